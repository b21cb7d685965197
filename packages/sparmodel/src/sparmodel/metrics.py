"""WOMD motion metrics by the official definitions, on numpy arrays.

Definitions follow the public Waymo Open Dataset metrics code and configuration (facts only,
our own implementation), at waymo-research/waymo-open-dataset commit
99a4cb3ff07e2fe06c2ce73da001f850f628e45a (2025-04-29, the source of the 1.6.x wheels):

* ``src/waymo_open_dataset/metrics/motion_metrics.cc``: ``GetChallengeConfig`` (2 Hz
  predictions, measurement steps 5/9/15 = 3/5/8 s, lateral/longitudinal miss thresholds
  1.0/2.0, 1.8/3.6, 3.0/6.0 m, speed bounds 1.4/11.0 m/s with scales 0.5/1.0,
  ``max_predictions`` 6), ``AverageDisplacement`` (minADE over the valid steps up to the
  measurement step; for a joint prediction the mean over its agents), ``DisplacementAtStep``
  (minFDE), ``GetDisplacementAtStep`` (error rotated by ``-heading`` of the ground truth at the
  measurement step; lateral = y, longitudinal = x), ``SpeedScaleFactor`` (speed at the current
  step 10), ``IsMatch`` (every agent of a joint prediction within its thresholds),
  ``ComputeMissRate``, ``ComputeOverlapRate`` (highest normalised confidence among the first K;
  boxes of every other object valid at the current step and at the step),
  ``ComputeMeanAveragePrecision`` (mAP and, with ``use_soft_mean_average_precision``, Soft mAP),
  ``ComputeMapMetric`` (bucketed mAP), ``GetObjectTypePriority`` /
  ``GetTrajectoryTypePriority`` (type and bucket of a joint prediction), ``ComputeAllMetrics``.
* ``src/waymo_open_dataset/metrics/motion_metrics_utils.cc``: ``ClassifyTrack`` (trajectory
  buckets for mAP), ``PredictionToPolygon`` (predicted box heading from the predicted
  positions, circular mean ``AverageAngle`` of the two neighbouring segments; length and width
  from the object's own state at the step, whether valid or not), ``GetNormalizedConfidences``.
* ``src/waymo_open_dataset/protos/motion_metrics.proto``: ``MotionMetricsConfig`` fields.

Shapes: ``K`` evaluated objects (or ``G`` groups of ``A`` agents for joint predictions),
``M <= 6`` modes, ``S = 16`` prediction steps at 2 Hz (track steps 15, 20, ..., 90, i.e. future
index ``4::5`` of the 80 future steps), ``H = 3`` horizons, ``N`` ground-truth tracks, ``T = 91``
track steps. All coordinates are global, in metres.

Deviations, both documented in ``docs/metrics.md``: results are averaged over the (type,
horizon) cells that have measurements (the official ``Accumulator::Mean`` reports 0 for an
empty cell); confidences must be finite and non-negative.
"""

from __future__ import annotations

import enum
import json
import math
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt
from womd_io.scenario import ObjectType

if TYPE_CHECKING:
    from rich.table import Table
    from womd_io.scenario import Scenario

F64 = npt.NDArray[np.float64]
B = npt.NDArray[np.bool_]
I64 = npt.NDArray[np.int64]

#: the object types the leaderboard reports and averages over
EVAL_TYPES: tuple[ObjectType, ...] = (ObjectType.VEHICLE, ObjectType.PEDESTRIAN, ObjectType.CYCLIST)
METRIC_NAMES = (
    "min_ade",
    "min_fde",
    "miss_rate",
    "overlap_rate",
    "mean_average_precision",
    "soft_mean_average_precision",
)


class TrajectoryType(enum.IntEnum):
    """Trajectory-shape buckets of the mAP metric (``motion_metrics_utils.h``)."""

    STATIONARY = 0
    STRAIGHT = 1
    STRAIGHT_LEFT = 2
    STRAIGHT_RIGHT = 3
    LEFT_U_TURN = 4
    LEFT_TURN = 5
    RIGHT_U_TURN = 6
    RIGHT_TURN = 7


NUM_TRAJECTORY_TYPES = 8

#: ``GetTrajectoryTypePriority`` of ``motion_metrics.cc``, indexed by :class:`TrajectoryType`:
#: a joint prediction's mAP bucket is its agents' highest-priority type
TRAJECTORY_TYPE_PRIORITY = np.array([0, 1, 3, 2, 6, 5, 7, 4], dtype=np.int64)
#: ``GetObjectTypePriority``, indexed by WOMD type code (unset, vehicle, pedestrian, cyclist,
#: other): a joint prediction counts for its agents' highest-priority object type
OBJECT_TYPE_PRIORITY = np.array([0, 2, 3, 4, 1], dtype=np.int64)


@dataclass(frozen=True)
class StepConfig:
    """One measurement step (0-based index into the 2 Hz prediction) and its miss thresholds."""

    measurement_step: int
    lateral_miss_threshold: float
    longitudinal_miss_threshold: float

    def __post_init__(self) -> None:
        if self.measurement_step < 0:
            raise ValueError(f"measurement_step must be >= 0, got {self.measurement_step}")
        if self.lateral_miss_threshold <= 0 or self.longitudinal_miss_threshold <= 0:
            raise ValueError("miss thresholds must be positive")


