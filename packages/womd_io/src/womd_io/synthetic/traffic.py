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
from .road_network import LaneTable, RoadNetwork, Turn
from .signals import SignalPlan
from .vulnerable_users import PedestrianPlan, PedestrianStepper, sample_cyclists

F64 = npt.NDArray[np.float64]
F32 = npt.NDArray[np.float32]
I64 = npt.NDArray[np.int64]
B = npt.NDArray[np.bool_]

ROUTE = 6  # lanes kept ahead in each route
KEY = 1.0e4  # lane * KEY + s orders agents along lanes (lanes are shorter than KEY metres)
YELLOW_DECEL = 3.0  # m/s^2: a vehicle stops for yellow when it can at this deceleration
STOP_WAIT = 1.0  # s at an all-way stop line before the vehicle may go
MAX_DECEL = 8.0
LC_PERIOD = 5  # simulation steps between lane-change decisions (1 s)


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


class _Routes:
    def __init__(self, net: RoadNetwork, rng: np.random.Generator) -> None:
        tab = net.table
        self.rng = rng
        nl = tab.num_lanes
        # one padding row (index nl == -1 after wrap) that leads nowhere
        self.exits = np.vstack([tab.exits, np.full((1, tab.exits.shape[1]), -1)])
        self.cum = np.vstack([tab.exit_cum, np.zeros((1, tab.exits.shape[1]))])
        self.nl = nl

    def next(self, lane: I64) -> I64:
        u = np.asarray(self.rng.random(lane.shape[0]))
        j = (u[:, None] >= self.cum[lane]).sum(axis=1)
        j = np.minimum(j, self.exits.shape[1] - 1)
        return self.exits[lane, j]

    def walk(self, start: I64) -> I64:
        r = np.full((start.shape[0], ROUTE), -1, dtype=np.int64)
        r[:, 0] = start
        for k in range(1, ROUTE):
            r[:, k] = self.next(r[:, k - 1])
        return r


def _place_initial(
    net: RoadNetwork, rng: np.random.Generator, cfg: SynthConfig
) -> tuple[I64, F64, B]:
    """Initial agents along every lane line: (lane, s, on a rightmost lane)."""
    tab = net.table
    road = ~tab.is_connector
    lanes_out: list[I64] = []
    s_out: list[F64] = []
    density = rng.uniform(*cfg.vehicle_density) / 1000.0
    for line_id in np.unique(tab.line_id[road]):
        pieces = np.flatnonzero(tab.line_id == line_id)
        pieces = pieces[np.argsort(tab.station0[pieces])]
        t0, t1 = tab.station0[pieces[0]], tab.station1[pieces[-1]]
        dens = density * (1.0 if tab.arterial[pieces[0]] else cfg.local_density_factor)
        n = int(rng.poisson(dens * (t1 - t0)))
        if n == 0:
            continue
        # spaced positions: sorted uniform with a minimum spacing of 9 m
        pos = np.sort(rng.uniform(0.0, max(t1 - t0 - 9.0 * n, 1.0), size=n)) + 9.0 * np.arange(n)
        pos = t0 + pos[pos < t1 - t0]
        k = np.searchsorted(tab.station0[pieces], pos, side="right") - 1
        lane = pieces[np.clip(k, 0, pieces.size - 1)]
        frac = (pos - tab.station0[lane]) / np.maximum(
            tab.station1[lane] - tab.station0[lane], 1e-9
        )
        lanes_out.append(lane)
        s_out.append(np.clip(frac, 0.0, 1.0) * tab.length[lane])
    if not lanes_out:
        return np.zeros(0, np.int64), np.zeros(0), np.zeros(0, bool)
    lane = np.concatenate(lanes_out)
    return lane, np.concatenate(s_out), tab.rightmost[lane]


