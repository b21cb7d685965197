"""The MotionChallengeSubmission proto: wire format, header validation, coverage, round trip."""

from __future__ import annotations

import numpy as np
import pytest
from sparmodel.predictions import STEPS_10HZ, Predictions
from sparmodel.proto import motion_submission_pb2 as pb
from sparmodel.submission import (
    SubmissionError,
    SubmissionHeader,
    build_submission,
    check_coverage,
    format_num_parameters,
    read_submission,
    write_submission,
)

# public field list of waymo_open_dataset/protos/motion_submission.proto
# (waymo-research/waymo-open-dataset @ 22e51efa143667f7e27442e06f6443f1093ea0a9)
PUBLIC_FIELDS = {
    "Trajectory": {"center_x": 2, "center_y": 3},
    "ScoredTrajectory": {"trajectory": 1, "confidence": 2},
    "SingleObjectPrediction": {"object_id": 1, "trajectories": 2},
    "PredictionSet": {"predictions": 1},
    "ObjectTrajectory": {"object_id": 1, "trajectory": 2},
    "ScoredJointTrajectory": {"trajectories": 2, "confidence": 3},
    "JointPrediction": {"joint_trajectories": 1},
    "ChallengeScenarioPredictions": {
        "scenario_id": 1, "single_predictions": 2, "joint_prediction": 3,
    },
    "MotionChallengeSubmission": {
        "scenario_predictions": 1, "submission_type": 2, "account_name": 3,
        "unique_method_name": 4, "authors": 5, "affiliation": 6, "description": 7,
        "method_link": 8, "uses_lidar_data": 9, "uses_camera_data": 10,
        "uses_public_model_pretraining": 11, "num_model_parameters": 12,
        "public_model_names": 13,
    },
}  # fmt: skip

HEADER = SubmissionHeader(
    account_name="me@example.com",
    unique_method_name="SparScene-test",
    authors=("A. Author", "B. Author"),
    affiliation="Somewhere",
    num_model_parameters="3200K",
    description="sparse scene graph",
    method_link="https://example.com",
)


def preds_for(required: dict[str, list[int]], m: int = 8) -> Predictions:
    keys = [(s, o) for s in required for o in required[s]]
    rng = np.random.default_rng(0)
    k = len(keys)
    return Predictions(
        scenario_id=tuple(s for s, _ in keys),
        object_id=np.array([o for _, o in keys]),
        trajectories=rng.normal(size=(k, m, 80, 2)) * 10 + 3000.0,
        scores=rng.random((k, m)).astype(np.float32),
        steps=STEPS_10HZ,
    )


def test_schema_matches_public_wire_format() -> None:
    for msg, fields in PUBLIC_FIELDS.items():
        desc = pb.DESCRIPTOR.message_types_by_name[msg]
        assert {f.name: f.number for f in desc.fields} == fields, msg
    assert pb.DESCRIPTOR.package == "sparmodel.waymo"
    enum = pb.MotionChallengeSubmission.SubmissionType
    assert enum.Value("MOTION_PREDICTION") == 1 and enum.Value("INTERACTION_PREDICTION") == 2
    traj = pb.DESCRIPTOR.message_types_by_name["Trajectory"]
    assert all(f.type == f.TYPE_FLOAT for f in traj.fields)
    # packed floats: tag (2 << 3 | 2) = 0x12, length 8, two little-endian floats
    raw = pb.Trajectory(center_x=[1.0, 2.0]).SerializeToString()
    assert raw == b"\x12\x08" + np.array([1.0, 2.0], "<f4").tobytes()


def test_num_model_parameters_format() -> None:
    assert format_num_parameters(3_200_000) == "3200K"
    assert format_num_parameters(12) == "1K"
    assert format_num_parameters(25_000_000_000) == "25000M"


def test_header_validation_names_every_problem() -> None:
    with pytest.raises(SubmissionError) as exc:
        SubmissionHeader("", "", (), "", "3.2M")
    msg = str(exc.value)
    for part in ("account_name", "unique_method_name", "authors", "affiliation", "'3.2M'"):
        assert part in msg
    with pytest.raises(SubmissionError, match="public_model_names"):
        SubmissionHeader("a@b", "m", ("x",), "y", "1K", uses_public_model_pretraining=True)


def test_build_has_header_16_points_and_at_most_6_modes() -> None:
    required = {"s1": [5, 7], "s0": [3]}
    p = preds_for(required)
    sub = build_submission(p, HEADER, required)
    assert sub.account_name == "me@example.com" and list(sub.authors) == ["A. Author", "B. Author"]
    assert sub.submission_type == pb.MotionChallengeSubmission.MOTION_PREDICTION
    assert sub.num_model_parameters == "3200K" and sub.method_link == "https://example.com"
    assert sub.HasField("uses_lidar_data") and not sub.uses_lidar_data
    assert [s.scenario_id for s in sub.scenario_predictions] == ["s0", "s1"]
    s1 = sub.scenario_predictions[1]
    assert s1.WhichOneof("prediction_set") == "single_predictions"
    assert [o.object_id for o in s1.single_predictions.predictions] == [5, 7]
    obj = s1.single_predictions.predictions[0]
    assert len(obj.trajectories) == 6
    k = p.keys().index(("s1", 5))
    tr = obj.trajectories[2]
    assert tr.confidence == pytest.approx(float(p.scores[k, 2]))
    np.testing.assert_allclose(tr.trajectory.center_x, p.trajectories[k, 2, 4::5, 0], rtol=1e-6)
    np.testing.assert_allclose(tr.trajectory.center_y, p.trajectories[k, 2, 4::5, 1], rtol=1e-6)
    assert len(tr.trajectory.center_x) == 16


def test_refuses_incomplete_coverage_and_names_it(tmp_path) -> None:
    required = {"s0": [1, 2], "s1": [3]}
    p = preds_for({"s0": [1], "s2": [9]})
    rep = check_coverage(p, required)
    assert rep.missing_scenarios == ("s1",)
    assert rep.missing_objects == (("s0", 2),)
    assert rep.extra_objects == (("s2", 9),)
    with pytest.raises(SubmissionError, match=r"missing scenarios: s1.*\('s0', 2\)"):
        write_submission(tmp_path / "sub.bin", p, HEADER, required)
    assert not (tmp_path / "sub.bin").exists()
    big = preds_for({"s0": [2**31]})
    with pytest.raises(SubmissionError, match="int32"):
        build_submission(big, HEADER, {"s0": [2**31]})


def test_write_read_roundtrip(tmp_path) -> None:
    required = {"a": [1, 2], "b": [3], "empty": []}
    p = preds_for({"a": [1, 2], "b": [3]})
    path = write_submission(tmp_path / "sub.bin", p, HEADER, required)
    sub, back = read_submission(path)
    assert [s.scenario_id for s in sub.scenario_predictions] == ["a", "b", "empty"]
    assert back.num_modes == 6 and back.steps.tolist() == list(range(15, 91, 5))
    for key in p.keys():
        i, j = p.keys().index(key), back.keys().index(key)
        np.testing.assert_allclose(
            back.trajectories[j], p.trajectories[i, :6, 4::5].astype(np.float32), rtol=0
        )
        np.testing.assert_allclose(back.scores[j], p.scores[i, :6])
    from sparmodel.submission import header_from_proto

    assert header_from_proto(sub) == HEADER
    (tmp_path / "bad.bin").write_bytes(b"\xff\xff\xff")
    with pytest.raises(ValueError, match="bad.bin"):
        read_submission(tmp_path / "bad.bin")
