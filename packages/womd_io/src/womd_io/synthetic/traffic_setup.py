"""Setting up a lane-following run (:mod:`womd_io.synthetic.traffic`): everything drawn or
tabulated before the first step, and what the steps record.

The agent pool (initial agents along the lanes, Poisson arrivals at boundary lanes) with every
agent's size and driver parameters; per-lane tables padded with one row that leads nowhere;
the agents' initial state and routes; the random slow-downs and lane-change draws of the whole
run; the per-step record. The draws happen in a fixed order, so a seed gives the same bytes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from .config import SynthConfig
from .road_network import RoadNetwork, Turn
from .signals import SignalPlan
from .vulnerable_users import sample_cyclists

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]
B = npt.NDArray[np.bool_]

ROUTE = 6  # lanes kept ahead in each route
KEY = 1.0e4  # lane * KEY + s orders agents along lanes (lanes are shorter than KEY metres)
LC_PERIOD = 5  # simulation steps between lane-change decisions (1 s)


class Routes:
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


def place_initial(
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


@dataclass(frozen=True)
class Drivers:
    """Per-agent vehicle and driver parameters, ``[N]`` each (cyclists included).

    Sizes in m; ``vfac`` the personal factor on the lane's speed limit; ``a_max``, ``b_comf``,
    ``t_head``, ``s0`` the IDM's a, b, T, s0; ``cyc_speed`` a cyclist's desired speed (inf for
    vehicles); ``bias`` the lateral bias (-1: cyclists ride at the right of their lane).
    """

    is_cyc: B
    length: F64
    width: F64
    height: F64
    vfac: F64
    a_max: F64
    b_comf: F64
    t_head: F64
    s0: F64
    cyc_speed: F64
    sqrt_ab2: F64
    half_len: F64
    bias: F64


@dataclass(frozen=True)
class Pool:
    """The agent pool: ``n0`` initial agents (``lane0``, ``s_init``), then scheduled arrivals
    at boundary lanes (``arr_lane``, ``arr_time`` in s)."""

    lane0: I64
    s_init: F64
    arr_lane: I64
    arr_time: F64
    drivers: Drivers

    @property
    def n0(self) -> int:
        return int(self.lane0.shape[0])

    @property
    def n(self) -> int:
        return self.n0 + int(self.arr_lane.shape[0])


def draw_pool(net: RoadNetwork, rng: np.random.Generator, cfg: SynthConfig) -> Pool:
    """Initial agents, arrivals and every agent's parameters (the draws in a fixed order)."""
    tab = net.table
    lane0, s_init, right0 = place_initial(net, rng, cfg)
    n0 = lane0.shape[0]
    entries = np.flatnonzero(tab.is_entry & ~tab.is_connector)
    horizon = cfg.total_steps * cfg.dt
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
    return Pool(lane0, s_init, arr_lane, arr_time, _draw_drivers(is_cyc, rng, cfg))


def _uniform(rng: np.random.Generator, bounds: tuple[float, float], n: int) -> F64:
    return rng.uniform(bounds[0], bounds[1], n)


def _draw_drivers(is_cyc: B, rng: np.random.Generator, cfg: SynthConfig) -> Drivers:
    """Sizes and driver parameters of cars, trucks (slower, duller) and cyclists."""
    n = is_cyc.shape[0]
    truck = ~is_cyc & (rng.random(n) < cfg.truck_fraction)
    length = np.where(truck, rng.uniform(7.5, 12.5, n), rng.uniform(4.1, 5.3, n))
    width = np.where(truck, rng.uniform(2.4, 2.6, n), rng.uniform(1.75, 2.1, n))
    height = np.where(truck, rng.uniform(2.8, 3.8, n), rng.uniform(1.4, 1.95, n))
    vfac = rng.uniform(*cfg.desired_speed_factor, n) * np.where(truck, 0.9, 1.0)
    a_max = rng.uniform(*cfg.max_accel, n) * np.where(truck, 0.6, 1.0)
    b_comf = _uniform(rng, cfg.comfort_decel, n)
    t_head = _uniform(rng, cfg.time_headway, n)
    s0 = _uniform(rng, cfg.min_gap, n)
    cyc = sample_cyclists(int(is_cyc.sum()), rng, cfg)
    length[is_cyc], width[is_cyc], height[is_cyc] = cyc.length, cyc.width, cyc.height
    cyc_speed = np.full(n, np.inf)
    cyc_speed[is_cyc] = cyc.desired_speed
    vfac[is_cyc] = 1.0
    a_max[is_cyc], b_comf[is_cyc], t_head[is_cyc], s0[is_cyc] = 1.0, 1.5, 1.0, 1.5
    return Drivers(
        is_cyc=is_cyc, length=length, width=width, height=height, vfac=vfac, a_max=a_max,
        b_comf=b_comf, t_head=t_head, s0=s0, cyc_speed=cyc_speed,
        sqrt_ab2=2.0 * np.sqrt(a_max * b_comf), half_len=0.5 * length,
        bias=np.where(is_cyc, -1.0, 0.0),
    )  # fmt: skip


