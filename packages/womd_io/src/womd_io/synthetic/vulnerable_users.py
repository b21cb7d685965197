"""Pedestrians: crossing at crosswalks, walking along sidewalks, standing.

Crossers walk a four-point path: along the sidewalk towards the corner, across the crosswalk
from kerb to kerb, and on along the far sidewalk. They wait at the kerb until the crosswalk's
walk signal allows them to start (see :mod:`.signals`) and no vehicle is on the crosswalk;
once on the crosswalk they keep going, and vehicles yield to them (see :mod:`.traffic`).
Walkers follow a sidewalk stretch beside a road; standers stay put. Cyclists ride in the lanes and are
simulated with the vehicles (``traffic``); their parameters are sampled here.

The motion is integrated for all pedestrians at once, one vectorized update per recorded
step, inside the traffic simulation loop (:class:`PedestrianStepper`).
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


@dataclass(frozen=True)
class PedestrianPlan:
    """Paths and parameters of ``P`` pedestrians (before they move).

    ``paths`` ``[P, W, 2]`` piecewise-linear paths, ``seg`` ``[P, W-1]`` their segment lengths,
    ``cum`` ``[P, W]`` the arc position of each waypoint, ``hold`` / ``hold_end`` ``[P]`` the
    arc positions of the near and far kerb of a crosser's crosswalk (inf / -inf for others),
    ``prog0`` ``[P]`` the initial arc positions.
    """

    paths: F64
    seg: F64
    cum: F64
    speed: F64
    hold: F64
    hold_end: F64
    crosswalk: I64
    prog0: F64
    length: F32
    width: F32
    height: F32

    @property
    def num(self) -> int:
        return int(self.paths.shape[0])

    def positions(self, progress: F64) -> tuple[F64, F64]:
        """Positions ``[..., P, 2]`` and path headings ``[..., P]`` at arc positions
        ``progress`` ``[..., P]``."""
        k = np.clip((progress[..., None] >= self.cum[:, 1:-1]).sum(axis=-1), 0, WAYPOINTS - 2)
        ar = np.arange(self.num)
        c0 = self.cum[ar, k]
        seglen = np.maximum(self.seg[ar, k], 1e-9)
        frac = np.clip((progress - c0) / seglen, 0.0, 1.0)[..., None]
        p0 = self.paths[ar, k]
        d = self.paths[ar, k + 1] - p0
        return p0 + frac * d, np.arctan2(d[..., 1], d[..., 0])


def plan_pedestrians(
    net: RoadNetwork, rng: np.random.Generator, cfg: SynthConfig
) -> PedestrianPlan:
    """Sample the pedestrians of a scene: crossers, walkers and standers."""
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
            # start before the kerb (waiting or walking up to it) or already crossing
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
    prog = np.minimum(prog, cum[:, -1])
    length = rng.uniform(0.4, 0.9, size=n).astype(np.float32)
    width = np.minimum(length, rng.uniform(0.4, 0.9, size=n)).astype(np.float32)
    height = rng.uniform(1.5, 1.95, size=n).astype(np.float32)
    return PedestrianPlan(
        paths=paths, seg=seg, cum=cum, speed=speed, hold=hold, hold_end=hold_end,
        crosswalk=cw_of, prog0=prog, length=length, width=width, height=height,
    )  # fmt: skip


class PedestrianStepper:
    """Moves all pedestrians one recorded step at a time (vectorized over pedestrians).

    A crosser stops at the near kerb while its crosswalk shows no walk signal or while a
    vehicle is on the crosswalk or less than 2 s from it (``blocked_crosswalk``); once on the
    crosswalk it keeps going. :meth:`occupied` tells, per crosswalk conflict point of the map
    (where a connector lane crosses a crosswalk's centre line), whether a pedestrian using that
    crosswalk is on it within half a lane width plus 1.8 m of the point: the points vehicles
    yield at.
    """

    def __init__(self, plan: PedestrianPlan, net: RoadNetwork, signals: SignalPlan) -> None:
        self.plan = plan
        self.prog = plan.prog0.copy()
        self.total = plan.cum[:, -1]
        self.crossers = plan.crosswalk >= 0
        self.walk = signals.walk  # [T, W]
        self.cw = np.where(self.crossers, plan.crosswalk, 0)
        self.nc = int(net.conflict_lane.shape[0])
        # only (conflict point, pedestrian) pairs on the same crosswalk matter
        pc, pu = np.nonzero(net.conflict_crosswalk[:, None] == plan.crosswalk[None, :])
        self.pc, self.pu = pc, pu
        self.r2 = (0.5 * net.table.width[net.conflict_lane[pc]] + 1.8) ** 2
        self.conflict_xy = net.conflict_xy[pc]

    def positions(self) -> tuple[F64, F64]:
        """Current positions ``[P, 2]`` and path headings ``[P]``."""
        return self.plan.positions(self.prog)

    def step(
        self, t: int, dt: float, blocked_crosswalk: B, vehicle_on: B, pos: F64, hdg: F64
    ) -> None:
        """Advance by ``dt`` from recorded step ``t`` (``pos``/``hdg``: :meth:`positions`).

        ``blocked_crosswalk`` ``[W + 1]``: a vehicle is on or close to crosswalk ``w``;
        ``vehicle_on`` ``[C]``: a vehicle's body is over conflict point ``c`` (a pedestrian
        already crossing waits in front of it instead of walking into its side).
        """
        p = self.plan
        nxt = np.minimum(self.prog + p.speed * dt, self.total)
        if self.walk.shape[1]:
            closed = ~self.walk[t, self.cw] | blocked_crosswalk[self.cw]
            wait = self.crossers & (self.prog <= p.hold) & (nxt > p.hold) & closed
            if self.pc.size and vehicle_on.any():
                rel = self.conflict_xy - pos[self.pu]
                ahead = rel[:, 0] * np.cos(hdg[self.pu]) + rel[:, 1] * np.sin(hdg[self.pu])
                near = (rel[:, 0] ** 2 + rel[:, 1] ** 2 < self.r2) & (ahead > 0.0)
                stop = np.zeros(p.num, dtype=bool)
                stop[self.pu[near & vehicle_on[self.pc]]] = True
                wait |= stop & (self.prog > p.hold) & (self.prog < p.hold_end)
            held = np.where(self.prog <= p.hold, np.minimum(self.prog, p.hold), self.prog)
            nxt = np.where(wait, held, nxt)
        self.prog = nxt

    def occupied(self, pos: F64) -> B:
        """``[C]`` conflict points with a pedestrian on them (``pos``: :meth:`positions`)."""
        out = np.zeros(self.nc, dtype=bool)
        if self.pc.size == 0:
            return out
        p = self.plan
        pr = self.prog[self.pu]
        d = pos[self.pu] - self.conflict_xy
        close = d[:, 0] ** 2 + d[:, 1] ** 2 < self.r2
        on = (pr > p.hold[self.pu]) & (pr < p.hold_end[self.pu])
        out[self.pc[close & on]] = True
        return out


def pedestrian_trajectories(plan: PedestrianPlan, progress: F64, dt: float) -> PedestrianSim:
    """Trajectories from the recorded arc positions ``progress`` ``[T, P]``."""
    steps, n = progress.shape
    xy, heading = plan.positions(progress)
    vel = np.zeros((steps, n, 2))
    if steps > 1:
        vel[:-1] = np.diff(xy, axis=0) / dt
        vel[-1] = vel[-2]
    crossers = plan.crosswalk >= 0
    on_cw = (
        crossers[None, :] & (progress > plan.hold[None, :]) & (progress < plan.hold_end[None, :])
    )
    return PedestrianSim(
        xy=xy, heading=heading, vel=vel, crosswalk=plan.crosswalk, on_crosswalk=on_cw,
        length=plan.length, width=plan.width, height=plan.height,
    )  # fmt: skip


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