@dataclass(frozen=True)
class MetricsConfig:
    """``MotionMetricsConfig`` of the WOMD challenge (defaults = ``GetChallengeConfig``)."""

    track_steps_per_second: int = 10
    prediction_steps_per_second: int = 2
    track_history_samples: int = 10
    track_future_samples: int = 80
    speed_lower_bound: float = 1.4
    speed_upper_bound: float = 11.0
    speed_scale_lower: float = 0.5
    speed_scale_upper: float = 1.0
    step_configurations: tuple[StepConfig, ...] = (
        StepConfig(5, 1.0, 2.0),
        StepConfig(9, 1.8, 3.6),
        StepConfig(15, 3.0, 6.0),
    )
    max_predictions: int = 6

    def __post_init__(self) -> None:
        if self.prediction_steps_per_second > self.track_steps_per_second:
            raise ValueError("prediction_steps_per_second cannot exceed track_steps_per_second")
        if self.track_steps_per_second % self.prediction_steps_per_second:
            raise ValueError("track_steps_per_second must be a multiple of the prediction rate")
        if self.speed_lower_bound >= self.speed_upper_bound:
            raise ValueError("speed_upper_bound must be greater than speed_lower_bound")
        if self.max_predictions < 1:
            raise ValueError("max_predictions must be >= 1")
        for sc in self.step_configurations:
            if sc.measurement_step >= self.num_prediction_steps:
                raise ValueError(
                    f"measurement_step {sc.measurement_step} outside the "
                    f"{self.num_prediction_steps} prediction steps"
                )

    @property
    def ratio(self) -> int:
        return self.track_steps_per_second // self.prediction_steps_per_second

    @property
    def num_track_steps(self) -> int:
        return self.track_history_samples + self.track_future_samples + 1

    @property
    def num_prediction_steps(self) -> int:
        return self.track_future_samples // self.ratio

    @property
    def prediction_track_steps(self) -> I64:
        """``[S]`` track step of each prediction step: ``(i + 1) * ratio + history`` (15..90)."""
        i = np.arange(self.num_prediction_steps, dtype=np.int64)
        return (i + 1) * self.ratio + self.track_history_samples

    @property
    def future_subsample_index(self) -> I64:
        """``[S]`` index into an 80-step (10 Hz) future: ``4, 9, ..., 79``."""
        return self.prediction_track_steps - self.track_history_samples - 1

    @property
    def horizons_s(self) -> tuple[int, ...]:
        """Horizon in seconds of each step configuration: ``(step + 1) / rate``."""
        return tuple(
            round((sc.measurement_step + 1) / self.prediction_steps_per_second)
            for sc in self.step_configurations
        )


def speed_scale(speed: npt.ArrayLike, config: MetricsConfig = MetricsConfig()) -> F64:
    """Miss-threshold scale for the speed (m/s) at the current step (``SpeedScaleFactor``).

    ``speed_scale_lower`` at or below ``speed_lower_bound``, ``speed_scale_upper`` at or above
    ``speed_upper_bound``, linear in between.
    """
    v = np.asarray(speed, dtype=np.float64)
    frac = (v - config.speed_lower_bound) / (config.speed_upper_bound - config.speed_lower_bound)
    frac = np.clip(frac, 0.0, 1.0)
    return config.speed_scale_lower + (config.speed_scale_upper - config.speed_scale_lower) * frac


def subsample_to_2hz(trajectories: npt.ArrayLike, config: MetricsConfig = MetricsConfig()) -> F64:
    """``[..., 80, 2]`` (10 Hz future, steps 11..90) or ``[..., 16, 2]`` -> ``[..., 16, 2]``."""
    t = np.asarray(trajectories, dtype=np.float64)
    if t.ndim < 2 or t.shape[-1] != 2:
        raise ValueError(f"trajectories must end in [..., steps, 2], got shape {t.shape}")
    if t.shape[-2] == config.track_future_samples:
        return t[..., config.future_subsample_index, :]
    if t.shape[-2] == config.num_prediction_steps:
        return t
    raise ValueError(
        f"trajectories must have {config.track_future_samples} (10 Hz) or "
        f"{config.num_prediction_steps} (2 Hz) steps, got {t.shape[-2]}"
    )


# --------------------------------------------------------------------------- ground truth


