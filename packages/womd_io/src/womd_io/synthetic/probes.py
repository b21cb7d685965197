"""Interaction probes: scenes whose to-predict agent's future follows from *other* agents.

Four families (``ProbeFamily``), one preset each (``ProbeConfig.preset(name)``), all in the
WOMD ``Scenario`` schema of the main generator:

* ``queue``: the ego vehicle cruises towards a leader in its lane 20-80 m ahead that is stopped,
  slow, or as fast as the ego; it brakes (Intelligent Driver Model) only for a slow leader;
* ``yield``: the ego approaches a right turn onto a main road and yields at the line if and
  only if a vehicle on the main road reaches the merge point within ``time_gap`` seconds
  of the ego (or before it);
* ``crosswalk``: the ego approaches a crosswalk and stops before it while a pedestrian is on
  it or entering it, and does not stop for a pedestrian who stands at the kerb, walks along the
  sidewalk or has already passed the ego's lane;
* ``occluded_leader``: as ``queue``, but the leader was last seen 0.3-0.8 s before the current
  step and is not visible now (the lanes keep it: the paper's TiL).

What makes them probes: the ego's own history is the same constant-speed approach whatever
happens (its reaction starts at the current step, by construction) and the map is the same, so
only the other agent's current (or last seen) state tells the outcome; the outcome is drawn
with probability ``interact_probability``. ``generate_probe(..., interacts=True / False)``
forces it without changing any other draw, so two scenes differ only in that agent.

Which variant should fail (``ProbeConfig.needs``): ``queue``, ``yield`` and ``crosswalk`` need
other agents' states, which ``AL+G2`` (lanes only) never sees; ``AL+G12`` sees them through
the lanes (TiL), ``full`` also directly (A2A). ``occluded_leader`` needs an agent that is not
visible now, which only TiL passes on (``L2A`` and ``A2A`` connect visible agents only), so
``AL+G2`` should fail it and A2A should not help.

:func:`probe_oracle` is the rule of each family applied to the scene's states at and before
the current step with the nominal driver parameters (the generated drivers vary around them),
i.e. what a perfect predictor would do. The layout and rules are in ``docs/synthetic.md``.
"""

from __future__ import annotations

import dataclasses
import enum
import hashlib
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from ..scenario import (
    Difficulty,
    LaneType,
    MapFeature,
    MapFeatureKind,
    ObjectType,
    Scenario,
    SignalStates,
    Tracks,
)

F64 = npt.NDArray[np.float64]
Range = tuple[float, float]

STEPS, CURRENT, DT = 91, 10, 0.1
ROAD_HALF_LENGTH = 250.0  # the main road runs from x = -250 to 250 m (local frame)
LANE_WIDTH = 3.6
PIECE = 25.0  # lanes are cut into pieces of this length, as WOMD lanes are
TURN_RADIUS = 10.0
SIDEWALK = 7.5  # |y| of the sidewalks along the main road


class ProbeFamily(enum.Enum):
    QUEUE = "queue"
    YIELD = "yield"
    CROSSWALK = "crosswalk"
    OCCLUDED_LEADER = "occluded_leader"


