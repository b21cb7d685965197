"""Predictions in global coordinates: the in-memory :class:`Predictions` and its Parquet file.

Parquet schema (one row per scenario, object, mode and step; see ``docs/formats.md``):

============= ======= ===========================================================
column        type    meaning
============= ======= ===========================================================
scenario_id   string  WOMD scenario id
object_id     int64   WOMD track id (``Track.id``), not the track index
mode          int8    0..M-1, in the model's order
step          int16   scenario time step (11..90 at 10 Hz, or 15, 20, ..., 90 at 2 Hz)
x, y          float64 global position, metres
score         float32 mode confidence (same on every step of a mode; probabilities)
============= ======= ===========================================================
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, ClassVar, Self

import numpy as np
import numpy.typing as npt
import pyarrow as pa
import pyarrow.parquet as pq
from womd_io.atomic import atomic_path

if TYPE_CHECKING:
    from scenegraph.graph import SceneGraph

F64 = npt.NDArray[np.float64]

CURRENT_INDEX = 10
#: track steps of an 80-step (10 Hz) future
STEPS_10HZ = np.arange(CURRENT_INDEX + 1, CURRENT_INDEX + 81, dtype=np.int16)
#: track steps of the 16-step (2 Hz) challenge prediction
STEPS_2HZ = np.arange(CURRENT_INDEX + 5, CURRENT_INDEX + 81, 5, dtype=np.int16)

PREDICTION_SCHEMA = pa.schema(
    [
        pa.field("scenario_id", pa.string(), nullable=False),
        pa.field("object_id", pa.int64(), nullable=False),
        pa.field("mode", pa.int8(), nullable=False),
        pa.field("step", pa.int16(), nullable=False),
        pa.field("x", pa.float64(), nullable=False),
        pa.field("y", pa.float64(), nullable=False),
        pa.field("score", pa.float32(), nullable=False),
    ]
)


@dataclass(frozen=True)
class PredictionArrays:
    """The arrays of marginal (:class:`Predictions`) and joint
    (:class:`~sparmodel.interactive.JointPredictions`) predictions, checked and stored with
    their dtypes by :func:`set_checked_fields`; ``AGENTS`` agents per row (None: one object)."""

    scenario_id: tuple[str, ...]
    object_id: npt.NDArray[np.int64]
    trajectories: F64
    scores: npt.NDArray[np.float32]
    steps: npt.NDArray[np.int16]

    AGENTS: ClassVar[int | None] = None

    def __post_init__(self) -> None:
        set_checked_fields(self, agents=self.AGENTS)

    @property
    def num_modes(self) -> int:
        return int(self.trajectories.shape[1])

    @classmethod
    def concat(cls, parts: Sequence[Self]) -> Self:
        """The rows of ``parts`` in order; they must share steps and the number of modes."""
        if not parts:
            raise ValueError("nothing to concatenate")
        steps, modes = parts[0].steps, parts[0].num_modes
        if any(not np.array_equal(p.steps, steps) or p.num_modes != modes for p in parts):
            raise ValueError("predictions to concatenate differ in steps or number of modes")
        return cls(
            scenario_id=tuple(s for p in parts for s in p.scenario_id),
            object_id=np.concatenate([p.object_id for p in parts]),
            trajectories=np.concatenate([p.trajectories for p in parts]),
            scores=np.concatenate([p.scores for p in parts]),
            steps=steps,
        )


@dataclass(frozen=True)
class Predictions(PredictionArrays):
    """Multi-modal predictions of ``K`` objects.

    ``scenario_id`` ``[K]`` (tuple of str), ``object_id`` ``[K]`` int64, ``trajectories``
    ``[K, M, T, 2]`` float64 global, ``scores`` ``[K, M]`` float32, ``steps`` ``[T]`` int16 scenario
    time steps of the trajectory points (``STEPS_10HZ`` or ``STEPS_2HZ``).
    """

    @property
    def num_objects(self) -> int:
        return int(self.trajectories.shape[0])

    def keys(self) -> list[tuple[str, int]]:
        """``(scenario_id, object_id)`` of every object."""
        return list(zip(self.scenario_id, self.object_id.tolist(), strict=True))

    def by_scenario(self) -> dict[str, npt.NDArray[np.int64]]:
        """scenario id -> ``[k]`` object indices (in the stored order)."""
        out: dict[str, list[int]] = {}
        for i, s in enumerate(self.scenario_id):
            out.setdefault(s, []).append(i)
        return {s: np.asarray(v, dtype=np.int64) for s, v in out.items()}

    def select(self, index: npt.ArrayLike) -> Predictions:
        idx = np.asarray(index, dtype=np.int64)
        return Predictions(
            scenario_id=tuple(self.scenario_id[i] for i in idx.tolist()),
            object_id=self.object_id[idx],
            trajectories=self.trajectories[idx],
            scores=self.scores[idx],
            steps=self.steps,
        )

    def to_2hz(self) -> Predictions:
        """The 16 challenge steps (15, 20, ..., 90); requires them to be present."""
        if np.array_equal(self.steps, STEPS_2HZ):
            return self
        pos = np.searchsorted(self.steps, STEPS_2HZ)
        pos = np.clip(pos, 0, len(self.steps) - 1)
        if not np.array_equal(self.steps[pos], STEPS_2HZ):
            raise ValueError(
                f"predictions lack the 2 Hz steps 15, 20, ..., 90 (have {self.steps.tolist()})"
            )
        return Predictions(
            self.scenario_id, self.object_id, self.trajectories[:, :, pos], self.scores, STEPS_2HZ
        )


def set_checked_fields(pred: PredictionArrays, agents: int | None) -> None:
    """Check the fields of a (frozen) :class:`Predictions` (``agents=None``) or
    :class:`~sparmodel.interactive.JointPredictions` (``agents`` per group) and store them with
    their dtypes; ValueError naming the first bad field, or the first object with a non-finite
    trajectory value.

    Layouts: ``trajectories`` ``[K, M, T, 2]`` or ``[G, M, A, T, 2]``, ``object_id`` ``[K]`` or
    ``[G, A]``, ``scenario_id`` ``[K | G]``, ``scores`` ``[K | G, M]``, ``steps`` ``[T]``
    strictly increasing.
    """
    per_object = () if agents is None else (agents,)
    traj = np.asarray(pred.trajectories, dtype=np.float64)
    if traj.ndim != 4 + len(per_object) or traj.shape[2:-2] != per_object or traj.shape[-1] != 2:
        layout = "K, M, T, 2" if agents is None else f"G, M, {agents}, T, 2"
        raise ValueError(f"trajectories must be [{layout}], got {traj.shape}")
    k, m, t = traj.shape[0], traj.shape[1], traj.shape[-2]
    sid = tuple(str(s) for s in pred.scenario_id)
    oid = np.asarray(pred.object_id, dtype=np.int64)
    scores = np.asarray(pred.scores, dtype=np.float32)
    steps = np.asarray(pred.steps, dtype=np.int16)
    if len(sid) != k or oid.shape != (k, *per_object):
        raise ValueError(
            f"scenario_id must have {k} entries and object_id shape {[k, *per_object]}"
        )
    if scores.shape != (k, m):
        raise ValueError(f"scores must have shape [{k}, {m}], got {scores.shape}")
    if steps.shape != (t,) or (t > 1 and np.any(np.diff(steps) <= 0)):
        raise ValueError(f"steps must be [{t}] strictly increasing, got {steps.tolist()}")
    bad = np.nonzero(~np.isfinite(traj).reshape(k, -1).all(axis=1))[0]
    if bad.size:
        i = int(bad[0])
        who = f"object {int(oid[i])}" if agents is None else f"objects {oid[i].tolist()}"
        raise ValueError(
            f"scenario {sid[i]} {who}: non-finite trajectory values ({bad.size} "
            f"{'objects' if agents is None else 'groups'} in all)"
        )
    fields = {"scenario_id": sid, "object_id": oid, "trajectories": traj, "scores": scores}
    for name, value in (fields | {"steps": steps}).items():
        object.__setattr__(pred, name, value)


def agent_to_global(trajectories: npt.ArrayLike, pose: npt.ArrayLike) -> F64:
    """Agent-frame ``[N, M, T, 2]`` -> global: rotate by each agent's heading, then translate.

    ``pose`` ``[N, 3]`` = (x, y, heading) of each agent frame, float64.
    """
    t = np.asarray(trajectories, dtype=np.float64)
    p = np.asarray(pose, dtype=np.float64)
    if t.ndim != 4 or t.shape[-1] != 2 or p.shape != (t.shape[0], 3):
        raise ValueError(
            f"trajectories must be [N, M, T, 2] and pose [N, 3], got {t.shape} and {p.shape}"
        )
    c = np.cos(p[:, 2])[:, None, None]
    s = np.sin(p[:, 2])[:, None, None]
    x = c * t[..., 0] - s * t[..., 1] + p[:, 0, None, None]
    y = s * t[..., 0] + c * t[..., 1] + p[:, 1, None, None]
    return np.stack([x, y], axis=-1)


def softmax(logits: npt.ArrayLike, axis: int = -1) -> npt.NDArray[np.float32]:
    z = np.asarray(logits, dtype=np.float64)
    z = z - z.max(axis=axis, keepdims=True)
    e = np.exp(z)
    return (e / e.sum(axis=axis, keepdims=True)).astype(np.float32)


def predictions_from_graph(
    graph: SceneGraph,
    trajectories: npt.ArrayLike,
    scores: npt.ArrayLike | None = None,
    only_to_predict: bool = True,
) -> Predictions:
    """Model output for a (collated) graph -> global :class:`Predictions`.

    ``trajectories`` ``[Na, M, 80, 2]`` in each agent's frame (``graph.agents.pose``);
    ``scores`` ``[Na, M]`` probabilities (softmax the model's logits first) or None (uniform
    ``1/M``). Keeps the ``tracks_to_predict`` agents unless ``only_to_predict`` is False.
    """
    a = graph.agents
    traj = np.asarray(trajectories, dtype=np.float64)
    na = a.num_nodes
    if traj.ndim != 4 or traj.shape[0] != na or traj.shape[-1] != 2:
        raise ValueError(f"trajectories must be [{na}, M, T, 2], got {traj.shape}")
    m, t = traj.shape[1], traj.shape[2]
    if t == len(STEPS_10HZ):
        steps = STEPS_10HZ
    elif t == len(STEPS_2HZ):
        steps = STEPS_2HZ
    else:
        raise ValueError(f"trajectories must have 80 or 16 steps, got {t}")
    sc = (
        np.full((na, m), 1.0 / m, np.float32)
        if scores is None
        else np.asarray(scores, dtype=np.float32)
    )
    if sc.shape != (na, m):
        raise ValueError(f"scores must be [{na}, {m}], got {sc.shape}")
    keep = np.nonzero(a.to_predict)[0] if only_to_predict else np.arange(na)
    glob = agent_to_global(traj[keep], a.pose[keep])
    scene = np.asarray(graph.agent_scene)[keep]
    return Predictions(
        scenario_id=tuple(graph.scenario_ids[int(i)] for i in scene),
        object_id=np.asarray(a.object_id)[keep],
        trajectories=glob,
        scores=sc[keep],
        steps=steps,
    )


def predictions_to_table(preds: Predictions) -> pa.Table:
    k, m, t, _ = preds.trajectories.shape
    n = k * m * t
    obj = np.repeat(np.arange(k), m * t)
    sid = pa.array(list(preds.scenario_id), pa.string()).take(pa.array(obj))
    return pa.Table.from_arrays(
        [
            sid,
            pa.array(np.repeat(preds.object_id, m * t)),
            pa.array(np.tile(np.repeat(np.arange(m, dtype=np.int8), t), k)),
            pa.array(np.tile(preds.steps, k * m)),
            pa.array(preds.trajectories[..., 0].reshape(n)),
            pa.array(preds.trajectories[..., 1].reshape(n)),
            pa.array(np.repeat(preds.scores.reshape(k * m), t)),
        ],
        schema=PREDICTION_SCHEMA,
    )


def write_predictions(path: str | Path, preds: Predictions) -> Path:
    """Write ``preds`` as Parquet (atomic: temporary name, then rename). Returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    table = predictions_to_table(preds)
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp, compression="zstd")
    return path


