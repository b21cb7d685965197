"""Constant-velocity predictor: the reference every learned model must beat.

The object keeps the velocity of its last valid history state: position at future step ``t``
(0-based, track step ``current + 1 + t``) is ``p_s + v_s * (current + 1 + t - s) * dt`` where ``s``
is the last valid history step. One mode (``M = 1``) with confidence 1.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

if TYPE_CHECKING:
    from collections.abc import Sequence

    from scenegraph.graph import SceneGraph
    from womd_io.scenario import Scenario

    from sparmodel.predictions import Predictions

F64 = npt.NDArray[np.float64]

DT = 0.1
FUTURE_STEPS = 80
CURRENT_INDEX = 10


def constant_velocity(
    position: npt.ArrayLike,
    velocity: npt.ArrayLike,
    steps_since_last: npt.ArrayLike | None = None,
    num_steps: int = FUTURE_STEPS,
    dt: float = DT,
) -> F64:
    """``[K, 2]`` positions and ``[K, 2]`` velocities (m/s) -> ``[K, 1, num_steps, 2]``.

    ``steps_since_last`` ``[K]``: how many steps before the current step the state was taken
    (0 when it is the current state).
    """
    p = np.asarray(position, dtype=np.float64)
    v = np.asarray(velocity, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2 or v.shape != p.shape:
        raise ValueError(f"position and velocity must both be [K, 2], got {p.shape}, {v.shape}")
    lag = np.zeros(p.shape[0]) if steps_since_last is None else np.asarray(steps_since_last, float)
    t = (np.arange(1, num_steps + 1, dtype=np.float64)[None, :] + lag[:, None]) * dt  # [K, T]
    return (p[:, None, :] + v[:, None, :] * t[..., None])[:, None]


def constant_velocity_scenario(
    scenario: Scenario, track_indices: npt.ArrayLike | None = None
) -> F64:
    """Global ``[K, 1, 80, 2]`` for ``track_indices`` (default: ``tracks_to_predict``) from the
    last valid state at or before the current step (WOMD velocities)."""
    tr = scenario.tracks
    idx = np.asarray(
        scenario.tracks_to_predict if track_indices is None else track_indices, dtype=np.int64
    )
    cur = scenario.current_time_index
    hist = tr.valid[idx, : cur + 1]
    if idx.size and not hist.any(axis=1).all():
        bad = idx[~hist.any(axis=1)]
        raise ValueError(
            f"scenario {scenario.scenario_id}: tracks {bad.tolist()} have no valid history state"
        )
    last = cur - np.argmax(hist[:, ::-1], axis=1)
    p = tr.xy()[idx, last]
    v = np.stack([tr.velocity_x[idx, last], tr.velocity_y[idx, last]], -1).astype(np.float64)
    return constant_velocity(p, v, cur - last)


def constant_velocity_graph(graph: SceneGraph) -> F64:
    """Agent-frame ``[Na, 1, 80, 2]`` for every agent of a (collated) graph, the same layout as
    the model's output: the history's velocity channels (``vx``, ``vy``, agent frame, m/s) at the
    last valid history step, whose position is the frame origin."""
    hist = graph.agents.history  # [Na, 11, 7]
    valid = hist[:, :, 6] > 0.5
    h = hist.shape[1]
    if hist.shape[0] and not valid.any(axis=1).all():
        raise ValueError("an agent has no valid history step")
    last = (h - 1) - np.argmax(valid[:, ::-1], axis=1)
    v = hist[np.arange(hist.shape[0]), last, 2:4].astype(np.float64)
    return constant_velocity(np.zeros_like(v), v, (h - 1) - last)


def constant_velocity_predictions(scenarios: Sequence[Scenario]) -> Predictions:
    """Constant velocity for every ``tracks_to_predict`` object of ``scenarios`` as global
    :class:`sparmodel.predictions.Predictions` (one mode, score 1): what the pictures and the
    studies draw and score beside the model."""
    from sparmodel.predictions import STEPS_10HZ, Predictions

    parts = []
    for s in scenarios:
        ttp = np.asarray(s.tracks_to_predict, dtype=np.int64)
        if ttp.size == 0:
            continue
        parts.append(
            Predictions(
                scenario_id=(s.scenario_id,) * len(ttp),
                object_id=s.tracks.object_id[ttp],
                trajectories=constant_velocity_scenario(s),
                scores=np.ones((len(ttp), 1), np.float32),
                steps=STEPS_10HZ,
            )
        )
    if not parts:
        raise ValueError("no tracks_to_predict objects to predict")
    return Predictions.concat(parts)