@dataclass(frozen=True)
class ProbeConfig:
    """One probe family's parameters (``preset(family)``; ranges are sampled per scene).

    ``ego_speed`` the ego's approach speed (m/s); ``key_distance`` the leader's gap ahead
    (``queue``, ``occluded_leader``), the ego's distance to the yield line (``yield``) or to the
    crosswalk (``crosswalk``) in m; ``idm_*`` the nominal driver (IDM a, b, T, s0; each scene's
    driver is within +-``driver_spread`` of it); ``time_gap`` the gap the ego accepts at the
    merge (s); ``occluded_steps`` how many steps before the current one the leader was last
    seen; ``distractors`` vehicles on the other lanes.
    """

    family: ProbeFamily
    interact_probability: float = 0.5
    ego_speed: Range = (8.0, 14.0)
    key_distance: Range = (20.0, 80.0)
    idm_accel: float = 1.5
    idm_decel: float = 2.0
    idm_headway: float = 1.5
    idm_min_gap: float = 2.0
    max_brake: float = 8.0
    driver_spread: float = 0.1
    time_gap: float = 4.0
    occluded_steps: tuple[int, int] = (3, 8)
    distractors: tuple[int, int] = (2, 4)
    piece_length: float = PIECE

    def __post_init__(self) -> None:
        object.__setattr__(self, "family", ProbeFamily(self.family))
        if not 0.0 <= self.interact_probability <= 1.0:
            raise ValueError(
                f"ProbeConfig.interact_probability must be in [0, 1], got {self.interact_probability}"
            )
        for name in ("ego_speed", "key_distance"):
            lo, hi = getattr(self, name)
            if not 0.0 < lo <= hi:
                raise ValueError(f"ProbeConfig.{name} must be 0 < low <= high, got {(lo, hi)}")
        lo, hi = self.occluded_steps
        if not 1 <= lo <= hi <= CURRENT:
            raise ValueError(f"ProbeConfig.occluded_steps must be in 1..{CURRENT}, got {(lo, hi)}")
        if self.piece_length < 5.0:
            raise ValueError(f"ProbeConfig.piece_length must be >= 5 m, got {self.piece_length}")
        if not 0.0 <= self.driver_spread < 1.0:
            raise ValueError(
                f"ProbeConfig.driver_spread must be in [0, 1), got {self.driver_spread}"
            )

    @staticmethod
    def preset(name: str) -> ProbeConfig:
        """The family's preset: ``queue``, ``yield``, ``crosswalk`` or ``occluded_leader``."""
        try:
            family = ProbeFamily(name)
        except ValueError:
            names = [f.value for f in ProbeFamily]
            raise ValueError(f"unknown probe preset {name!r}; choose one of {names}") from None
        if family is ProbeFamily.YIELD:
            # the ego starts within the A2L radius (30 m) of the main-road lane it merges into,
            # and main-road lanes are long pieces (as WOMD lanes between junctions are), so
            # the conflicting vehicle upstream is in the ego's lane reach (O then F, F)
            return ProbeConfig(family, ego_speed=(5.0, 8.0), key_distance=(8.0, 18.0),
                               time_gap=3.0, piece_length=125.0)  # fmt: skip
        if family is ProbeFamily.CROSSWALK:
            return ProbeConfig(family, ego_speed=(8.0, 13.0), key_distance=(25.0, 60.0))
        return ProbeConfig(family)

    @property
    def needs(self) -> str:
        """What the family needs and the variant that should fail it (docs and reports)."""
        if self.family is ProbeFamily.OCCLUDED_LEADER:
            return "an agent not visible now (TiL only): AL+G2 should fail"
        return "other agents' current states (TiL or A2A): AL+G2 should fail"


@dataclass(frozen=True)
class ProbeScene:
    """A probe: the scenario, its family, the ego (the one track to predict), the agent it
    must react to (``key_agent``), whether that agent forces a reaction (``interacts``) and the
    local-to-global transform (``rotation`` rad, ``offset`` m) of its layout."""

    scenario: Scenario
    family: ProbeFamily
    ego: int
    key_agent: int
    interacts: bool
    rotation: float
    offset: F64


@dataclass(frozen=True)
class _Driver:
    accel: float
    decel: float
    headway: float
    min_gap: float
    max_brake: float


@dataclass
class _Agent:
    """One track in the local frame: ``xy`` ``[T, 2]``, ``heading`` ``[T]``, ``valid`` ``[T]``."""

    kind: ObjectType
    xy: F64
    heading: F64
    valid: npt.NDArray[np.bool_]
    size: tuple[float, float, float]


# --------------------------------------------------------------------------- kinematics


def _path_points(path: F64, s: F64) -> tuple[F64, F64]:
    """Positions ``[T, 2]`` and headings ``[T]`` at arc lengths ``s`` along polyline ``path``."""
    seg = np.diff(path, axis=0)
    cum = np.concatenate([[0.0], np.cumsum(np.hypot(seg[:, 0], seg[:, 1]))])
    xy = np.stack([np.interp(s, cum, path[:, 0]), np.interp(s, cum, path[:, 1])], axis=-1)
    k = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg) - 1)
    return xy, np.arctan2(seg[k, 1], seg[k, 0])


