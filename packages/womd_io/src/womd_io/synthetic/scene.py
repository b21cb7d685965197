"""One synthetic scene: map, signals, agents, sensing and selection, as a WOMD ``Scenario``."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from ..scenario import (
    LaneNeighbor,
    MapFeature,
    MapFeatureKind,
    ObjectType,
    Scenario,
    SignalStates,
    Tracks,
)
from .config import SynthConfig
from .road_network import RoadNetwork, build_road_network
from .selection import select_tracks_to_predict
from .sensing import validity
from .signals import build_signal_plan
from .traffic import simulate_traffic
from .vulnerable_users import pedestrian_trajectories, plan_pedestrians

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]
B = npt.NDArray[np.bool_]


class AgentKind:
    """Where a track comes from in the simulation (ground truth, not in the proto)."""

    MOVING_VEHICLE = 0  # lane-following vehicle
    CYCLIST = 1  # lane-following cyclist
    PARKED = 2
    PEDESTRIAN = 3


@dataclass(frozen=True)
class SceneTruth:
    """Simulation ground truth aligned with the scenario's tracks (``N`` tracks, ``T`` steps).

    ``kind`` ``[N]`` :class:`AgentKind`; ``exists`` ``[N, T]`` the agent is on the map (valid or
    not); ``lane`` ``[N, T]`` map feature id of the lane a lane follower is on (-1 otherwise);
    ``accel`` ``[N, T]`` its longitudinal acceleration; ``leader`` ``[N, T]`` the track index of
    the agent ahead along its route within 80 m (-1 none or not a track) and ``leader_accel``
    ``[N, T]`` that leader's acceleration (NaN without a leader, also when the leader is not a
    track); ``speed`` ``[N, T]`` the true speed of every agent; ``lane_changes`` counts the lane
    changes of the whole simulation.
    """

    kind: npt.NDArray[np.int8]
    exists: B
    lane: I64
    accel: F64
    speed: F64
    leader: I64
    leader_accel: F64
    lane_changes: int


@dataclass(frozen=True)
class SyntheticScene:
    scenario: Scenario
    truth: SceneTruth


def scenario_id(seed: int, index: int) -> str:
    """16 hex digits derived from ``(seed, index)`` (WOMD ids are 16 hex digits too)."""
    return hashlib.blake2b(f"womd-synth/{seed}/{index}".encode(), digest_size=8).hexdigest()


def _rng(seed: int, index: int) -> np.random.Generator:
    if seed < 0 or index < 0:
        raise ValueError(f"seed and index must be non-negative, got seed={seed}, index={index}")
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(index)]))


def _parked(net: RoadNetwork, rng: np.random.Generator, cfg: SynthConfig) -> tuple[F64, F64]:
    """Parked vehicles along local-road kerbs: positions ``[P, 2]`` and headings ``[P]``."""
    density = rng.uniform(*cfg.parked_per_km) / 1000.0
    pos, hdg = [], []
    for k0, k1, side in net.kerbs:
        d = k1 - k0
        ln = float(np.hypot(*d))
        n = int(rng.poisson(density * ln))
        if n == 0 or ln < 8.0:
            continue
        t = np.sort(rng.uniform(0.0, max(ln - 6.5 * n, 1.0), size=n)) + 6.5 * np.arange(n)
        t = t[t < ln]
        u = d / ln
        pos.append(k0 + t[:, None] * u)
        base = np.arctan2(u[1], u[0]) + (np.pi if side > 0 else 0.0)
        hdg.append(base + rng.normal(0.0, 0.03, size=t.size))
    if not pos:
        return np.zeros((0, 2)), np.zeros(0)
    return np.concatenate(pos), np.concatenate(hdg)


def generate_scene(
    seed: int, config: SynthConfig = SynthConfig(), index: int = 0
) -> SyntheticScene:
    """Generate scene ``index`` of the synthetic dataset with ``seed``: scenario and truth.

    Deterministic: the numpy generator is seeded with ``SeedSequence([seed, index])``.
    """
    cfg = config
    rng = _rng(seed, index)
    net = build_road_network(rng, cfg)
    signals = build_signal_plan(net, rng, cfg)
    ped_plan = plan_pedestrians(net, rng, cfg)
    traffic, ped_prog = simulate_traffic(net, signals, ped_plan, rng, cfg)
    peds = pedestrian_trajectories(ped_plan, ped_prog, cfg.dt)
    t0, t1 = cfg.burn_in_steps, cfg.burn_in_steps + cfg.num_steps
    steps = cfg.num_steps
    cur = cfg.current_time_index

    # ---- gather agents over the recorded window --------------------------------------------
    tr_keep = np.flatnonzero(traffic.active[t0:t1].any(axis=0))
    p_xy, p_h = _parked(net, rng, cfg)
    npk = p_xy.shape[0]
    npd = peds.num
    ntr = tr_keep.size
    n = ntr + npk + npd
    xy = np.zeros((steps, n, 2))
    head = np.zeros((steps, n))
    vel = np.zeros((steps, n, 2))
    exists = np.zeros((steps, n), dtype=bool)
    length = np.zeros(n, np.float32)
    width = np.zeros(n, np.float32)
    height = np.zeros(n, np.float32)
    kind = np.zeros(n, np.int8)
    sl = slice(0, ntr)
    xy[:, sl] = np.nan_to_num(traffic.xy[t0:t1, tr_keep])
    head[:, sl] = traffic.heading[t0:t1, tr_keep]
    vel[:, sl] = traffic.vel[t0:t1, tr_keep]
    exists[:, sl] = traffic.active[t0:t1, tr_keep]
    length[sl], width[sl], height[sl] = (
        traffic.length[tr_keep], traffic.width[tr_keep], traffic.height[tr_keep]
    )  # fmt: skip
    kind[sl] = np.where(traffic.is_cyclist[tr_keep], AgentKind.CYCLIST, AgentKind.MOVING_VEHICLE)
    sl = slice(ntr, ntr + npk)
    xy[:, sl] = p_xy[None]
    head[:, sl] = p_h[None]
    exists[:, sl] = True
    length[sl] = rng.uniform(4.2, 5.2, npk)
    width[sl] = rng.uniform(1.8, 2.05, npk)
    height[sl] = rng.uniform(1.45, 1.9, npk)
    kind[sl] = AgentKind.PARKED
    sl = slice(ntr + npk, n)
    xy[:, sl] = peds.xy[t0:t1]
    head[:, sl] = peds.heading[t0:t1]
    vel[:, sl] = peds.vel[t0:t1]
    exists[:, sl] = True
    length[sl], width[sl], height[sl] = peds.length, peds.width, peds.height
    kind[sl] = AgentKind.PEDESTRIAN
    otype = np.select(
        [kind == AgentKind.CYCLIST, kind == AgentKind.PEDESTRIAN],
        [ObjectType.CYCLIST, ObjectType.PEDESTRIAN],
        ObjectType.VEHICLE,
    ).astype(np.int8)

    # ---- the SDC: a moving vehicle present throughout, near the middle of the map -------------
    centre = net.table.xy.mean(axis=0)
    full = exists.all(axis=0) & (kind == AgentKind.MOVING_VEHICLE)
    if not full.any():
        full = kind == AgentKind.MOVING_VEHICLE
    if not full.any():
        full = np.ones(n, dtype=bool)
    cand = np.flatnonzero(full)
    dist = np.hypot(*(xy[cur, cand] - centre).T)
    spd = np.hypot(*vel[cur, cand].T)
    w = np.exp(-dist / 40.0) * (0.25 + (spd > 2.0))
    sdc = int(rng.choice(cand, p=w / w.sum()))

    radius = 0.35 * (length + width).astype(np.float64)
    is_veh = (kind == AgentKind.MOVING_VEHICLE) | (kind == AgentKind.PARKED)
    valid = validity(xy, exists, radius, height.astype(np.float64), is_veh, sdc, rng, cfg)  # [N, T]
    keep = np.flatnonzero(valid.any(axis=1))
    # shuffle the track order (WOMD's order carries no meaning)
    keep = keep[rng.permutation(keep.size)]
    sdc_new = int(np.flatnonzero(keep == sdc)[0])
    nk = keep.size
    v_ = valid[keep]
    xy_k = np.transpose(xy[:, keep], (1, 0, 2))  # [N, T, 2]
    vel_k = np.transpose(vel[:, keep], (1, 0, 2))
    head_k = head[:, keep].T
    # detection noise
    xy_k = xy_k + rng.normal(0.0, cfg.position_noise, size=xy_k.shape)
    head_k = head_k + rng.normal(0.0, cfg.heading_noise, size=head_k.shape)
    ttp, diff = select_tracks_to_predict(
        xy_k, vel_k, v_, otype[keep], sdc_new, cur, cfg.dt, rng, cfg.max_tracks_to_predict
    )

    # ---- truth aligned with tracks ---------------------------------------------------------
    lane_base = int(rng.integers(1, 400))
    pool_to_track = np.full(traffic.num, -1, dtype=np.int64)
    tr_pos = np.full(n, -1, dtype=np.int64)
    tr_pos[keep] = np.arange(nk)
    pool_to_track[tr_keep] = tr_pos[:ntr]
    t_lane = np.full((nk, steps), -1, dtype=np.int64)
    t_acc = np.zeros((nk, steps))
    t_lead = np.full((nk, steps), -1, dtype=np.int64)
    t_lacc = np.full((nk, steps), np.nan)
    is_tr = keep < ntr
    src = tr_keep[keep[is_tr]]
    ln = traffic.lane[t0:t1, src].T
    t_lane[is_tr] = np.where(ln >= 0, ln + lane_base, -1)
    t_acc[is_tr] = traffic.accel[t0:t1, src].T
    ld = traffic.leader[t0:t1, src].T  # pool indices
    t_lead[is_tr] = np.where(ld >= 0, pool_to_track[np.maximum(ld, 0)], -1)
    lacc = traffic.accel[t0:t1][np.arange(steps)[None, :], np.maximum(ld, 0)]
    t_lacc[is_tr] = np.where(ld >= 0, lacc, np.nan)

    # objects of interest: a predicted vehicle and its predicted leader, else none
    ooi: list[int] = []
    for i in ttp:
        ls = t_lead[i, cur:]
        hit = ls[np.isin(ls, ttp)]
        if hit.size:
            ooi = [int(i), int(hit[0])]
            break

    # ---- global frame: rotation, offset, ground plane -----------------------------------------
    theta = rng.uniform(-np.pi, np.pi)
    sign = rng.choice([-1.0, 1.0], size=2)
    offset = sign * rng.uniform(*cfg.global_offset, size=2)
    z0 = rng.uniform(-200.0, 200.0)
    grad = rng.normal(0.0, 0.01, size=2)
    rot = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])

    def to_global(p: F64) -> F64:
        return p @ rot.T + offset

    def with_z(p: F64) -> F64:
        g = to_global(p)
        return np.concatenate([g, (z0 + p @ grad)[..., None]], axis=-1)

    gxy = to_global(xy_k)
    gz = z0 + xy_k @ grad + 0.5 * height[keep][:, None]
    gvel = vel_k @ rot.T
    ghead = (head_k + theta + np.pi) % (2 * np.pi) - np.pi
    ids = 1000 + np.sort(rng.choice(np.arange(1, 20 * max(nk, 1) + 1), size=nk, replace=False))
    ids = ids[rng.permutation(nk)]
    vmask = v_
    f32 = np.float32

    def masked(a: np.ndarray, dtype: type) -> np.ndarray:
        return np.where(vmask, a, 0).astype(dtype)

    size_l = np.broadcast_to(length[keep][:, None], (nk, steps))
    size_w = np.broadcast_to(width[keep][:, None], (nk, steps))
    size_h = np.broadcast_to(height[keep][:, None], (nk, steps))
    tracks = Tracks(
        object_id=ids.astype(np.int64),
        object_type=otype[keep],
        center_x=masked(gxy[..., 0], np.float64),
        center_y=masked(gxy[..., 1], np.float64),
        center_z=masked(gz, np.float64),
        length=masked(size_l, f32),
        width=masked(size_w, f32),
        height=masked(size_h, f32),
        heading=masked(ghead, f32),
        velocity_x=masked(gvel[..., 0], f32),
        velocity_y=masked(gvel[..., 1], f32),
        valid=vmask.copy(),
    )

    features = _map_features(net, lane_base, with_z)
    # dynamic map states: every recorded step, every signal-controlled lane
    sig_lanes = signals.lanes
    nsig = sig_lanes.size
    if nsig:
        stop_pts = with_z(np.stack([net.lanes[i].xy[0] for i in sig_lanes]))
        sig = SignalStates(
            step=np.repeat(np.arange(steps, dtype=np.int32), nsig),
            lane_id=np.tile(sig_lanes + lane_base, steps).astype(np.int64),
            state=signals.state[t0:t1].reshape(-1).astype(np.int8),
            stop_point=np.tile(stop_pts, (steps, 1)),
        )
    else:
        sig = SignalStates.empty()
    scn = Scenario(
        scenario_id=scenario_id(seed, index),
        timestamps_seconds=np.round(np.arange(steps) * cfg.dt, 6),
        current_time_index=cur,
        sdc_track_index=sdc_new,
        tracks=tracks,
        map_features=features,
        signal_states=sig,
        num_dynamic_map_states=steps,
        tracks_to_predict=ttp.astype(np.int32),
        tracks_to_predict_difficulty=diff.astype(np.int8),
        objects_of_interest=np.array([ids[i] for i in ooi], dtype=np.int32),
    )
    truth = SceneTruth(
        kind=kind[keep], exists=exists[:, keep].T.copy(), lane=t_lane, accel=t_acc,
        speed=np.hypot(vel_k[..., 0], vel_k[..., 1]),
        leader=t_lead, leader_accel=t_lacc, lane_changes=traffic.lane_changes,
    )  # fmt: skip
    return SyntheticScene(scn, truth)


def _map_features(net: RoadNetwork, base: int, with_z) -> tuple[MapFeature, ...]:  # type: ignore[no-untyped-def]
    from ..scenario import BoundarySegment

    nl = net.num_lanes
    feats: list[MapFeature] = []
    # transform every polyline at once, then split
    polys = [ln.xy for ln in net.lanes] + [lp.xy for lp in net.lines]
    polys += [sg.position[None, :] for sg in net.stop_signs] + [cw.polygon for cw in net.crosswalks]
    cuts = np.cumsum([p.shape[0] for p in polys])[:-1]
    pts = iter(np.split(with_z(np.concatenate(polys)), cuts))

    def nb(n: LaneNeighbor) -> LaneNeighbor:
        return LaneNeighbor(
            n.feature_id + base, n.self_start_index, n.self_end_index,
            n.neighbor_start_index, n.neighbor_end_index,
            tuple(bd(b) for b in n.boundaries),
        )  # fmt: skip

    def bd(b: BoundarySegment) -> BoundarySegment:
        return BoundarySegment(
            b.lane_start_index, b.lane_end_index, b.boundary_feature_id + base, b.boundary_type
        )

    for i, ln in enumerate(net.lanes):
        feats.append(
            MapFeature(
                id=i + base,
                kind=MapFeatureKind.LANE,
                points=next(pts),
                lane_type=ln.lane_type,
                speed_limit_mph=ln.speed_mph,
                interpolating=False,
                entry_lanes=tuple(e + base for e in ln.entry),
                exit_lanes=tuple(e + base for e in ln.exit),
                left_neighbors=tuple(nb(x) for x in ln.left_neighbors),
                right_neighbors=tuple(nb(x) for x in ln.right_neighbors),
                left_boundaries=tuple(bd(x) for x in ln.left_boundaries),
                right_boundaries=tuple(bd(x) for x in ln.right_boundaries),
            )  # fmt: skip
        )
    for j, lp in enumerate(net.lines):
        feats.append(
            MapFeature(
                id=nl + j + base,
                kind=MapFeatureKind.ROAD_EDGE if lp.is_edge else MapFeatureKind.ROAD_LINE,
                points=next(pts),
                line_type=lp.type_code,
            )
        )
    fid = nl + len(net.lines) + base
    for sg in net.stop_signs:
        feats.append(
            MapFeature(
                id=fid,
                kind=MapFeatureKind.STOP_SIGN,
                points=next(pts),
                controlled_lanes=tuple(c + base for c in sg.lanes),
            )  # fmt: skip
        )
        fid += 1
    for _ in net.crosswalks:
        feats.append(MapFeature(id=fid, kind=MapFeatureKind.CROSSWALK, points=next(pts)))
        fid += 1
    return tuple(feats)


def generate_scenario(seed: int, config: SynthConfig = SynthConfig(), index: int = 0) -> Scenario:
    """One synthetic WOMD scenario (see :func:`generate_scene` for the ground truth too)."""
    return generate_scene(seed, config, index).scenario
