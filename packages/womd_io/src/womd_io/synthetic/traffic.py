"""Lane-following traffic: vehicles and cyclists, vectorized over agents per step.

Every lane follower keeps a route of ``ROUTE`` lanes ahead (its current lane first), drawn
from the lane topology: at the end of a lane it takes one of the lane's exit lanes, so at an
intersection it goes straight, turns left or right (weights 0.6 / 0.2 / 0.2 among the
connectors that exist). Longitudinal motion follows the Intelligent Driver Model (Treiber,
Hennecke and Helbing, "Congested traffic states in empirical observations and microscopic
simulations", Phys. Rev. E 62, 1805, 2000):

    a = a_max * [1 - (v / v0)^4 - (s*(v, dv) / s)^2],
    s*(v, dv) = s0 + max(0, v T + v dv / (2 sqrt(a_max b))),

with ``s`` the bumper-to-bumper gap to the leader and ``dv`` the approach rate. The leader is
the nearest agent ahead along the route (same lane or one of the next route lanes). Standing
obstacles with ``dv = v`` stop the agent at red or yellow lights (if it can still stop at
3 m/s^2), at an all-way stop line (until it has stopped for 1 s and the intersection has no
agent in the first half of a conflicting connector, first come first served), and before a crosswalk a
pedestrian is on. The desired speed is the lane's limit times a personal factor, lowered
ahead of slower lanes (turns) so that the agent can brake to them at ``b``. Drivers also
slow down at random now and then (``speed_dip_rate`` per second: the desired speed drops to
``speed_dip_factor`` of normal for ``speed_dip_duration`` seconds), the stochastic element of
the Nagel-Schreckenberg model (Nagel and Schreckenberg, J. Phys. I France 2, 2221, 1992) in
continuous form; the free-road term is bounded below by ``-b`` so that such a dip, or a lower
limit, is met by comfortable braking rather than by the raw IDM term.

The simulation advances in steps of ``sim_substeps`` recorded steps (0.2 s by default) with
a constant acceleration per step; the recorded 10 Hz states inside a step follow exactly from
it (the IDM is routinely integrated with steps of this size; drivers react with delay anyway).

Lane changes are discretionary, a simplified MOBIL rule (Kesting, Treiber and Helbing,
"General lane-changing model MOBIL for car-following models", Transp. Res. Rec. 1999, 2007):
once per second, random candidates (``lane_change_rate`` per second) switch to a
neighbouring lane when the IDM acceleration
there beats the current one by 0.3 m/s^2 (politeness 0.2) and the new follower need not
brake harder than 3 m/s^2. The lateral move is a smooth 3-5 s blend; during its first half
the changer is also seen as a leader in the lane it leaves. Vehicles enter the map at
boundary lanes (Poisson arrivals) and leave it at boundary lanes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from .config import SynthConfig
from .road_network import RoadNetwork
from .signals import SignalPlan
from .traffic_setup import (
    KEY,
    LC_PERIOD,
    ROUTE,
    Drivers,
    Noise,
    Record,
    RouteCache,
    Routes,
    State,
    Tables,
    draw_noise,
    draw_pool,
    initial_state,
    lane_tables,
)
from .vulnerable_users import PedestrianPlan, PedestrianStepper

F64 = npt.NDArray[np.float64]
F32 = npt.NDArray[np.float32]
I64 = npt.NDArray[np.int64]
B = npt.NDArray[np.bool_]

YELLOW_DECEL = 3.0  # m/s^2: a vehicle stops for yellow when it can at this deceleration
STOP_WAIT = 1.0  # s at an all-way stop line before the vehicle may go
MAX_DECEL = 8.0


@dataclass(frozen=True)
class TrafficSim:
    """Lane-follower trajectories over all simulated steps ``T`` (``N`` agents).

    ``xy`` ``[T, N, 2]`` (NaN while inactive), ``heading``/``speed``/``accel`` ``[T, N]``,
    ``vel`` ``[T, N, 2]``, ``lane`` ``[T, N]`` (-1 while inactive), ``leader`` ``[T, N]``
    (index of the agent ahead along the route within 80 m, -1 none), ``gap`` ``[T, N]``
    (bumper-to-bumper gap to it), ``active`` ``[T, N]``; per agent ``is_cyclist``, sizes.
    """

    xy: F64
    heading: F64
    vel: F64
    speed: F64
    accel: F64
    lane: I64
    leader: I64
    gap: F64
    active: B
    is_cyclist: B
    length: F32
    width: F32
    height: F32
    lane_changes: int

    @property
    def num(self) -> int:
        return int(self.xy.shape[1])


def _idm(v: F64, v0: F64, gap: F64, dv: F64, a: F64, b: F64, T: F64, s0: F64) -> F64:
    s_star = s0 + np.maximum(0.0, v * T + v * dv / (2.0 * np.sqrt(a * b)))
    inter = (s_star / np.maximum(gap, 0.1)) ** 2
    inter = np.where(np.isfinite(gap), inter, 0.0)
    return a * (1.0 - (v / np.maximum(v0, 0.1)) ** 4 - inter)


@dataclass(frozen=True)
class _Sim:
    """What stays fixed during a run."""

    net: RoadNetwork
    cfg: SynthConfig
    tables: Tables
    drivers: Drivers
    routes: Routes
    walkers: PedestrianStepper
    cache: RouteCache
    rng: np.random.Generator

    @property
    def pad(self) -> int:
        return self.net.table.num_lanes

    @property
    def dts(self) -> float:
        return self.cfg.sim_substeps * self.cfg.dt  # one simulation step, s


@dataclass(frozen=True)
class _Leaders:
    """Agents and lane-change ghosts sorted along lanes (``key``, ``lane``, ``s``, ``idx``
    ``[M]``), and per agent ``[N]`` the leader (-1 none), the gap to it and the approach rate."""

    key: F64
    lane: I64
    s: F64
    idx: I64
    lead: I64
    gap: F64
    dv: F64


def simulate_traffic(
    net: RoadNetwork,
    signals: SignalPlan,
    peds: PedestrianPlan,
    rng: np.random.Generator,
    cfg: SynthConfig,
) -> tuple[TrafficSim, F64]:
    """Run the lane-following simulation (with the pedestrians) for ``cfg.total_steps`` steps.

    Returns the lane followers and the pedestrians' arc positions ``[T, P]`` along their
    paths. All per-step work is vectorized over the agent pool; inactive agents sit on a
    padding lane. The random draws happen in a fixed order (same seed, same bytes).
    """
    steps = cfg.total_steps
    routes = Routes(net, rng)
    pool = draw_pool(net, rng, cfg)
    tables = lane_tables(net, signals, steps)
    walkers = PedestrianStepper(peds, net, signals)
    st = initial_state(pool, tables, routes, signals, rng)
    cache = RouteCache(pool.n, ROUTE)
    cache.refresh(np.arange(pool.n0), st.route, tables, pool.drivers)
    n_sim = -(-steps // cfg.sim_substeps)
    noise = draw_noise(rng, cfg, n_sim, pool.drivers.is_cyc)
    sim = _Sim(net, cfg, tables, pool.drivers, routes, walkers, cache, rng)
    rec = Record.empty(n_sim, pool.n, sim.pad)
    ped_prog = np.zeros((steps, peds.num))
    for u in range(n_sim):
        _simulation_step(sim, st, rec, noise, ped_prog, u)
    return _recorded_states(sim, rec), ped_prog


def _simulation_step(
    sim: _Sim, st: State, rec: Record, noise: Noise, ped_prog: F64, u: int
) -> None:
    """Advance everything by one simulation step ``u`` (``sim_substeps`` recorded steps)."""
    t = u * sim.cfg.sim_substeps  # recorded step at the start of this simulation step
    now = t * sim.cfg.dt
    _arrivals(sim, st, now)
    ld = _leaders(sim, st)
    d_line, v0 = _desired_speed(sim, st, noise.dip_fac[u])
    gap_obs, d_front, ped_pos, ped_hdg = _obstacles(sim, st, t, d_line)
    acc = _acceleration(sim.drivers, st.v, ld, v0, gap_obs)
    if sim.tables.any_stop:
        _all_way_stops(sim, st, d_line, now)
    _walk(sim, st, d_front, ped_pos, ped_hdg, t, ped_prog)
    rec.lane[u], rec.next_lane[u], rec.s[u], rec.v[u] = st.lane, st.route[:, 1], st.s, st.v
    rec.accel[u], rec.leader[u], rec.gap[u] = acc, ld.lead, ld.gap
    if u % LC_PERIOD == 0:
        _discretionary_lane_changes(sim, st, rec, ld, acc, noise.lc_draw[u], t)
    _advance(sim, st, acc)


def _arrivals(sim: _Sim, st: State, now: float) -> None:
    """Activate pending agents whose arrival time has come and whose lane start is clear
    (one per lane and step)."""
    due = st.pending & (st.spawn_time <= now)
    if not due.any():
        return
    occ_s = np.full(sim.pad + 1, np.inf)
    np.minimum.at(occ_s, st.lane, st.s - sim.drivers.half_len)
    cand_idx = np.flatnonzero(due & (occ_s[st.spawn_lane] > sim.drivers.length + 8.0))
    if cand_idx.size:
        _, first = np.unique(st.spawn_lane[cand_idx], return_index=True)
        go = cand_idx[first]
        st.active[go], st.pending[go] = True, False
        st.lane[go], st.s[go], st.v[go] = st.spawn_lane[go], 0.0, st.v_arrive[go]
        st.route[go] = sim.routes.walk(st.lane[go])
        sim.cache.refresh(go, st.route, sim.tables, sim.drivers)


def _leaders(sim: _Sim, st: State) -> _Leaders:
    """Sort agents (and lane-change ghosts) along lanes; each agent's leader is the next one
    on its lane, else the first one on the next lanes of its route."""
    lane, s, pad = st.lane, st.s, sim.pad
    agents = np.arange(lane.shape[0])
    gh = np.flatnonzero(st.ghost_lane >= 0)
    if gh.size:
        e_lane = np.concatenate([lane, st.ghost_lane[gh]])
        e_s = np.concatenate([s, s[gh] + st.ghost_off[gh]])
        e_idx = np.concatenate([agents, gh])
    else:
        e_lane, e_s, e_idx = lane, s, agents
    key = e_lane * KEY + e_s
    order = np.argsort(key, kind="stable")
    skey, s_lane, s_s, s_idx = key[order], e_lane[order], e_s[order], e_idx[order]
    m = skey.shape[0]
    rank = np.empty(m, dtype=np.int64)
    rank[order] = np.arange(m)
    nxt = np.minimum(rank[: lane.shape[0]] + 1, m - 1)
    same = (s_lane[nxt] == lane) & (rank[: lane.shape[0]] + 1 < m)
    first_pos = np.minimum(np.searchsorted(skey, np.arange(pad + 1) * KEY), m - 1)
    has = s_lane[first_pos] == np.arange(pad + 1)
    first_idx = np.where(has, s_idx[first_pos], -1)
    first_s = np.where(has, s_s[first_pos], np.inf)
    first_s[pad] = np.inf
    ahead = st.route[:, 1:]
    f_dist = sim.cache.cum[:, 1:] + first_s[ahead] - s[:, None]
    kb = np.argmin(f_dist, axis=1)
    d_route = f_dist[agents, kb]
    lead = np.where(
        same, s_idx[nxt], np.where(np.isfinite(d_route), first_idx[ahead][agents, kb], -1)
    )
    lead_d = np.where(same, s_s[nxt] - s, d_route)
    la = np.maximum(lead, 0)
    half_len = sim.drivers.half_len
    gap = np.where(lead >= 0, lead_d - half_len - half_len[la], np.inf)
    return _Leaders(skey, s_lane, s_s, s_idx, lead, gap, st.v - st.v[la])


def _desired_speed(sim: _Sim, st: State, dip_fac: F64) -> tuple[F64, F64]:
    """(``[N, K-1]`` distance to the start of each next route lane, ``[N]`` desired speed):
    the lane's, lowered ahead of slower lanes so that the agent can brake to them at ``b``."""
    cache, b_comf = sim.cache, sim.drivers.b_comf
    d_line = cache.cum[:, 1:] - st.s[:, None]
    v_allow = np.sqrt(cache.lim[:, 1:] ** 2 + 2.0 * b_comf[:, None] * np.maximum(d_line, 0.0))
    v0 = np.minimum(cache.lim[:, 0], v_allow.min(axis=1))
    return d_line, np.maximum(v0 * dip_fac, 0.1)