def _idm(s0: float, v0: float, obstacle: F64, obstacle_v: F64, driver: _Driver) -> F64:
    """Arc lengths ``[T]`` from the current step on (``s0`` at index 0) of an IDM driver
    (Treiber et al. 2000) with desired speed ``v0`` behind ``obstacle`` (the arc length of the
    obstacle's rear minus the driver's half length, ``inf`` for none) moving at ``obstacle_v``."""
    n = obstacle.shape[0]
    s, v = np.empty(n), v0
    s[0] = s0
    root = 2.0 * np.sqrt(driver.accel * driver.decel)
    for k in range(n - 1):
        gap = max(obstacle[k] - s[k], 0.1)
        dv = v - obstacle_v[k]
        s_star = driver.min_gap + max(0.0, v * driver.headway + v * dv / root)
        acc = driver.accel * (1.0 - (v / v0) ** 4 - (s_star / gap) ** 2)
        acc = min(max(acc, -driver.max_brake), driver.accel)
        v_new = max(v + acc * DT, 0.0)
        s[k + 1] = s[k] + 0.5 * (v + v_new) * DT
        v = v_new
    return s


def _timeline(s_now: float, v: float) -> F64:
    """Arc lengths ``[STEPS]`` of constant speed ``v`` through ``s_now`` at the current step."""
    return s_now + v * (np.arange(STEPS, dtype=np.float64) - CURRENT) * DT


def _straight(x_now: float, y: float, v: float, heading: float = 0.0) -> tuple[F64, F64]:
    """A constant-speed track along ``y`` (``heading`` 0: +x, pi: -x)."""
    d = np.cos(heading)
    x = x_now + d * v * (np.arange(STEPS) - CURRENT) * DT
    return np.stack([x, np.full(STEPS, y)], axis=-1), np.full(STEPS, heading)


# --------------------------------------------------------------------------- map


def _lane_chain(p0: F64, p1: F64, cuts: F64, base: int, speed_mph: float) -> list[MapFeature]:
    """A straight lane from ``p0`` to ``p1`` cut at the arc lengths ``cuts`` into pieces
    (ids ``base``, ``base + 1``, ...) chained by exit/entry, sampled every 0.5 m."""
    length = float(np.hypot(*(p1 - p0)))
    edges = np.concatenate([[0.0], cuts[(cuts > 1.0) & (cuts < length - 1.0)], [length]])
    u = (p1 - p0) / length
    feats = []
    for i in range(len(edges) - 1):
        n = max(2, int(round((edges[i + 1] - edges[i]) / 0.5)) + 1)
        s = np.linspace(edges[i], edges[i + 1], n)
        pts = p0[None, :] + s[:, None] * u[None, :]
        feats.append(_lane(base + i, pts, speed_mph, (base + i - 1,) if i else (),
                           (base + i + 1,) if i < len(edges) - 2 else ()))  # fmt: skip
    return feats


def _lane(
    fid: int, xy: F64, mph: float, entry: tuple[int, ...], exit_: tuple[int, ...]
) -> MapFeature:
    pts = np.column_stack([xy, np.zeros(len(xy))])
    return MapFeature(
        id=fid, kind=MapFeatureKind.LANE, points=pts, lane_type=int(LaneType.SURFACE_STREET),
        speed_limit_mph=mph, entry_lanes=entry, exit_lanes=exit_,
    )  # fmt: skip


def probe_ego_path(family: ProbeFamily, piece_length: float = PIECE) -> F64:
    """The ego's lane path polyline ``[P, 2]`` of a probe family (local frame), as the
    generator lays it out (for diagnostics that look along the ego's path)."""
    return _map(family, None, piece_length)[1]


