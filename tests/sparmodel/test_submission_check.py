"""Upload-ready submissions (.tar.gz of shards), the server-style checker, joint submissions,
and the CLI's refusals (bad submissions, no ground truth, graph config mismatch)."""

from __future__ import annotations

import dataclasses
import tarfile

import numpy as np
import pytest
import typer
from eval_helpers import graph_from_scenario, make_scenario, straight_scenarios
from sparmodel.interactive import JointPredictions, joint_from_marginal, joint_from_predictions
from sparmodel.predictions import STEPS_10HZ, Predictions
from sparmodel.proto import motion_submission_pb2 as pb
from sparmodel.submission import (
    INTERACTION,
    SubmissionError,
    SubmissionHeader,
    build_submission,
    write_submission,
)
from sparmodel.submission_check import check_files, load_submission, predictions_from_files
from typer.testing import CliRunner

HEADER = SubmissionHeader("me@example.com", "m", ("A",), "Lab", "1K")
JOINT_HEADER = dataclasses.replace(HEADER, submission_type=INTERACTION)


def required_of(scns) -> dict[str, list[int]]:
    return {s.scenario_id: [int(s.tracks.object_id[i]) for i in s.tracks_to_predict] for s in scns}


def preds_for(required: dict[str, list[int]], m: int = 6, seed: int = 0) -> Predictions:
    keys = [(s, o) for s in required for o in required[s]]
    rng = np.random.default_rng(seed)
    return Predictions(
        scenario_id=tuple(s for s, _ in keys),
        object_id=np.array([o for _, o in keys]),
        trajectories=rng.normal(size=(len(keys), m, 80, 2)) + 1000.0,
        scores=rng.random((len(keys), m)).astype(np.float32),
        steps=STEPS_10HZ,
    )


def pair_scenarios(num: int = 3):
    return [dataclasses.replace(s, tracks_to_predict=np.array([0, 1], np.int32),
                                tracks_to_predict_difficulty=np.zeros(2, np.int8))
            for s in straight_scenarios(num)]  # fmt: skip


# ----------------------------------------------------------------------------- writer / reader


