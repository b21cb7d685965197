"""Predictions Parquet, agent-frame -> global conversion and the model-driven predict path."""

from __future__ import annotations

import os
import re
import stat

import numpy as np
import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
from eval_helpers import ConstantVelocityModule, graph_from_scenario, straight_scenarios
from sparmodel.interactive import JointPredictions
from sparmodel.predictions import (
    STEPS_2HZ,
    STEPS_10HZ,
    Predictions,
    agent_to_global,
    predictions_from_graph,
    read_predictions,
    softmax,
    write_predictions,
)


def sample_predictions(k: int = 3, m: int = 6, t: int = 80) -> Predictions:
    rng = np.random.default_rng(0)
    return Predictions(
        scenario_id=tuple(f"s{i % 2}" for i in range(k)),
        object_id=np.arange(k) + 10,
        trajectories=rng.normal(size=(k, m, t, 2)) + 5000.0,
        scores=softmax(rng.normal(size=(k, m))),
        steps=STEPS_10HZ if t == 80 else STEPS_2HZ,
    )


def test_agent_to_global_rotates_then_translates() -> None:
    traj = np.array([[[[1.0, 0.0], [0.0, 2.0]]]])  # [1, 1, 2, 2]
    pose = np.array([[100.0, 200.0, np.pi / 2]])
    np.testing.assert_allclose(agent_to_global(traj, pose)[0, 0], [[100.0, 201.0], [98.0, 200.0]])
    with pytest.raises(ValueError, match="pose"):
        agent_to_global(traj, np.zeros((2, 3)))


def test_parquet_roundtrip_and_polars(tmp_path) -> None:
    p = sample_predictions()
    path = write_predictions(tmp_path / "preds.parquet", p)
    df = pl.read_parquet(path)
    assert df.columns == ["scenario_id", "object_id", "mode", "step", "x", "y", "score"]
    assert df.height == 3 * 6 * 80
    assert df["step"].min() == 11 and df["step"].max() == 90
    assert df.schema["x"] == pl.Float64 and df.schema["mode"] == pl.Int8
    back = read_predictions(path)
    assert back.scenario_id == p.scenario_id or set(back.keys()) == set(p.keys())
    order = [back.keys().index(k) for k in p.keys()]
    np.testing.assert_array_equal(back.trajectories[order], p.trajectories)
    np.testing.assert_array_equal(back.scores[order], p.scores)
    assert np.array_equal(back.steps, STEPS_10HZ)
    # any row order reads back the same
    shuffled = pq.read_table(path).take(np.random.default_rng(1).permutation(df.height))
    pq.write_table(shuffled, tmp_path / "shuffled.parquet")
    again = read_predictions(tmp_path / "shuffled.parquet")
    np.testing.assert_array_equal(again.trajectories, back.trajectories)
    assert not list(tmp_path.glob(".*.tmp"))
    # the usual permissions (mkstemp's 0600 is not kept)
    mask = os.umask(0)
    os.umask(mask)
    assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~mask


def test_to_2hz_selects_steps_15_to_90() -> None:
    p = sample_predictions()
    q = p.to_2hz()
    assert q.steps.tolist() == list(range(15, 91, 5))
    np.testing.assert_array_equal(q.trajectories, p.trajectories[:, :, 4::5])


def test_read_rejects_bad_files(tmp_path) -> None:
    path = write_predictions(tmp_path / "p.parquet", sample_predictions(2, 2, 16))
    table = pq.read_table(path)
    pq.write_table(table.drop_columns(["score"]), tmp_path / "noscore.parquet")
    with pytest.raises(ValueError, match=r"missing columns \['score'\]"):
        read_predictions(tmp_path / "noscore.parquet")
    pq.write_table(table.slice(1), tmp_path / "short.parquet")
    with pytest.raises(ValueError, match="every object needs every mode at every step"):
        read_predictions(tmp_path / "short.parquet")
    dup = pa.concat_tables([table.slice(0, table.num_rows - 1), table.slice(0, 1)])
    pq.write_table(dup, tmp_path / "dup.parquet")
    with pytest.raises(ValueError, match="duplicated"):
        read_predictions(tmp_path / "dup.parquet")
    (tmp_path / "junk.parquet").write_bytes(b"not parquet")
    with pytest.raises(ValueError, match="junk.parquet"):
        read_predictions(tmp_path / "junk.parquet")


def test_predictions_validate_shapes() -> None:
    with pytest.raises(ValueError, match="scores"):
        Predictions(("a",), np.array([1]), np.zeros((1, 6, 80, 2)), np.zeros((1, 5)), STEPS_10HZ)
    with pytest.raises(ValueError, match="non-finite"):
        Predictions(
            ("a",), np.array([1]), np.full((1, 1, 16, 2), np.nan), np.ones((1, 1)), STEPS_2HZ
        )


