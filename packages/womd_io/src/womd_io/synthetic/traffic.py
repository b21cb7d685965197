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
agent on a conflicting connector, first come first served), and before a crosswalk a
pedestrian is on. The desired speed is the lane's limit times a personal factor, lowered
ahead of slower lanes (turns) so that the agent can brake to them at ``b``.

Lane changes are discretionary, a simplified MOBIL rule (Kesting, Treiber and Helbing,
"General lane-changing model MOBIL for car-following models", Transp. Res. Rec. 1999, 2007):
a random few candidates per step switch to a neighbouring lane when the IDM acceleration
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
from .vulnerable_users import sample_cyclists

F64 = npt.NDArray[np.float64]
F32 = npt.NDArray[np.float32]
I64 = npt.NDArray[np.int64]
B = npt.NDArray[np.bool_]

ROUTE = 6  # lanes kept ahead in each route
KEY = 1.0e4  # lane * KEY + s orders agents along lanes (lanes are shorter than KEY metres)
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
        u = self.rng.random(lane.shape[0])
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
        n = int(rng.poisson(density * (t1 - t0)))
        if n == 0:
            continue
        # spaced positions: sorted uniform with a minimum spacing of 9 m
        pos = np.sort(rng.uniform(0.0, max(t1 - t0 - 9.0 * n, 1.0), size=n)) + 9.0 * np.arange(n)
        pos = t0 + pos[pos < t1 - t0]
        k = np.searchsorted(tab.station0[pieces], pos, side="right") - 1
        lane = pieces[np.clip(k, 0, pieces.size - 1)]
        frac = (pos - tab.station0[lane]) / np.maximum(tab.station1[lane] - tab.station0[lane], 1e-9)
        lanes_out.append(lane)
        s_out.append(np.clip(frac, 0.0, 1.0) * tab.length[lane])
    if not lanes_out:
        return np.zeros(0, np.int64), np.zeros(0), np.zeros(0, bool)
    lane = np.concatenate(lanes_out)
    return lane, np.concatenate(s_out), tab.rightmost[lane]


