"""``sparmodel export``: safetensors + config.json loadable in one call, and an ONNX model that
onnxruntime runs to torch's numbers (1e-4) on a real WOMD scene and on synthetic ones."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from graph_factory import random_graph
from scenegraph.collate import collate
from sparmodel.batch import GraphBatch
from sparmodel.checkpoint import UnverifiedCheckpointWarning, save_checkpoint
from sparmodel.config import ModelConfig
from sparmodel.export import (
    ExportError,
    OnnxSparScene,
    ScatterAttention,
    export_pretrained,
    load_pretrained,
    onnx_session,
    run_onnx,
    synthetic_example,
)
from sparmodel.model import SparSceneModel


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """A tiny model with mode scores, its checkpoint and its export (ONNX included)."""
    tmp = tmp_path_factory.mktemp("export")
    torch.manual_seed(3)
    cfg = ModelConfig.preset("tiny", mode_scores=True, heads=4)
    model = SparSceneModel(cfg).eval()
    ckpt = save_checkpoint(tmp / "m.pt", model, cfg, epoch=2, metrics={"val_minFDE": 1.5})
    result = export_pretrained(ckpt, tmp / "release", tmp / "release" / "model.onnx")
    return model, ckpt, result


def _assert_matches(model, session, batch):
    with torch.no_grad():
        ref = model(batch)
    traj, scores = run_onnx(session, batch)
    assert traj.shape == tuple(ref.trajectories.shape)
    np.testing.assert_allclose(traj, ref.trajectories.numpy(), atol=1e-4, rtol=0)
    np.testing.assert_allclose(scores, ref.scores.numpy(), atol=1e-4, rtol=0)


def test_safetensors_folder_loads_in_one_call(exported):
    model, _, result = exported
    meta = json.loads(result.config.read_text())
    assert meta["format"] == "sparscene-pretrained" and meta["source"]["epoch"] == 2
    assert meta["source"]["metrics"] == {"val_minFDE": 1.5}
    loaded = load_pretrained(result.weights.parent)
    assert loaded.config == model.config and not loaded.training
    batch = GraphBatch.from_graph(collate([random_graph(i) for i in range(2)]))
    with torch.no_grad():
        assert torch.equal(loaded(batch).trajectories, model(batch).trajectories)


def test_scatter_attention_equals_segment_attention():
    torch.manual_seed(0)
    model = SparSceneModel(ModelConfig.preset("tiny", heads=2)).eval()
    wrapped = OnnxSparScene(model)
    assert any(isinstance(m, ScatterAttention) for m in wrapped.modules())
    assert not any(isinstance(m, ScatterAttention) for m in model.modules())  # a copy
    batch = GraphBatch.from_graph(collate([random_graph(i, 9, 11) for i in range(3)]))
    from sparmodel.export import onnx_inputs

    args = [torch.from_numpy(a) for a in onnx_inputs(batch).values()]
    with torch.no_grad():
        (got,) = wrapped(*args)
        ref = model(batch).trajectories
    # numpy's comparison: torch.testing.assert_close imports torch.distributed (seconds)
    np.testing.assert_allclose(got.numpy(), ref.numpy(), atol=1e-5, rtol=1e-5)


def test_onnxruntime_matches_torch_on_synthetic_scenes(exported):
    model, _, result = exported
    session = onnx_session(result.onnx)
    # other sizes than the tracing example (dynamic axes), and a collated batch
    _assert_matches(model, session, synthetic_example(11))
    graphs = [random_graph(i, num_agents=5 + i, num_lanes=7) for i in range(3)]
    _assert_matches(model, session, GraphBatch.from_graph(collate(graphs)))


def test_onnxruntime_matches_torch_on_the_real_womd_scene(exported, womd_sample_path):
    import womd_io
    from scenegraph.build import build_scene_graph
    from scenegraph.config import GraphConfig

    (scenario,) = list(womd_io.read_tfrecord_scenarios(womd_sample_path))
    graph = build_scene_graph(scenario, GraphConfig.preset("paper"))
    model, _, result = exported
    _assert_matches(model, onnx_session(result.onnx), GraphBatch.from_graph(graph))


def test_export_of_another_version_is_one_line(tmp_path, exported):
    from sparmodel.cli import app
    from typer.testing import CliRunner

    model, ckpt, _ = exported
    raw = torch.load(ckpt, weights_only=True)
    runner = CliRunner()
    newer = dict(raw, format=raw["format"] + 1)
    torch.save(newer, tmp_path / "newer.pt")
    res = runner.invoke(app, ["export", str(tmp_path / "newer.pt"), "--out", str(tmp_path / "x")])
    assert res.exit_code == 1 and "newer.pt" in res.output and "format" in res.output
    assert len(res.output.strip().splitlines()) == 1
    renamed = dict(
        raw, model={k.replace("decoders.", "heads."): v for k, v in raw["model"].items()}
    )
    torch.save(renamed, tmp_path / "old.pt")
    # a hand-made checkpoint has no sidecar: the warning says its content is not checked
    with pytest.warns(UnverifiedCheckpointWarning, match="no sidecar old.pt.json"):
        res = runner.invoke(app, ["export", str(tmp_path / "old.pt"), "--out", str(tmp_path / "y")])
    assert res.exit_code == 1 and "another model version" in res.output
    assert "missing decoders." in res.output and len(res.output.strip().splitlines()) == 1
    with pytest.raises(ExportError, match="not a sparmodel export folder"):
        load_pretrained(tmp_path)