@dataclass(frozen=True)
class GroundTruth:
    """Ground-truth tracks of one or more scenes on the ``T = 91`` step grid.

    ``xy`` ``[N, T, 2]`` float64, ``heading`` ``[N, T]`` float64 rad, ``velocity`` ``[N, T, 2]``
    float64 m/s, ``length``/``width`` ``[N, T]`` float64 m, ``valid`` ``[N, T]`` bool,
    ``object_type`` ``[N]`` int8 WOMD codes, ``object_id`` ``[N]`` int64, ``scene`` ``[N]`` int64
    (tracks of different scenes never overlap each other).
    """

    xy: F64
    heading: F64
    velocity: F64
    length: F64
    width: F64
    valid: B
    object_type: npt.NDArray[np.int8]
    object_id: I64
    scene: I64

    def __post_init__(self) -> None:
        xy = np.asarray(self.xy, dtype=np.float64)
        if xy.ndim != 3 or xy.shape[2] != 2:
            raise ValueError(f"ground truth xy must be [N, T, 2], got {xy.shape}")
        n, t = xy.shape[:2]
        conv: dict[str, Any] = {"xy": xy}
        for name, shape, dtype in (
            ("heading", (n, t), np.float64),
            ("velocity", (n, t, 2), np.float64),
            ("length", (n, t), np.float64),
            ("width", (n, t), np.float64),
            ("valid", (n, t), np.bool_),
            ("object_type", (n,), np.int8),
            ("object_id", (n,), np.int64),
            ("scene", (n,), np.int64),
        ):
            arr = np.asarray(getattr(self, name), dtype=dtype)
            if arr.shape != shape:
                raise ValueError(f"ground truth {name} must have shape {shape}, got {arr.shape}")
            conv[name] = arr
        for name, arr in conv.items():
            object.__setattr__(self, name, arr)

    @property
    def num_tracks(self) -> int:
        return int(self.xy.shape[0])

    @property
    def num_steps(self) -> int:
        return int(self.xy.shape[1])

    @staticmethod
    def from_states(
        states: npt.ArrayLike,
        object_type: npt.ArrayLike,
        box_size: npt.ArrayLike | None = None,
        object_id: npt.ArrayLike | None = None,
        scene: npt.ArrayLike | None = None,
    ) -> GroundTruth:
        """From ``states`` ``[N, T, 6]`` = (x, y, heading, vx, vy, valid).

        ``box_size`` is ``[N, 2]`` or ``[N, T, 2]`` (length, width), default 0 (no overlaps);
        ``object_id`` defaults to ``arange(N)``, ``scene`` to all zeros.
        """
        s = np.asarray(states, dtype=np.float64)
        if s.ndim != 3 or s.shape[2] != 6:
            raise ValueError(
                f"states must be [N, T, 6] (x, y, heading, vx, vy, valid), got {s.shape}"
            )
        n, t = s.shape[:2]
        if box_size is None:
            size = np.zeros((n, t, 2))
        else:
            size = np.asarray(box_size, dtype=np.float64)
            if size.shape == (n, 2):
                size = np.broadcast_to(size[:, None, :], (n, t, 2))
            elif size.shape != (n, t, 2):
                raise ValueError(f"box_size must be [N, 2] or [N, T, 2], got {size.shape}")
        return GroundTruth(
            xy=s[..., 0:2],
            heading=s[..., 2],
            velocity=s[..., 3:5],
            length=size[..., 0],
            width=size[..., 1],
            valid=s[..., 5] > 0.5,
            object_type=np.asarray(object_type),
            object_id=np.arange(n) if object_id is None else np.asarray(object_id),
            scene=np.zeros(n, np.int64) if scene is None else np.asarray(scene),
        )

    @staticmethod
    def from_scenarios(scenarios: Sequence[Scenario]) -> tuple[GroundTruth, I64]:
        """All tracks of ``scenarios`` (scene ``i`` = ``scenarios[i]``) and the ``[K]`` indices
        (into the returned tracks) of every ``tracks_to_predict`` entry, in scenario order."""
        parts: list[GroundTruth] = []
        targets: list[I64] = []
        offset = 0
        for i, scn in enumerate(scenarios):
            tr = scn.tracks
            n = tr.num_tracks
            if parts and tr.num_steps != parts[0].num_steps:
                raise ValueError(
                    f"scenario {scn.scenario_id} has {tr.num_steps} steps, "
                    f"{scenarios[0].scenario_id} has {parts[0].num_steps}"
                )
            parts.append(
                GroundTruth(
                    xy=tr.xy(),
                    heading=tr.heading.astype(np.float64),
                    velocity=np.stack([tr.velocity_x, tr.velocity_y], axis=-1).astype(np.float64),
                    length=tr.length.astype(np.float64),
                    width=tr.width.astype(np.float64),
                    valid=tr.valid,
                    object_type=tr.object_type,
                    object_id=tr.object_id,
                    scene=np.full(n, i, np.int64),
                )
            )
            ttp = np.asarray(scn.tracks_to_predict, dtype=np.int64)
            if ttp.size and (ttp.min() < 0 or ttp.max() >= n):
                raise ValueError(
                    f"scenario {scn.scenario_id}: tracks_to_predict index out of range [0, {n})"
                )
            targets.append(ttp + offset)
            offset += n
        if not parts:
            raise ValueError("no scenarios given")
        return concat_ground_truth(parts), np.concatenate(targets).astype(np.int64)


def concat_ground_truth(parts: Sequence[GroundTruth]) -> GroundTruth:
    """Concatenate ground truths along tracks (scene indices are kept as given)."""
    return GroundTruth(
        **{
            name: np.concatenate([getattr(p, name) for p in parts])
            for name in (
                "xy",
                "heading",
                "velocity",
                "length",
                "width",
                "valid",
                "object_type",
                "object_id",
                "scene",
            )
        }  # fmt: skip
    )


# --------------------------------------------------------------------------- per object


@dataclass(frozen=True)
class ObjectMetrics:
    """Per-object (or per joint group) measurements; NaN where the official code takes none.

    ``K`` rows: objects (marginal) or groups of agents (joint, :func:`joint_metrics`).
    ``object_type`` ``[K]``; ``min_ade``, ``min_fde``, ``miss``, ``overlap`` ``[K, H]`` float64
    (``miss``/``overlap`` are 0/1); ``trajectory_type`` ``[K]`` int8 (:class:`TrajectoryType`,
    -1 when unclassifiable); ``true_positive`` ``[K, H, M]`` bool (mode within the scaled
    thresholds, for every agent); ``measured`` ``[K, H]`` bool (ground truth of every agent
    valid at the measurement step);
    ``confidence`` ``[K, M]`` float64 and ``mode_valid`` ``[K, M]`` bool (padded to
    ``max_predictions`` modes).
    """

    object_type: npt.NDArray[np.int8]
    min_ade: F64
    min_fde: F64
    miss: F64
    overlap: F64
    trajectory_type: npt.NDArray[np.int8]
    true_positive: B
    measured: B
    confidence: F64
    mode_valid: B

    @property
    def num_objects(self) -> int:
        return int(self.object_type.shape[0])

    @staticmethod
    def concat(parts: Sequence[ObjectMetrics]) -> ObjectMetrics:
        if not parts:
            raise ValueError("nothing to concatenate")
        return ObjectMetrics(
            **{
                f: np.concatenate([getattr(p, f) for p in parts])
                for f in ObjectMetrics.__dataclass_fields__
            }
        )