def simulate_traffic(
    net: RoadNetwork,
    signals: SignalPlan,
    occupied: B,
    rng: np.random.Generator,
    cfg: SynthConfig,
) -> TrafficSim:
    """Run the lane-following simulation for ``cfg.total_steps`` steps.

    ``occupied`` ``[T, C]`` flags crosswalk conflict points with a pedestrian on them.
    """
    tab = net.table
    nl = tab.num_lanes
    steps = cfg.total_steps
    dt = cfg.dt
    routes = _Routes(net, rng)

    # ---- the agent pool: initial agents, then scheduled arrivals at boundary lanes ----------
    lane0, s_init, right0 = _place_initial(net, rng, cfg)
    n0 = lane0.shape[0]
    entries = np.flatnonzero(tab.is_entry & ~tab.is_connector)
    horizon = steps * dt
    rate = rng.uniform(*cfg.arrival_rate)
    arr_lane_l, arr_time_l = [], []
    for e in entries:
        k = int(rng.poisson(rate * horizon))
        if k:
            arr_lane_l.append(np.full(k, e))
            arr_time_l.append(np.sort(rng.uniform(0.0, horizon, size=k)))
    arr_lane = np.concatenate(arr_lane_l) if arr_lane_l else np.zeros(0, np.int64)
    arr_time = np.concatenate(arr_time_l) if arr_time_l else np.zeros(0)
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
    cyc_speed = np.zeros(n)
    cyc_speed[is_cyc] = cyc.desired_speed
    a_max[is_cyc] = 1.0
    b_comf[is_cyc] = 1.5
    t_head[is_cyc] = 1.0
    s0[is_cyc] = 1.5
    # cyclists ride at the right of their lane
    bias = np.where(is_cyc, -1.0, 0.0)

    lane = np.full(n, -1, dtype=np.int64)
    lane[:n0] = lane0
    lane[n0:] = arr_lane
    s = np.zeros(n)
    s[:n0] = s_init
    route = routes.walk(np.maximum(lane, 0))
    route[lane < 0] = -1
    limit0 = np.where(is_cyc, np.minimum(cyc_speed, tab.speed_limit[lane]), vfac * tab.speed_limit[lane])
    v = np.zeros(n)
    v[:n0] = limit0[:n0] * rng.uniform(0.4, 1.0, n0)
    v[n0:] = limit0[n0:] * rng.uniform(0.7, 1.0, n - n0)
    active = np.zeros(n, dtype=bool)
    active[:n0] = True
    pending = np.zeros(n, dtype=bool)
    pending[n0:] = True
    spawn_time = np.full(n, np.inf)
    spawn_time[n0:] = arr_time
    exited = np.zeros(n, dtype=bool)
    # lane change state: lateral offset d (left positive) relative to the lane centre
    lc_d0 = np.zeros(n)
    lc_left = np.zeros(n)  # seconds left in the manoeuvre
    lc_total = np.ones(n)
    ghost_lane = np.full(n, -1, dtype=np.int64)
    ghost_off = np.zeros(n)
    # all-way stops
    stop_ctrl = np.zeros(nl + 1, dtype=bool)
    for sg in net.stop_signs:
        stop_ctrl[sg.lanes] = True
    stop_time = np.full(n, np.inf)
    released = np.full(n, -1, dtype=np.int64)
    conflict = _connector_conflicts(net)
    # crosswalk conflict points per lane (at most 2), padded row nl
    conf_s = np.full((nl + 1, 2), np.inf)
    conf_row = np.zeros((nl + 1, 2), dtype=np.int64)
    fill = np.zeros(nl + 1, dtype=np.int64)
    for r, (ln, cs) in enumerate(zip(net.conflict_lane, net.conflict_s, strict=True)):
        j = fill[ln]
        if j < 2:
            conf_s[ln, j], conf_row[ln, j] = cs, r
            fill[ln] += 1
    red = np.concatenate([signals.red, np.zeros((steps, 1), bool)], axis=1)
    yellow = np.concatenate([signals.yellow, np.zeros((steps, 1), bool)], axis=1)
    speed_limit = np.concatenate([tab.speed_limit, [30.0]])
    length_pad = np.concatenate([tab.length, [0.0]])
    road_piece = np.flatnonzero(~tab.is_connector)
    piece_key = tab.line_id[road_piece] * KEY + tab.station0[road_piece]
    piece_order = np.argsort(piece_key)
    piece_key, road_piece = piece_key[piece_order], road_piece[piece_order]
    # per-lane desired speed of each agent
    desired = np.where(is_cyc, cyc_speed, 0.0)

    # ---- outputs -------------------------------------------------------------------------
    out_xy = np.full((steps, n, 2), np.nan)
    out_h = np.zeros((steps, n))
    out_v = np.zeros((steps, n))
    out_a = np.zeros((steps, n))
    out_lane = np.full((steps, n), -1, dtype=np.int64)
    out_leader = np.full((steps, n), -1, dtype=np.int64)
    out_gap = np.full((steps, n), np.inf)
    out_active = np.zeros((steps, n), dtype=bool)
    prev_d = np.zeros(n)
    n_lc = 0
    idx = np.arange(n)

    for t in range(steps):
        now = t * dt
        # ---- arrivals: activate pending agents whose lane start is clear --------------------
        due = pending & (spawn_time <= now)
        if due.any():
            occ_s = np.full(nl + 1, np.inf)
            np.minimum.at(occ_s, lane[active], s[active] - 0.5 * length[active])
            ok = due & (occ_s[lane] > length + 8.0)
            # one arrival per lane per step
            cand_idx = np.flatnonzero(ok)
            _, first = np.unique(lane[cand_idx], return_index=True)
            go = cand_idx[first]
            active[go] = True
            pending[go] = False
            s[go] = 0.0
            route[go] = routes.walk(lane[go])

        act = np.flatnonzero(active)
        # ---- leaders: sort (lane, s) of agents and of lane-change ghosts ------------------
        gh = act[(ghost_lane[act] >= 0)]
        e_lane = np.concatenate([lane[act], ghost_lane[gh]])
        e_s = np.concatenate([s[act], s[gh] + ghost_off[gh]])
        e_idx = np.concatenate([act, gh])
        key = e_lane * KEY + e_s
        order = np.argsort(key, kind="stable")
        key, e_lane, e_s, e_idx = key[order], e_lane[order], e_s[order], e_idx[order]
        m = key.shape[0]
        rlen = length_pad[route[act]]  # [A, K]
        rlen[:, 0] = tab.length[lane[act]]
        cumoff = np.concatenate([np.zeros((act.size, 1)), np.cumsum(rlen[:, :-1], axis=1)], axis=1)
        cumoff = np.where(route[act] >= 0, cumoff, np.inf)
        sa = s[act]
        # same-lane leader: the next entry after (lane, s), skipping the agent's own ghost
        pos = np.searchsorted(key, lane[act] * KEY + sa, side="right")
        lead = np.full(act.size, -1, dtype=np.int64)
        lead_s = np.full(act.size, np.inf)
        for _ in range(2):
            okp = pos < m
            pc = np.minimum(pos, m - 1)
            same = okp & (e_lane[pc] == lane[act]) & (lead < 0)
            own = same & (e_idx[pc] == act)
            take = same & ~own
            lead = np.where(take, e_idx[pc], lead)
            lead_s = np.where(take, e_s[pc] - sa, lead_s)
            pos = np.where(own, pos + 1, pos)
        # otherwise the first agent on the next route lanes
        first_pos = np.searchsorted(key, np.arange(nl + 1) * KEY, side="left")
        fpc = np.minimum(first_pos, m - 1)
        has = (first_pos < m) & (e_lane[fpc] == np.arange(nl + 1))
        first_idx = np.where(has, e_idx[fpc], -1)
        first_s = np.where(has, e_s[fpc], np.inf)
        r_ahead = route[act, 1:]
        f_idx = first_idx[r_ahead]
        f_idx = np.where(f_idx == act[:, None], -1, f_idx)
        f_dist = np.where(f_idx >= 0, cumoff[:, 1:] + first_s[r_ahead] - sa[:, None], np.inf)
        kbest = np.argmin(f_dist, axis=1)
        dbest = f_dist[np.arange(act.size), kbest]
        use = (lead < 0) & np.isfinite(dbest)
        lead = np.where(use, f_idx[np.arange(act.size), kbest], lead)
        lead_s = np.where(use, dbest, lead_s)
        la = np.maximum(lead, 0)
        gap = np.where(lead >= 0, lead_s - 0.5 * (length[act] + length[la]), np.inf)
        dv = np.where(lead >= 0, v[act] - v[la], 0.0)

        # ---- desired speed with anticipation of slower lanes ahead --------------------------
        fac = np.where(is_cyc[act], 0.0, vfac[act])
        lim_here = np.where(is_cyc[act], np.minimum(desired[act], tab.speed_limit[lane[act]]),
                            fac * tab.speed_limit[lane[act]])  # fmt: skip
        lim_ahead = np.where(is_cyc[act, None], np.minimum(desired[act, None], speed_limit[r_ahead]),
                             fac[:, None] * speed_limit[r_ahead])  # fmt: skip
        dist_ahead = np.maximum(cumoff[:, 1:] - sa[:, None], 0.0)
        v_allow = np.sqrt(lim_ahead**2 + 2.0 * b_comf[act, None] * dist_ahead)
        v0 = np.minimum(lim_here, np.min(np.where(r_ahead >= 0, v_allow, np.inf), axis=1))

        # ---- standing obstacles ahead: signals, stop lines, crosswalks -------------------
        va = v[act]
        d_line = cumoff[:, 1:] - sa[:, None]  # distance to the start of route lane k
        red_k = red[t, r_ahead]
        yel_k = yellow[t, r_ahead] & (d_line - 0.5 * length[act, None] > va[:, None] ** 2 / (2 * YELLOW_DECEL))  # fmt: skip
        stop_k = stop_ctrl[r_ahead] & (released[act, None] != r_ahead)
        # only the first stop-controlled lane ahead matters for stop lines
        obst = np.where(red_k | yel_k | stop_k, d_line - 0.5 * length[act, None] - 0.5, np.inf)
        # crosswalks with pedestrians (current lane included)
        cs = conf_s[route[act]]  # [A, K, 2]
        occ = occupied[t][conf_row[route[act]]] & np.isfinite(cs)
        d_cw = cumoff[:, :, None] + cs - sa[:, None, None]
        d_cw = np.where(occ & (d_cw > 0.5), d_cw - 0.5 * length[act, None, None] - 1.0, np.inf)
        gap_obs = np.minimum(np.min(obst, axis=1), np.min(d_cw.reshape(act.size, -1), axis=1))

        acc_lead = _idm(va, v0, gap, dv, a_max[act], b_comf[act], t_head[act], s0[act])
        acc_obs = _idm(va, v0, gap_obs, va, a_max[act], b_comf[act], t_head[act], s0[act])
        acc = np.clip(np.minimum(acc_lead, acc_obs), -MAX_DECEL, a_max[act])

        # ---- all-way stops: register stops, release first come first served --------------
        nxt = route[act, 1]
        at_line = stop_ctrl[nxt] & (d_line[:, 0] - 0.5 * length[act] < 3.0) & (va < 0.3)
        newly = at_line & ~np.isfinite(stop_time[act])
        stop_time[act[newly]] = now
        waiting = act[np.isfinite(stop_time[act]) & (released[act] < 0) & stop_ctrl[nxt]
                      & (now - stop_time[act] >= STOP_WAIT)]  # fmt: skip
        if waiting.size:
            on_conn = act[tab.is_connector[lane[act]]]
            busy = np.concatenate([lane[on_conn][s[on_conn] < tab.length[lane[on_conn]] - 4.0],
                                   released[act][released[act] >= 0]])  # fmt: skip
            for i in waiting[np.argsort(stop_time[waiting], kind="stable")]:
                c = route[i, 1]
                if busy.size == 0 or not conflict[c, busy].any():
                    released[i] = c
                    busy = np.append(busy, c)

        # ---- record this step -------------------------------------------------------------
        p, hdg = tab.locate(lane[act], sa)
        # lateral offset: lane-change blend plus cyclists' bias to the right
        prog = np.where(lc_left[act] > 0, 1.0 - lc_left[act] / lc_total[act], 1.0)
        blend = 1.0 - (3 * prog**2 - 2 * prog**3)
        d = lc_d0[act] * blend + bias[act] * np.maximum(0.5 * tab.width[lane[act]] - 0.9, 0.0)
        ddot = (d - prev_d[act]) / dt
        nrm = np.stack([-np.sin(hdg), np.cos(hdg)], axis=1)
        out_xy[t, act] = p + nrm * d[:, None]
        out_h[t, act] = hdg + np.arctan2(ddot, np.maximum(va, 1.0))
        prev_d[act] = d
        out_v[t, act] = va
        out_a[t, act] = acc
        out_lane[t, act] = lane[act]
        close = (lead >= 0) & (gap < 80.0)
        out_leader[t, act] = np.where(close, lead, -1)
        out_gap[t, act] = np.where(close, gap, np.inf)
        out_active[t, act] = True

        # ---- discretionary lane changes (few candidates per step) -------------------------
        cand = act[(rng.random(act.size) < cfg.lane_change_rate * dt) & ~is_cyc[act]
                   & ~tab.is_connector[lane[act]] & (lc_left[act] <= 0) & (va > 2.0)]  # fmt: skip
        if cand.size:
            n_lc += _lane_changes(
                cand, act, acc_lead, lane, s, v, route, routes, tab, key, e_lane, e_s, e_idx,
                piece_key, road_piece, length, vfac, a_max, b_comf, t_head, s0, lc_d0,
                lc_left, lc_total, ghost_lane, ghost_off, rng,
            )  # fmt: skip

        # ---- integrate (ballistic), advance along the route ------------------------------
        vn = np.maximum(va + acc * dt, 0.0)
        stopping = (vn == 0.0) & (acc < 0)
        ds = np.where(stopping, va**2 / (2.0 * np.maximum(-acc, 1e-6)), 0.5 * (va + vn) * dt)
        s[act] = s[act] + np.minimum(ds, va * dt + 0.5 * a_max[act] * dt**2)
        v[act] = vn
        lc_left[act] = np.maximum(lc_left[act] - dt, 0.0)
        ghost_lane[act] = np.where(lc_left[act] > 0.5 * lc_total[act], ghost_lane[act], -1)
        for _ in range(2):
            over = act[s[act] >= tab.length[lane[act]]]
            if over.size == 0:
                break
            s[over] -= tab.length[lane[over]]
            route[over, :-1] = route[over, 1:]
            route[over, -1] = routes.next(route[over, -2])
            lane[over] = route[over, 0]
            ghost_lane[over] = -1
            gone = over[lane[over] < 0]
            active[gone] = False
            exited[gone] = True
            entered = over[lane[over] >= 0]
            hit = entered[released[entered] == lane[entered]]
            released[hit] = -1
            stop_time[hit] = np.inf
            act = np.flatnonzero(active)

    vel = np.zeros((steps, n, 2))
    fin = np.isfinite(out_xy[..., 0])
    vel[..., 0] = np.where(fin, out_v * np.cos(out_h), 0.0)
    vel[..., 1] = np.where(fin, out_v * np.sin(out_h), 0.0)
    del idx
    return TrafficSim(
        xy=out_xy, heading=out_h, vel=vel, speed=out_v, accel=out_a, lane=out_lane,
        leader=out_leader, gap=out_gap, active=out_active, is_cyclist=is_cyc,
        length=length.astype(np.float32), width=width.astype(np.float32),
        height=height.astype(np.float32), lane_changes=n_lc,
    )  # fmt: skip


def _lane_changes(
    cand: I64, act: I64, acc_lead: F64, lane: I64, s: F64, v: F64, route: I64, routes: _Routes,
    tab: LaneTable, key: F64, e_lane: I64, e_s: F64, e_idx: I64, piece_key: F64, road_piece: I64,
    length: F64, vfac: F64, a_max: F64, b_comf: F64, t_head: F64, s0: F64, lc_d0: F64,
    lc_left: F64, lc_total: F64, ghost_lane: I64, ghost_off: F64, rng: np.random.Generator,
) -> int:  # fmt: skip
    """MOBIL-style discretionary lane changes for the candidate agents (in place)."""
    m = key.shape[0]
    pos_in_act = np.searchsorted(act, cand)
    a_cur = acc_lead[pos_in_act]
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
        return 0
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
    route[sel] = routes.walk(new_lane)
    return int(sel.size)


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