def points_along(path: F64, s: F64) -> tuple[F64, F64]:
    """Positions ``[T, 2]`` and headings ``[T]`` at arc lengths ``s`` along polyline ``path``."""
    return _path_points(path, s)


def _map(
    family: ProbeFamily, crosswalk_x: float | None, piece: float = PIECE
) -> tuple[list[MapFeature], F64]:
    """Map features (local frame) and the ego's path polyline.

    Main road: eastbound lanes ``E0`` (y = 0) and ``E1`` (y = -3.6, the right lane) and the
    westbound ``W0`` (y = 3.6); for ``yield`` a northbound side road at x = 0 ending at
    y = -13.6 with a right-turn connector onto ``E1`` at x = 10.
    """
    L = ROAD_HALF_LENGTH
    start = 10.0 + L - piece * np.floor((10.0 + L) / piece)
    cuts = np.arange(start, 2 * L, piece)  # E lanes: a piece starts at x = 10
    feats = _lane_chain(np.array([-L, 0.0]), np.array([L, 0.0]), cuts, 100, 35.0)
    e1 = _lane_chain(np.array([-L, -LANE_WIDTH]), np.array([L, -LANE_WIDTH]), cuts, 200, 35.0)
    feats += e1
    feats += _lane_chain(np.array([L, LANE_WIDTH]), np.array([-L, LANE_WIDTH]), cuts, 300, 35.0)
    path = np.array([[-L, 0.0], [L, 0.0]])
    fid = 400
    if family is ProbeFamily.YIELD:
        y_line = -LANE_WIDTH - TURN_RADIUS
        side = _lane_chain(np.array([0.0, -L]), np.array([0.0, y_line]),
                           np.arange(PIECE, L, PIECE), 500, 25.0)  # fmt: skip
        ang = np.linspace(np.pi, np.pi / 2, 32)
        arc = np.column_stack([TURN_RADIUS + TURN_RADIUS * np.cos(ang),
                               y_line + TURN_RADIUS * np.sin(ang)])  # fmt: skip
        target = next(f.id for f in e1 if abs(f.points[0, 0] - TURN_RADIUS) < 1e-6)
        conn = _lane(490, arc, 15.0, (side[-1].id,), (target,))
        side[-1] = dataclasses.replace(side[-1], exit_lanes=(conn.id,))
        e1_target = next(i for i, f in enumerate(feats) if f.id == target)
        feats[e1_target] = dataclasses.replace(
            feats[e1_target], entry_lanes=(*feats[e1_target].entry_lanes, conn.id)
        )
        feats += [*side, conn]
        path = np.concatenate([[[0.0, -L]], arc, [[L, -LANE_WIDTH]]])
    for y in (-LANE_WIDTH - 1.8, LANE_WIDTH + 1.8):
        pts = np.column_stack([np.linspace(-L, L, 101), np.full(101, y), np.zeros(101)])
        feats.append(MapFeature(id=fid, kind=MapFeatureKind.ROAD_EDGE, points=pts, line_type=1))
        fid += 1
    if crosswalk_x is not None:
        c = crosswalk_x
        poly = np.array([[c - 2, -SIDEWALK + 1, 0], [c + 2, -SIDEWALK + 1, 0],
                         [c + 2, SIDEWALK - 1, 0], [c - 2, SIDEWALK - 1, 0]])  # fmt: skip
        feats.append(MapFeature(id=fid, kind=MapFeatureKind.CROSSWALK, points=poly))
    return feats, path


# --------------------------------------------------------------------------- families


def _driver(cfg: ProbeConfig, rng: np.random.Generator | None) -> _Driver:
    """The nominal driver (``rng`` None: the oracle's) or one drawn around it."""

    def f() -> float:
        return (
            1.0 if rng is None else float(rng.uniform(1 - cfg.driver_spread, 1 + cfg.driver_spread))
        )

    return _Driver(cfg.idm_accel * f(), cfg.idm_decel * f(), cfg.idm_headway * f(),
                   cfg.idm_min_gap * f(), cfg.max_brake)  # fmt: skip