@dataclass(frozen=True)
class Tables:
    """Per-lane tables padded with one row (index ``L``, also reached as -1) that leads
    nowhere, and the crosswalk conflict points and signal states the simulation looks up.

    ``conf_s`` / ``conf_row`` ``[L + 1, 2]``: arc positions and rows of (up to two) crosswalk
    conflict points per lane; ``red`` / ``yellow`` ``[T, L + 1]``; ``conflict`` ``[L + 1,
    L + 1]`` crossing connectors; ``piece_key`` / ``road_piece`` the road lane pieces sorted
    by line and station (lane changes look up the target piece).
    """

    speed_limit: F64
    lane_len: F64
    lane_len_r: F64
    stop_ctrl: B
    conf_s: F64
    conf_row: I64
    conflict_cw: I64
    red: B
    yellow: B
    conflict: B
    piece_key: F64
    road_piece: I64
    width_pad: F64
    has_nb: B
    cyc_off: F64

    @property
    def any_stop(self) -> bool:
        return bool(self.stop_ctrl.any())


def lane_tables(net: RoadNetwork, signals: SignalPlan, steps: int) -> Tables:
    tab = net.table
    nl = tab.num_lanes
    stop_ctrl = np.zeros(nl + 1, dtype=bool)
    for sg in net.stop_signs:
        stop_ctrl[sg.lanes] = True
    conf_s = np.full((nl + 1, 2), np.inf)
    conf_row = np.zeros((nl + 1, 2), dtype=np.int64)
    fill = np.zeros(nl + 1, dtype=np.int64)
    for r, (ln, cs) in enumerate(zip(net.conflict_lane, net.conflict_s, strict=True)):
        j = fill[ln]
        if j < 2:
            conf_s[ln, j], conf_row[ln, j] = cs, r
            fill[ln] += 1
    road_piece = np.flatnonzero(~tab.is_connector)
    piece_key = tab.line_id[road_piece] * KEY + tab.station0[road_piece]
    piece_order = np.argsort(piece_key)
    width_pad = np.concatenate([tab.width, [3.5]])
    return Tables(
        speed_limit=np.concatenate([tab.speed_limit, [30.0]]),
        lane_len=np.concatenate([tab.length, [np.inf]]),
        lane_len_r=np.concatenate([tab.length, [0.0]]),
        stop_ctrl=stop_ctrl,
        conf_s=conf_s,
        conf_row=np.where(np.isfinite(conf_s), conf_row, net.conflict_lane.shape[0]),
        conflict_cw=np.concatenate([net.conflict_crosswalk, [len(net.crosswalks)]]),
        red=np.concatenate([signals.red, np.zeros((steps, 1), bool)], axis=1),
        yellow=np.concatenate([signals.yellow, np.zeros((steps, 1), bool)], axis=1),
        conflict=connector_conflicts(net),
        piece_key=piece_key[piece_order],
        road_piece=road_piece[piece_order],
        width_pad=width_pad,
        has_nb=np.concatenate([(tab.left_line >= 0) | (tab.right_line >= 0), [False]]),
        cyc_off=np.maximum(0.5 * width_pad - 0.9, 0.0),
    )


class RouteCache:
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
        self.kidx = np.arange(k)

    def refresh(self, rows: I64, route: I64, tables: Tables, drv: Drivers) -> None:
        r = route[rows]
        ln = tables.lane_len_r[r]
        cum = np.zeros(r.shape)
        cum[:, 1:] = np.cumsum(ln[:, :-1], axis=1)
        self.cum[rows] = np.where(r >= 0, cum, np.inf)
        self.lim[rows] = np.minimum(
            drv.cyc_speed[rows, None], drv.vfac[rows, None] * tables.speed_limit[r]
        )
        self.stop[rows] = tables.stop_ctrl[r] & (self.kidx > 0)
        self.cw[rows] = (cum[:, :, None] + tables.conf_s[r]).reshape(rows.shape[0], -1)
        self.cw_row[rows] = tables.conf_row[r].reshape(rows.shape[0], -1)


@dataclass
class State:
    """The agents' state, ``[N]`` each: lane (the padding lane while inactive) and arc
    position ``s`` on it, the route ``[N, ROUTE]``, speed; arrivals (``spawn_*``,
    ``v_arrive``); lane-change manoeuvres (``lc_*``, the ``ghost_*`` left in the old lane);
    all-way stops (``stop_time`` when the agent stopped at the line, ``released`` the
    connector it may enter, -2 none)."""

    lane: I64
    s: F64
    route: I64
    v: F64
    active: B
    pending: B
    spawn_lane: I64
    spawn_time: F64
    v_arrive: F64
    lc_d0: F64  # lateral offset of the old lane centre (left positive)
    lc_left: F64  # seconds left in the manoeuvre
    lc_total: F64
    ghost_lane: I64
    ghost_off: F64
    stop_time: F64
    released: I64