def _obstacles(sim: _Sim, st: State, t: int, d_line: F64) -> tuple[F64, F64, F64, F64]:
    """The gap to the nearest standing obstacle (red / yellow light, stop line, pedestrian on a
    crosswalk ahead), ``[N]``; also each agent's distance to the crosswalk conflict points
    ``[N, 2K]`` and the pedestrians' positions and headings (for their step)."""
    tables, cache, half_len = sim.tables, sim.cache, sim.drivers.half_len
    ahead, v = st.route[:, 1:], st.v
    must = tables.red[t][ahead] | cache.stop[:, 1:] & (st.released[:, None] != ahead)
    must |= tables.yellow[t][ahead] & (
        d_line - half_len[:, None] > (v * v / (2 * YELLOW_DECEL))[:, None]
    )
    # IDM keeps s0 to a standing obstacle: shift obstacles by s0 so that the front stops
    # about 1 m before a stop line and 1.5 m before a crosswalk
    obst = np.where(must, d_line, np.inf).min(axis=1) - half_len - 1.0
    # a pedestrian on a crosswalk ahead: yield while the front has not reached the
    # pedestrians' line (the crosswalk centre), stopping 1.5 m before the crosswalk (or as
    # soon as possible when already on it)
    ped_pos, ped_hdg = sim.walkers.positions()
    occ_pad = np.zeros(sim.net.conflict_lane.shape[0] + 1, dtype=bool)
    occ_pad[:-1] = sim.walkers.occupied(ped_pos)
    d_front = cache.cw - (st.s + half_len)[:, None]  # [N, 2K] front to the pedestrians' line
    d_cw = np.where(occ_pad[cache.cw_row] & (d_front > 0.3), d_front, np.inf).min(axis=1)
    cw_half = 0.5 * sim.net.crosswalk_width
    return np.minimum(obst, d_cw - cw_half - 1.5) + sim.drivers.s0, d_front, ped_pos, ped_hdg