def read_predictions(path: str | Path) -> Predictions:
    """Read a predictions Parquet file (any row order) back into :class:`Predictions`.

    Every object must have the same modes ``0..M-1`` and the same steps; a mode's score must be
    the same on all its steps.
    """
    path = Path(path)
    try:
        table = pq.read_table(path)
    except (OSError, pa.ArrowInvalid) as exc:
        raise ValueError(f"{path}: not a readable Parquet file: {exc}") from exc
    missing = [f.name for f in PREDICTION_SCHEMA if f.name not in table.column_names]
    if missing:
        raise ValueError(f"{path}: missing columns {missing} (expected {PREDICTION_SCHEMA.names})")
    try:
        table = table.select(PREDICTION_SCHEMA.names).cast(PREDICTION_SCHEMA)
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError) as exc:
        raise ValueError(f"{path}: columns do not match the predictions schema: {exc}") from exc
    if table.num_rows == 0:
        raise ValueError(f"{path}: no predictions")
    table = table.sort_by(
        [("scenario_id", "ascending"), ("object_id", "ascending"), ("mode", "ascending"),
         ("step", "ascending")]
    )  # fmt: skip
    sid_col = table.column("scenario_id").combine_chunks()
    sid_codes, sid_names = _factorize(sid_col)
    oid = table.column("object_id").to_numpy()
    mode = table.column("mode").to_numpy()
    step = table.column("step").to_numpy()
    steps = np.unique(step).astype(np.int16)
    modes = np.unique(mode)
    m, t = len(modes), len(steps)
    if not np.array_equal(modes, np.arange(m)):
        raise ValueError(f"{path}: modes must be 0..M-1, got {modes.tolist()}")
    # every (scenario, object) needs exactly the modes 0..M-1 at the same steps, once each
    new_key = (sid_codes[1:] != sid_codes[:-1]) | (oid[1:] != oid[:-1])
    starts = np.flatnonzero(np.r_[True, new_key])
    sizes = np.diff(np.r_[starts, oid.size])
    expect_mode = np.repeat(modes, t)
    expect_step = np.tile(steps, m)
    for j in np.flatnonzero(sizes != m * t)[:1]:
        r = int(starts[j])
        raise ValueError(
            f"{path}: scenario {sid_names[sid_codes[r]]} object {int(oid[r])}: {int(sizes[j])} "
            f"rows, expected {m} modes x {t} steps = {m * t} (every object needs every mode at "
            "every step, once: rows are missing or duplicated)"
        )
    k = starts.size
    shape = (k, m, t)
    bad = ~(
        (mode.reshape(k, m * t) == expect_mode).all(1)
        & (step.reshape(k, m * t) == expect_step).all(1)
    )
    if bad.any():
        r = int(starts[np.argmax(bad)])
        raise ValueError(
            f"{path}: scenario {sid_names[sid_codes[r]]} object {int(oid[r])}: its (mode, step) "
            f"rows are not modes 0..{m - 1} x steps {steps.tolist()} each once (a row is "
            "duplicated or misplaced)"
        )
    score = table.column("score").to_numpy().reshape(shape)
    uneven = ~(score == score[:, :, :1]).all(axis=(1, 2))
    if uneven.any():
        r = int(starts[np.argmax(uneven)])
        raise ValueError(
            f"{path}: scenario {sid_names[sid_codes[r]]} object {int(oid[r])}: a mode's score "
            "differs between its steps"
        )
    xy = np.stack(
        [table.column("x").to_numpy().reshape(shape), table.column("y").to_numpy().reshape(shape)],
        axis=-1,
    )
    first = np.arange(k) * m * t
    return Predictions(
        scenario_id=tuple(sid_names[c] for c in sid_codes[first].tolist()),
        object_id=oid[first],
        trajectories=xy,
        scores=score[:, :, 0],
        steps=steps,
    )


def _factorize(arr: pa.Array) -> tuple[npt.NDArray[np.int64], list[str]]:
    enc = arr.dictionary_encode()
    return enc.indices.to_numpy(zero_copy_only=False).astype(np.int64), enc.dictionary.to_pylist()
