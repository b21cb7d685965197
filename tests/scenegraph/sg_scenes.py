"""Hand-built WOMD-schema scenarios for the scenegraph tests (no files, no generator)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from womd_io.scenario import (
    LaneNeighbor,
    MapFeature,
    MapFeatureKind,
    Scenario,
    SignalStates,
    Tracks,
)

T = 91
CUR = 10


@dataclass
class Lane:
    id: int
    points: Sequence[Sequence[float]]  # [P, 2]
    exits: Sequence[int] = ()
    entries: Sequence[int] = ()
    left: Sequence[int] = ()
    right: Sequence[int] = ()
    lane_type: int = 2
    neighbor_ranges: dict[int, tuple[int, int, int, int]] = field(default_factory=dict)


@dataclass
class Agent:
    x: float
    y: float
    heading: float = 0.0
    visible: bool = True  # valid at the current step (else valid only at steps 0..5)
    speed: float = 0.0


def straight(x0: float, y0: float, x1: float, y1: float, n: int = 11) -> list[list[float]]:
    return np.stack([np.linspace(x0, x1, n), np.linspace(y0, y1, n)], 1).tolist()


def lane_feature(lane: Lane, by_id: dict[int, Lane]) -> MapFeature:
    pts = np.asarray(lane.points, dtype=np.float64).reshape(-1, 2)
    pts3 = np.concatenate([pts, np.zeros((pts.shape[0], 1))], axis=1)

    def nbrs(ids: Sequence[int]) -> tuple[LaneNeighbor, ...]:
        out = []
        for i in ids:
            if i in lane.neighbor_ranges:
                a, b, c, d = lane.neighbor_ranges[i]
            else:
                other = by_id.get(i)
                m = len(other.points) - 1 if other is not None else 0
                a, b, c, d = 0, pts.shape[0] - 1, 0, m
            out.append(LaneNeighbor(i, a, b, c, d))
        return tuple(out)

    return MapFeature(
        id=lane.id,
        kind=MapFeatureKind.LANE,
        points=pts3,
        lane_type=lane.lane_type,
        speed_limit_mph=25.0,
        entry_lanes=tuple(lane.entries),
        exit_lanes=tuple(lane.exits),
        left_neighbors=nbrs(lane.left),
        right_neighbors=nbrs(lane.right),
    )


def make_tracks(agents: Sequence[Agent], num_steps: int = T, cur: int = CUR) -> Tracks:
    n = len(agents)
    t = np.arange(num_steps, dtype=np.float64) - cur
    x = np.zeros((n, num_steps))
    y = np.zeros((n, num_steps))
    hd = np.zeros((n, num_steps), np.float32)
    vx = np.zeros((n, num_steps), np.float32)
    vy = np.zeros((n, num_steps), np.float32)
    valid = np.ones((n, num_steps), bool)
    for i, a in enumerate(agents):
        c, s = np.cos(a.heading), np.sin(a.heading)
        x[i] = a.x + a.speed * 0.1 * t * c
        y[i] = a.y + a.speed * 0.1 * t * s
        hd[i] = a.heading
        vx[i] = a.speed * c
        vy[i] = a.speed * s
        if not a.visible:
            valid[i, 6:] = False
            # last valid history position is the agent's (x, y)
            x[i] -= a.speed * 0.1 * (5 - cur) * c
            y[i] -= a.speed * 0.1 * (5 - cur) * s
    ones = np.ones((n, num_steps), np.float32)
    return Tracks(
        object_id=np.arange(100, 100 + n, dtype=np.int64),
        object_type=np.ones(n, np.int8),
        center_x=x,
        center_y=y,
        center_z=np.zeros((n, num_steps)),
        length=4.5 * ones,
        width=2.0 * ones,
        height=1.5 * ones,
        heading=hd,
        velocity_x=vx,
        velocity_y=vy,
        valid=valid,
    )


def make_scenario(
    lanes: Sequence[Lane],
    agents: Sequence[Agent],
    scenario_id: str = "hand",
    extra_features: Sequence[MapFeature] = (),
    signals: SignalStates | None = None,
) -> Scenario:
    by_id = {ln.id: ln for ln in lanes}
    feats = tuple(lane_feature(ln, by_id) for ln in lanes) + tuple(extra_features)
    return Scenario(
        scenario_id=scenario_id,
        timestamps_seconds=np.arange(T) * 0.1,
        current_time_index=CUR,
        sdc_track_index=0,
        tracks=make_tracks(agents),
        map_features=feats,
        signal_states=signals if signals is not None else SignalStates.empty(),
        num_dynamic_map_states=T,
        tracks_to_predict=np.array([0], np.int32) if agents else np.zeros(0, np.int32),
        tracks_to_predict_difficulty=np.zeros(1 if agents else 0, np.int8),
    )


def edges(g, name: str) -> set[tuple[int, int]]:  # type: ignore[no-untyped-def]
    """Edge set ``{(src, dst)}`` of relation ``name``."""
    r = g.relations[name]
    src, dst = r.edge_index()
    return set(zip(src.tolist(), dst.tolist(), strict=True))


def random_scenario(
    seed: int, num_lanes: int = 40, num_agents: int = 25, min_points: int = 1
) -> Scenario:
    """A random map: curved lanes over a 200 m square with random exits, entries and
    neighbours (some dangling ids, some self references), agents near lanes, some not valid
    now; coordinates offset by kilometres as in WOMD."""
    rng = np.random.default_rng(seed)
    off = rng.uniform(-5000, 5000, size=2)
    lanes = []
    for i in range(num_lanes):
        p0 = rng.uniform(0, 200, size=2)
        ang = rng.uniform(-np.pi, np.pi)
        n = int(rng.integers(min_points, 30))
        steps = rng.uniform(0.0, 3.0, size=(n - 1, 1)) * np.stack(
            [np.cos(ang + np.cumsum(rng.normal(0, 0.1, n - 1))),
             np.sin(ang + np.cumsum(rng.normal(0, 0.1, n - 1)))], 1)  # fmt: skip
        pts = np.concatenate([p0[None], p0 + np.cumsum(steps, axis=0)]) + off
        ids = 1000 + i

        def pick(k: int) -> list[int]:
            out = rng.integers(1000, 1000 + num_lanes + 3, size=k).tolist()  # +3: dangling
            return out

        lanes.append(
            Lane(
                ids,
                pts.tolist(),
                exits=pick(int(rng.integers(0, 3))),
                entries=pick(int(rng.integers(0, 3))),
                left=pick(int(rng.integers(0, 2))),
                right=pick(int(rng.integers(0, 2))),
            )
        )
    agents = []
    for _ in range(num_agents):
        lane = lanes[int(rng.integers(num_lanes))]
        p = np.asarray(lane.points)[int(rng.integers(len(lane.points)))]
        q = p + rng.normal(0, 3.0, size=2)
        agents.append(
            Agent(
                float(q[0]),
                float(q[1]),
                float(rng.uniform(-np.pi, np.pi)),
                visible=bool(rng.random() < 0.8),
                speed=float(rng.uniform(0, 10)),
            )  # fmt: skip
        )
    return make_scenario(lanes, agents, scenario_id=f"random-{seed}")


_REAL: dict[str, Scenario] = {}


def load_real(path) -> Scenario:  # type: ignore[no-untyped-def]
    """The real WOMD sample scenario (decoded once per session)."""
    key = str(path)
    if key not in _REAL:
        from womd_io.codec import decode_scenario
        from womd_io.tfrecord import iter_records

        _REAL[key] = decode_scenario(next(iter(iter_records(path))).payload)
    return _REAL[key]


def transform_scenario(scn: Scenario, angle: float, tx: float, ty: float) -> Scenario:
    """Rotate the whole scene by ``angle`` about the origin, then translate by ``(tx, ty)``."""
    from dataclasses import replace

    c, s = np.cos(angle), np.sin(angle)

    def xy(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return c * x - s * y + tx, s * x + c * y + ty

    tr = scn.tracks
    x, y = xy(tr.center_x, tr.center_y)
    vx = (c * tr.velocity_x - s * tr.velocity_y).astype(np.float32)
    vy = (s * tr.velocity_x + c * tr.velocity_y).astype(np.float32)
    hd = (tr.heading.astype(np.float64) + angle).astype(np.float32)
    tracks = replace(tr, center_x=x, center_y=y, velocity_x=vx, velocity_y=vy, heading=hd)
    feats = []
    for f in scn.map_features:
        p = f.points.copy()
        p[:, 0], p[:, 1] = xy(f.points[:, 0], f.points[:, 1])
        feats.append(replace(f, points=p))
    return replace(scn, tracks=tracks, map_features=tuple(feats))


_SYNTH: dict[tuple[int, str], Scenario] = {}


def synthetic(seed: int, preset: str = "womd") -> Scenario:
    """``womd_io.synthetic.generate_scenario(seed, SynthConfig.preset(preset))``, generated
    once per session; skips the calling test when the generator is not available."""
    key = (seed, preset)
    if key not in _SYNTH:
        try:
            from womd_io.synthetic import SynthConfig, generate_scenario
        except ImportError:
            import pytest

            pytest.skip("womd_io.synthetic.generate_scenario is not available")
        _SYNTH[key] = generate_scenario(seed, SynthConfig.preset(preset))
    return _SYNTH[key]