def _classify_tracks(gt: GroundTruth, idx: I64, current: int) -> npt.NDArray[np.int8]:
    """``ClassifyTrack`` for tracks ``idx``: ``[K]`` :class:`TrajectoryType` or -1."""
    valid = gt.valid[idx]
    k, t = valid.shape
    future = valid[:, current + 1 :]
    has_future = future.any(axis=1)
    # last valid index after the current step
    last = t - 1 - np.argmax(future[:, ::-1], axis=1)
    ok = has_future & valid[:, current]
    rows = np.arange(k)
    start_xy = gt.xy[idx, current]
    end_xy = gt.xy[idx[rows], last]
    delta = end_xy - start_xy
    disp = np.hypot(delta[:, 0], delta[:, 1])
    h0 = gt.heading[idx, current]
    dh = _wrap(gt.heading[idx[rows], last] - h0)
    c, s = np.cos(h0), np.sin(h0)
    dx = c * delta[:, 0] + s * delta[:, 1]
    dy = -s * delta[:, 0] + c * delta[:, 1]
    v0 = np.hypot(*gt.velocity[idx, current].T)
    v1 = np.hypot(*gt.velocity[idx[rows], last].T)
    vmax = np.maximum(v0, v1)
    out = np.where(dx < 0.0, TrajectoryType.LEFT_U_TURN, TrajectoryType.LEFT_TURN)
    out = np.where(
        dy < 0, np.where(dx < 0.0, TrajectoryType.RIGHT_U_TURN, TrajectoryType.RIGHT_TURN), out
    )
    straight = np.where(
        np.abs(dy) < 2.5,
        TrajectoryType.STRAIGHT,
        np.where(dy < 0, TrajectoryType.STRAIGHT_RIGHT, TrajectoryType.STRAIGHT_LEFT),
    )
    out = np.where(np.abs(dh) < math.pi / 6.0, straight, out)
    out = np.where((vmax < 2.0) & (disp < 3.0), TrajectoryType.STATIONARY, out)
    return np.where(ok, out, -1).astype(np.int8)


def _wrap(a: F64) -> F64:
    return (a + np.pi) % (2.0 * np.pi) - np.pi


def trajectory_headings(traj: F64) -> F64:
    """``[..., S, 2]`` -> ``[..., S]`` box headings from predicted positions
    (``PredictionToPolygon``): first/last step from the adjacent segment, otherwise the circular
    mean of the incoming and outgoing segment directions."""
    seg = np.diff(traj, axis=-2)  # [..., S-1, 2]
    ang = np.arctan2(seg[..., 1], seg[..., 0])  # [..., S-1]
    s = traj.shape[-2]
    out = np.empty(traj.shape[:-1])
    out[..., 0] = ang[..., 0]
    out[..., s - 1] = ang[..., s - 2]
    if s > 2:
        a, b = ang[..., 1:], ang[..., :-1]  # next segment, previous segment
        out[..., 1 : s - 1] = np.arctan2(np.sin(a) + np.sin(b), np.cos(a) + np.cos(b))
    return out


def boxes_overlap(
    center_a: F64, heading_a: F64, size_a: F64, center_b: F64, heading_b: F64, size_b: F64
) -> B:
    """Oriented boxes with positive intersection area (separating-axis test, broadcasting).

    ``center_*`` ``[..., 2]``, ``heading_*`` ``[...]``, ``size_*`` ``[..., 2]`` (length along the
    heading, width). Touching boxes and degenerate (zero-size) boxes do not overlap.
    """
    dx = center_b[..., 0] - center_a[..., 0]
    dy = center_b[..., 1] - center_a[..., 1]
    ca, sa = np.cos(heading_a), np.sin(heading_a)
    cb, sb = np.cos(heading_b), np.sin(heading_b)
    la, wa = 0.5 * size_a[..., 0], 0.5 * size_a[..., 1]
    lb, wb = 0.5 * size_b[..., 0], 0.5 * size_b[..., 1]
    # |cos| and |sin| of the relative heading give every cross projection of the two frames
    c = np.abs(ca * cb + sa * sb)
    s = np.abs(sa * cb - ca * sb)
    # axes of A: its heading (u_a) and its normal (v_a); then those of B
    sep = np.abs(dx * ca + dy * sa) >= la + lb * c + wb * s
    sep |= np.abs(-dx * sa + dy * ca) >= wa + lb * s + wb * c
    sep |= np.abs(dx * cb + dy * sb) >= lb + la * c + wa * s
    sep |= np.abs(-dx * sb + dy * cb) >= wb + la * s + wa * c
    # a box without area (a point or a segment) has no positive intersection area
    sep |= (la <= 0) | (wa <= 0) | (lb <= 0) | (wb <= 0)
    return np.asarray(~sep)


