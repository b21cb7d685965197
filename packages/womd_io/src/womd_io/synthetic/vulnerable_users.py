"""Pedestrians: crossing at crosswalks, walking along sidewalks, standing.

Crossers walk a four-point path: along the sidewalk towards the corner, across the crosswalk
from kerb to kerb, and on along the far sidewalk. They wait at the kerb until the crosswalk's
walk signal allows them to start (see :mod:`.signals`); once on the crosswalk they keep going.
Walkers follow a sidewalk stretch beside a road; standers stay put. Pedestrians do not react
to vehicles; vehicles yield to them (see :mod:`.traffic`). Cyclists ride in the lanes and are
simulated with the vehicles (``traffic``); their parameters are sampled here.

The motion is integrated for all pedestrians at once, one vectorized update per step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from .config import SynthConfig
from .road_network import RoadNetwork
from .signals import SignalPlan

F64 = npt.NDArray[np.float64]
F32 = npt.NDArray[np.float32]
I64 = npt.NDArray[np.int64]
B = npt.NDArray[np.bool_]

WAYPOINTS = 4


@dataclass(frozen=True)
class PedestrianSim:
    """Pedestrian trajectories over all simulated steps ``T`` (``P`` pedestrians).

    ``xy`` ``[T, P, 2]``, ``heading`` / ``speed`` ``[T, P]``, ``vel`` ``[T, P, 2]``;
    ``crosswalk`` ``[P]`` is the crosswalk a crosser uses (-1 for walkers and standers) and
    ``on_crosswalk`` ``[T, P]`` whether the pedestrian is between the kerbs of it.
    """

    xy: F64
    heading: F64
    vel: F64
    crosswalk: I64
    on_crosswalk: B
    length: F32
    width: F32
    height: F32

    @property
    def num(self) -> int:
        return int(self.xy.shape[1])


def simulate_pedestrians(
    net: RoadNetwork, signals: SignalPlan, rng: np.random.Generator, cfg: SynthConfig
) -> PedestrianSim:
    steps = cfg.total_steps
    n = int(rng.integers(cfg.pedestrians[0], cfg.pedestrians[1] + 1))
    ncw = len(net.crosswalks)
    paths = np.zeros((n, WAYPOINTS, 2))
    hold = np.full(n, np.inf)  # arc position of the kerb where a crosser waits
    hold_end = np.full(n, -np.inf)  # arc position of the far kerb
    cw_of = np.full(n, -1, dtype=np.int64)
    speed = rng.uniform(*cfg.pedestrian_speed, size=n)
    prog = np.zeros(n)
    standing = rng.random(n) < cfg.standing_pedestrian_fraction
    kind = np.where(standing, 2, np.where(rng.random(n) < 0.7, 0, 1))  # 0 cross, 1 walk, 2 stand
    if ncw == 0:
        kind[kind == 0] = 1
    if not net.sidewalks:
        kind[:] = 0 if ncw else 2
    for p in range(n):
        if kind[p] == 0:
            ci = int(rng.integers(ncw))
            cw = net.crosswalks[ci]
            a, b = (cw.a, cw.b) if rng.random() < 0.5 else (cw.b, cw.a)
            e = cw.polygon[3] - cw.polygon[0]
            e = e / np.hypot(*e)  # leg direction, away from the intersection centre
            l1, l2 = rng.uniform(4.0, 15.0), rng.uniform(5.0, 20.0)
            paths[p] = [a + e * l1, a, b, b + e * l2]
            hold[p] = l1
            hold_end[p] = l1 + float(np.hypot(*(b - a)))
            cw_of[p] = ci
            prog[p] = rng.uniform(0.0, hold_end[p] + 2.0)
        else:
            s0, s1 = net.sidewalks[int(rng.integers(len(net.sidewalks)))]
            if rng.random() < 0.5:
                s0, s1 = s1, s0
            w = rng.uniform(0.05, 0.95)
            start = s0 + w * (s1 - s0) + rng.normal(0.0, 0.25, size=2)
            d = s1 - s0
            d = d / max(np.hypot(*d), 1e-9)
            far = float(np.hypot(*(s1 - start)))
            if kind[p] == 2:
                ang = rng.uniform(-np.pi, np.pi)
                d = np.array([np.cos(ang), np.sin(ang)])
                speed[p] = 0.0
                far = 0.0
            pts = start + np.outer(np.linspace(0.0, 1.0, WAYPOINTS), d * max(far, 1e-3))
            paths[p] = pts
    seg = np.linalg.norm(np.diff(paths, axis=1), axis=2)  # [P, W-1]
    cum = np.concatenate([np.zeros((n, 1)), np.cumsum(seg, axis=1)], axis=1)  # [P, W]
    total = cum[:, -1]
    prog = np.minimum(prog, total)
    walk = signals.walk
    allowed_cw = np.ones((steps, n), dtype=bool)
    crossers = cw_of >= 0
    if crossers.any():
        allowed_cw[:, crossers] = walk[:, cw_of[crossers]]
    progress = np.empty((steps, n))
    for t in range(steps):
        progress[t] = prog
        nxt = np.minimum(prog + speed * cfg.dt, total)
        blocked = (prog <= hold) & (nxt > hold) & ~allowed_cw[t]
        prog = np.where(blocked, np.minimum(prog, hold), nxt)
    # positions along the piecewise-linear paths, all steps at once
    k = np.clip((progress[:, :, None] >= cum[None, :, 1:-1]).sum(axis=2), 0, WAYPOINTS - 2)
    ar = np.arange(n)[None, :]
    c0 = cum[ar, k]
    seglen = np.maximum(seg[ar, k], 1e-9)
    frac = np.clip((progress - c0) / seglen, 0.0, 1.0)[..., None]
    p0 = paths[ar, k]
    p1 = paths[ar, k + 1]
    xy = p0 + frac * (p1 - p0)
    d = p1 - p0
    heading = np.broadcast_to(np.arctan2(d[..., 1], d[..., 0]), (steps, n)).copy()
    vel = np.zeros((steps, n, 2))
    vel[:-1] = np.diff(xy, axis=0) / cfg.dt
    vel[-1] = vel[-2] if steps > 1 else 0.0
    on_cw = crossers[None, :] & (progress > hold[None, :]) & (progress < hold_end[None, :])
    length = rng.uniform(0.4, 0.9, size=n).astype(np.float32)
    width = np.minimum(length, rng.uniform(0.4, 0.9, size=n)).astype(np.float32)
    height = rng.uniform(1.5, 1.95, size=n).astype(np.float32)
    return PedestrianSim(
        xy=xy, heading=heading, vel=vel, crosswalk=cw_of, on_crosswalk=on_cw,
        length=length, width=width, height=height,
    )  # fmt: skip


def conflict_occupancy(net: RoadNetwork, peds: PedestrianSim) -> B:
    """``[T, C]``: is a pedestrian at (or about to step onto) crosswalk conflict point ``c``.

    A conflict point (where a connector lane crosses a crosswalk's centre line) is occupied
    while a pedestrian using that crosswalk is within half a lane width plus 1.8 m of it.
    """
    steps = peds.xy.shape[0]
    nc = net.conflict_lane.shape[0]
    if nc == 0 or peds.num == 0:
        return np.zeros((steps, nc), dtype=bool)
    # only (conflict point, pedestrian) pairs on the same crosswalk matter
    pc, pu = np.nonzero(net.conflict_crosswalk[:, None] == peds.crosswalk[None, :])
    if pc.size == 0:
        return np.zeros((steps, nc), dtype=bool)
    radius = 0.5 * net.table.width[net.conflict_lane[pc]] + 1.8  # [Q]
    d = peds.xy[:, pu, :] - net.conflict_xy[None, pc, :]  # [T, Q, 2]
    close = (d[..., 0] ** 2 + d[..., 1] ** 2) < radius[None, :] ** 2
    moving = np.hypot(peds.vel[:, pu, 0], peds.vel[:, pu, 1]) > 0.2  # [T, Q]
    hit = close & (peds.on_crosswalk[:, pu] | moving)
    out = np.zeros((steps, nc), dtype=bool)
    tt, qq = np.nonzero(hit)
    out[tt, pc[qq]] = True
    return out


@dataclass(frozen=True)
class CyclistParams:
    desired_speed: F64
    length: F32
    width: F32
    height: F32


def sample_cyclists(n: int, rng: np.random.Generator, cfg: SynthConfig) -> CyclistParams:
    """Desired speed and size of ``n`` cyclists."""
    return CyclistParams(
        desired_speed=rng.uniform(*cfg.cyclist_speed, size=n),
        length=rng.uniform(1.6, 2.0, size=n).astype(np.float32),
        width=rng.uniform(0.55, 0.8, size=n).astype(np.float32),
        height=rng.uniform(1.5, 1.9, size=n).astype(np.float32),
    )
