"""Which tracks a scenario asks to predict, as WOMD chooses them.

WOMD lists up to 8 ``tracks_to_predict`` per scenario, chosen among agents with a valid
current state and future, with a bias towards agents that move and behave non-trivially and
towards pedestrians and cyclists (Ettinger et al., "Large Scale Interactive Motion
Forecasting for Autonomous Driving: The Waymo Open Motion Dataset", ICCV 2021, Sec. 3.2).
Our rule: candidates are valid at the current step and at the last step, have at least 6 of
the 11 history steps and half of the future steps valid, are not the SDC, and move (at least
2 m between the current and the last step, 1 m for pedestrians). Up to ``max_k`` are drawn
without replacement with weights ``1 + min(e, 30) / 5`` (``e`` the distance at the last step
from the constant-velocity extrapolation of the current state), doubled for pedestrians and
cyclists. Difficulty: ``LEVEL_2`` when ``e`` exceeds 10 m (3 m for pedestrians and
cyclists), else ``LEVEL_1`` (WOMD does not publish its own rule; ours follows its intent,
"harder to predict").
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from ..scenario import Difficulty, ObjectType

F64 = npt.NDArray[np.float64]
I32 = npt.NDArray[np.int32]
I8 = npt.NDArray[np.int8]
B = npt.NDArray[np.bool_]


def constant_velocity_error(xy: F64, vel: F64, valid: B, current: int, dt: float) -> F64:
    """``[N]`` distance at the last step between each track and its constant-velocity
    extrapolation from the current step (NaN where either state is invalid).

    ``xy``/``vel`` ``[N, T, 2]``, ``valid`` ``[N, T]``.
    """
    last = xy.shape[1] - 1
    pred = xy[:, current] + vel[:, current] * (last - current) * dt
    err = np.hypot(*(xy[:, last] - pred).T)
    return np.where(valid[:, current] & valid[:, last], err, np.nan)


def select_tracks_to_predict(
    xy: F64,
    vel: F64,
    valid: B,
    object_type: npt.NDArray[np.int8],
    sdc: int,
    current: int,
    dt: float,
    rng: np.random.Generator,
    max_k: int = 8,
) -> tuple[I32, I8]:
    """Track indices ``[K]`` (``K <= max_k``) and their difficulty codes ``[K]``."""
    n, steps = valid.shape
    if n == 0 or max_k == 0 or current >= steps - 1:
        return np.zeros(0, np.int32), np.zeros(0, np.int8)
    last = steps - 1
    vru = (object_type == ObjectType.PEDESTRIAN) | (object_type == ObjectType.CYCLIST)
    err = constant_velocity_error(xy, vel, valid, current, dt)
    moved = np.hypot(*(xy[:, last] - xy[:, current]).T)
    need = np.where(object_type == ObjectType.PEDESTRIAN, 1.0, 2.0)
    cand = (
        valid[:, current]
        & valid[:, last]
        & (valid[:, : current + 1].sum(axis=1) >= min(6, current + 1))
        & (valid[:, current + 1 :].mean(axis=1) >= 0.5)
        & (moved >= need)
    )
    cand[sdc] = False
    if not cand.any():
        # WOMD always asks for at least one track: fall back to agents valid now and at the end
        cand = valid[:, current] & valid[:, last]
        cand[sdc] = False
    if not cand.any():
        cand = valid[:, current] & valid[:, current + 1 :].any(axis=1)
        cand[sdc] = False
    idx = np.flatnonzero(cand)
    if idx.size == 0:
        return np.zeros(0, np.int32), np.zeros(0, np.int8)
    e = np.nan_to_num(err[idx], nan=0.0)
    w = (1.0 + np.minimum(e, 30.0) / 5.0) * np.where(vru[idx], 2.0, 1.0)
    k = min(max_k, idx.size)
    pick = np.sort(rng.choice(idx, size=k, replace=False, p=w / w.sum()))
    hard = err[pick] > np.where(vru[pick], 3.0, 10.0)
    diff = np.where(hard, Difficulty.LEVEL_2, Difficulty.LEVEL_1).astype(np.int8)
    return pick.astype(np.int32), diff