def _acceleration(drv: Drivers, v: F64, ld: _Leaders, v0: F64, gap_obs: F64) -> F64:
    """IDM with the stronger of the leader and obstacle interaction terms (an infinite gap
    gives a zero term); the free-road term is bounded below by ``-b``."""
    s_l = drv.s0 + np.maximum(0.0, v * (drv.t_head + ld.dv / drv.sqrt_ab2))
    s_o = drv.s0 + v * (drv.t_head + v / drv.sqrt_ab2)
    inter = np.maximum(s_l / np.maximum(ld.gap, 0.1), s_o / np.maximum(gap_obs, 0.1)) ** 2
    r = (v / v0) ** 2
    free = np.maximum(drv.a_max * (1.0 - r * r), -drv.b_comf)
    return np.clip(free - drv.a_max * inter, -MAX_DECEL, drv.a_max)


def _all_way_stops(sim: _Sim, st: State, d_line: F64, now: float) -> None:
    """Register agents stopped at an all-way stop line; release them first come first served
    onto connectors that conflict with none that is occupied or released."""
    tab, stop_ctrl, pad = sim.net.table, sim.tables.stop_ctrl, sim.pad
    lane, active, released = st.lane, st.active, st.released
    nx1 = st.route[:, 1]
    half_len = sim.drivers.half_len
    at_line = active & stop_ctrl[nx1] & (d_line[:, 0] - half_len < 2.5) & (st.v < 0.3)
    st.stop_time = np.where(at_line & np.isinf(st.stop_time), now, st.stop_time)
    waiting = np.flatnonzero(active & stop_ctrl[nx1] & (released != nx1)
                             & (now - st.stop_time >= STOP_WAIT))  # fmt: skip
    if not waiting.size:
        return
    on_conn = active & tab.is_connector[np.minimum(lane, pad - 1)] & (lane < pad)
    on_conn &= st.s < 0.5 * sim.tables.lane_len[lane]  # past half-way it has cleared the crossing
    pend = active & (released >= 0) & (released == nx1)  # released, not yet entered
    busy = np.concatenate([lane[on_conn], released[pend]])
    for i in waiting[np.argsort(st.stop_time[waiting], kind="stable")]:
        c = nx1[i]
        if busy.size == 0 or not sim.tables.conflict[c, busy].any():
            released[i] = c
            busy = np.append(busy, c)