def _overlap_per_step(top: F64, gt: GroundTruth, targets: I64, config: MetricsConfig) -> B:
    """``[K, S]``: the top trajectory's box overlaps another valid object's box at the step.

    Pairs are first screened with the boxes' circumscribed circles; only the close ones get the
    separating-axis test."""
    steps = config.prediction_track_steps
    cur = config.track_history_samples
    k, ns = targets.shape[0], steps.shape[0]
    out = np.zeros((k, ns), dtype=bool)
    if k == 0:
        return out
    heading = trajectory_headings(top)  # [K, S]
    # the step's state as it is, valid or not (``PredictionToPolygon``): an invalid state's
    # size is whatever the data holds there (0 x 0 in WOMD for most), so it rarely overlaps
    size = np.stack([gt.length[targets][:, steps], gt.width[targets][:, steps]], -1)  # [K, S, 2]
    rad = 0.5 * np.hypot(size[..., 0], size[..., 1])  # [K, S]
    present = gt.valid[:, cur]
    tscene = gt.scene[targets]
    order = np.argsort(tscene, kind="stable")
    bounds = np.flatnonzero(np.diff(tscene[order])) + 1
    for ks in np.split(order, bounds):
        sc = tscene[ks[0]]
        others = np.nonzero((gt.scene == sc) & present)[0]
        if others.size == 0:
            continue
        o_xy = gt.xy[others][:, steps]  # [No, S, 2]
        o_size = np.stack([gt.length[others][:, steps], gt.width[others][:, steps]], -1)
        o_rad = 0.5 * np.hypot(o_size[..., 0], o_size[..., 1])
        o_ok = gt.valid[others][:, steps]  # [No, S]
        d = top[ks][:, None] - o_xy[None]  # [Ks, No, S, 2]
        near = (d[..., 0] ** 2 + d[..., 1] ** 2) < (rad[ks][:, None] + o_rad[None]) ** 2
        near &= o_ok[None]
        near &= (gt.object_id[others][None, :] != gt.object_id[targets[ks]][:, None])[..., None]
        a, o, st = np.nonzero(near)
        if a.size == 0:
            continue
        hit = boxes_overlap(
            top[ks[a], st], heading[ks[a], st], size[ks[a], st],
            o_xy[o, st], gt.heading[others[o], steps[st]], o_size[o, st],
        )  # fmt: skip
        out[ks[a[hit]], st[hit]] = True
    return out


def top_modes(
    pred_trajectory: npt.ArrayLike, pred_score: npt.ArrayLike, k: int = 1
) -> tuple[F64, F64]:
    """The ``k`` highest-scored modes of every object, best first: ``([K, k, T, 2], [K, k])``.

    ``pred_trajectory`` ``[K, M, T, 2]``, ``pred_score`` ``[K, M]`` (any real scores; ties keep
    the mode order). Scoring the result with ``k = 1`` gives the most-likely-mode ADE, FDE and
    miss rate (a diagnostic next to the official best-of-``M`` metrics, which it leaves
    untouched: it only selects modes before them).
    """
    traj = np.asarray(pred_trajectory, dtype=np.float64)
    score = np.asarray(pred_score, dtype=np.float64)
    if traj.ndim != 4 or score.shape != traj.shape[:2]:
        raise ValueError(
            f"top_modes: need trajectories [K, M, T, 2] and scores [K, M], got "
            f"{traj.shape} and {score.shape}"
        )
    if not 1 <= k <= traj.shape[1]:
        raise ValueError(f"top_modes: k must be in 1..{traj.shape[1]}, got {k}")
    order = np.argsort(-score, axis=1, kind="stable")[:, :k]  # [K, k]
    rows = np.arange(traj.shape[0])[:, None]
    return traj[rows, order], score[rows, order]


def _check_scores(score: npt.ArrayLike | None, g: int, m_all: int) -> F64:
    if score is None:
        return np.ones((g, m_all))
    out = np.asarray(score, dtype=np.float64)
    if out.shape != (g, m_all):
        raise ValueError(f"pred_score must have shape [{g}, {m_all}], got {out.shape}")
    if not np.all(np.isfinite(out)) or np.any(out < 0):
        raise ValueError("pred_score must be finite and non-negative (confidences)")
    return out


def _at_2hz(pred_trajectory: npt.ArrayLike, leading: str, config: MetricsConfig) -> F64:
    """``pred_trajectory`` at the 16 metric steps; ValueError unless it is
    ``[<leading>, steps, 2]`` (``leading`` e.g. ``"K, M"``)."""
    traj = subsample_to_2hz(pred_trajectory, config)
    if traj.ndim != leading.count(",") + 3:
        raise ValueError(f"pred_trajectory must be [{leading}, steps, 2], got {traj.shape}")
    return traj


def object_metrics(
    pred_trajectory: npt.ArrayLike,
    pred_score: npt.ArrayLike | None,
    gt: GroundTruth,
    targets: npt.ArrayLike,
    config: MetricsConfig = MetricsConfig(),
) -> ObjectMetrics:
    """Per-object (marginal, Motion Prediction) measurements for ``K`` predicted objects.

    ``pred_trajectory`` ``[K, M, 80 | 16, 2]`` global positions (80: 10 Hz future steps 11..90,
    subsampled at ``4::5``; 16: steps 15, 20, ..., 90); only the first ``max_predictions`` modes
    in the order given count. ``pred_score`` ``[K, M]`` finite non-negative confidences or None
    (uniform). ``targets`` ``[K]`` index of each object's track in ``gt``.
    """
    traj = _at_2hz(pred_trajectory, "K, M", config)
    tgt = np.asarray(targets, dtype=np.int64)
    if tgt.shape != traj.shape[:1]:
        raise ValueError(f"targets must have shape [{traj.shape[0]}], got {tgt.shape}")
    return group_metrics(traj[:, :, None], pred_score, gt, tgt[:, None], config)


def joint_metrics(
    pred_trajectory: npt.ArrayLike,
    pred_score: npt.ArrayLike | None,
    gt: GroundTruth,
    targets: npt.ArrayLike,
    config: MetricsConfig = MetricsConfig(),
) -> ObjectMetrics:
    """Joint (Interaction Prediction) measurements for ``G`` groups of ``A`` agents.

    ``pred_trajectory`` ``[G, M, A, 80 | 16, 2]`` (mode ``m`` of group ``g`` is one joint
    future of its ``A`` agents), ``pred_score`` ``[G, M]`` or None, ``targets`` ``[G, A]`` track
    indices. Rows of the result are groups (see :func:`group_metrics`).
    """
    traj = _at_2hz(pred_trajectory, "G, M, A", config)
    return group_metrics(traj, pred_score, gt, targets, config)