@dataclass(frozen=True)
class _KeyState:
    """What the ego reacts to, as seen at (or last before) the current step, in the local
    frame: position, velocity, length, and the step it was seen at."""

    xy: F64
    vel: F64
    length: float
    step: int


def ego_future_s(
    family: ProbeFamily, cfg: ProbeConfig, driver: _Driver, s_now: float, v: float,
    ego_len: float, key: _KeyState, path: F64,
) -> F64:  # fmt: skip
    """The family's rule: the ego's arc lengths ``[STEPS - CURRENT]`` along ``path`` from the
    current step on, given what it reacts to (``key``, extrapolated at constant velocity)."""
    n = STEPS - CURRENT
    t = (np.arange(n) + CURRENT - key.step) * DT  # time since the key agent was seen
    key_xy = key.xy[None, :] + t[:, None] * key.vel[None, :]
    half = 0.5 * ego_len
    inf = np.full(n, np.inf)
    if family in (ProbeFamily.QUEUE, ProbeFamily.OCCLUDED_LEADER):
        lead = key_xy[:, 0] + ROAD_HALF_LENGTH - 0.5 * key.length - half
        return _idm(s_now, v, lead, np.full(n, key.vel[0]), driver)
    if family is ProbeFamily.YIELD:
        s_line = ROAD_HALF_LENGTH - LANE_WIDTH - TURN_RADIUS  # arc length of the yield line
        s_merge = s_line + 0.5 * np.pi * TURN_RADIUS
        t_ego = (s_merge - s_now) / v
        t_key = (TURN_RADIUS - key.xy[0]) / max(key.vel[0], 0.1) - (CURRENT - key.step) * DT
        if not 0.0 < t_key < t_ego + cfg.time_gap:
            return _idm(s_now, v, inf, np.zeros(n), driver)
        release = t_key + 1.0  # the key vehicle is past the merge point
        stop = np.where(np.arange(n) * DT < release, s_line - half, np.inf)
        return _idm(s_now, v, stop, np.zeros(n), driver)
    # crosswalk: a pedestrian on it, not yet 2.5 m past the ego's lane, holds the ego 1.5 m
    # before it (the crosswalk is 4 m wide and centred on the pedestrian's walking line)
    if not -SIDEWALK + 0.5 <= key_xy[0, 1] <= 2.5:
        return _idm(s_now, v, inf, np.zeros(n), driver)
    hold = np.arange(n) * DT < _leave_time(key)
    stop = np.where(hold, key_xy[0, 0] + ROAD_HALF_LENGTH - 2.0 - 1.5 - half, np.inf)
    return _idm(s_now, v, stop, np.zeros(n), driver)


def _leave_time(key: _KeyState) -> float:
    """Seconds from the current step until a northbound pedestrian is 2.5 m past y = 0."""
    if key.vel[1] <= 0.2:
        return np.inf if key.xy[1] < 2.5 else 0.0
    return max((2.5 - key.xy[1]) / key.vel[1] - (CURRENT - key.step) * DT, 0.0)


def _vehicle_size(rng: np.random.Generator) -> tuple[float, float, float]:
    return (
        float(rng.uniform(4.2, 5.2)),
        float(rng.uniform(1.8, 2.0)),
        float(rng.uniform(1.4, 1.8)),
    )