class _RouteCache:
    """Per-agent arrays derived from the route, refreshed only for agents whose route changed.

    ``cum`` ``[N, K]`` arc position of the start of each route lane (inf past the route's end),
    ``lim`` ``[N, K]`` the agent's desired speed on each route lane, ``stop`` ``[N, K]`` whether
    the lane starts at an all-way stop line, ``cw`` / ``cw_row`` ``[N, 2K]`` arc positions and
    rows of the crosswalk conflict points on the route.
    """

    def __init__(self, n: int, k: int) -> None:
        self.cum = np.full((n, k), np.inf)
        self.lim = np.zeros((n, k))
        self.stop = np.zeros((n, k), dtype=bool)
        self.cw = np.full((n, 2 * k), np.inf)
        self.cw_row = np.zeros((n, 2 * k), dtype=np.int64)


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
    padding lane.
    """
    tab = net.table
    nl = tab.num_lanes
    pad = nl  # padding lane index (also reached through index -1)
    steps = cfg.total_steps
    dt = cfg.dt
    sub = cfg.sim_substeps  # recorded steps per simulation step
    dts = sub * dt  # simulation step: constant acceleration over it, states recorded inside
    routes = _Routes(net, rng)

    # ---- the agent pool: initial agents, then scheduled arrivals at boundary lanes ----------
    lane0, s_init, right0 = _place_initial(net, rng, cfg)
    n0 = lane0.shape[0]
    entries = np.flatnonzero(tab.is_entry & ~tab.is_connector)
    horizon = steps * dt
    rate = rng.uniform(*cfg.arrival_rate)
    k_arr = rng.poisson(rate * horizon, size=entries.shape[0])
    arr_lane = np.repeat(entries, k_arr)
    arr_time = rng.uniform(0.0, horizon, size=arr_lane.shape[0])
    n = n0 + arr_lane.shape[0]
    n_cyc = int(rng.integers(cfg.cyclists[0], cfg.cyclists[1] + 1))
    is_cyc = np.zeros(n, dtype=bool)
    cand = np.flatnonzero(right0)
    if cand.size and n_cyc:
        is_cyc[rng.choice(cand, size=min(n_cyc, cand.size), replace=False)] = True
    truck = ~is_cyc & (rng.random(n) < cfg.truck_fraction)
    length = np.where(truck, rng.uniform(7.5, 12.5, n), rng.uniform(4.1, 5.3, n))
    width = np.where(truck, rng.uniform(2.4, 2.6, n), rng.uniform(1.75, 2.1, n))
    height = np.where(truck, rng.uniform(2.8, 3.8, n), rng.uniform(1.4, 1.95, n))
    vfac = rng.uniform(*cfg.desired_speed_factor, n) * np.where(truck, 0.9, 1.0)
    a_max = rng.uniform(*cfg.max_accel, n) * np.where(truck, 0.6, 1.0)
    b_comf = rng.uniform(*cfg.comfort_decel, n)
    t_head = rng.uniform(*cfg.time_headway, n)
    s0 = rng.uniform(*cfg.min_gap, n)
    cyc = sample_cyclists(int(is_cyc.sum()), rng, cfg)
    length[is_cyc], width[is_cyc], height[is_cyc] = cyc.length, cyc.width, cyc.height
    cyc_speed = np.full(n, np.inf)
    cyc_speed[is_cyc] = cyc.desired_speed
    vfac[is_cyc] = 1.0
    a_max[is_cyc], b_comf[is_cyc], t_head[is_cyc], s0[is_cyc] = 1.0, 1.5, 1.0, 1.5
    sqrt_ab2 = 2.0 * np.sqrt(a_max * b_comf)
    half_len = 0.5 * length
    # lateral bias: cyclists ride at the right of their lane
    bias = np.where(is_cyc, -1.0, 0.0)

    # padded per-lane tables (row pad == -1 leads nowhere)
    speed_limit = np.concatenate([tab.speed_limit, [30.0]])
    lane_len = np.concatenate([tab.length, [np.inf]])
    lane_len_r = np.concatenate([tab.length, [0.0]])
    stop_ctrl = np.zeros(nl + 1, dtype=bool)
    for sg in net.stop_signs:
        stop_ctrl[sg.lanes] = True
    any_stop = bool(stop_ctrl.any())
    conf_s = np.full((nl + 1, 2), np.inf)
    conf_row = np.zeros((nl + 1, 2), dtype=np.int64)
    fill = np.zeros(nl + 1, dtype=np.int64)
    for r, (ln, cs) in enumerate(zip(net.conflict_lane, net.conflict_s, strict=True)):
        j = fill[ln]
        if j < 2:
            conf_s[ln, j], conf_row[ln, j] = cs, r
            fill[ln] += 1
    walkers = PedestrianStepper(peds, net, signals)
    ped_prog = np.zeros((steps, peds.num))
    occ_pad = np.zeros(net.conflict_lane.shape[0] + 1, dtype=bool)
    n_cw = len(net.crosswalks)
    n_conf = int(net.conflict_lane.shape[0])
    conflict_cw = np.concatenate([net.conflict_crosswalk, [n_cw]])
    cw_half = 0.5 * net.crosswalk_width
    conf_row = np.where(np.isfinite(conf_s), conf_row, net.conflict_lane.shape[0])
    red = np.concatenate([signals.red, np.zeros((steps, 1), bool)], axis=1)
    yellow = np.concatenate([signals.yellow, np.zeros((steps, 1), bool)], axis=1)
    conflict = _connector_conflicts(net)
    road_piece = np.flatnonzero(~tab.is_connector)
    piece_key = tab.line_id[road_piece] * KEY + tab.station0[road_piece]
    piece_order = np.argsort(piece_key)
    piece_key, road_piece = piece_key[piece_order], road_piece[piece_order]
    width_pad = np.concatenate([tab.width, [3.5]])
    has_nb = np.concatenate([(tab.left_line >= 0) | (tab.right_line >= 0), [False]])
    cyc_off = np.maximum(0.5 * width_pad - 0.9, 0.0)

    # ---- state ---------------------------------------------------------------------------
    lane = np.full(n, pad, dtype=np.int64)
    lane[:n0] = lane0
    spawn_lane = np.full(n, pad, dtype=np.int64)
    spawn_lane[n0:] = arr_lane
    s = np.zeros(n)
    s[:n0] = s_init
    route = np.full((n, ROUTE), -1, dtype=np.int64)
    route[:n0] = routes.walk(lane0)
    v = np.zeros(n)
    lim_spawn = np.minimum(cyc_speed, vfac * speed_limit[np.where(lane < pad, lane, spawn_lane)])
    v[:n0] = lim_spawn[:n0] * rng.uniform(0.4, 1.0, n0)
    # agents that start in front of a stop line (stop sign or red light) start slower, as if
    # already braking for it: the speed scales with the distance to the line (full at 40 m)
    nx = route[:n0, 1]
    controlled = stop_ctrl[nx] | signals.red[0][np.where(nx >= 0, nx, 0)] & (nx >= 0)
    to_line = tab.length[lane0] - s_init
    v[:n0] = np.where(controlled, v[:n0] * np.clip(to_line / 40.0, 0.0, 1.0), v[:n0])
    v_arrive = lim_spawn * rng.uniform(0.7, 1.0, n)
    active = np.zeros(n, dtype=bool)
    active[:n0] = True
    pending = np.zeros(n, dtype=bool)
    pending[n0:] = True
    spawn_time = np.full(n, np.inf)
    spawn_time[n0:] = arr_time
    lc_d0 = np.zeros(n)  # lateral offset of the old lane centre (left positive)
    lc_left = np.zeros(n)  # seconds left in the manoeuvre
    lc_total = np.ones(n)
    ghost_lane = np.full(n, -1, dtype=np.int64)
    ghost_off = np.zeros(n)
    stop_time = np.full(n, np.inf)
    released = np.full(n, -2, dtype=np.int64)
    cache = _RouteCache(n, ROUTE)
    kidx = np.arange(ROUTE)

    def refresh(rows: I64) -> None:
        r = route[rows]
        ln = lane_len_r[r]
        cum = np.zeros(r.shape)
        cum[:, 1:] = np.cumsum(ln[:, :-1], axis=1)
        cache.cum[rows] = np.where(r >= 0, cum, np.inf)
        cache.lim[rows] = np.minimum(cyc_speed[rows, None], vfac[rows, None] * speed_limit[r])
        cache.stop[rows] = stop_ctrl[r] & (kidx > 0)
        cache.cw[rows] = (cum[:, :, None] + conf_s[r]).reshape(rows.shape[0], -1)
        cache.cw_row[rows] = conf_row[r].reshape(rows.shape[0], -1)

    refresh(np.arange(n0))

    n_sim = -(-steps // sub)
    # ---- outputs, one row per simulation step ---------------------------------------------
    rec_lane = np.full((n_sim, n), pad, dtype=np.int64)
    rec_next = np.full((n_sim, n), pad, dtype=np.int64)
    rec_s = np.zeros((n_sim, n))
    rec_v = np.zeros((n_sim, n))
    rec_a = np.zeros((n_sim, n))
    rec_lead = np.full((n_sim, n), -1, dtype=np.int64)
    rec_gap = np.full((n_sim, n), np.inf)
    n_lc = 0
    events: list[tuple[int, int, float, float]] = []  # lane changes: agent, step, duration, d0
    agents = np.arange(n)
    lane_ids = np.arange(nl + 1) * KEY

    # random slow-downs, drawn for the whole run: a dip starting at step u lasts its duration
    # (a new one replaces it); dip_fac[u, i] multiplies the desired speed
    starts = (rng.random((n_sim, n)) < cfg.speed_dip_rate * dts) & ~is_cyc[None, :]
    dur_steps = np.ceil(rng.uniform(*cfg.speed_dip_duration, (n_sim, n)) / dts)
    fac = rng.uniform(*cfg.speed_dip_factor, (n_sim, n))
    su = np.arange(n_sim)[:, None]
    last = np.maximum.accumulate(np.where(starts, su, -1), axis=0)
    lc_ = np.maximum(last, 0)
    col = np.arange(n)[None, :]
    in_dip = (last >= 0) & (su < last + dur_steps[lc_, col])
    dip_fac = np.where(in_dip, fac[lc_, col], 1.0)
    # lane-change decisions are taken once per LC_PERIOD simulation steps
    lc_draw = rng.random((n_sim, n)) < cfg.lane_change_rate * dts * LC_PERIOD
    for u in range(n_sim):
        t = u * sub  # recorded step at the start of this simulation step
        now = t * dt
        # ---- arrivals: activate pending agents whose lane start is clear --------------------
        due = pending & (spawn_time <= now)
        if due.any():
            occ_s = np.full(nl + 1, np.inf)
            np.minimum.at(occ_s, lane, s - half_len)
            cand_idx = np.flatnonzero(due & (occ_s[spawn_lane] > length + 8.0))
            if cand_idx.size:
                _, first = np.unique(spawn_lane[cand_idx], return_index=True)
                go = cand_idx[first]
                active[go], pending[go] = True, False
                lane[go], s[go], v[go] = spawn_lane[go], 0.0, v_arrive[go]
                route[go] = routes.walk(lane[go])
                refresh(go)

        # ---- leaders: sort agents (and lane-change ghosts) along lanes -------------------
        gh = np.flatnonzero(ghost_lane >= 0)
        if gh.size:
            e_lane = np.concatenate([lane, ghost_lane[gh]])
            e_s = np.concatenate([s, s[gh] + ghost_off[gh]])
            e_idx = np.concatenate([agents, gh])
        else:
            e_lane, e_s, e_idx = lane, s, agents
        key = e_lane * KEY + e_s
        order = np.argsort(key, kind="stable")
        skey, s_lane, s_s, s_idx = key[order], e_lane[order], e_s[order], e_idx[order]
        m = skey.shape[0]
        rank = np.empty(m, dtype=np.int64)
        rank[order] = np.arange(m)
        nxt = np.minimum(rank[:n] + 1, m - 1)
        same = (s_lane[nxt] == lane) & (rank[:n] + 1 < m)
        first_pos = np.minimum(np.searchsorted(skey, lane_ids), m - 1)
        has = s_lane[first_pos] == np.arange(nl + 1)
        first_idx = np.where(has, s_idx[first_pos], -1)
        first_s = np.where(has, s_s[first_pos], np.inf)
        first_s[pad] = np.inf
        ahead = route[:, 1:]
        f_dist = cache.cum[:, 1:] + first_s[ahead] - s[:, None]
        kb = np.argmin(f_dist, axis=1)
        d_route = f_dist[agents, kb]
        lead = np.where(
            same, s_idx[nxt], np.where(np.isfinite(d_route), first_idx[ahead][agents, kb], -1)
        )
        lead_d = np.where(same, s_s[nxt] - s, d_route)
        la = np.maximum(lead, 0)
        gap = np.where(lead >= 0, lead_d - half_len - half_len[la], np.inf)
        dv = v - v[la]

        # ---- desired speed, anticipating slower lanes ahead ---------------------------------
        d_line = cache.cum[:, 1:] - s[:, None]  # [N, K-1] distance to the start of route lanes
        v_allow = np.sqrt(cache.lim[:, 1:] ** 2 + 2.0 * b_comf[:, None] * np.maximum(d_line, 0.0))
        v0 = np.minimum(cache.lim[:, 0], v_allow.min(axis=1))
        v0 = np.maximum(v0 * dip_fac[u], 0.1)

        # ---- standing obstacles: red / yellow lights, stop lines, pedestrians --------------
        must = red[t][ahead] | cache.stop[:, 1:] & (released[:, None] != ahead)
        must |= yellow[t][ahead] & (
            d_line - half_len[:, None] > (v * v / (2 * YELLOW_DECEL))[:, None]
        )
        # IDM keeps s0 to a standing obstacle: shift obstacles by s0 so that the front stops
        # about 1 m before a stop line and 1.5 m before a crosswalk
        obst = np.where(must, d_line, np.inf).min(axis=1) - half_len - 1.0
        # a pedestrian on a crosswalk ahead: yield while the front has not reached the
        # pedestrians' line (the crosswalk centre), stopping 1.5 m before the crosswalk (or as
        # soon as possible when already on it)
        ped_pos, ped_hdg = walkers.positions()
        occ_pad[:-1] = walkers.occupied(ped_pos)
        d_front = cache.cw - (s + half_len)[:, None]  # [N, 2K] front to the pedestrians' line
        d_cw = np.where(occ_pad[cache.cw_row] & (d_front > 0.3), d_front, np.inf).min(axis=1)
        gap_obs = np.minimum(obst, d_cw - cw_half - 1.5) + s0

        # ---- IDM (the stronger of the leader and obstacle interaction terms) -----------------
        # (an infinite gap gives a zero interaction term)
        s_l = s0 + np.maximum(0.0, v * (t_head + dv / sqrt_ab2))
        s_o = s0 + v * (t_head + v / sqrt_ab2)
        inter = np.maximum(s_l / np.maximum(gap, 0.1), s_o / np.maximum(gap_obs, 0.1)) ** 2
        r = (v / v0) ** 2
        free = np.maximum(a_max * (1.0 - r * r), -b_comf)
        acc = np.clip(free - a_max * inter, -MAX_DECEL, a_max)

        # ---- all-way stops: register stops, release first come first served --------------
        if any_stop:
            nx1 = route[:, 1]
            at_line = active & stop_ctrl[nx1] & (d_line[:, 0] - half_len < 2.5) & (v < 0.3)
            stop_time = np.where(at_line & np.isinf(stop_time), now, stop_time)
            waiting = np.flatnonzero(active & stop_ctrl[nx1] & (released != nx1)
                                     & (now - stop_time >= STOP_WAIT))  # fmt: skip
            if waiting.size:
                on_conn = active & tab.is_connector[np.minimum(lane, nl - 1)] & (lane < pad)
                on_conn &= s < 0.5 * lane_len[lane]  # past half-way it has cleared the crossing
                pend = active & (released >= 0) & (released == nx1)  # released, not yet entered
                busy = np.concatenate([lane[on_conn], released[pend]])
                for i in waiting[np.argsort(stop_time[waiting], kind="stable")]:
                    c = nx1[i]
                    if busy.size == 0 or not conflict[c, busy].any():
                        released[i] = c
                        busy = np.append(busy, c)

        # ---- record the states of this step (constant acceleration inside it) ---------------
        # pedestrians: wait at the kerb while a vehicle is on the crosswalk or < 2 s from it
        # (the inactive agents' route caches are stale: mask them out)
        beyond = np.where(active, -(length + 1.0), np.inf)[:, None]
        near = (d_front > beyond) & (d_front < (1.0 + 2.0 * v)[:, None])
        rows = cache.cw_row[near]
        blocked_cw = np.zeros(n_cw + 1, dtype=bool)
        blocked_cw[conflict_cw[rows]] = True
        veh_on = np.zeros(n_conf + 1, dtype=bool)
        veh_on[rows[d_front[near] < 1.0]] = True
        before = walkers.prog
        walkers.step(t, dts, blocked_cw, veh_on[:-1], ped_pos, ped_hdg)
        for j in range(sub):  # constant walking speed within the step
            if t + j < steps:
                ped_prog[t + j] = before + (walkers.prog - before) * (j / sub)
        rec_lane[u], rec_next[u], rec_s[u], rec_v[u] = lane, route[:, 1], s, v
        rec_a[u], rec_lead[u], rec_gap[u] = acc, lead, gap

        # ---- discretionary lane changes (few candidates per step) -------------------------
        lc_cand = np.zeros(0, dtype=np.int64)
        if u % LC_PERIOD == 0:
            lc_cand = np.flatnonzero(lc_draw[u] & active & ~is_cyc & (lc_left <= 0) & (v > 2.0))
        if lc_cand.size:
            lc_cand = lc_cand[has_nb[lane[lc_cand]]]
        if lc_cand.size:
            sel = _lane_changes(
                lc_cand, acc, lane, s, v, tab, skey, s_lane, s_s, s_idx, piece_key, road_piece,
                length, vfac, a_max, b_comf, t_head, s0, lc_d0, lc_left, lc_total, ghost_lane,
                ghost_off, rng,
            )  # fmt: skip
            if sel.size:
                # on the new lane from the next simulation step on
                t_ev = t + sub - 1
                events.extend((int(i), t_ev, float(lc_total[i]), float(lc_d0[i])) for i in sel)
                route[sel] = routes.walk(lane[sel])
                refresh(sel)
                n_lc += int(sel.size)

        # ---- integrate (ballistic), advance along the route ------------------------------
        vn = np.maximum(v + acc * dts, 0.0)
        ds = np.where((vn == 0.0) & (acc < 0), v * v / (2.0 * np.maximum(-acc, 1e-6)), 0.5 * (v + vn) * dts)  # fmt: skip
        s = s + np.where(active, ds, 0.0)
        v = vn
        lc_left = np.maximum(lc_left - dts, 0.0)
        ghost_lane = np.where(lc_left > 0.5 * lc_total, ghost_lane, -1)
        over = np.flatnonzero(s >= lane_len[lane])
        while over.size:
            s[over] -= lane_len[lane[over]]
            route[over, :-1] = route[over, 1:]
            route[over, -1] = routes.next(route[over, -2])
            new = route[over, 0]
            gone = over[new < 0]
            lane[over] = np.where(new < 0, pad, new)
            active[gone] = False
            s[gone] = 0.0
            ghost_lane[over] = -1
            ent = over[new >= 0]
            hit = ent[released[ent] == lane[ent]]
            released[hit] = -2
            stop_time[hit] = np.inf
            refresh(over)
            over = over[s[over] >= lane_len[lane[over]]]

    # ---- the recorded 10 Hz states inside each simulation step (constant acceleration) -----
    tt = np.arange(steps)
    uu = tt // sub
    tau = ((tt % sub) * dt)[:, None]
    out_lane, nxt_lane = rec_lane[uu], rec_next[uu]
    s_u, v_u, out_a = rec_s[uu], rec_v[uu], rec_a[uu]
    out_leader, out_gap = rec_lead[uu], rec_gap[uu]
    vj = v_u + out_a * tau
    sj = np.where(
        vj < 0, s_u + v_u * v_u / (2.0 * np.maximum(-out_a, 1e-6)),
        s_u + v_u * tau + 0.5 * out_a * tau * tau,
    )  # fmt: skip
    over_j = sj >= lane_len[out_lane]
    out_s = np.where(over_j, sj - lane_len_r[out_lane], sj)
    out_lane = np.where(over_j, np.where(nxt_lane >= 0, nxt_lane, pad), out_lane)
    out_v = np.maximum(vj, 0.0)
    # ---- positions and headings of every recorded state at once ----------------------------
    valid = out_lane < pad
    out_lane = np.where(valid, out_lane, -1)
    close = valid & (out_leader >= 0) & (out_gap < 80.0)
    out_leader = np.where(close, out_leader, -1)
    out_gap = np.where(close, out_gap, np.inf)
    # lateral offsets: lane-change blends (smoothstep) and the cyclists' bias to the right
    out_d = np.where(valid, bias[None, :] * cyc_off[np.where(valid, out_lane, pad)], 0.0)
    for i, t_start, dur, d0 in events:
        # recorded before the change at step t_start; on the new lane from the next step
        prog = np.clip((tt[t_start + 1 :] - t_start) * dt / dur, 0.0, 1.0)
        out_d[t_start + 1 :, i] += d0 * (1.0 - prog * prog * (3.0 - 2.0 * prog))
    li = np.where(valid, out_lane, 0)
    xy, hdg = tab.locate(li.reshape(-1), out_s.reshape(-1))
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
    sim = TrafficSim(
        xy=xy, heading=hdg, vel=vel, speed=out_v, accel=out_a, lane=out_lane,
        leader=out_leader, gap=out_gap, active=valid, is_cyclist=is_cyc,
        length=length.astype(np.float32), width=width.astype(np.float32),
        height=height.astype(np.float32), lane_changes=n_lc,
    )  # fmt: skip
    return sim, ped_prog


def _lane_changes(
    cand: I64, acc: F64, lane: I64, s: F64, v: F64, tab: LaneTable, key: F64, e_lane: I64,
    e_s: F64, e_idx: I64, piece_key: F64, road_piece: I64, length: F64, vfac: F64,
    a_max: F64, b_comf: F64, t_head: F64, s0: F64, lc_d0: F64, lc_left: F64, lc_total: F64,
    ghost_lane: I64, ghost_off: F64, rng: np.random.Generator,
) -> I64:  # fmt: skip
    """MOBIL-style discretionary lane changes of the candidates (state updated in place).

    Returns the agents that changed lane (their routes must be redrawn by the caller).
    """
    m = key.shape[0]
    a_cur = acc[cand]
    cl = lane[cand]
    go_left = rng.random(cand.size) < 0.5
    left_ok, right_ok = tab.left_line[cl] >= 0, tab.right_line[cl] >= 0
    go_left = np.where(left_ok & ~right_ok, True, np.where(right_ok & ~left_ok, False, go_left))
    target_line = np.where(go_left, tab.left_line[cl], tab.right_line[cl])
    ok = target_line >= 0
    frac = s[cand] / tab.length[cl]
    station = tab.station0[cl] + frac * (tab.station1[cl] - tab.station0[cl])
    j = np.searchsorted(piece_key, target_line * KEY + station, side="right") - 1
    j = np.clip(j, 0, road_piece.shape[0] - 1)
    tl = road_piece[j]
    ok &= (tab.line_id[tl] == target_line) & (station < tab.station1[tl] - 3.0)
    tfrac = (station - tab.station0[tl]) / np.maximum(tab.station1[tl] - tab.station0[tl], 1e-9)
    ts = np.clip(tfrac, 0.0, 1.0) * tab.length[tl]
    # leader and follower in the target lane (same lane piece only)
    pos = np.searchsorted(key, tl * KEY + ts, side="left")
    pl = np.minimum(pos, m - 1)
    has_l = (pos < m) & (e_lane[pl] == tl)
    pf = np.maximum(pos - 1, 0)
    has_f = (pos > 0) & (e_lane[pf] == tl)
    li, fi = e_idx[pl], e_idx[pf]
    gap_l = np.where(has_l, e_s[pl] - ts - 0.5 * (length[cand] + length[li]), np.inf)
    gap_f = np.where(has_f, ts - e_s[pf] - 0.5 * (length[cand] + length[fi]), np.inf)
    v0 = vfac[cand] * tab.speed_limit[tl]
    a_new = _idm(v[cand], v0, gap_l, np.where(has_l, v[cand] - v[li], 0.0),
                 a_max[cand], b_comf[cand], t_head[cand], s0[cand])  # fmt: skip
    vf0 = vfac[fi] * tab.speed_limit[tl]
    af_new = _idm(v[fi], vf0, gap_f, v[fi] - v[cand], a_max[fi], b_comf[fi], t_head[fi], s0[fi])
    af_new = np.where(has_f, af_new, 0.0)
    safe = (gap_l > 2.0) & (gap_f > 2.0) & (af_new > -3.0)
    incentive = a_new - a_cur + 0.2 * np.minimum(af_new, 0.0)
    do = ok & safe & (incentive > 0.3)
    sel = cand[do]
    if sel.size == 0:
        return sel
    new_lane = tl[do]
    ghost_lane[sel] = lane[sel]
    ghost_off[sel] = s[sel] - ts[do]
    w = tab.width[new_lane]
    lc_d0[sel] = np.where(go_left[do], -w, w)  # old centre relative to the new lane (left +)
    dur = rng.uniform(3.0, 5.0, sel.size)
    lc_left[sel] = dur
    lc_total[sel] = dur
    lane[sel] = new_lane
    s[sel] = ts[do]
    return sel


def _connector_conflicts(net: RoadNetwork) -> B:
    """``[L + 1, L + 1]``: do two connector lanes of one intersection cross or merge.

    Right-hand traffic: connectors from the same approach never conflict; from opposite
    approaches only a left turn conflicts with the other's straight or right; from
    perpendicular approaches everything conflicts except two right turns.
    """
    tab = net.table
    nl = tab.num_lanes
    out = np.zeros((nl + 1, nl + 1), dtype=bool)
    for it in net.intersections:
        c = np.array(it.connectors, dtype=np.int64)
        if c.size == 0:
            continue
        leg = np.array([net.lanes[i].approach_leg for i in c])
        turn = tab.turn[c]
        rel = (leg[:, None] - leg[None, :]) % 4
        left = turn == Turn.LEFT
        right = turn == Turn.RIGHT
        opposite = rel == 2
        perp = (rel == 1) | (rel == 3)
        opp_conf = opposite & (left[:, None] ^ left[None, :])
        perp_conf = perp & ~(right[:, None] & right[None, :])
        out[np.ix_(c, c)] = opp_conf | perp_conf
    return out
