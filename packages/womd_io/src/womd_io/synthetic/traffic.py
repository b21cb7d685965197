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
from .road_network import RoadNetwork, Turn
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


@dataclass(frozen=True)
class _Drivers:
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
class _Pool:
    """The agent pool: ``n0`` initial agents (``lane0``, ``s_init``), then scheduled arrivals
    at boundary lanes (``arr_lane``, ``arr_time`` in s)."""

    lane0: I64
    s_init: F64
    arr_lane: I64
    arr_time: F64
    drivers: _Drivers

    @property
    def n0(self) -> int:
        return int(self.lane0.shape[0])

    @property
    def n(self) -> int:
        return self.n0 + int(self.arr_lane.shape[0])


def _draw_pool(net: RoadNetwork, rng: np.random.Generator, cfg: SynthConfig) -> _Pool:
    """Initial agents, arrivals and every agent's parameters (the draws in a fixed order)."""
    tab = net.table
    lane0, s_init, right0 = _place_initial(net, rng, cfg)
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
    return _Pool(lane0, s_init, arr_lane, arr_time, _draw_drivers(is_cyc, rng, cfg))


def _uniform(rng: np.random.Generator, bounds: tuple[float, float], n: int) -> F64:
    return rng.uniform(bounds[0], bounds[1], n)


def _draw_drivers(is_cyc: B, rng: np.random.Generator, cfg: SynthConfig) -> _Drivers:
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
    return _Drivers(
        is_cyc=is_cyc, length=length, width=width, height=height, vfac=vfac, a_max=a_max,
        b_comf=b_comf, t_head=t_head, s0=s0, cyc_speed=cyc_speed,
        sqrt_ab2=2.0 * np.sqrt(a_max * b_comf), half_len=0.5 * length,
        bias=np.where(is_cyc, -1.0, 0.0),
    )  # fmt: skip


@dataclass(frozen=True)
class _Tables:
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


def _lane_tables(net: RoadNetwork, signals: SignalPlan, steps: int) -> _Tables:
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
    return _Tables(
        speed_limit=np.concatenate([tab.speed_limit, [30.0]]),
        lane_len=np.concatenate([tab.length, [np.inf]]),
        lane_len_r=np.concatenate([tab.length, [0.0]]),
        stop_ctrl=stop_ctrl,
        conf_s=conf_s,
        conf_row=np.where(np.isfinite(conf_s), conf_row, net.conflict_lane.shape[0]),
        conflict_cw=np.concatenate([net.conflict_crosswalk, [len(net.crosswalks)]]),
        red=np.concatenate([signals.red, np.zeros((steps, 1), bool)], axis=1),
        yellow=np.concatenate([signals.yellow, np.zeros((steps, 1), bool)], axis=1),
        conflict=_connector_conflicts(net),
        piece_key=piece_key[piece_order],
        road_piece=road_piece[piece_order],
        width_pad=width_pad,
        has_nb=np.concatenate([(tab.left_line >= 0) | (tab.right_line >= 0), [False]]),
        cyc_off=np.maximum(0.5 * width_pad - 0.9, 0.0),
    )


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
        self.kidx = np.arange(k)

    def refresh(self, rows: I64, route: I64, tables: _Tables, drv: _Drivers) -> None:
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
class _State:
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


def _initial_state(
    pool: _Pool, tables: _Tables, routes: _Routes, signals: SignalPlan, rng: np.random.Generator
) -> _State:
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
    return _State(
        lane=lane, s=s, route=route, v=v, active=active, pending=~active, spawn_lane=spawn_lane,
        spawn_time=spawn_time, v_arrive=v_arrive, lc_d0=np.zeros(n), lc_left=np.zeros(n),
        lc_total=np.ones(n), ghost_lane=np.full(n, -1, dtype=np.int64), ghost_off=np.zeros(n),
        stop_time=np.full(n, np.inf), released=np.full(n, -2, dtype=np.int64),
    )  # fmt: skip


@dataclass(frozen=True)
class _Noise:
    """Random draws for the whole run, ``[U, N]`` (one row per simulation step):
    ``dip_fac`` multiplies the desired speed (random slow-downs: a dip starting at step u lasts
    its duration, a new one replaces it); ``lc_draw`` lane-change candidates (looked at once
    per ``LC_PERIOD`` steps)."""

    dip_fac: F64
    lc_draw: B


def _draw_noise(rng: np.random.Generator, cfg: SynthConfig, n_sim: int, is_cyc: B) -> _Noise:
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
    return _Noise(dip_fac, lc_draw)