def _walk(
    sim: _Sim, st: State, d_front: F64, ped_pos: F64, ped_hdg: F64, t: int, ped_prog: F64
) -> None:
    """Step the pedestrians: they wait at the kerb while a vehicle is on the crosswalk or
    less than 2 s from it (the inactive agents' route caches are stale: masked out)."""
    beyond = np.where(st.active, -(sim.drivers.length + 1.0), np.inf)[:, None]
    near = (d_front > beyond) & (d_front < (1.0 + 2.0 * st.v)[:, None])
    rows = sim.cache.cw_row[near]
    blocked_cw = np.zeros(len(sim.net.crosswalks) + 1, dtype=bool)
    blocked_cw[sim.tables.conflict_cw[rows]] = True
    veh_on = np.zeros(int(sim.net.conflict_lane.shape[0]) + 1, dtype=bool)
    veh_on[rows[d_front[near] < 1.0]] = True
    walkers, sub, steps = sim.walkers, sim.cfg.sim_substeps, sim.cfg.total_steps
    before = walkers.prog
    walkers.step(t, sim.dts, blocked_cw, veh_on[:-1], ped_pos, ped_hdg)
    for j in range(sub):  # constant walking speed within the step
        if t + j < steps:
            ped_prog[t + j] = before + (walkers.prog - before) * (j / sub)


