"""Traffic-signal phase plans and per-step lane states.

Each signalised intersection runs a fixed-time plan of up to four protected phases, in order:
north-south through and right, north-south left arrow, east-west through and right, east-west
left arrow; each phase is green for its sampled time, then yellow (``yellow_time``), then all
red (``all_red_time``). Phases without lanes (a missing leg) are skipped. A random offset into
the cycle makes phases change at random times within the 9 s scene. Connector lanes of a phase
show ``GO`` / ``CAUTION`` / ``STOP`` (left turns: the ``ARROW_*`` codes), the WOMD
``TrafficSignalLaneState`` codes; the stop point is the connector's first point (the stop line),
as in WOMD, where the controlled lanes are the lanes that start at the stop line.

Pedestrians may start crossing a crosswalk while the through phase parallel to it is green
with at least 4 s left (legs N/S are walked during the east-west phase and vice versa). At
all-way stops pedestrians may always cross.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from ..scenario import SignalState
from .config import SynthConfig
from .road_network import Control, RoadNetwork, Turn

I64 = npt.NDArray[np.int64]
I8 = npt.NDArray[np.int8]
B = npt.NDArray[np.bool_]

# phase index of a connector: (approach on the N-S road?, left turn?)
_PHASES = 4  # 0 NS through, 1 NS left, 2 EW through, 3 EW left


@dataclass(frozen=True)
class SignalPlan:
    """Signal states over all simulated steps (burn-in included).

    ``lanes`` ``[C]`` are the signal-controlled connector lanes, ``state`` ``[T, C]`` their
    WOMD codes per step; ``red`` / ``yellow`` ``[T, L]`` flag every lane that vehicles must not
    enter (STOP or ARROW_STOP) or should not enter if they can still stop (CAUTION codes);
    ``walk`` ``[T, W]`` says whether pedestrians may start crossing crosswalk ``w``.
    """

    lanes: I64
    state: I8
    red: B
    yellow: B
    walk: B


def build_signal_plan(net: RoadNetwork, rng: np.random.Generator, cfg: SynthConfig) -> SignalPlan:
    steps = cfg.total_steps
    t = np.arange(steps) * cfg.dt
    tab = net.table
    nl = tab.num_lanes
    red = np.zeros((steps, nl), dtype=bool)
    yellow = np.zeros((steps, nl), dtype=bool)
    walk = np.ones((steps, len(net.crosswalks)), dtype=bool)
    lanes_all: list[int] = []
    states_all: list[I8] = []
    cw_of_inter: dict[int, list[int]] = {}
    for ci, cw in enumerate(net.crosswalks):
        cw_of_inter.setdefault(cw.intersection, []).append(ci)
    for idx, it in enumerate(net.intersections):
        if it.control != Control.SIGNAL or not it.connectors:
            continue
        conn = np.array(it.connectors, dtype=np.int64)
        legs = np.array([net.lanes[c].approach_leg for c in conn])
        left = np.array([net.lanes[c].turn == Turn.LEFT for c in conn])
        phase = np.where(legs % 2 == 0, 0, 2) + left.astype(np.int64)
        green = np.array(
            [rng.uniform(*(cfg.left_arrow_time if p % 2 else cfg.green_time)) for p in range(4)]
        )
        present = np.array([np.any(phase == p) for p in range(_PHASES)])
        dur = np.where(present, green + cfg.yellow_time + cfg.all_red_time, 0.0)
        start = np.concatenate([[0.0], np.cumsum(dur)[:-1]])
        cycle = float(dur.sum())
        tau = (t + rng.uniform(0.0, cycle)) % cycle  # [T]
        rel = tau[:, None] - start[None, :]  # [T, 4] time into each phase
        is_green = (rel >= 0) & (rel < green[None, :]) & present[None, :]
        is_yellow = (rel >= green[None, :]) & (rel < green[None, :] + cfg.yellow_time) & present
        g = is_green[:, phase]  # [T, C]
        y = is_yellow[:, phase]
        go = np.where(left, SignalState.ARROW_GO, SignalState.GO)
        caution = np.where(left, SignalState.ARROW_CAUTION, SignalState.CAUTION)
        stop = np.where(left, SignalState.ARROW_STOP, SignalState.STOP)
        st = np.where(g, go[None, :], np.where(y, caution[None, :], stop[None, :]))
        red[:, conn] = ~g & ~y
        yellow[:, conn] = y
        lanes_all.extend(conn.tolist())
        states_all.append(st.astype(np.int8))
        # pedestrians: legs N/S (0, 2) walk with the EW through phase (2), legs E/W with NS (0)
        remaining = green[None, :] - rel
        for ci in cw_of_inter.get(idx, []):
            p = 2 if net.crosswalks[ci].leg % 2 == 0 else 0
            walk[:, ci] = is_green[:, p] & (remaining[:, p] >= 4.0)
    state = np.concatenate(states_all, axis=1) if states_all else np.zeros((steps, 0), np.int8)
    return SignalPlan(
        lanes=np.array(lanes_all, dtype=np.int64), state=state, red=red, yellow=yellow, walk=walk
    )