def group_metrics(
    pred_trajectory: npt.ArrayLike,
    pred_score: npt.ArrayLike | None,
    gt: GroundTruth,
    targets: npt.ArrayLike,
    config: MetricsConfig = MetricsConfig(),
) -> ObjectMetrics:
    """Measurements of ``G`` prediction groups (``MultimodalPrediction``) of ``A`` agents each.

    ``pred_trajectory`` ``[G, M, A, 16, 2]`` global, ``targets`` ``[G, A]``. As in
    ``motion_metrics.cc``: a mode's displacement is the mean over its agents (none when any agent
    lacks valid ground truth), minADE/minFDE the minimum over the first ``max_predictions``
    modes; a mode matches when every agent is within its scaled thresholds; the overlap is that
    of any agent of the top-confidence mode; the group's object type and mAP bucket are the
    highest-priority ones among its agents. ``A = 1`` is the marginal case.
    """
    traj = np.asarray(pred_trajectory, dtype=np.float64)
    tgt = np.asarray(targets, dtype=np.int64)
    if traj.ndim != 5 or traj.shape[-2:] != (config.num_prediction_steps, 2):
        raise ValueError(
            f"pred_trajectory must be [G, M, A, {config.num_prediction_steps}, 2], got {traj.shape}"
        )
    g, m_all, a = traj.shape[:3]
    if tgt.shape != (g, a):
        raise ValueError(f"targets must have shape [{g}, {a}], got {tgt.shape}")
    if g and (tgt.min() < 0 or tgt.max() >= gt.num_tracks):
        raise ValueError(f"targets index out of range [0, {gt.num_tracks})")
    if gt.num_steps != config.num_track_steps:
        raise ValueError(
            f"ground truth has {gt.num_steps} steps; metrics need {config.num_track_steps} "
            "(history, current and future: the test split has no futures)"
        )
    if m_all < 1 or a < 1:
        raise ValueError("pred_trajectory has no modes or no agents")
    if not np.all(np.isfinite(traj)):
        raise ValueError("pred_trajectory contains non-finite values")
    score = _check_scores(pred_score, g, m_all)
    mm = config.max_predictions
    m = min(m_all, mm)
    traj, score = traj[:, :m], score[:, :m]

    steps = config.prediction_track_steps
    gval = gt.valid[tgt][:, :, steps]  # [G, A, S]
    err = traj - gt.xy[tgt][:, :, steps][:, None]  # [G, M, A, S, 2]
    dist = np.hypot(err[..., 0], err[..., 1])  # [G, M, A, S]
    speed = np.nan_to_num(
        np.hypot(*np.moveaxis(gt.velocity[tgt, config.track_history_samples], -1, 0))
    )
    scale = speed_scale(speed, config)[:, None]  # [G, 1, A]
    gh = gt.heading[tgt][:, :, steps]  # [G, A, S]

    nh = len(config.step_configurations)
    ade = np.full((g, nh), np.nan)
    fde = np.full((g, nh), np.nan)
    miss = np.full((g, nh), np.nan)
    tp = np.zeros((g, nh, mm), dtype=bool)
    measured = np.zeros((g, nh), dtype=bool)
    for h, sc in enumerate(config.step_configurations):
        j = sc.measurement_step
        mask = gval[:, :, : j + 1]  # [G, A, j+1]
        cnt = mask.sum(-1)  # [G, A]
        with np.errstate(invalid="ignore", divide="ignore"):
            agent_ade = np.where(mask[:, None], dist[..., : j + 1], 0.0).sum(-1) / cnt[:, None]
        ade[:, h] = np.where((cnt > 0).all(1), agent_ade.mean(-1).min(1), np.nan)
        ok: B = np.asarray(gval[:, :, j].all(1))  # [G]: every agent valid at the step
        measured[:, h] = ok
        fde[:, h] = np.where(ok, dist[..., j].mean(-1).min(1), np.nan)
        c, s = np.cos(gh[:, None, :, j]), np.sin(gh[:, None, :, j])  # [G, 1, A]
        ex, ey = err[..., j, 0], err[..., j, 1]  # [G, M, A]
        lon = (c * ex + s * ey) / scale
        lat = (-s * ex + c * ey) / scale
        within: B = np.asarray(
            (np.abs(lat) <= sc.lateral_miss_threshold)
            & (np.abs(lon) <= sc.longitudinal_miss_threshold)
        )
        hit: B = np.asarray(within.all(-1))  # [G, M]: every agent within
        tp[:, h, :m] = hit & ok[:, None]
        miss[:, h] = np.where(ok, (~hit.any(axis=1)).astype(np.float64), np.nan)

    # overlap: highest normalised confidence among the first K modes (ties: the first)
    total = score.sum(axis=1, keepdims=True)
    norm = np.where(total > 0, score / np.where(total > 0, total, 1.0), 1.0 / m)
    top = traj[np.arange(g), np.argmax(norm, axis=1)]  # [G, A, S, 2]
    per_agent = _overlap_per_step(top.reshape(g * a, *top.shape[2:]), gt, tgt.reshape(-1), config)
    ov_step: B = np.asarray(per_agent.reshape(g, a, -1).any(1))  # [G, S]
    ov_cum = np.logical_or.accumulate(ov_step, axis=1) if g else ov_step
    overlap = ov_cum[:, [sc.measurement_step for sc in config.step_configurations]]

    conf = np.zeros((g, mm))
    conf[:, :m] = score
    mode_valid = np.zeros((g, mm), dtype=bool)
    mode_valid[:, :m] = True
    return ObjectMetrics(
        object_type=_group_object_type(gt.object_type[tgt]),
        min_ade=ade,
        min_fde=fde,
        miss=miss,
        overlap=overlap.astype(np.float64).reshape(g, nh),
        trajectory_type=_group_trajectory_type(
            _classify_tracks(gt, tgt.reshape(-1), config.track_history_samples).reshape(g, a)
        ),
        true_positive=tp,
        measured=measured,
        confidence=conf,
        mode_valid=mode_valid,
    )