def _discretionary_lane_changes(
    sim: _Sim, st: State, rec: Record, ld: _Leaders, acc: F64, draw: B, t: int
) -> None:
    """Lane changes of this step's candidates (few per step); redraw the changers' routes."""
    lc_cand = np.flatnonzero(
        draw & st.active & ~sim.drivers.is_cyc & (st.lc_left <= 0) & (st.v > 2.0)
    )
    if lc_cand.size:
        lc_cand = lc_cand[sim.tables.has_nb[st.lane[lc_cand]]]
    if not lc_cand.size:
        return
    sel = _lane_changes(lc_cand, acc, sim, st, ld)
    if sel.size:
        # on the new lane from the next simulation step on
        t_ev = t + sim.cfg.sim_substeps - 1
        rec.events.extend((int(i), t_ev, float(st.lc_total[i]), float(st.lc_d0[i])) for i in sel)
        st.route[sel] = sim.routes.walk(st.lane[sel])
        sim.cache.refresh(sel, st.route, sim.tables, sim.drivers)
        rec.lane_changes += int(sel.size)


def _advance(sim: _Sim, st: State, acc: F64) -> None:
    """Integrate (ballistic, constant acceleration) and move agents past a lane's end onto
    the next lane of their route; agents leaving the map become inactive."""
    dts, lane_len, pad = sim.dts, sim.tables.lane_len, sim.pad
    v = st.v
    vn = np.maximum(v + acc * dts, 0.0)
    ds = np.where((vn == 0.0) & (acc < 0), v * v / (2.0 * np.maximum(-acc, 1e-6)), 0.5 * (v + vn) * dts)  # fmt: skip
    st.s = s = st.s + np.where(st.active, ds, 0.0)
    st.v = vn
    st.lc_left = np.maximum(st.lc_left - dts, 0.0)
    st.ghost_lane = np.where(st.lc_left > 0.5 * st.lc_total, st.ghost_lane, -1)
    lane, route, released = st.lane, st.route, st.released
    over = np.flatnonzero(s >= lane_len[lane])
    while over.size:
        s[over] -= lane_len[lane[over]]
        route[over, :-1] = route[over, 1:]
        route[over, -1] = sim.routes.next(route[over, -2])
        new = route[over, 0]
        gone = over[new < 0]
        lane[over] = np.where(new < 0, pad, new)
        st.active[gone] = False
        s[gone] = 0.0
        st.ghost_lane[over] = -1
        ent = over[new >= 0]
        hit = ent[released[ent] == lane[ent]]
        released[hit] = -2
        st.stop_time[hit] = np.inf
        sim.cache.refresh(over, route, sim.tables, sim.drivers)
        over = over[s[over] >= lane_len[lane[over]]]