@pytest.mark.parametrize("agents", [None, 2])
def test_marginal_and_joint_predictions_share_one_field_check(agents: int | None) -> None:
    """Predictions ``[K, M, T, 2]`` and JointPredictions ``[G, M, 2, T, 2]`` go through the same
    checks (set_checked_fields): layout, ids, scores, increasing steps, finite values."""
    a = () if agents is None else (agents,)

    def make(**over: object) -> Predictions | JointPredictions:
        args = dict(scenario_id=("s", "t"), object_id=np.arange(2 * (agents or 1)).reshape(2, *a),
                    trajectories=np.zeros((2, 3, *a, 16, 2)), scores=np.ones((2, 3)),
                    steps=STEPS_2HZ) | over  # fmt: skip
        return (Predictions if agents is None else JointPredictions)(**args)  # type: ignore[arg-type]

    p = make()
    assert p.trajectories.dtype == np.float64 and p.scores.dtype == np.float32
    assert (
        p.object_id.dtype == np.int64 and p.steps.dtype == np.int16 and p.scenario_id == ("s", "t")
    )
    layout = "K, M, T, 2" if agents is None else "G, M, 2, T, 2"
    with pytest.raises(ValueError, match=re.escape(f"trajectories must be [{layout}]")):
        make(trajectories=np.zeros((2, 3, 16, 3)))
    with pytest.raises(ValueError, match="scenario_id must have 2 entries"):
        make(scenario_id=("s",))
    with pytest.raises(ValueError, match=re.escape("scores must have shape [2, 3]")):
        make(scores=np.ones((2, 4)))
    with pytest.raises(ValueError, match="steps must be .16. strictly increasing"):
        make(steps=STEPS_2HZ[::-1])
    bad = np.zeros((2, 3, *a, 16, 2))
    bad[1, 2, ..., 5, 0] = np.inf
    who = "object 1" if agents is None else "objects [2, 3]"
    with pytest.raises(ValueError, match=re.escape(f"scenario t {who}: non-finite trajectory")):
        make(trajectories=bad)
    both = type(p).concat([p, make(scenario_id=("u", "v"))])
    assert type(both) is type(p) and both.scenario_id == ("s", "t", "u", "v")
    assert both.trajectories.shape == (4, 3, *a, 16, 2)
    with pytest.raises(ValueError, match="differ in steps or number of modes"):
        type(p).concat([p, make(steps=STEPS_2HZ + 1)])
    with pytest.raises(ValueError, match="nothing to concatenate"):
        type(p).concat([])


def test_predictions_from_graph_keeps_tracks_to_predict_in_global_frame() -> None:
    scn = straight_scenarios(1)[0]
    g = graph_from_scenario(scn)
    na = g.agents.num_nodes
    # the ground-truth future in the agent frame is the perfect model output
    out = np.repeat(g.agents.future[:, None].astype(np.float64), 6, axis=1)
    p = predictions_from_graph(g, out, None)
    assert p.object_id.tolist() == [100, 200, 300] and p.num_modes == 6
    np.testing.assert_allclose(p.scores, 1 / 6)
    xy = scn.tracks.xy()[:3, 11:]
    np.testing.assert_allclose(p.trajectories[:, 0], xy, atol=1e-3)
    assert predictions_from_graph(g, out, None, only_to_predict=False).num_objects == na


def test_predict_cache_with_stand_in_model(tmp_path) -> None:
    from sparmodel.predict import predict_cache, required_from_graph
    from sparmodel.submission import SubmissionHeader, read_submission

    scns = straight_scenarios(3)
    graphs = [graph_from_scenario(s) for s in scns]
    header = SubmissionHeader("me@example.com", "cv-test", ("A. Author",), "Lab", "1K")
    summary = predict_cache(
        ConstantVelocityModule(), graphs, tmp_path / "p.parquet", tmp_path / "sub.bin",
        header, batch_size=2,
    )  # fmt: skip
    assert (summary.num_scenes, summary.num_objects, summary.num_modes) == (3, 9, 6)
    p = read_predictions(tmp_path / "p.parquet")
    probs = softmax(np.array([2.0, 0, 0, 0, 0, 0]))
    np.testing.assert_allclose(p.scores, np.broadcast_to(probs, (9, 6)), rtol=1e-6)
    # constant velocity on straight lines is the truth
    for s in scns:
        for i in s.tracks_to_predict:
            k = p.keys().index((s.scenario_id, int(s.tracks.object_id[i])))
            np.testing.assert_allclose(p.trajectories[k, 0], s.tracks.xy()[i, 11:], atol=2e-3)
    sub, back = read_submission(tmp_path / "sub.bin")
    assert len(sub.scenario_predictions) == 3 and back.num_objects == 9
    assert required_from_graph(graphs[0]) == {"scn000": [100, 200, 300]}


def test_real_model_checkpoint_predicts_without_futures(tmp_path) -> None:
    pytest.importorskip("sparmodel.model")
    from sparmodel.checkpoint import load_model, save_checkpoint
    from sparmodel.config import ModelConfig
    from sparmodel.model import SparSceneModel
    from sparmodel.predict import predict_cache

    cfg = ModelConfig.preset("tiny", mode_scores=True)
    torch.manual_seed(0)
    save_checkpoint(tmp_path / "m.pt", SparSceneModel(cfg), cfg, include_rng=False)
    model, cfg2 = load_model(tmp_path / "m.pt")
    assert cfg2 == cfg
    scn = straight_scenarios(1)[0]
    g = graph_from_scenario(scn)
    # the test split: no futures at all
    import dataclasses

    a = g.agents.replace(
        future=np.zeros_like(g.agents.future),
        future_valid=np.zeros_like(g.agents.future_valid),
    )
    g = dataclasses.replace(g, agents=a)
    summary = predict_cache(model, [g], tmp_path / "p.parquet")
    p = read_predictions(tmp_path / "p.parquet")
    assert summary.num_objects == 3 and p.trajectories.shape == (3, 6, 80, 2)
    np.testing.assert_allclose(p.scores.sum(axis=1), 1.0, rtol=1e-5)
    assert np.all(np.isfinite(p.trajectories))
