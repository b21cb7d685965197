"""The WOMD motion challenge submission: a binary ``MotionChallengeSubmission`` proto.

Schema: :mod:`sparmodel.proto.motion_submission_pb2`, our own copy of the public field list of
``waymo_open_dataset/protos/motion_submission.proto`` (same names, numbers and types, so the
bytes are what the evaluation server reads). Every ``tracks_to_predict`` entry of every scenario
gets at most 6 scored trajectories of 16 points (steps 15, 20, ..., 90, global ``center_x`` /
``center_y``), keyed by the track's object id. :func:`write_submission` validates the header and
the coverage first and refuses to write (naming what is missing) when anything is wrong.

The server accepts the file as is or several such files packed in a ``.tar.gz``; this module
writes one file.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from womd_io.atomic import atomic_write_bytes

from sparmodel.predictions import STEPS_2HZ, Predictions
from sparmodel.proto import motion_submission_pb2 as pb

MAX_TRAJECTORIES = 6
INT32_MIN, INT32_MAX = -(2**31), 2**31 - 1
#: ``num_model_parameters``: an integer followed by a multiplier suffix, e.g. "3200K"
_NUM_PARAMS_RE = re.compile(r"^[0-9]+[KMBT]$")


class SubmissionError(ValueError):
    """A submission that would be rejected: the message names every problem found."""


def format_num_parameters(n: int) -> str:
    """Parameter count in the form the challenge asks for: ``3_200_000 -> "3200K"``.

    Rounded to the nearest thousand (at least ``"1K"``); counts of ten billion and more use M.
    """
    if n < 0:
        raise ValueError("parameter count must be non-negative")
    if n >= 10_000_000_000:
        return f"{round(n / 1_000_000)}M"
    return f"{max(1, round(n / 1000))}K"


@dataclass(frozen=True)
class SubmissionHeader:
    """The header fields of ``MotionChallengeSubmission`` (required ones validated)."""

    account_name: str
    unique_method_name: str
    authors: tuple[str, ...]
    affiliation: str
    num_model_parameters: str
    description: str = ""
    method_link: str = ""
    uses_lidar_data: bool = False
    uses_camera_data: bool = False
    uses_public_model_pretraining: bool = False
    public_model_names: tuple[str, ...] = ()
    submission_type: int = pb.MotionChallengeSubmission.MOTION_PREDICTION

    def __post_init__(self) -> None:
        object.__setattr__(self, "authors", tuple(self.authors))
        object.__setattr__(self, "public_model_names", tuple(self.public_model_names))
        problems = []
        if not self.account_name.strip():
            problems.append("account_name (the email registered at waymo.com/open) is empty")
        if not self.unique_method_name.strip():
            problems.append("unique_method_name is empty")
        if not self.authors or not all(a.strip() for a in self.authors):
            problems.append("authors must list at least one non-empty name")
        if not self.affiliation.strip():
            problems.append("affiliation is empty")
        if not _NUM_PARAMS_RE.match(self.num_model_parameters):
            problems.append(
                f"num_model_parameters {self.num_model_parameters!r} must be an integer followed "
                "by K, M, B or T (e.g. '3200K')"
            )
        if self.submission_type != pb.MotionChallengeSubmission.MOTION_PREDICTION:
            problems.append("submission_type must be MOTION_PREDICTION")
        if self.uses_public_model_pretraining and not self.public_model_names:
            problems.append("uses_public_model_pretraining is set but public_model_names is empty")
        if problems:
            raise SubmissionError("invalid submission header: " + "; ".join(problems))


@dataclass(frozen=True)
class CoverageReport:
    """What a set of predictions lacks against the required ``tracks_to_predict``."""

    missing_scenarios: tuple[str, ...] = ()
    missing_objects: tuple[tuple[str, int], ...] = ()
    extra_objects: tuple[tuple[str, int], ...] = ()
    problems: tuple[str, ...] = field(default=())

    @property
    def ok(self) -> bool:
        return not (
            self.missing_scenarios or self.missing_objects or self.extra_objects or self.problems
        )

    def message(self, limit: int = 20) -> str:
        parts = []

        def show(items: Sequence[object]) -> str:
            s = ", ".join(map(str, items[:limit]))
            return s + (f", ... ({len(items)} in all)" if len(items) > limit else "")

        if self.missing_scenarios:
            parts.append(f"missing scenarios: {show(self.missing_scenarios)}")
        if self.missing_objects:
            parts.append(f"missing (scenario, object_id): {show(self.missing_objects)}")
        if self.extra_objects:
            parts.append(
                f"objects not in tracks_to_predict (scenario, object_id): {show(self.extra_objects)}"
            )
        parts.extend(self.problems)
        return "; ".join(parts)


def check_coverage(preds: Predictions, required: Mapping[str, Sequence[int]]) -> CoverageReport:
    """Compare predicted (scenario, object) pairs with ``required`` (scenario id -> the object
    ids of its ``tracks_to_predict``); also flags duplicates and ids outside int32."""
    have: dict[str, set[int]] = {}
    dup: list[tuple[str, int]] = []
    for s, o in preds.keys():
        objs = have.setdefault(s, set())
        if o in objs:
            dup.append((s, o))
        objs.add(o)
    missing_s = tuple(sorted(s for s in required if s not in have and len(required[s])))
    missing_o = tuple(
        (s, int(o)) for s in sorted(required) if s in have for o in required[s] if o not in have[s]
    )
    extra = tuple(
        (s, o)
        for s in sorted(have)
        for o in sorted(have[s])
        if s not in required or o not in set(int(x) for x in required[s])
    )
    problems = []
    if dup:
        problems.append(f"duplicate predictions for (scenario, object_id): {dup[:20]}")
    bad = [(s, o) for s, o in preds.keys() if not INT32_MIN <= o <= INT32_MAX]
    if bad:
        problems.append(f"object ids outside int32: {bad[:20]}")
    return CoverageReport(missing_s, missing_o, extra, tuple(problems))


def build_submission(
    preds: Predictions, header: SubmissionHeader, required: Mapping[str, Sequence[int]]
) -> pb.MotionChallengeSubmission:
    """Validated ``MotionChallengeSubmission``: one ``ChallengeScenarioPredictions`` per required
    scenario (in sorted order), its objects in ``tracks_to_predict`` order, the first 6 modes."""
    report = check_coverage(preds, required)
    if not report.ok:
        raise SubmissionError("submission does not cover tracks_to_predict: " + report.message())
    p2 = preds.to_2hz()
    if preds.num_modes < 1:
        raise SubmissionError("predictions have no modes")
    if not np.all(np.isfinite(p2.scores)):
        raise SubmissionError("scores contain non-finite values")
    xy = p2.trajectories.astype(np.float32)
    if not np.all(np.isfinite(xy)):
        raise SubmissionError("trajectories do not fit float32")
    m = min(p2.num_modes, MAX_TRAJECTORIES)
    index = {key: i for i, key in enumerate(p2.keys())}
    sub = pb.MotionChallengeSubmission(
        account_name=header.account_name,
        unique_method_name=header.unique_method_name,
        authors=list(header.authors),
        affiliation=header.affiliation,
        description=header.description,
        method_link=header.method_link,
        submission_type=header.submission_type,  # type: ignore[arg-type]
        uses_lidar_data=header.uses_lidar_data,
        uses_camera_data=header.uses_camera_data,
        uses_public_model_pretraining=header.uses_public_model_pretraining,
        public_model_names=list(header.public_model_names),
        num_model_parameters=header.num_model_parameters,
    )
    for sid in sorted(required):
        sp = sub.scenario_predictions.add(scenario_id=sid)
        sp.single_predictions.SetInParent()
        for oid in required[sid]:
            i = index[(sid, int(oid))]
            obj = sp.single_predictions.predictions.add(object_id=int(oid))
            for j in range(m):
                st = obj.trajectories.add(confidence=float(p2.scores[i, j]))
                st.trajectory.center_x.extend(xy[i, j, :, 0].tolist())
                st.trajectory.center_y.extend(xy[i, j, :, 1].tolist())
    return sub


def write_submission(
    path: str | Path,
    preds: Predictions,
    header: SubmissionHeader,
    required: Mapping[str, Sequence[int]],
) -> Path:
    """Validate, then write the binary proto atomically (temporary name, then rename)."""
    data = build_submission(preds, header, required).SerializeToString()
    return atomic_write_bytes(path, data)


def header_from_proto(sub: pb.MotionChallengeSubmission) -> SubmissionHeader:
    return SubmissionHeader(
        account_name=sub.account_name,
        unique_method_name=sub.unique_method_name,
        authors=tuple(sub.authors),
        affiliation=sub.affiliation,
        num_model_parameters=sub.num_model_parameters,
        description=sub.description,
        method_link=sub.method_link,
        uses_lidar_data=sub.uses_lidar_data,
        uses_camera_data=sub.uses_camera_data,
        uses_public_model_pretraining=sub.uses_public_model_pretraining,
        public_model_names=tuple(sub.public_model_names),
        submission_type=sub.submission_type,
    )


def read_submission(path: str | Path) -> tuple[pb.MotionChallengeSubmission, Predictions]:
    """Parse a submission file into the proto and 2 Hz :class:`Predictions`.

    Objects with fewer than the most trajectories are padded by repeating their last trajectory
    with confidence 0 (a padded mode never becomes the top mode and never changes min-over-modes
    metrics; it can add false positives to mAP). Raises ``ValueError`` naming the scenario and
    object of a malformed entry.
    """
    path = Path(path)
    sub = pb.MotionChallengeSubmission()
    try:
        sub.ParseFromString(path.read_bytes())
    except Exception as exc:  # protobuf's DecodeError
        raise ValueError(f"{path}: not a MotionChallengeSubmission proto: {exc}") from exc
    sids: list[str] = []
    oids: list[int] = []
    trajs: list[np.ndarray] = []
    confs: list[np.ndarray] = []
    t = len(STEPS_2HZ)
    for sp in sub.scenario_predictions:
        if sp.WhichOneof("prediction_set") == "joint_prediction":
            raise ValueError(
                f"{path}: scenario {sp.scenario_id} holds joint (interaction) predictions"
            )
        for obj in sp.single_predictions.predictions:
            if len(obj.trajectories) == 0:
                raise ValueError(
                    f"{path}: scenario {sp.scenario_id} object {obj.object_id} has no trajectories"
                )
            tr = obj.trajectories[:MAX_TRAJECTORIES]
            arr = np.empty((len(tr), t, 2))
            for j, st in enumerate(tr):
                cx, cy = st.trajectory.center_x, st.trajectory.center_y
                if len(cx) != t or len(cy) != t:
                    raise ValueError(
                        f"{path}: scenario {sp.scenario_id} object {obj.object_id} trajectory {j} "
                        f"has {len(cx)}/{len(cy)} points, expected {t}"
                    )
                arr[j, :, 0] = cx
                arr[j, :, 1] = cy
            sids.append(sp.scenario_id)
            oids.append(obj.object_id)
            trajs.append(arr)
            confs.append(np.array([st.confidence for st in tr]))
    if not trajs:
        raise ValueError(f"{path}: the submission holds no predictions")
    m = max(a.shape[0] for a in trajs)
    traj = np.zeros((len(trajs), m, t, 2))
    score = np.zeros((len(trajs), m), np.float32)
    for i, (a, c) in enumerate(zip(trajs, confs, strict=True)):
        traj[i, : a.shape[0]] = a
        traj[i, a.shape[0] :] = a[-1]
        score[i, : a.shape[0]] = c
    preds = Predictions(
        scenario_id=tuple(sids),
        object_id=np.asarray(oids, np.int64),
        trajectories=traj,
        scores=score,
        steps=STEPS_2HZ,
    )
    return sub, preds