@dataclass
class _Record:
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
    def empty(n_sim: int, n: int, pad: int) -> _Record:
        return _Record(
            lane=np.full((n_sim, n), pad, dtype=np.int64),
            next_lane=np.full((n_sim, n), pad, dtype=np.int64),
            s=np.zeros((n_sim, n)),
            v=np.zeros((n_sim, n)),
            accel=np.zeros((n_sim, n)),
            leader=np.full((n_sim, n), -1, dtype=np.int64),
            gap=np.full((n_sim, n), np.inf),
            events=[],
        )


@dataclass(frozen=True)
class _Sim:
    """What stays fixed during a run."""

    net: RoadNetwork
    cfg: SynthConfig
    tables: _Tables
    drivers: _Drivers
    routes: _Routes
    walkers: PedestrianStepper
    cache: _RouteCache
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
    routes = _Routes(net, rng)
    pool = _draw_pool(net, rng, cfg)
    tables = _lane_tables(net, signals, steps)
    walkers = PedestrianStepper(peds, net, signals)
    st = _initial_state(pool, tables, routes, signals, rng)
    cache = _RouteCache(pool.n, ROUTE)
    cache.refresh(np.arange(pool.n0), st.route, tables, pool.drivers)
    n_sim = -(-steps // cfg.sim_substeps)
    noise = _draw_noise(rng, cfg, n_sim, pool.drivers.is_cyc)
    sim = _Sim(net, cfg, tables, pool.drivers, routes, walkers, cache, rng)
    rec = _Record.empty(n_sim, pool.n, sim.pad)
    ped_prog = np.zeros((steps, peds.num))
    for u in range(n_sim):
        _simulation_step(sim, st, rec, noise, ped_prog, u)
    return _recorded_states(sim, rec), ped_prog


def _simulation_step(
    sim: _Sim, st: _State, rec: _Record, noise: _Noise, ped_prog: F64, u: int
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


def _arrivals(sim: _Sim, st: _State, now: float) -> None:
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


def _leaders(sim: _Sim, st: _State) -> _Leaders:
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


def _desired_speed(sim: _Sim, st: _State, dip_fac: F64) -> tuple[F64, F64]:
    """(``[N, K-1]`` distance to the start of each next route lane, ``[N]`` desired speed):
    the lane's, lowered ahead of slower lanes so that the agent can brake to them at ``b``."""
    cache, b_comf = sim.cache, sim.drivers.b_comf
    d_line = cache.cum[:, 1:] - st.s[:, None]
    v_allow = np.sqrt(cache.lim[:, 1:] ** 2 + 2.0 * b_comf[:, None] * np.maximum(d_line, 0.0))
    v0 = np.minimum(cache.lim[:, 0], v_allow.min(axis=1))
    return d_line, np.maximum(v0 * dip_fac, 0.1)


def _obstacles(sim: _Sim, st: _State, t: int, d_line: F64) -> tuple[F64, F64, F64, F64]:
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


def _acceleration(drv: _Drivers, v: F64, ld: _Leaders, v0: F64, gap_obs: F64) -> F64:
    """IDM with the stronger of the leader and obstacle interaction terms (an infinite gap
    gives a zero term); the free-road term is bounded below by ``-b``."""
    s_l = drv.s0 + np.maximum(0.0, v * (drv.t_head + ld.dv / drv.sqrt_ab2))
    s_o = drv.s0 + v * (drv.t_head + v / drv.sqrt_ab2)
    inter = np.maximum(s_l / np.maximum(ld.gap, 0.1), s_o / np.maximum(gap_obs, 0.1)) ** 2
    r = (v / v0) ** 2
    free = np.maximum(drv.a_max * (1.0 - r * r), -drv.b_comf)
    return np.clip(free - drv.a_max * inter, -MAX_DECEL, drv.a_max)


def _all_way_stops(sim: _Sim, st: _State, d_line: F64, now: float) -> None:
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
    sim: _Sim, st: _State, d_front: F64, ped_pos: F64, ped_hdg: F64, t: int, ped_prog: F64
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
    sim: _Sim, st: _State, rec: _Record, ld: _Leaders, acc: F64, draw: B, t: int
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


def _advance(sim: _Sim, st: _State, acc: F64) -> None:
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


def _recorded_states(sim: _Sim, rec: _Record) -> TrafficSim:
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
    sim: _Sim, rec: _Record, out_lane: I64, out_s: F64, out_v: F64, valid: B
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


def _lane_changes(cand: I64, acc: F64, sim: _Sim, st: _State, ld: _Leaders) -> I64:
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


def _target_positions(sim: _Sim, st: _State, cand: I64, go_left: B) -> tuple[B, I64, F64, B]:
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
    sim: _Sim, st: _State, ld: _Leaders, cand: I64, tl: I64, ts: F64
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