def initial_state(
    pool: Pool, tables: Tables, routes: Routes, signals: SignalPlan, rng: np.random.Generator
) -> State:
    n0, n, pad = pool.n0, pool.n, tables.speed_limit.shape[0] - 1
    lane = np.full(n, pad, dtype=np.int64)
    lane[:n0] = pool.lane0
    spawn_lane = np.full(n, pad, dtype=np.int64)
    spawn_lane[n0:] = pool.arr_lane
    s = np.zeros(n)
    s[:n0] = pool.s_init
    route = np.full((n, ROUTE), -1, dtype=np.int64)
    route[:n0] = routes.walk(pool.lane0)
    drv = pool.drivers
    v = np.zeros(n)
    limit = tables.speed_limit[np.where(lane < pad, lane, spawn_lane)]
    lim_spawn = np.minimum(drv.cyc_speed, drv.vfac * limit)
    v[:n0] = lim_spawn[:n0] * rng.uniform(0.4, 1.0, n0)
    # agents that start in front of a stop line (stop sign or red light) start slower, as if
    # already braking for it: the speed scales with the distance to the line (full at 40 m)
    nx = route[:n0, 1]
    controlled = tables.stop_ctrl[nx] | signals.red[0][np.where(nx >= 0, nx, 0)] & (nx >= 0)
    to_line = tables.lane_len_r[pool.lane0] - pool.s_init
    v[:n0] = np.where(controlled, v[:n0] * np.clip(to_line / 40.0, 0.0, 1.0), v[:n0])
    v_arrive = lim_spawn * rng.uniform(0.7, 1.0, n)
    active = np.zeros(n, dtype=bool)
    active[:n0] = True
    spawn_time = np.full(n, np.inf)
    spawn_time[n0:] = pool.arr_time
    return State(
        lane=lane, s=s, route=route, v=v, active=active, pending=~active, spawn_lane=spawn_lane,
        spawn_time=spawn_time, v_arrive=v_arrive, lc_d0=np.zeros(n), lc_left=np.zeros(n),
        lc_total=np.ones(n), ghost_lane=np.full(n, -1, dtype=np.int64), ghost_off=np.zeros(n),
        stop_time=np.full(n, np.inf), released=np.full(n, -2, dtype=np.int64),
    )  # fmt: skip


@dataclass(frozen=True)
class Noise:
    """Random draws for the whole run, ``[U, N]`` (one row per simulation step):
    ``dip_fac`` multiplies the desired speed (random slow-downs: a dip starting at step u lasts
    its duration, a new one replaces it); ``lc_draw`` lane-change candidates (looked at once
    per ``LC_PERIOD`` steps)."""

    dip_fac: F64
    lc_draw: B


def draw_noise(rng: np.random.Generator, cfg: SynthConfig, n_sim: int, is_cyc: B) -> Noise:
    n = is_cyc.shape[0]
    dts = cfg.sim_substeps * cfg.dt
    starts = (rng.random((n_sim, n)) < cfg.speed_dip_rate * dts) & ~is_cyc[None, :]
    dur_steps = np.ceil(rng.uniform(*cfg.speed_dip_duration, (n_sim, n)) / dts)
    fac = rng.uniform(*cfg.speed_dip_factor, (n_sim, n))
    su = np.arange(n_sim)[:, None]
    last = np.maximum.accumulate(np.where(starts, su, -1), axis=0)
    lc_ = np.maximum(last, 0)
    col = np.arange(n)[None, :]
    in_dip = (last >= 0) & (su < last + dur_steps[lc_, col])
    dip_fac = np.where(in_dip, fac[lc_, col], 1.0)
    lc_draw = rng.random((n_sim, n)) < cfg.lane_change_rate * dts * LC_PERIOD
    return Noise(dip_fac, lc_draw)


@dataclass
class Record:
    """What each simulation step records, ``[U, N]`` each, and the lane changes made
    (agent, recorded step, duration, lateral offset ``d0``)."""

    lane: I64
    next_lane: I64
    s: F64
    v: F64
    accel: F64
    leader: I64
    gap: F64
    events: list[tuple[int, int, float, float]]
    lane_changes: int = 0

    @staticmethod
    def empty(n_sim: int, n: int, pad: int) -> Record:
        return Record(
            lane=np.full((n_sim, n), pad, dtype=np.int64),
            next_lane=np.full((n_sim, n), pad, dtype=np.int64),
            s=np.zeros((n_sim, n)),
            v=np.zeros((n_sim, n)),
            accel=np.zeros((n_sim, n)),
            leader=np.full((n_sim, n), -1, dtype=np.int64),
            gap=np.full((n_sim, n), np.inf),
            events=[],
        )


def connector_conflicts(net: RoadNetwork) -> B:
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