def _recorded_states(sim: _Sim, rec: Record) -> TrafficSim:
    """The recorded 10 Hz states inside each simulation step (constant acceleration), then
    positions and headings of all of them at once."""
    dt, steps, pad = sim.cfg.dt, sim.cfg.total_steps, sim.pad
    lane_len, lane_len_r = sim.tables.lane_len, sim.tables.lane_len_r
    tt = np.arange(steps)
    uu = tt // sim.cfg.sim_substeps
    tau = ((tt % sim.cfg.sim_substeps) * dt)[:, None]
    out_lane, nxt_lane = rec.lane[uu], rec.next_lane[uu]
    s_u, v_u, out_a = rec.s[uu], rec.v[uu], rec.accel[uu]
    out_leader, out_gap = rec.leader[uu], rec.gap[uu]
    vj = v_u + out_a * tau
    sj = np.where(
        vj < 0, s_u + v_u * v_u / (2.0 * np.maximum(-out_a, 1e-6)),
        s_u + v_u * tau + 0.5 * out_a * tau * tau,
    )  # fmt: skip
    over_j = sj >= lane_len[out_lane]
    out_s = np.where(over_j, sj - lane_len_r[out_lane], sj)
    out_lane = np.where(over_j, np.where(nxt_lane >= 0, nxt_lane, pad), out_lane)
    out_v = np.maximum(vj, 0.0)
    valid = out_lane < pad
    out_lane = np.where(valid, out_lane, -1)
    close = valid & (out_leader >= 0) & (out_gap < 80.0)
    xy, hdg, vel = _poses(sim, rec, out_lane, out_s, out_v, valid)
    drv = sim.drivers
    return TrafficSim(
        xy=xy, heading=hdg, vel=vel, speed=out_v, accel=out_a, lane=out_lane,
        leader=np.where(close, out_leader, -1), gap=np.where(close, out_gap, np.inf),
        active=valid, is_cyclist=drv.is_cyc, length=drv.length.astype(np.float32),
        width=drv.width.astype(np.float32), height=drv.height.astype(np.float32),
        lane_changes=rec.lane_changes,
    )  # fmt: skip


def _poses(
    sim: _Sim, rec: Record, out_lane: I64, out_s: F64, out_v: F64, valid: B
) -> tuple[F64, F64, F64]:
    """``xy`` ``[T, N, 2]``, heading ``[T, N]`` and velocity ``[T, N, 2]`` of every recorded
    state: the lane's centre line, shifted sideways by lane-change blends (smoothstep) and the
    cyclists' bias to the right; the heading follows the lateral motion."""
    dt, steps, pad = sim.cfg.dt, sim.cfg.total_steps, sim.pad
    n = out_lane.shape[1]
    tt = np.arange(steps)
    cyc_off = sim.tables.cyc_off
    out_d = np.where(
        valid, sim.drivers.bias[None, :] * cyc_off[np.where(valid, out_lane, pad)], 0.0
    )
    for i, t_start, dur, d0 in rec.events:
        # recorded before the change at step t_start; on the new lane from the next step
        prog = np.clip((tt[t_start + 1 :] - t_start) * dt / dur, 0.0, 1.0)
        out_d[t_start + 1 :, i] += d0 * (1.0 - prog * prog * (3.0 - 2.0 * prog))
    li = np.where(valid, out_lane, 0)
    xy, hdg = sim.net.table.locate(li.reshape(-1), out_s.reshape(-1))
    xy = xy.reshape(steps, n, 2)
    hdg = hdg.reshape(steps, n)
    nrm = np.stack([-np.sin(hdg), np.cos(hdg)], axis=-1)
    xy = xy + nrm * out_d[..., None]
    ddot = np.zeros((steps, n))
    ddot[1:] = np.diff(out_d, axis=0) / dt
    ddot[1:] = np.where(valid[1:] & valid[:-1], ddot[1:], 0.0)
    hdg = hdg + np.arctan2(ddot, np.maximum(out_v, 1.0))
    xy = np.where(valid[..., None], xy, np.nan)
    vel = np.stack([out_v * np.cos(hdg), out_v * np.sin(hdg)], axis=-1)
    vel = np.where(valid[..., None], vel, 0.0)
    return xy, hdg, vel