def test_targz_has_complete_shards_and_is_reproducible(tmp_path) -> None:
    required = {f"s{i:02d}": [1, 2] for i in range(12)}
    p = preds_for(required)
    one = build_submission(p, HEADER, required).ByteSize()
    path = write_submission(tmp_path / "sub.tar.gz", p, HEADER, required, max_shard_bytes=one // 3)
    with tarfile.open(path) as tar:
        names = tar.getnames()
        assert all(m.mtime == 0 and m.uid == 0 for m in tar.getmembers())
    n = len(names)
    assert n >= 3 and names == [f"sub.binproto-{i:05d}-of-{n:05d}" for i in range(n)]
    files = load_submission(path)
    assert all(f.proto.account_name == "me@example.com" for f in files)  # header in every shard
    assert sum(len(f.proto.scenario_predictions) for f in files) == 12
    back = predictions_from_files(files)
    assert sorted(back.keys()) == sorted(p.keys())
    first = path.read_bytes()
    write_submission(tmp_path / "sub.tar.gz", p, HEADER, required, max_shard_bytes=one // 3)
    assert path.read_bytes() == first  # same bytes on a rerun
    # the same shards unpacked into a folder read the same
    folder = tmp_path / "unpacked"
    with tarfile.open(path) as tar:
        tar.extractall(folder, filter="data")
    assert len(load_submission(folder)) == n
    assert check_files(load_submission(folder), required).ok()
    # a shard that does not fit is refused, nothing written
    with pytest.raises(SubmissionError, match="do not fit"):
        write_submission(tmp_path / "tiny.tar.gz", p, HEADER, required, max_shard_bytes=100)
    assert not (tmp_path / "tiny.tar.gz").exists()


def test_unreadable_inputs_are_one_line_errors(tmp_path) -> None:
    (tmp_path / "x.tar.gz").write_bytes(b"not gzip")
    with pytest.raises(SubmissionError, match=r"x\.tar\.gz: not a readable \.tar\.gz"):
        load_submission(tmp_path / "x.tar.gz")
    with pytest.raises(SubmissionError, match="does not exist"):
        load_submission(tmp_path / "nope.bin")
    (tmp_path / "empty").mkdir()
    with pytest.raises(SubmissionError, match="holds no submission files"):
        load_submission(tmp_path / "empty")


# ----------------------------------------------------------------------------- checker


def _sub_file(tmp_path, mutate, name="sub.bin", header=HEADER):
    required = {f"s{i:02d}": [1, 2] for i in range(4)}
    sub = build_submission(preds_for(required), header, required)
    mutate(sub)
    (tmp_path / name).write_bytes(sub.SerializeToString())
    return load_submission(tmp_path / name), required


def _problems(tmp_path, mutate, **kw) -> list[str]:
    files, required = _sub_file(tmp_path, mutate, **kw)
    return check_files(files, required).lines()


def test_checker_finds_what_the_server_rejects(tmp_path) -> None:
    assert _problems(tmp_path, lambda s: None) == []

    def extra(s):
        s.scenario_predictions[0].single_predictions.predictions[0].object_id = 77

    got = _problems(tmp_path, extra)
    assert any("scenario s00 object 77: Invalid predicted object ID found" in g for g in got)
    assert any("scenario s00: missing required objects [1]" in g for g in got)

    def dup(s):
        preds = s.scenario_predictions[1].single_predictions.predictions
        preds.add().CopyFrom(preds[0])

    assert any("scenario s01 object 1: predicted twice" in g for g in _problems(tmp_path, dup))

    def short(s):
        tr = s.scenario_predictions[2].single_predictions.predictions[1].trajectories[3]
        del tr.trajectory.center_x[-1]

    assert any("scenario s02 object 2 trajectory 3: 15/16 points" in g
               for g in _problems(tmp_path, short))  # fmt: skip

    def nan(s):
        s.scenario_predictions[3].single_predictions.predictions[0].trajectories[
            0
        ].trajectory.center_y[4] = float("nan")

    assert any(
        "scenario s03 object 1 trajectory 0: non-finite" in g for g in _problems(tmp_path, nan)
    )

    def seven(s):
        objs = s.scenario_predictions[0].single_predictions.predictions[1].trajectories
        objs.add().CopyFrom(objs[0])

    assert any("object 2: 7 trajectories, expected 1 to 6" in g for g in _problems(tmp_path, seven))

    def drop(s):
        del s.scenario_predictions[1:]

    got = _problems(tmp_path, drop)
    assert got == ["3 scenarios of the split have no prediction: s01, s02, s03"]

    def unknown(s):
        s.scenario_predictions.add(scenario_id="zz").single_predictions.SetInParent()

    assert any("scenario zz: not in the split" in g for g in _problems(tmp_path, unknown))

    def joint_inside(s):
        sp = s.scenario_predictions[0]
        sp.joint_prediction.joint_trajectories.add()

    assert any("scenario s00: joint predictions in a MOTION_PREDICTION submission" in g
               for g in _problems(tmp_path, joint_inside))  # fmt: skip

    def no_header(s):
        s.affiliation = ""

    assert any("affiliation is empty" in g for g in _problems(tmp_path, no_header))


def test_checker_shards_duplicates_and_kind(tmp_path) -> None:
    required = {f"s{i:02d}": [1, 2] for i in range(6)}
    p = preds_for(required)
    write_submission(tmp_path / "a.tar.gz", p, HEADER, required, max_shard_bytes=2500)
    files = load_submission(tmp_path / "a.tar.gz")
    assert len(files) >= 3
    rep = check_files(files[:1] + files[2:], required)
    assert any("numbers [1] are missing" in g for g in rep.lines())
    rep = check_files([*files, files[0]], required)
    assert any("predicted again (first in" in g for g in rep.lines())
    # marginal where joint is expected, and the reverse
    assert any("marginal predictions are expected" not in g and "INTERACTION_PREDICTION" in g
               for g in check_files(files, required, interactive=True).lines())  # fmt: skip


# ----------------------------------------------------------------------------- joint


def test_best_six_of_36_products() -> None:
    traj = np.arange(2 * 6 * 16 * 2, dtype=float).reshape(1, 2, 6, 16, 2)
    sa = np.array([0.5, 0.2, 0.1, 0.1, 0.05, 0.05])
    sb = np.array([0.4, 0.4, 0.1, 0.05, 0.03, 0.02])
    jt, js = joint_from_marginal(traj, np.stack([sa, sb])[None])
    # products: (0,0)=.2 (0,1)=.2 (1,0)=.08 (1,1)=.08 (0,2)=.05 then .04 ties (2,0),(2,1),(3,0),
    # (3,1): the first in (i, j) order is (2,0)
    assert js[0] == pytest.approx([0.2, 0.2, 0.08, 0.08, 0.05, 0.04], rel=1e-6)
    pairs = [(0, 0), (0, 1), (1, 0), (1, 1), (0, 2), (2, 0)]
    for m, (i, j) in enumerate(pairs):
        np.testing.assert_array_equal(jt[0, m, 0], traj[0, 0, i])
        np.testing.assert_array_equal(jt[0, m, 1], traj[0, 1, j])


def test_joint_submission_roundtrip_and_checks(tmp_path) -> None:
    scns = pair_scenarios(3)
    required = required_of(scns)
    pairs = {s: (o[0], o[1]) for s, o in required.items()}
    joint = joint_from_predictions(preds_for(required), pairs)
    path = write_submission(tmp_path / "j.tar.gz", joint, JOINT_HEADER, required)
    files = load_submission(path)
    sp = files[0].proto.scenario_predictions[0]
    assert sp.WhichOneof("prediction_set") == "joint_prediction"
    assert len(sp.joint_prediction.joint_trajectories) == 6
    assert [
        t.object_id for t in sp.joint_prediction.joint_trajectories[0].trajectories
    ] == required[sp.scenario_id]
    assert check_files(files, required).ok()
    back = predictions_from_files(files)
    assert isinstance(back, JointPredictions) and back.trajectories.shape == (3, 6, 2, 16, 2)
    np.testing.assert_allclose(
        back.trajectories, joint.to_2hz().trajectories.astype(np.float32), rtol=0
    )
    # a marginal header with joint predictions, and a pair that is not tracks_to_predict
    with pytest.raises(SubmissionError, match="INTERACTION_PREDICTION"):
        build_submission(joint, HEADER, required)
    wrong = {**required, "scn000": [100, 300]}
    with pytest.raises(SubmissionError, match=r"scenario scn000: joint prediction of objects"):
        build_submission(joint, JOINT_HEADER, wrong)
    rep = check_files(files, wrong)
    assert any("scenario scn000 joint trajectory 0: objects [100, 200], tracks_to_predict are [100, 300]" in g
               for g in rep.lines())  # fmt: skip


# ----------------------------------------------------------------------------- CLI


def _app(monkeypatch, scns, graphs=None) -> typer.Typer:
    import sparmodel.eval_commands as ec
    import sparmodel.submission_commands as sc

    monkeypatch.setattr(ec, "_read_scenarios", lambda path: iter(scns))
    monkeypatch.setattr(sc, "_read_scenarios", lambda path: iter(scns))
    if graphs is not None:
        monkeypatch.setattr(ec, "open_graphs", lambda cache, flags=None: graphs)
    app = typer.Typer()
    ec.register(app)
    sc.register(app)
    return app


def _cv_preds(scns) -> Predictions:
    from sparmodel.baselines_cv import constant_velocity_scenario

    keys = [(s.scenario_id, int(s.tracks.object_id[i])) for s in scns for i in s.tracks_to_predict]
    cv = np.concatenate([constant_velocity_scenario(s) for s in scns])
    return Predictions(tuple(k[0] for k in keys), np.array([k[1] for k in keys]),
                       np.repeat(cv, 2, axis=1), np.full((len(keys), 2), 0.5, np.float32), STEPS_10HZ)  # fmt: skip


def test_cli_submission_check_and_evaluate_refuse_bad_submissions(tmp_path, monkeypatch) -> None:
    scns = straight_scenarios(40)
    required = required_of(scns)
    app = _app(monkeypatch, scns)
    run = CliRunner().invoke
    p = _cv_preds(scns)
    good = write_submission(tmp_path / "good.tar.gz", p, HEADER, required)
    res = run(app, ["submission", "check", str(good), "--data", str(tmp_path)])
    assert res.exit_code == 0 and "40 of 40 scenarios, marginal predictions: valid" in res.output
    res = run(app, ["evaluate", "--predictions", str(good), "--data", str(tmp_path)])
    assert res.exit_code == 0, res.output
    # 10 of 40 scenarios missing: refused by both, unless --allow-missing
    keep = {s for s in list(required)[:30]}
    rows = [i for i, s in enumerate(p.scenario_id) if s in keep]
    part = write_submission(
        tmp_path / "part.tar.gz", p.select(rows), HEADER, {s: required[s] for s in keep}
    )
    res = run(app, ["submission", "check", str(part), "--data", str(tmp_path)])
    assert res.exit_code == 1 and "10 scenarios of the split have no prediction" in res.output
    res = run(app, ["evaluate", "--predictions", str(part), "--data", str(tmp_path)])
    assert res.exit_code == 1 and "10 of 40 scenarios have no prediction" in res.output
    assert res.output.count("\n") == 1 and res.output.startswith("error: ")
    res = run(
        app, ["evaluate", "--predictions", str(part), "--data", str(tmp_path), "--allow-missing"]
    )
    assert res.exit_code == 0, res.output
    # an extra object and a duplicated object
    sub = build_submission(p, HEADER, required)
    objs = sub.scenario_predictions[5].single_predictions.predictions
    objs.add().CopyFrom(objs[0])
    objs[-1].object_id = 4242
    objs.add().CopyFrom(objs[1])
    (tmp_path / "bad.bin").write_bytes(sub.SerializeToString())
    res = run(
        app, ["evaluate", "--predictions", str(tmp_path / "bad.bin"), "--data", str(tmp_path)]
    )
    assert res.exit_code == 1
    assert "Invalid predicted object ID found (scenario, object): ('scn005', 4242)" in res.output
    assert "predicted twice (scenario, object): ('scn005', 205)" in res.output
    assert "--allow-missing" not in res.output
    res = run(app, ["submission", "check", str(tmp_path / "bad.bin"), "--data", str(tmp_path)])
    assert res.exit_code == 1 and "Invalid predicted object ID found" in res.output
    # a marginal submission scored as interactive: refused with one line
    res = run(
        app, ["evaluate", "--predictions", str(good), "--data", str(tmp_path), "--interactive"]
    )
    assert res.exit_code == 1 and "where joint ones (--interactive) are expected" in res.output
    # the Parquet path refuses an unknown object too (it was silently ignored before)
    from sparmodel.predictions import write_predictions

    extra = Predictions.concat([p, dataclasses.replace(p.select([0]), object_id=np.array([555]))])
    write_predictions(tmp_path / "x.parquet", extra)
    res = run(
        app, ["evaluate", "--predictions", str(tmp_path / "x.parquet"), "--data", str(tmp_path)]
    )
    assert res.exit_code == 1 and "('scn000', 555)" in res.output


def test_cli_refuses_data_without_ground_truth(tmp_path, monkeypatch) -> None:
    full = straight_scenarios(1)[0]
    st = np.stack([full.tracks.center_x, full.tracks.center_y, full.tracks.heading,
                   full.tracks.velocity_x, full.tracks.velocity_y, full.tracks.valid], -1)[:, :11]  # fmt: skip
    test = make_scenario("tst000", st, [1, 2, 3, 1], [1, 2, 3, 4], [0, 1, 2])
    app = _app(monkeypatch, [test])
    res = CliRunner().invoke(app, ["evaluate", "--baseline", "cv", "--data", str(tmp_path)])
    assert res.exit_code == 1
    assert res.output.startswith("error: scenario tst000: 11 time steps, no ground-truth future")
    # a cache without futures (test split): refused, no OR 0.0000
    g = graph_from_scenario(full)
    nofut = dataclasses.replace(g, agents=g.agents.replace(future_valid=np.zeros_like(g.agents.future_valid)))  # fmt: skip
    app = _app(monkeypatch, [full], graphs=[nofut])
    res = CliRunner().invoke(app, ["evaluate", "--baseline", "cv", "--cache", str(tmp_path)])
    assert res.exit_code == 1 and "no ground-truth futures" in res.output
    assert "0.0000" not in res.output


def test_cli_refuses_graph_config_mismatch(tmp_path, monkeypatch) -> None:
    pytest.importorskip("sparmodel.model")
    import torch
    from scenegraph.config import GraphConfig
    from sparmodel.checkpoint import save_checkpoint
    from sparmodel.config import ModelConfig
    from sparmodel.model import SparSceneModel

    scns = straight_scenarios(1)

    class Cache(list):
        config = GraphConfig(radius=10.0, strategy="O")

    graphs = Cache([graph_from_scenario(s) for s in scns])
    cfg = ModelConfig.preset("tiny")
    torch.manual_seed(0)
    ckpt = save_checkpoint(tmp_path / "m.pt", SparSceneModel(cfg), cfg, include_rng=False,
                           graph_config=GraphConfig().to_dict())  # fmt: skip
    app = _app(monkeypatch, scns, graphs=graphs)
    run = CliRunner().invoke
    res = run(app, ["evaluate", str(ckpt), "--cache", str(tmp_path)])
    assert res.exit_code == 1
    assert "radius 30 m, strategy 'OFF'" in res.output and "radius 10 m, strategy 'O'" in res.output
    res = run(
        app, ["predict", str(ckpt), "--cache", str(tmp_path), "--out", str(tmp_path / "p.parquet")]
    )
    assert res.exit_code == 1 and "--allow-config-mismatch" in res.output
    assert not (tmp_path / "p.parquet").exists()
    res = run(app, ["evaluate", str(ckpt), "--cache", str(tmp_path), "--allow-config-mismatch"])
    assert res.exit_code == 0, res.output


def test_cli_interactive_end_to_end(tmp_path, monkeypatch) -> None:
    pytest.importorskip("sparmodel.model")
    import torch
    from sparmodel.checkpoint import save_checkpoint
    from sparmodel.config import ModelConfig
    from sparmodel.model import SparSceneModel

    scns = pair_scenarios(3)
    graphs = [graph_from_scenario(s) for s in scns]
    app = _app(monkeypatch, scns, graphs=graphs)
    run = CliRunner().invoke
    res = run(app, ["evaluate", "--baseline", "cv", "--data", str(tmp_path), "--interactive"])
    assert res.exit_code == 0, res.output
    assert "PEDESTRIAN" in res.output and "VEHICLE" not in res.output  # vehicle + pedestrian pairs
    cfg = ModelConfig.preset("tiny", mode_scores=True)
    torch.manual_seed(0)
    ckpt = save_checkpoint(tmp_path / "m.pt", SparSceneModel(cfg), cfg, include_rng=False)
    sub = tmp_path / "joint.tar.gz"
    res = run(app, ["predict", str(ckpt), "--cache", str(tmp_path), "--out", str(tmp_path / "p.parquet"),
                    "--submission", str(sub), "--interactive", "--account-name", "a@b.c",
                    "--method-name", "m", "--author", "X", "--affiliation", "L"])  # fmt: skip
    assert res.exit_code == 0, res.output
    files = load_submission(sub)
    assert files[0].proto.submission_type == pb.MotionChallengeSubmission.INTERACTION_PREDICTION
    res = run(app, ["submission", "check", str(sub), "--data", str(tmp_path)])
    assert res.exit_code == 0 and "joint predictions: valid" in res.output
    res = run(app, ["submission", "check", str(sub), "--data", str(tmp_path), "--motion"])
    assert res.exit_code == 1
    import json

    outs = {}
    for name, args in {
        "submission": ["--predictions", str(sub)],
        "parquet": ["--predictions", str(tmp_path / "p.parquet")],
        "model": [str(ckpt), "--cache", str(tmp_path)],
    }.items():
        js = tmp_path / f"{name}.json"
        res = run(app, ["evaluate", *args, "--data", str(tmp_path), "--interactive",
                        "--json", str(js)])  # fmt: skip
        assert res.exit_code == 0, res.output
        outs[name] = json.loads(js.read_text())
    # the same joint metrics three ways (the submission holds float32 positions)
    for name in ("parquet", "model"):
        assert outs[name]["prediction"] == "joint"
        for key in ("min_ade", "min_fde", "miss_rate", "soft_mean_average_precision"):
            want = outs["submission"]["average"][key]
            assert outs[name]["average"][key] == pytest.approx(want, abs=1e-4), key
    cells = outs["model"]["by_type"]
    assert [c["object_type"] for c in cells] == ["PEDESTRIAN"] * 3
    assert all("soft_mean_average_precision" in c for c in cells)
    res = run(app, ["evaluate", "--predictions", str(sub), "--data", str(tmp_path)])
    assert res.exit_code == 1 and "holds joint (INTERACTION_PREDICTION) predictions" in res.output


def test_prediction_file_errors_name_scenario_and_object(tmp_path) -> None:
    import pyarrow.parquet as pq
    from sparmodel.predictions import predictions_to_table, read_predictions

    p = preds_for({"s0": [1, 2], "s1": [3]}, m=2)
    table = predictions_to_table(p)
    # a missing step of one object
    pq.write_table(table.slice(1), tmp_path / "short.parquet")
    with pytest.raises(ValueError, match=r"scenario s0 object 1: 159 rows, expected 2 modes x 80"):
        read_predictions(tmp_path / "short.parquet")
    # one row of object 3 duplicated in place of another of its rows
    rows = np.arange(table.num_rows)
    first3 = int(np.flatnonzero(table.column("object_id").to_numpy() == 3)[0])
    rows[first3 + 1] = first3
    pq.write_table(table.take(rows), tmp_path / "dup.parquet")
    with pytest.raises(ValueError, match=r"scenario s1 object 3: its \(mode, step\) rows"):
        read_predictions(tmp_path / "dup.parquet")
    with pytest.raises(ValueError, match=r"scenario s1 object 3: non-finite trajectory values"):
        bad = p.trajectories.copy()
        bad[2, 1, 7, 0] = np.nan
        Predictions(p.scenario_id, p.object_id, bad, p.scores, p.steps)


def test_real_sample_is_not_an_interactive_scenario(womd_sample_path) -> None:
    from sparmodel.evaluate import evaluate_constant_velocity, read_scenarios_any
    from sparmodel.interactive import InteractionError

    scns = list(read_scenarios_any(womd_sample_path))
    with pytest.raises(InteractionError, match=r"scenario 637f20cafde22ff8: 3 tracks_to_predict"):
        evaluate_constant_velocity(scns, interactive=True)
    # marginal scoring still reports Soft mAP, which equals mAP when no mode matches twice
    m = evaluate_constant_velocity(scns)  # one mode per object
    for row in m.rows:
        assert row.soft_mean_average_precision == pytest.approx(row.mean_average_precision) or (
            np.isnan(row.mean_average_precision) and np.isnan(row.soft_mean_average_precision)
        )