def _build(cfg: ProbeConfig, rng: np.random.Generator, interacts: bool) -> tuple[list[_Agent], int, int, list[MapFeature]]:  # fmt: skip
    """Agents (local frame), ego and key indices, map: the layout of one family."""
    fam = cfg.family
    v = float(rng.uniform(*cfg.ego_speed))
    dist = float(rng.uniform(*cfg.key_distance))
    driver = _driver(cfg, rng)
    ego_size, key_size = _vehicle_size(rng), _vehicle_size(rng)
    steps = np.arange(STEPS)
    crosswalk_x = None
    ego_x = float(rng.uniform(-70.0, -40.0))
    if fam is ProbeFamily.CROSSWALK:
        crosswalk_x = ego_x + dist
    feats, path = _map(fam, crosswalk_x, cfg.piece_length)
    L = ROAD_HALF_LENGTH
    key_valid = np.ones(STEPS, bool)
    u = float(rng.uniform())  # the key agent's state within its outcome (same draw either way)
    if fam in (ProbeFamily.QUEUE, ProbeFamily.OCCLUDED_LEADER):
        s_now = ego_x + L
        if interacts:  # stopped or slow
            key_v = 0.0 if (u < 0.5 or fam is ProbeFamily.OCCLUDED_LEADER) else v * (0.15 + 0.5 * u)
        else:
            key_v = v * (1.0 + 0.3 * u)
        seen = CURRENT
        if fam is ProbeFamily.OCCLUDED_LEADER:
            seen = CURRENT - int(rng.integers(cfg.occluded_steps[0], cfg.occluded_steps[1] + 1))
            key_valid[seen + 1 :] = False
        # ``dist``: bumper-to-bumper gap at the current step
        key_xy, key_h = _straight(ego_x + dist + 0.5 * (ego_size[0] + key_size[0]), 0.0, key_v)
        key = _KeyState(key_xy[seen], np.array([key_v, 0.0]), key_size[0], seen)
        key_agent = _Agent(ObjectType.VEHICLE, key_xy, key_h, key_valid, key_size)
    elif fam is ProbeFamily.YIELD:
        s_line = L - LANE_WIDTH - TURN_RADIUS
        s_now = s_line - dist
        s_merge = s_line + 0.5 * np.pi * TURN_RADIUS
        t_ego = (s_merge - s_now) / v
        key_v = float(rng.uniform(8.0, 12.0))
        # time for the key vehicle to reach the merge point: yield iff 0 < t < t_ego + gap
        hi = t_ego + cfg.time_gap
        t_key = 0.3 + u * (hi - 0.6) if interacts else (
            -2.0 + 2.0 * u if u < 0.3 else hi + 0.5 + 6.0 * (u - 0.3)
        )  # fmt: skip
        key_xy, key_h = _straight(TURN_RADIUS - key_v * t_key, -LANE_WIDTH, key_v)
        key = _KeyState(key_xy[CURRENT], np.array([key_v, 0.0]), key_size[0], CURRENT)
        key_agent = _Agent(ObjectType.VEHICLE, key_xy, key_h, key_valid, key_size)
    else:  # crosswalk
        s_now = ego_x + L
        speed = float(rng.uniform(1.0, 1.6))
        cx = crosswalk_x if crosswalk_x is not None else 0.0
        if interacts:  # on the crosswalk or entering it, walking north
            y_now = -SIDEWALK + 0.5 + u * (SIDEWALK - 0.5)
            vel = np.array([0.0, speed])
        elif u < 0.35:  # standing at the kerb
            y_now, vel = -SIDEWALK, np.zeros(2)
        elif u < 0.7:  # walking along the sidewalk
            y_now, vel = -SIDEWALK, np.array([speed if u < 0.52 else -speed, 0.0])
        else:  # already past the ego's lane
            y_now, vel = 2.6 + (u - 0.7) * 10.0, np.array([0.0, speed])
        jitter = float(rng.uniform(-3.0, 3.0))  # drawn in every case (same later draws)
        x_now = cx if vel[0] == 0 else cx + jitter
        t = (steps - CURRENT) * DT
        pxy = np.stack([x_now + vel[0] * t, y_now + vel[1] * t], axis=-1)
        pxy[:, 1] = np.minimum(pxy[:, 1], SIDEWALK)  # reached the far sidewalk: stays there
        heading = np.full(STEPS, np.arctan2(vel[1], vel[0]) if np.any(vel) else np.pi / 2)
        key = _KeyState(pxy[CURRENT], vel, 0.5, CURRENT)
        key_size = (0.6, 0.6, 1.7)
        key_agent = _Agent(ObjectType.PEDESTRIAN, pxy, heading, key_valid, key_size)
    # the ego: constant speed up to the current step, then the family's rule
    s_hist = _timeline(s_now, v)[: CURRENT + 1]
    s_fut = ego_future_s(fam, cfg, driver, s_now, v, ego_size[0], key, path)
    ego_xy, ego_h = _path_points(path, np.concatenate([s_hist, s_fut[1:]]))
    ego = _Agent(ObjectType.VEHICLE, ego_xy, ego_h, np.ones(STEPS, bool), ego_size)
    agents = [ego, key_agent]
    # the SDC and distractors: constant speed on the other lanes (some stopped)
    sdc_xy, sdc_h = _straight(
        float(rng.uniform(-20.0, 40.0)), LANE_WIDTH, float(rng.uniform(7, 12)), np.pi
    )
    agents.append(
        _Agent(ObjectType.VEHICLE, sdc_xy, sdc_h, np.ones(STEPS, bool), _vehicle_size(rng))
    )
    other_lanes = (-LANE_WIDTH, LANE_WIDTH) if fam is not ProbeFamily.YIELD else (0.0, LANE_WIDTH)
    for _ in range(int(rng.integers(cfg.distractors[0], cfg.distractors[1] + 1))):
        y = float(rng.choice(other_lanes))
        dv = 0.0 if rng.uniform() < 0.3 else float(rng.uniform(5.0, 14.0))
        xy, h = _straight(float(rng.uniform(-90.0, 110.0)), y, dv, 0.0 if y <= 0 else np.pi)
        agents.append(_Agent(ObjectType.VEHICLE, xy, h, np.ones(STEPS, bool), _vehicle_size(rng)))
    for a in agents:  # off the map: not observed
        a.valid &= (np.abs(a.xy[:, 0]) <= L) & (np.abs(a.xy[:, 1]) <= L)
    return agents, 0, 1, feats


