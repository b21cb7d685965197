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

Scoring refuses, with one-line errors: data without ground-truth futures
(:class:`NoGroundTruthError`: 11-step test scenarios, a cache without futures) and predictions
the evaluation server would reject (:class:`MissingPredictionsError`: duplicated objects,
objects outside ``tracks_to_predict``, unknown scenarios and, unless ``allow_missing``, missing
scenarios or objects). Interaction Prediction (joint modes of each scenario's two
``tracks_to_predict`` agents) is scored by :func:`evaluate_joint_predictions` and the
``interactive`` flags.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from sparmodel.baselines_cv import constant_velocity_scenario
from sparmodel.interactive import (
    InteractionError,
    JointPredictions,
    interacting_pair,
    joint_from_marginal,
)
from sparmodel.metrics import (
    GroundTruth,
    MetricsConfig,
    MotionMetrics,
    ObjectMetrics,
    aggregate,
    joint_metrics,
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
    """Predictions do not match the split's ``tracks_to_predict`` (missing, unknown or
    duplicated objects or scenarios); the message is one line listing them."""


class NoGroundTruthError(ValueError):
    """The data has no ground-truth futures (e.g. the WOMD test split): nothing to score."""


def _chunks(items: Iterable[Any], n: int) -> Iterable[list[Any]]:
    buf: list[Any] = []
    for x in items:
        buf.append(x)
        if len(buf) == n:
            yield buf
            buf = []
    if buf:
        yield buf


def require_futures(scenarios: Sequence[Scenario], config: MetricsConfig = MetricsConfig()) -> None:
    """Refuse scenarios without the full 91-step tracks (the test split stops at step 10)."""
    for s in scenarios:
        if s.tracks.num_steps != config.num_track_steps:
            raise NoGroundTruthError(
                f"scenario {s.scenario_id}: {s.tracks.num_steps} time steps, no ground-truth "
                f"future (test split?); scoring needs {config.num_track_steps}"
            )


def _listing(items: Sequence[Any], what: str, limit: int = 10) -> str:
    shown = ", ".join(map(str, items[:limit]))
    return f"{len(items)} {what}: {shown}" + (" ..." if len(items) > limit else "")


class _Coverage:
    """Predicted (scenario, object) keys against the split, gathered chunk by chunk."""

    def __init__(self, keys: Sequence[tuple[str, Any]]):
        self.index: dict[tuple[str, Any], int] = {}
        self.duplicates: list[tuple[str, Any]] = []
        self.objects: dict[str, list[Any]] = {}  # scenario -> its predicted objects
        for i, key in enumerate(keys):
            if key in self.index:
                self.duplicates.append(key)
            else:
                self.objects.setdefault(key[0], []).append(key[1])
            self.index[key] = i
        self.wanted = set(self.objects)
        self.seen: set[str] = set()
        self.missing_scenarios: list[str] = []
        self.missing_objects: list[tuple[str, Any]] = []
        self.unknown_objects: list[tuple[str, Any]] = []

    def visit(self, sid: str, required: Sequence[Any]) -> list[int | None]:
        """Rows of ``required`` objects of scenario ``sid`` (None where not predicted)."""
        self.seen.add(sid)
        if sid not in self.wanted:
            if len(required):
                self.missing_scenarios.append(sid)
            return [None] * len(required)
        rows = [self.index.get((sid, o)) for o in required]
        self.missing_objects += [(sid, o) for o, r in zip(required, rows, strict=True) if r is None]
        req = set(required)
        self.unknown_objects += [(sid, o) for o in self.objects[sid] if o not in req]
        return rows

    def raise_problems(self, allow_missing: bool) -> None:
        problems = []
        if self.duplicates:
            problems.append(_listing(self.duplicates, "objects predicted twice (scenario, object)"))
        absent = sorted(self.wanted - self.seen)
        if absent:
            problems.append(_listing(absent, "predicted scenarios are not in the data"))
        if self.unknown_objects:
            problems.append(
                _listing(
                    self.unknown_objects,
                    "objects not in tracks_to_predict: Invalid predicted object ID found "
                    "(scenario, object)",
                )
            )
        if not allow_missing and self.missing_scenarios:
            n = len(self.missing_scenarios) + len(self.seen & self.wanted)
            problems.append(
                _listing(self.missing_scenarios, f"of {n} scenarios have no prediction")
            )
        if not allow_missing and self.missing_objects:
            problems.append(
                _listing(self.missing_objects, "tracks_to_predict objects have no prediction "
                         "(scenario, object)")
            )  # fmt: skip
        if problems:
            some_missing = self.missing_scenarios or self.missing_objects
            hint = " (--allow-missing scores the predicted ones only)" if some_missing else ""
            raise MissingPredictionsError("; ".join(problems) + ("" if allow_missing else hint))


def evaluate_predictions(
    preds: Predictions,
    scenarios: Iterable[Scenario],
    config: MetricsConfig = MetricsConfig(),
    allow_missing: bool = False,
    with_map: bool = True,
) -> MotionMetrics:
    """Score marginal ``preds`` against every scenario of ``scenarios`` (the split).

    As the official validation requires, every ``tracks_to_predict`` object of every scenario
    needs exactly one prediction, and no other object may be predicted; ``allow_missing`` scores
    the predicted scenarios and objects only (duplicates and unknown objects still fail).
    Raises :class:`MissingPredictionsError` listing the problems, :class:`NoGroundTruthError`
    for scenarios without futures.
    """
    p2 = preds.to_2hz()
    cov = _Coverage(p2.keys())
    parts: list[ObjectMetrics] = []
    for chunk in _chunks(scenarios, CHUNK_SCENES):
        require_futures(chunk, config)
        gt, targets = GroundTruth.from_scenarios(chunk)
        rows: list[int] = []
        keep: list[int] = []
        by_scene: dict[int, list[int]] = {}
        for t in targets.tolist():
            by_scene.setdefault(int(gt.scene[t]), []).append(t)
        for i, scn in enumerate(chunk):
            tr = by_scene.get(i, [])
            got = cov.visit(scn.scenario_id, [int(gt.object_id[t]) for t in tr])
            rows += [r for r in got if r is not None]
            keep += [t for t, r in zip(tr, got, strict=True) if r is not None]
        if rows:
            r = np.asarray(rows)
            parts.append(
                object_metrics(p2.trajectories[r], p2.scores[r], gt, np.asarray(keep), config)
            )
    cov.raise_problems(allow_missing)
    if not parts:
        raise MissingPredictionsError("no tracks_to_predict object has a prediction")
    return aggregate(ObjectMetrics.concat(parts), config, with_map)


def _pair_targets(chunk: Sequence[Scenario], gt: GroundTruth) -> npt.NDArray[np.int64]:
    """``[G, 2]`` track indices (into ``gt``) of each scenario's interacting pair."""
    offsets = np.concatenate([[0], np.cumsum([s.tracks.num_tracks for s in chunk])])
    return np.asarray(
        [[offsets[i] + a for a in interacting_pair(s)] for i, s in enumerate(chunk)], np.int64
    ).reshape(-1, 2)


def evaluate_joint_predictions(
    joint: JointPredictions,
    scenarios: Iterable[Scenario],
    config: MetricsConfig = MetricsConfig(),
    allow_missing: bool = False,
    with_map: bool = True,
) -> MotionMetrics:
    """Score joint predictions (Interaction Prediction) against every scenario of the split:
    each needs one joint prediction of its two ``tracks_to_predict`` agents (same rules as
    :func:`evaluate_predictions`, per scenario)."""
    j2 = joint.to_2hz()
    keys = [
        (s, tuple(sorted(o))) for s, o in zip(j2.scenario_id, j2.object_id.tolist(), strict=True)
    ]
    cov = _Coverage(keys)
    parts: list[ObjectMetrics] = []
    for chunk in _chunks(scenarios, CHUNK_SCENES):
        require_futures(chunk, config)
        gt, _ = GroundTruth.from_scenarios(chunk)
        pairs = _pair_targets(chunk, gt)
        rows: list[int] = []
        keep: list[int] = []
        for i, scn in enumerate(chunk):
            ids = tuple(sorted(int(gt.object_id[t]) for t in pairs[i]))
            (r,) = cov.visit(scn.scenario_id, [ids])
            if r is not None:
                rows.append(r)
                keep.append(i)
        if rows:
            sel = np.asarray(rows)
            # targets in the prediction's agent order
            tgt = pairs[keep]
            same = j2.object_id[sel][:, 0] == gt.object_id[tgt[:, 0]]
            tgt = np.where(same[:, None], tgt, tgt[:, ::-1])
            parts.append(joint_metrics(j2.trajectories[sel], j2.scores[sel], gt, tgt, config))
    cov.raise_problems(allow_missing)
    if not parts:
        raise MissingPredictionsError("no interacting pair has a joint prediction")
    return aggregate(ObjectMetrics.concat(parts), config, with_map, joint=True)


def evaluate_constant_velocity(
    scenarios: Iterable[Scenario],
    config: MetricsConfig = MetricsConfig(),
    with_map: bool = True,
    interactive: bool = False,
) -> MotionMetrics:
    """The constant-velocity baseline scored through the same code, on scenario ground truth
    (``interactive``: one joint mode of the two agents' constant-velocity futures)."""
    parts: list[ObjectMetrics] = []
    for chunk in _chunks(scenarios, CHUNK_SCENES):
        require_futures(chunk, config)
        gt, targets = GroundTruth.from_scenarios(chunk)
        if interactive:
            pairs = _pair_targets(chunk, gt)
            cv = np.stack([constant_velocity_scenario(s, interacting_pair(s)) for s in chunk])
            parts.append(joint_metrics(cv.transpose(0, 2, 1, 3, 4), None, gt, pairs, config))
            continue
        if targets.size == 0:
            continue
        pred = np.concatenate([constant_velocity_scenario(s) for s in chunk])
        parts.append(object_metrics(pred, None, gt, targets, config))
    if not parts:
        raise ValueError("no tracks_to_predict objects in the data")
    return aggregate(ObjectMetrics.concat(parts), config, with_map, joint=interactive)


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


def _future_count(graph: SceneGraph) -> int:
    """``tracks_to_predict`` agents of ``graph`` with at least one valid future step."""
    a = graph.agents
    return int(np.asarray(a.future_valid)[np.asarray(a.to_predict, bool)].any(axis=1).sum())


def require_cache_futures(graphs: Sequence[SceneGraph]) -> None:
    """Refuse a cache whose first scene has ``tracks_to_predict`` agents but no ground-truth
    future at all (a test-split cache), before any model runs."""
    if (
        len(graphs)
        and np.asarray(graphs[0].agents.to_predict).any()
        and not _future_count(graphs[0])
    ):
        raise NoGroundTruthError(_NO_FUTURES)


_NO_FUTURES = (
    "the graph cache has no ground-truth futures for its tracks_to_predict agents (test "
    "split?): nothing to score; use `sparmodel predict` to write predictions"
)


def _cache_pairs(graph: SceneGraph, targets: npt.NDArray[np.int64]) -> npt.NDArray[np.int64]:
    """``[G, 2]``: the two ``tracks_to_predict`` agents of every scene of a collated graph."""
    scene = np.asarray(graph.agent_scene)[targets]
    out = []
    for i, sid in enumerate(graph.scenario_ids):
        mine = targets[scene == i]
        if mine.size != 2:
            raise InteractionError(
                f"scenario {sid}: {mine.size} tracks_to_predict agents in the cache; "
                "Interaction Prediction needs exactly 2 (build the cache from the interactive split)"
            )
        out.append(mine)
    return np.asarray(out, np.int64).reshape(-1, 2)


def _score_cache_batch(
    g: SceneGraph,
    traj: F64,
    scores: npt.ArrayLike | None,
    config: MetricsConfig,
    interactive: bool,
) -> ObjectMetrics | None:
    """Metrics of one collated batch on its cache ground truth; ``traj`` ``[K, M, T, 2]``
    global for the ``to_predict`` agents in node order."""
    gt, targets = ground_truth_from_graph(g)
    if targets.size == 0:
        return None
    if not interactive:
        return object_metrics(traj, scores, gt, targets, config)
    pairs = _cache_pairs(g, targets)
    pos = np.searchsorted(targets, pairs)  # rows of traj (targets are sorted node indices)
    sc = np.ones(traj.shape[:2]) if scores is None else np.asarray(scores, np.float64)
    jt, js = joint_from_marginal(traj[pos], sc[pos])
    return joint_metrics(jt, js, gt, pairs, config)


def evaluate_model(
    model: torch.nn.Module,
    graphs: Sequence[SceneGraph],
    config: MetricsConfig = MetricsConfig(),
    batch_size: int = 8,
    device: Any = None,
    scenarios: Iterable[Scenario] | None = None,
    progress: Callable[[int], Any] | None = None,
    with_map: bool = True,
    interactive: bool = False,
) -> MotionMetrics:
    """Run ``model`` over ``graphs`` and score its ``tracks_to_predict`` predictions, against
    ``scenarios`` when given (exact; the scenarios of the cache are taken from them) or the
    graphs' own futures (approximate headings). ``interactive`` scores the joint modes of each
    scene's two agents (:func:`sparmodel.interactive.joint_from_marginal`)."""
    from sparmodel.interactive import JointPredictions, joint_from_predictions, required_pairs
    from sparmodel.predict import predict_graphs

    if scenarios is None:
        require_cache_futures(graphs)
    parts: list[ObjectMetrics] = []
    preds: list[Predictions] = []
    with_future = 0
    for g, p in predict_graphs(model, graphs, batch_size, device, progress):
        if scenarios is not None:
            preds.append(p)
            continue
        with_future += _future_count(g)
        om = _score_cache_batch(g, p.trajectories, p.scores, config, interactive)
        if om is not None:
            parts.append(om)
    if scenarios is not None:
        if not preds:
            raise ValueError("no scenes to evaluate")
        allp = Predictions.concat(preds)
        ids = set(allp.scenario_id)
        scns = [s for s in scenarios if s.scenario_id in ids]
        if not interactive:
            return evaluate_predictions(allp, scns, config, with_map=with_map)
        joint = JointPredictions.concat([joint_from_predictions(allp, required_pairs(scns))])
        return evaluate_joint_predictions(joint, scns, config, with_map=with_map)
    if not with_future:
        raise NoGroundTruthError(_NO_FUTURES)
    if not parts:
        raise ValueError("no tracks_to_predict agents in the cache")
    return aggregate(ObjectMetrics.concat(parts), config, with_map, joint=interactive)


def evaluate_constant_velocity_graphs(
    graphs: Sequence[SceneGraph],
    config: MetricsConfig = MetricsConfig(),
    with_map: bool = True,
    interactive: bool = False,
) -> MotionMetrics:
    """Constant velocity on the cache ground truth (same approximation as :func:`evaluate_model`)."""
    from sparmodel.baselines_cv import constant_velocity_graph

    require_cache_futures(graphs)
    parts: list[ObjectMetrics] = []
    with_future = 0
    for g in graphs:
        with_future += _future_count(g)
        to_predict = np.nonzero(g.agents.to_predict)[0]
        cv = agent_to_global(constant_velocity_graph(g)[to_predict], g.agents.pose[to_predict])
        om = _score_cache_batch(g, cv, None, config, interactive)
        if om is not None:
            parts.append(om)
    if not with_future:
        raise NoGroundTruthError(_NO_FUTURES)
    if not parts:
        raise ValueError("no tracks_to_predict agents in the cache")
    return aggregate(ObjectMetrics.concat(parts), config, with_map, joint=interactive)