def _group_object_type(types: npt.NDArray[np.int8]) -> npt.NDArray[np.int8]:
    """``[G, A]`` WOMD type codes -> ``[G]`` the highest-priority type of each group
    (``GetObjectTypePriority``: unset < other < vehicle < pedestrian < cyclist)."""
    prio = OBJECT_TYPE_PRIORITY[types.astype(np.int64)]
    return np.take_along_axis(types, prio.argmax(1)[:, None], 1)[:, 0].astype(np.int8)


def _group_trajectory_type(types: npt.NDArray[np.int8]) -> npt.NDArray[np.int8]:
    """``[G, A]`` :class:`TrajectoryType` (-1: unclassifiable) -> ``[G]`` the highest-priority
    classifiable type (``GetTrajectoryTypePriority``), -1 when no agent is classifiable."""
    t = types.astype(np.int64)
    prio = np.where(t >= 0, TRAJECTORY_TYPE_PRIORITY[np.maximum(t, 0)], -1)
    best = np.take_along_axis(t, prio.argmax(1)[:, None], 1)[:, 0]
    return np.where(prio.max(1) >= 0, best, -1).astype(np.int8)


# --------------------------------------------------------------------------- mAP


def average_precision(confidence: F64, true_positive: B, num_gt: int) -> float:
    """Area under the precision/recall curve as ``ComputeMeanAveragePrecision`` computes it.

    Samples are sorted by confidence (descending), false positives first on ties; the area sums
    ``precision * d(recall)`` over the points whose precision exceeds every later precision.
    """
    n = confidence.shape[0]
    if n == 0 or num_gt <= 0:
        return 0.0
    order = np.lexsort((true_positive.astype(np.int8), -confidence))
    tps = np.cumsum(true_positive[order].astype(np.float64))
    precision = tps / np.arange(1, n + 1)
    recall = tps / num_gt
    # suffix maximum of precision strictly after each index
    later = np.maximum.accumulate(precision[::-1])[::-1]
    later_excl = np.append(later[1:], -np.inf)
    rec_pts = np.nonzero(precision > later_excl)[0]  # increasing; always holds the last index
    p = precision[rec_pts]
    r = recall[rec_pts]
    area = r[0] * p[0] + np.sum(p[1:] * (r[1:] - r[:-1]))
    return float(area)


def _mean_average_precision(om: ObjectMetrics, sel: B, h: int, soft: bool = False) -> float:
    """Bucketed mAP (``ComputeMapMetric``) over the objects ``sel`` at horizon ``h``.

    Modes are taken in descending confidence; after an object's first true positive, later
    matching modes count as false positives (mAP) or are left out (``soft``: Soft mAP, the
    ``use_soft_mean_average_precision`` branch of ``ComputeMeanAveragePrecision``).
    """
    take = sel & om.measured[:, h] & (om.trajectory_type >= 0)
    if not take.any():
        return math.nan
    ttype = om.trajectory_type[take].astype(np.int64)
    ttype = np.where(ttype == TrajectoryType.RIGHT_U_TURN, TrajectoryType.RIGHT_TURN, ttype)
    conf = om.confidence[take]
    valid = om.mode_valid[take]
    tp = om.true_positive[take, h]
    # modes in descending confidence; equal confidences give the same samples in any order
    order = np.argsort(-np.where(valid, conf, -np.inf), axis=1, kind="stable")
    conf_s = np.take_along_axis(conf, order, 1)
    tp_s = np.take_along_axis(tp, order, 1)
    valid_s = np.take_along_axis(valid, order, 1)
    first_tp = tp_s & (np.cumsum(tp_s, axis=1) == 1)
    if soft:
        valid_s = valid_s & ~(tp_s & ~first_tp)
    aps = []
    for b in range(NUM_TRAJECTORY_TYPES):
        rows = ttype == b
        if not rows.any():
            continue
        v = valid_s[rows]
        aps.append(average_precision(conf_s[rows][v], first_tp[rows][v], int(rows.sum())))
    return float(np.mean(aps)) if aps else math.nan


# --------------------------------------------------------------------------- results


@dataclass(frozen=True)
class MetricsRow:
    """Metrics of one object type (or ``"ALL"`` averaged) at one horizon. NaN: no measurement."""

    object_type: str
    horizon_s: int
    measurement_step: int
    min_ade: float
    min_fde: float
    miss_rate: float
    overlap_rate: float
    mean_average_precision: float
    soft_mean_average_precision: float
    num_objects: int


@dataclass(frozen=True)
class MetricsSummary:
    """Averages over the (type, horizon) cells that have a measurement (leaderboard style)."""

    min_ade: float
    min_fde: float
    miss_rate: float
    overlap_rate: float
    mean_average_precision: float
    soft_mean_average_precision: float