def _probe_id(family: ProbeFamily, seed: int, index: int) -> str:
    return hashlib.blake2b(
        f"womd-probe/{family.value}/{seed}/{index}".encode(), digest_size=8
    ).hexdigest()


def generate_probe(
    seed: int, config: ProbeConfig, index: int = 0, interacts: bool | None = None
) -> ProbeScene:
    """Probe scene ``index`` of ``seed`` (deterministic). ``interacts`` forces the outcome
    (the key agent's state class) and leaves every other draw as it was."""
    if seed < 0 or index < 0:
        raise ValueError(f"seed and index must be >= 0, got {seed}, {index}")
    fam = config.family
    rng = np.random.default_rng(np.random.SeedSequence([seed, index, list(ProbeFamily).index(fam)]))
    draw = bool(rng.uniform() < config.interact_probability)
    rot, sign = float(rng.uniform(-np.pi, np.pi)), rng.choice([-1.0, 1.0], size=2)
    offset = sign * rng.uniform(1000.0, 9000.0, size=2)
    inter = draw if interacts is None else bool(interacts)
    agents, ego, key, feats = _build(config, rng, inter)
    scn = _to_scenario(_probe_id(fam, seed, index), agents, ego, key, feats, rot, offset)
    return ProbeScene(scn, fam, ego, key, inter, rot, offset)


