"""Score predictions with the WOMD motion metrics of :mod:`sparmodel.metrics`.

Two sources of ground truth:

* **scenarios** (``--data``, exact): :class:`womd_io.Scenario` tracks, i.e. the official inputs
  (positions, headings, velocities, box sizes of every track, ``tracks_to_predict``).
* **graph cache** (``evaluate CKPT --cache DIR`` without ``--data``): rebuilt from the agents of
  each :class:`scenegraph.graph.SceneGraph`: future positions (``agents.future`` rotated and
  translated by ``agents.pose``) and ``future_valid``; the current state is the pose (valid for
  visible agents); the speed at the current step is the norm of the history velocity at step 10;
  box sizes are the static length/width. The cache stores no future headings or velocities, so
  they are **estimated** from the motion (central differences; the heading is carried forward
  while an object moves slower than 0.5 m/s). Tracks without any valid history step are not in
  the graph and do not count for overlaps. Use ``--data`` for exact numbers.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from sparmodel.baselines_cv import constant_velocity_scenario
from sparmodel.metrics import (
    GroundTruth,
    MetricsConfig,
    MotionMetrics,
    ObjectMetrics,
    aggregate,
    object_metrics,
)
from sparmodel.predictions import Predictions, agent_to_global

if TYPE_CHECKING:
    import torch
    from scenegraph.graph import SceneGraph
    from womd_io.scenario import Scenario

F64 = npt.NDArray[np.float64]

#: below this speed (m/s) an estimated heading is carried forward instead of recomputed
HEADING_MIN_SPEED = 0.5
DT = 0.1
CHUNK_SCENES = 64


def read_scenarios_any(path: str | Path) -> Iterator[Scenario]:
    """Scenarios of a Parquet dataset (directory or file, ``womd_io.read_scenarios``) or of a
    WOMD TFRecord file (name containing ``.tfrecord``; CRCs verified by ``womd_io.tfrecord``)."""
    import womd_io

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"ground truth {path} does not exist")
    if path.is_file() and ".tfrecord" in path.name:
        yield from womd_io.read_tfrecord_scenarios(path)
        return
    yield from womd_io.read_scenarios(path)


class MissingPredictionsError(ValueError):
    """Predictions do not cover the ``tracks_to_predict`` of the scenarios they name."""


def _chunks(items: Iterable[Any], n: int) -> Iterable[list[Any]]:
    buf: list[Any] = []
    for x in items:
        buf.append(x)
        if len(buf) == n:
            yield buf
            buf = []
    if buf:
        yield buf


def evaluate_predictions(
    preds: Predictions,
    scenarios: Iterable[Scenario],
    config: MetricsConfig = MetricsConfig(),
    allow_missing: bool = False,
    with_map: bool = True,
) -> MotionMetrics:
    """Score ``preds`` against the scenarios they name (other scenarios are skipped).

    Every ``tracks_to_predict`` object of a predicted scenario needs a prediction, as the
    official validation requires (``allow_missing`` scores only the predicted ones instead);
    predictions of objects outside ``tracks_to_predict`` are ignored. Raises
    :class:`MissingPredictionsError` naming what is missing, and ``ValueError`` when a predicted
    scenario is not in ``scenarios``.
    """
    p2 = preds.to_2hz()
    index = {key: i for i, key in enumerate(p2.keys())}
    wanted = set(p2.scenario_id)
    seen: set[str] = set()
    missing: list[tuple[str, int]] = []
    parts: list[ObjectMetrics] = []
    for chunk in _chunks((s for s in scenarios if s.scenario_id in wanted), CHUNK_SCENES):
        gt, targets = GroundTruth.from_scenarios(chunk)
        rows: list[int] = []
        keep: list[int] = []
        for t in targets.tolist():
            sid = chunk[int(gt.scene[t])].scenario_id
            key = (sid, int(gt.object_id[t]))
            if key in index:
                rows.append(index[key])
                keep.append(t)
            else:
                missing.append(key)
        seen.update(s.scenario_id for s in chunk)
        if rows:
            r = np.asarray(rows)
            parts.append(
                object_metrics(p2.trajectories[r], p2.scores[r], gt, np.asarray(keep), config)
            )
    absent = sorted(wanted - seen)
    if absent:
        raise ValueError(
            f"{len(absent)} predicted scenarios are not in the data: {absent[:10]}"
            + (" ..." if len(absent) > 10 else "")
        )
    if missing and not allow_missing:
        raise MissingPredictionsError(
            f"no prediction for {len(missing)} tracks_to_predict objects (scenario, object_id): "
            f"{missing[:10]}" + (" ..." if len(missing) > 10 else "")
        )
    if not parts:
        raise ValueError("no tracks_to_predict object has a prediction")
    return aggregate(ObjectMetrics.concat(parts), config, with_map)


def evaluate_constant_velocity(
    scenarios: Iterable[Scenario], config: MetricsConfig = MetricsConfig(), with_map: bool = True
) -> MotionMetrics:
    """The constant-velocity baseline scored through the same code, on scenario ground truth."""
    parts: list[ObjectMetrics] = []
    for chunk in _chunks(scenarios, CHUNK_SCENES):
        gt, targets = GroundTruth.from_scenarios(chunk)
        if targets.size == 0:
            continue
        pred = np.concatenate([constant_velocity_scenario(s) for s in chunk])
        parts.append(object_metrics(pred, None, gt, targets, config))
    if not parts:
        raise ValueError("no tracks_to_predict objects in the data")
    return aggregate(ObjectMetrics.concat(parts), config, with_map)


# --------------------------------------------------------------------------- cache ground truth


def _estimate_velocity(xy: F64, valid: npt.NDArray[np.bool_], dt: float = DT) -> F64:
    """``[N, T, 2]`` finite-difference velocity: central where both neighbours are valid, else
    one-sided, else 0."""
    n, t, _ = xy.shape
    fwd = np.zeros_like(xy)
    bwd = np.zeros_like(xy)
    fwd_ok = np.zeros((n, t), bool)
    bwd_ok = np.zeros((n, t), bool)
    fwd[:, :-1] = (xy[:, 1:] - xy[:, :-1]) / dt
    fwd_ok[:, :-1] = valid[:, 1:] & valid[:, :-1]
    bwd[:, 1:] = fwd[:, :-1]
    bwd_ok[:, 1:] = fwd_ok[:, :-1]
    both = fwd_ok & bwd_ok
    v = np.where(both[..., None], 0.5 * (fwd + bwd), 0.0)
    v = np.where((fwd_ok & ~bwd_ok)[..., None], fwd, v)
    v = np.where((bwd_ok & ~fwd_ok)[..., None], bwd, v)
    return v


def _forward_fill(values: F64, known: npt.NDArray[np.bool_]) -> F64:
    """Replace unknown entries of ``[N, T]`` by the last known value on their row (the first
    column must be known)."""
    t = values.shape[1]
    idx = np.where(known, np.arange(t)[None, :], 0)
    idx = np.maximum.accumulate(idx, axis=1)
    return np.take_along_axis(values, idx, axis=1)


def ground_truth_from_graph(
    graph: SceneGraph, current: int = 10
) -> tuple[GroundTruth, npt.NDArray[np.int64]]:
    """Approximate ground truth of a (collated) graph's agents (see the module docstring).

    Returns the :class:`GroundTruth` (one track per agent, scene = ``agent_scene``) and the
    ``[Na]`` int64 indices of the ``tracks_to_predict`` agents.
    """
    a = graph.agents
    na = a.num_nodes
    f = a.future.shape[1]
    t = current + 1 + f
    xy = np.zeros((na, t, 2))
    valid = np.zeros((na, t), bool)
    pose = np.asarray(a.pose, dtype=np.float64)
    xy[:, current] = pose[:, :2]
    valid[:, current] = a.visible
    fut = agent_to_global(np.asarray(a.future, np.float64)[:, None], pose)[:, 0]
    xy[:, current + 1 :] = fut
    valid[:, current + 1 :] = a.future_valid
    vel = _estimate_velocity(xy, valid)
    # current velocity: the history's last-step velocity (agent frame, same norm as global)
    hist = a.history
    c, s = np.cos(pose[:, 2]), np.sin(pose[:, 2])
    hv = hist[:, -1, 2:4].astype(np.float64)
    hv_ok = hist[:, -1, 6] > 0.5
    vel[:, current] = np.where(
        hv_ok[:, None], np.stack([c * hv[:, 0] - s * hv[:, 1], s * hv[:, 0] + c * hv[:, 1]], -1), 0
    )
    speed = np.hypot(vel[..., 0], vel[..., 1])
    heading = np.arctan2(vel[..., 1], vel[..., 0])
    known = (speed >= HEADING_MIN_SPEED) & valid
    known[:, : current + 1] = False
    heading[:, current] = pose[:, 2]
    known[:, current] = True
    heading[:, current + 1 :] = _forward_fill(heading[:, current:], known[:, current:])[:, 1:]
    size = np.asarray(a.static, np.float64)[:, :2]
    gt = GroundTruth(
        xy=xy,
        heading=heading,
        velocity=vel,
        length=np.broadcast_to(size[:, None, 0], (na, t)),
        width=np.broadcast_to(size[:, None, 1], (na, t)),
        valid=valid,
        object_type=a.object_type,
        object_id=a.object_id,
        scene=np.asarray(graph.agent_scene, np.int64),
    )
    return gt, np.nonzero(a.to_predict)[0].astype(np.int64)


def evaluate_model(
    model: torch.nn.Module,
    graphs: Sequence[SceneGraph],
    config: MetricsConfig = MetricsConfig(),
    batch_size: int = 8,
    device: Any = None,
    scenarios: Iterable[Scenario] | None = None,
    progress: Callable[[int], Any] | None = None,
    with_map: bool = True,
) -> MotionMetrics:
    """Run ``model`` over ``graphs`` and score its ``tracks_to_predict`` predictions, against
    ``scenarios`` when given (exact) or the graphs' own futures (approximate headings)."""
    from sparmodel.predict import predict_graphs

    parts: list[ObjectMetrics] = []
    preds: list[Predictions] = []
    for g, p in predict_graphs(model, graphs, batch_size, device, progress):
        if scenarios is not None:
            preds.append(p)
            continue
        gt, targets = ground_truth_from_graph(g)
        if targets.size == 0:
            continue
        # predictions_from_graph keeps the to_predict agents in node order, as targets does
        parts.append(object_metrics(p.trajectories, p.scores, gt, targets, config))
    if scenarios is not None:
        if not preds:
            raise ValueError("no scenes to evaluate")
        return evaluate_predictions(Predictions.concat(preds), scenarios, config, with_map=with_map)
    if not parts:
        raise ValueError("no tracks_to_predict agents with futures in the cache")
    return aggregate(ObjectMetrics.concat(parts), config, with_map)


def evaluate_constant_velocity_graphs(
    graphs: Sequence[SceneGraph], config: MetricsConfig = MetricsConfig(), with_map: bool = True
) -> MotionMetrics:
    """Constant velocity on the cache ground truth (same approximation as :func:`evaluate_model`)."""
    from sparmodel.baselines_cv import constant_velocity_graph

    parts: list[ObjectMetrics] = []
    for g in graphs:
        gt, targets = ground_truth_from_graph(g)
        if targets.size == 0:
            continue
        cv = agent_to_global(constant_velocity_graph(g)[targets], g.agents.pose[targets])
        parts.append(object_metrics(cv, None, gt, targets, config))
    if not parts:
        raise ValueError("no tracks_to_predict agents in the cache")
    return aggregate(ObjectMetrics.concat(parts), config, with_map)
