"""Interaction Prediction: joint futures of the two interacting agents of a scenario.

The WOMD interactive splits (``validation_interactive``, ``testing_interactive``) list the two
interacting agents in ``tracks_to_predict`` (and ``objects_of_interest``); a prediction is a set
of up to 6 *joint* modes, each a trajectory for both agents with one confidence, and a mode
matches only when both agents are within their miss thresholds (``IsMatch`` in
``motion_metrics.cc``).

Our model predicts marginal modes per agent. :func:`joint_from_marginal` turns them into joint
modes without retraining: of the ``M x M`` pairs of the two agents' modes, the ``k`` with the
highest product of the mode probabilities, in descending order (ties in ``(i, j)`` order), each
scored by that product (the probability of the pair if the agents' modes were independent;
comparable across scenes, which mAP needs). See ``docs/metrics.md`` for why not a joint head.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import TYPE_CHECKING, ClassVar

import numpy as np
import numpy.typing as npt

from sparmodel.predictions import STEPS_2HZ, PredictionArrays, Predictions

if TYPE_CHECKING:
    from womd_io.scenario import Scenario

F64 = npt.NDArray[np.float64]
NUM_AGENTS = 2
MAX_JOINT_MODES = 6


class InteractionError(ValueError):
    """Input that Interaction Prediction cannot use; the message is one line naming it."""


@dataclass(frozen=True)
class JointPredictions(PredictionArrays):
    """Joint predictions of ``G`` agent pairs.

    ``scenario_id`` ``[G]``, ``object_id`` ``[G, 2]`` int64, ``trajectories`` ``[G, M, 2, T, 2]``
    float64 global (mode, agent, step, xy), ``scores`` ``[G, M]`` float32, ``steps`` ``[T]``.
    """

    AGENTS: ClassVar[int | None] = NUM_AGENTS

    @property
    def num_groups(self) -> int:
        return int(self.trajectories.shape[0])

    def to_2hz(self) -> JointPredictions:
        """The 16 challenge steps (15, 20, ..., 90)."""
        if np.array_equal(self.steps, STEPS_2HZ):
            return self
        pos = np.searchsorted(self.steps, STEPS_2HZ).clip(0, len(self.steps) - 1)
        if not np.array_equal(self.steps[pos], STEPS_2HZ):
            raise ValueError("joint predictions lack the 2 Hz steps 15, 20, ..., 90")
        return JointPredictions(
            self.scenario_id, self.object_id, self.trajectories[:, :, :, pos], self.scores,
            STEPS_2HZ,
        )  # fmt: skip


def joint_from_marginal(
    trajectories: npt.ArrayLike, scores: npt.ArrayLike, k: int = MAX_JOINT_MODES
) -> tuple[F64, npt.NDArray[np.float32]]:
    """Best ``k`` of the ``M x M`` products of two agents' marginal modes.

    ``trajectories`` ``[G, 2, M, T, 2]``, ``scores`` ``[G, 2, M]`` non-negative mode
    probabilities. Returns ``[G, k', 2, T, 2]`` and ``[G, k']`` (``k' = min(k, M * M)``), modes
    in descending product score; ties keep ``(i, j)`` order.
    """
    traj = np.asarray(trajectories, dtype=np.float64)
    sc = np.asarray(scores, dtype=np.float64)
    if traj.ndim != 5 or traj.shape[1] != NUM_AGENTS:
        raise ValueError(f"trajectories must be [G, 2, M, T, 2], got {traj.shape}")
    g, _, m = traj.shape[:3]
    if sc.shape != (g, NUM_AGENTS, m):
        raise ValueError(f"scores must be [{g}, 2, {m}], got {sc.shape}")
    if not np.all(np.isfinite(sc)) or np.any(sc < 0):
        raise ValueError("marginal scores must be finite and non-negative")
    prod = (sc[:, 0, :, None] * sc[:, 1, None, :]).reshape(g, m * m)  # pair (i, j) at i * m + j
    kk = min(k, m * m)
    order = np.argsort(-prod, axis=1, kind="stable")[:, :kk]  # [G, k']
    i, j = order // m, order % m
    rows = np.arange(g)[:, None]
    joint = np.stack([traj[rows, 0, i], traj[rows, 1, j]], axis=2)  # [G, k', 2, T, 2]
    return joint, np.take_along_axis(prod, order, 1).astype(np.float32)


def interacting_pair(scn: Scenario) -> tuple[int, int]:
    """Track indices of the two agents to predict jointly: ``tracks_to_predict``, which the
    official metrics score (``ValidateRequiredIds``) and which the interactive splits fill with
    the two ``objects_of_interest``. Raises :class:`InteractionError` otherwise."""
    ttp = [int(i) for i in np.asarray(scn.tracks_to_predict)]
    if len(ttp) != NUM_AGENTS:
        ooi = len(scn.objects_of_interest)
        raise InteractionError(
            f"scenario {scn.scenario_id}: {len(ttp)} tracks_to_predict and {ooi} "
            "objects_of_interest; Interaction Prediction needs exactly 2 (use the interactive "
            "validation/test split)"
        )
    return ttp[0], ttp[1]


def required_pairs(scenarios: Iterable[Scenario]) -> dict[str, tuple[int, int]]:
    """scenario id -> the object ids of its interacting pair (see :func:`interacting_pair`)."""
    out: dict[str, tuple[int, int]] = {}
    for s in scenarios:
        a, b = interacting_pair(s)
        oid = s.tracks.object_id
        out[s.scenario_id] = (int(oid[a]), int(oid[b]))
    return out


def joint_from_predictions(
    preds: Predictions, pairs: dict[str, tuple[int, int]], k: int = MAX_JOINT_MODES
) -> JointPredictions:
    """Marginal :class:`Predictions` -> :class:`JointPredictions` of every pair in ``pairs``
    (both agents must be predicted; extra objects are ignored)."""
    index = {key: i for i, key in enumerate(preds.keys())}
    rows: list[tuple[int, int]] = []
    missing: list[str] = []
    sids: list[str] = []
    for sid, (a, b) in pairs.items():
        if (sid, a) in index and (sid, b) in index:
            rows.append((index[(sid, a)], index[(sid, b)]))
            sids.append(sid)
        else:
            missing.append(f"{sid} objects {[o for o in (a, b) if (sid, o) not in index]}")
    if missing:
        raise InteractionError(
            f"no marginal prediction for {len(missing)} interacting agents: "
            + "; ".join(missing[:10])
            + (" ..." if len(missing) > 10 else "")
        )
    r = np.asarray(rows, dtype=np.int64).reshape(-1, NUM_AGENTS)
    traj, score = joint_from_marginal(preds.trajectories[r], preds.scores[r], k)
    return JointPredictions(
        scenario_id=tuple(sids),
        object_id=preds.object_id[r],
        trajectories=traj,
        scores=score,
        steps=preds.steps,
    )


def joint_from_scenario_groups(preds: Predictions, k: int = MAX_JOINT_MODES) -> JointPredictions:
    """Joint modes for every scenario of marginal ``preds``, which must predict exactly the two
    interacting agents of each scenario (in stored order)."""
    groups = preds.by_scenario()
    bad = [(s, len(r)) for s, r in groups.items() if len(r) != NUM_AGENTS]
    if bad:
        s, n = bad[0]
        raise InteractionError(
            f"scenario {s}: {n} predicted objects; joint scoring needs the 2 interacting agents "
            f"({len(bad)} such scenarios)"
        )
    pairs = {s: (int(preds.object_id[r[0]]), int(preds.object_id[r[1]])) for s, r in groups.items()}
    return joint_from_predictions(preds, pairs, k)