def _to_scenario(
    sid: str, agents: list[_Agent], ego: int, key: int, feats: list[MapFeature],
    rot: float, offset: F64,
) -> Scenario:  # fmt: skip
    c, s = np.cos(rot), np.sin(rot)
    r = np.array([[c, -s], [s, c]])
    xy = np.stack([a.xy for a in agents]) @ r.T + offset  # [N, T, 2]
    head = (np.stack([a.heading for a in agents]) + rot + np.pi) % (2 * np.pi) - np.pi
    local_xy = np.stack([a.xy for a in agents])
    step = np.diff(local_xy, axis=1) / DT  # backward differences: exact for constant speed
    vel = np.concatenate([step[:, :1], step], axis=1) @ r.T
    valid = np.stack([a.valid for a in agents])
    n = len(agents)
    size = np.array([a.size for a in agents], np.float32)

    def grid(v: np.ndarray, dtype: type) -> np.ndarray:
        return np.where(valid, v, 0).astype(dtype)

    tracks = Tracks(
        object_id=np.arange(1, n + 1, dtype=np.int64) * 7 + 1000,
        object_type=np.array([int(a.kind) for a in agents], np.int8),
        center_x=grid(xy[..., 0], np.float64),
        center_y=grid(xy[..., 1], np.float64),
        center_z=grid(np.broadcast_to(0.5 * size[:, 2:3], valid.shape), np.float64),
        length=grid(np.broadcast_to(size[:, 0:1], valid.shape), np.float32),
        width=grid(np.broadcast_to(size[:, 1:2], valid.shape), np.float32),
        height=grid(np.broadcast_to(size[:, 2:3], valid.shape), np.float32),
        heading=grid(head, np.float32),
        velocity_x=grid(vel[..., 0], np.float32),
        velocity_y=grid(vel[..., 1], np.float32),
        valid=valid,
    )
    moved = feats_global(feats, r, offset)
    cv_end = xy[ego, CURRENT] + vel[ego, CURRENT] * (STEPS - 1 - CURRENT) * DT
    hard = float(np.hypot(*(xy[ego, -1] - cv_end))) > 10.0
    return Scenario(
        scenario_id=sid,
        timestamps_seconds=np.round(np.arange(STEPS) * DT, 6),
        current_time_index=CURRENT,
        sdc_track_index=2,
        tracks=tracks,
        map_features=moved,
        signal_states=SignalStates.empty(),
        num_dynamic_map_states=STEPS,
        tracks_to_predict=np.array([ego], np.int32),
        tracks_to_predict_difficulty=np.array(
            [int(Difficulty.LEVEL_2 if hard else Difficulty.LEVEL_1)], np.int8
        ),
        objects_of_interest=tracks.object_id[[ego, key]].astype(np.int32),
    )


def feats_global(feats: list[MapFeature], r: F64, offset: F64) -> tuple[MapFeature, ...]:
    """Map features moved from the local frame by rotation ``r`` and ``offset``."""
    out = []
    for f in feats:
        p = f.points.copy()
        p[:, :2] = p[:, :2] @ r.T + offset
        out.append(dataclasses.replace(f, points=p))
    return tuple(out)


def probe_oracle(probe: ProbeScene, config: ProbeConfig) -> F64:
    """``[STEPS - CURRENT - 1, 2]`` global positions of the ego at steps 11..90 by the family's
    rule, from the scene's states at and before the current step (the key agent's last valid
    one) and the nominal driver: what a perfect predictor would predict."""
    scn, tr = probe.scenario, probe.scenario.tracks
    c, s = np.cos(probe.rotation), np.sin(probe.rotation)
    r = np.array([[c, -s], [s, c]])

    def local(p: F64) -> F64:
        return (p - probe.offset) @ r  # inverse rotation

    cur = scn.current_time_index
    k = probe.key_agent
    seen = int(np.flatnonzero(tr.valid[k, : cur + 1])[-1])
    kxy = local(tr.xy()[k, seen])
    kvel = np.array([tr.velocity_x[k, seen], tr.velocity_y[k, seen]], np.float64) @ r
    key = _KeyState(kxy, kvel, float(tr.length[k, seen]), seen)
    exy = local(tr.xy()[probe.ego, cur])
    ev = float(np.hypot(tr.velocity_x[probe.ego, cur], tr.velocity_y[probe.ego, cur]))
    _, path = _map(config.family, None, config.piece_length)
    seg = np.diff(path, axis=0)
    cum = np.concatenate([[0.0], np.cumsum(np.hypot(seg[:, 0], seg[:, 1]))])
    # arc length of the ego's current position: nearest point of the path polyline
    dense = np.linspace(0.0, cum[-1], int(cum[-1] / 0.05) + 1)
    pts, _ = _path_points(path, dense)
    s_now = float(dense[np.argmin(np.hypot(*(pts - exy).T))])
    fut = ego_future_s(config.family, config, _driver(config, None), s_now, ev,
                       float(tr.length[probe.ego, cur]), key, path)  # fmt: skip
    xy, _ = _path_points(path, fut[1:])
    return xy @ r.T + probe.offset