def _lane_changes(cand: I64, acc: F64, sim: _Sim, st: State, ld: _Leaders) -> I64:
    """MOBIL-style discretionary lane changes of the candidates (state updated in place):
    a change is made when the IDM acceleration on the target lane beats the current one by
    0.3 m/s^2 (politeness 0.2) and the new follower need not brake harder than 3 m/s^2.

    Returns the agents that changed lane (their routes must be redrawn by the caller).
    """
    tab, rng = sim.net.table, sim.rng
    go_left = rng.random(cand.size) < 0.5
    go_left, tl, ts, ok = _target_positions(sim, st, cand, go_left)
    a_new, af_new, safe = _target_accelerations(sim, st, ld, cand, tl, ts)
    incentive = a_new - acc[cand] + 0.2 * np.minimum(af_new, 0.0)
    do = ok & safe & (incentive > 0.3)
    sel = cand[do]
    if sel.size == 0:
        return sel
    new_lane = tl[do]
    st.ghost_lane[sel] = st.lane[sel]
    st.ghost_off[sel] = st.s[sel] - ts[do]
    w = tab.width[new_lane]
    st.lc_d0[sel] = np.where(go_left[do], -w, w)  # old centre relative to the new lane (left +)
    dur = rng.uniform(3.0, 5.0, sel.size)
    st.lc_left[sel] = dur
    st.lc_total[sel] = dur
    st.lane[sel] = new_lane
    st.s[sel] = ts[do]
    return sel


def _target_positions(sim: _Sim, st: State, cand: I64, go_left: B) -> tuple[B, I64, F64, B]:
    """The side (left where only the left neighbour exists, right where only the right one,
    else ``go_left``), the target lane piece at the same station and the arc position on it
    of every candidate, and whether that piece exists and does not end within 3 m."""
    tab, piece_key, road_piece = sim.net.table, sim.tables.piece_key, sim.tables.road_piece
    cl = st.lane[cand]
    left_ok, right_ok = tab.left_line[cl] >= 0, tab.right_line[cl] >= 0
    go_left = np.where(left_ok & ~right_ok, True, np.where(right_ok & ~left_ok, False, go_left))
    target_line = np.where(go_left, tab.left_line[cl], tab.right_line[cl])
    ok = target_line >= 0
    frac = st.s[cand] / tab.length[cl]
    station = tab.station0[cl] + frac * (tab.station1[cl] - tab.station0[cl])
    j = np.searchsorted(piece_key, target_line * KEY + station, side="right") - 1
    j = np.clip(j, 0, road_piece.shape[0] - 1)
    tl = road_piece[j]
    ok &= (tab.line_id[tl] == target_line) & (station < tab.station1[tl] - 3.0)
    tfrac = (station - tab.station0[tl]) / np.maximum(tab.station1[tl] - tab.station0[tl], 1e-9)
    ts = np.clip(tfrac, 0.0, 1.0) * tab.length[tl]
    return go_left, tl, ts, ok


def _target_accelerations(
    sim: _Sim, st: State, ld: _Leaders, cand: I64, tl: I64, ts: F64
) -> tuple[F64, F64, B]:
    """IDM accelerations of the candidates and of their new followers after a change to
    ``tl`` at ``ts`` (leader and follower on the same lane piece only), and whether the
    change is safe (2 m gaps, the follower brakes less than 3 m/s^2)."""
    tab, drv, v, length = sim.net.table, sim.drivers, st.v, sim.drivers.length
    key, e_lane, e_s, e_idx = ld.key, ld.lane, ld.s, ld.idx
    m = key.shape[0]
    pos = np.searchsorted(key, tl * KEY + ts, side="left")
    pl = np.minimum(pos, m - 1)
    has_l = (pos < m) & (e_lane[pl] == tl)
    pf = np.maximum(pos - 1, 0)
    has_f = (pos > 0) & (e_lane[pf] == tl)
    li, fi = e_idx[pl], e_idx[pf]
    gap_l = np.where(has_l, e_s[pl] - ts - 0.5 * (length[cand] + length[li]), np.inf)
    gap_f = np.where(has_f, ts - e_s[pf] - 0.5 * (length[cand] + length[fi]), np.inf)
    v0 = drv.vfac[cand] * tab.speed_limit[tl]
    a_new = _idm(v[cand], v0, gap_l, np.where(has_l, v[cand] - v[li], 0.0),
                 drv.a_max[cand], drv.b_comf[cand], drv.t_head[cand], drv.s0[cand])  # fmt: skip
    vf0 = drv.vfac[fi] * tab.speed_limit[tl]
    af_new = _idm(v[fi], vf0, gap_f, v[fi] - v[cand],
                  drv.a_max[fi], drv.b_comf[fi], drv.t_head[fi], drv.s0[fi])  # fmt: skip
    af_new = np.where(has_f, af_new, 0.0)
    safe = (gap_l > 2.0) & (gap_f > 2.0) & (af_new > -3.0)
    return a_new, af_new, safe
