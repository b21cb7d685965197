"""The model through the real pipeline: synthetic WOMD-schema scenes -> scenegraph builder /
cache -> GraphBatch -> SparSceneModel, and ``sparmodel train`` on a cache."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from scene_transform import transform_scenario
from sparmodel.batch import GraphBatch
from sparmodel.checkpoint import load_model
from sparmodel.cli import app
from sparmodel.config import ModelConfig
from sparmodel.model import SparSceneModel
from typer.testing import CliRunner

synthetic = pytest.importorskip("womd_io.synthetic")
build = pytest.importorskip("scenegraph.build")
sg_config = pytest.importorskip("scenegraph.config")


def _small():
    return synthetic.SynthConfig.preset("small")


def test_rotation_translation_symmetry_through_builder():
    scn = synthetic.generate_scenario(3, _small())
    moved = transform_scenario(scn, angle=2.1, shift=(-4321.0, 987.5))
    cfg = sg_config.GraphConfig.preset("paper")
    g1, g2 = build.build_scene_graph(scn, cfg), build.build_scene_graph(moved, cfg)
    assert not np.allclose(g1.agents.pose[:, :2], g2.agents.pose[:, :2])
    for name in g1.relations:  # same graph topology
        np.testing.assert_array_equal(g1.relations[name].indices, g2.relations[name].indices)
    torch.manual_seed(0)
    model = SparSceneModel(ModelConfig.preset("tiny", mode_scores=True)).eval()
    with torch.no_grad():
        o1, o2 = model(GraphBatch.from_graph(g1)), model(GraphBatch.from_graph(g2))
    torch.testing.assert_close(o1.trajectories, o2.trajectories, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(o1.scores, o2.scores, rtol=1e-4, atol=1e-4)


def test_train_cli_on_a_synthetic_cache_and_resume(tmp_path):
    from scenegraph.cache import build_cache

    shards = synthetic.write_synthetic_shards(tmp_path / "raw", 4, 2, seed=5, config=_small())
    cache = build_cache(
        shards[0].parent, tmp_path / "graphs", sg_config.GraphConfig.preset("paper")
    )
    run = tmp_path / "run"
    args = [
        "train",
        "--cache",
        str(cache),
        "--val-cache",
        str(cache),
        "--out",
        str(run),
        "--preset",
        "tiny",
        "--epochs",
        "2",
        "--batch-scenes",
        "2",
        "--workers",
        "1",
        "--no-progress",
        "--max-nodes",
        "400",
    ]
    runner = CliRunner()
    first = runner.invoke(app, [*args, "--stop-after", "1"])
    assert first.exit_code == 0, first.output
    second = runner.invoke(app, [*args, "--resume"])
    assert second.exit_code == 0, second.output
    records = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in records] == [1, 2]
    assert all(np.isfinite(r["train_loss"]) and r["val_agents"] > 0 for r in records)
    model, cfg = load_model(run / "last.pt")
    assert cfg == ModelConfig.preset("tiny") and isinstance(model, SparSceneModel)
    ckpt = torch.load(run / "last.pt", weights_only=True)
    assert json.loads(ckpt["graph_config"]) == sg_config.GraphConfig.preset("paper").to_dict()
    # a validation cache built with another graph config is refused
    other = build_cache(
        shards[0].parent, tmp_path / "graphs2", sg_config.GraphConfig.preset("ablation")
    )
    bad = runner.invoke(
        app,
        [
            "train",
            "--cache",
            str(cache),
            "--val-cache",
            str(other),
            "--out",
            str(tmp_path / "r2"),
            "--preset",
            "tiny",
            "--epochs",
            "1",
            "--workers",
            "0",
            "--no-progress",
        ],
    )
    assert bad.exit_code == 1 and "different graph configs" in bad.output


def test_cli_help_has_examples_and_errors_are_clear(tmp_path):
    runner = CliRunner()
    res = runner.invoke(app, ["train", "--help"])
    assert res.exit_code == 0 and "Example: sparmodel train --cache" in res.output
    res = runner.invoke(app, ["params", "--preset", "cpu-small"])
    assert res.exit_code == 0 and "total" in res.output
    res = runner.invoke(
        app,
        ["train", "--cache", str(tmp_path / "nope"), "--out", str(tmp_path / "r"), "--no-progress"],
    )
    assert res.exit_code == 1 and "nope" in res.output