@dataclass(frozen=True)
class MotionMetrics:
    """Per type and horizon values (``rows``), per-horizon averages over types
    (``by_horizon``, type ``"ALL"``) and the overall average over types and horizons."""

    rows: tuple[MetricsRow, ...]
    by_horizon: tuple[MetricsRow, ...]
    average: MetricsSummary
    num_objects: int
    num_skipped_type: int = 0
    config: MetricsConfig = field(default_factory=MetricsConfig)
    #: rows are joint predictions of agent pairs (Interaction Prediction), not single objects
    joint: bool = False

    def get(self, object_type: str | ObjectType, horizon_s: int) -> MetricsRow:
        name = object_type.name if isinstance(object_type, ObjectType) else object_type
        for row in (*self.rows, *self.by_horizon):
            if row.object_type == name and row.horizon_s == horizon_s:
                return row
        raise KeyError(f"no metrics for type {name} at {horizon_s} s")

    def to_dict(self) -> dict[str, Any]:
        def clean(d: dict[str, Any]) -> dict[str, Any]:
            return {
                k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in d.items()
            }

        return {
            "average": clean(asdict(self.average)),
            "by_horizon": [clean(asdict(r)) for r in self.by_horizon],
            "by_type": [clean(asdict(r)) for r in self.rows],
            "num_objects": self.num_objects,
            "num_skipped_type": self.num_skipped_type,
            "prediction": "joint" if self.joint else "marginal",
            "definition": "WOMD motion metrics (official challenge config), see docs/metrics.md",
        }

    def to_json(self, indent: int = 2) -> str:
        return json.dumps(self.to_dict(), indent=indent)

    def table(self, title: str = "WOMD motion metrics") -> Table:
        from rich import box
        from rich.table import Table

        # compact borders: nine columns still fit an 80-character terminal
        tab = Table(title=title, box=box.SIMPLE_HEAD, pad_edge=False)
        tab.add_column("type", justify="left", no_wrap=True, min_width=10)
        for col in ("t", "n", "minADE", "minFDE", "MR", "OR", "mAP", "Soft mAP"):
            tab.add_column(col, justify="right", no_wrap=True)

        def fmt(v: float) -> str:
            return "-" if math.isnan(v) else f"{v:.4f}"

        for r in (*self.rows, *self.by_horizon):
            tab.add_row(
                r.object_type, f"{r.horizon_s} s", str(r.num_objects), fmt(r.min_ade),
                fmt(r.min_fde), fmt(r.miss_rate), fmt(r.overlap_rate),
                fmt(r.mean_average_precision), fmt(r.soft_mean_average_precision),
            )  # fmt: skip
        a = self.average
        tab.add_row(
            "AVERAGE", "all", str(self.num_objects), fmt(a.min_ade), fmt(a.min_fde),
            fmt(a.miss_rate), fmt(a.overlap_rate), fmt(a.mean_average_precision),
            fmt(a.soft_mean_average_precision), style="bold",
        )  # fmt: skip
        return tab


def _nanmean(values: Iterable[float]) -> float:
    v = [x for x in values if not math.isnan(x)]
    return float(np.mean(v)) if v else math.nan


def aggregate(
    om: ObjectMetrics,
    config: MetricsConfig = MetricsConfig(),
    with_map: bool = True,
    joint: bool = False,
) -> MotionMetrics:
    """Means per object type and horizon (``Accumulator::Mean`` over measured objects), then
    averages over types and horizons of the cells that hold measurements."""
    rows: list[MetricsRow] = []
    in_eval = np.isin(om.object_type, [int(t) for t in EVAL_TYPES])
    for t in EVAL_TYPES:
        sel = om.object_type == int(t)
        if not sel.any():
            continue
        for h, sc in enumerate(config.step_configurations):

            def mean(a: F64, sel: B = sel) -> float:
                x = a[sel]
                x = x[~np.isnan(x)]
                return float(x.mean()) if x.size else math.nan

            rows.append(
                MetricsRow(
                    object_type=t.name,
                    horizon_s=config.horizons_s[h],
                    measurement_step=sc.measurement_step,
                    min_ade=mean(om.min_ade[:, h]),
                    min_fde=mean(om.min_fde[:, h]),
                    miss_rate=mean(om.miss[:, h]),
                    overlap_rate=mean(om.overlap[:, h]),
                    mean_average_precision=(
                        _mean_average_precision(om, sel, h) if with_map else math.nan
                    ),
                    soft_mean_average_precision=(
                        _mean_average_precision(om, sel, h, soft=True) if with_map else math.nan
                    ),
                    num_objects=int((sel & ~np.isnan(om.min_fde[:, h])).sum()),
                )
            )
    by_h: list[MetricsRow] = []
    for h, sc in enumerate(config.step_configurations):
        cell = [r for r in rows if r.measurement_step == sc.measurement_step]
        by_h.append(
            MetricsRow(
                object_type="ALL",
                horizon_s=config.horizons_s[h],
                measurement_step=sc.measurement_step,
                num_objects=sum(r.num_objects for r in cell),
                **{n: _nanmean(getattr(r, n) for r in cell) for n in METRIC_NAMES},
            )
        )
    average = MetricsSummary(**{n: _nanmean(getattr(r, n) for r in rows) for n in METRIC_NAMES})
    return MotionMetrics(
        rows=tuple(rows),
        by_horizon=tuple(by_h),
        average=average,
        num_objects=int(in_eval.sum()),
        num_skipped_type=int((~in_eval).sum()),
        config=config,
        joint=joint,
    )


def compute_motion_metrics(
    pred_trajectory: npt.ArrayLike,
    pred_score: npt.ArrayLike | None,
    gt: GroundTruth,
    targets: npt.ArrayLike,
    config: MetricsConfig = MetricsConfig(),
    with_map: bool = True,
) -> MotionMetrics:
    """:func:`object_metrics` then :func:`aggregate` (see those for shapes)."""
    return aggregate(
        object_metrics(pred_trajectory, pred_score, gt, targets, config), config, with_map
    )
