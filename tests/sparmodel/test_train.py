"""Training: overfitting, exact resume, NaN stop, checkpoints."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
from graph_factory import random_graph
from sparmodel.checkpoint import load_checkpoint, load_model, save_checkpoint
from sparmodel.config import ModelConfig
from sparmodel.data import SceneDataset, collate_scenes
from sparmodel.model import SparSceneModel
from sparmodel.train import NonFiniteLossError, TrainConfig, make_optimizer, train, train_step


def _cfg(tmp_path, **kw) -> TrainConfig:
    base = dict(
        cache="in-memory",
        out=str(tmp_path),
        preset="tiny",
        epochs=2,
        batch_scenes=2,
        progress=False,
        lr=3e-3,
        workers=0,
        logger="none",
    )
    base.update(kw)
    return TrainConfig(**base)


def test_overfit_a_handful_of_scenes():
    torch.manual_seed(0)
    batch = collate_scenes([random_graph(i, num_agents=6, num_lanes=8) for i in range(3)])
    model = SparSceneModel(ModelConfig.preset("tiny", hidden=32, decoder_hidden=64))
    opt = make_optimizer(model, lr=1e-2, weight_decay=0.0)
    losses = [train_step(model, batch, opt, grad_clip=5.0).loss for _ in range(120)]
    assert losses[0] > 20.0  # metres-scale targets, untrained model
    assert min(losses[-10:]) < 0.02 * losses[0], losses[::10]


def test_resume_is_bit_identical(tmp_path, small_graphs):
    ds = SceneDataset(small_graphs)
    straight = train(_cfg(tmp_path / "a"), ds, ds)
    first = train(_cfg(tmp_path / "b", stop_after=1), ds, ds)
    assert len(first.metrics) == 1
    resumed = train(_cfg(tmp_path / "b", resume=True), ds, ds)
    assert [m["epoch"] for m in resumed.metrics] == [2]
    sa, sb = straight.model.state_dict(), resumed.model.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    lines = (tmp_path / "b" / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(x)["epoch"] for x in lines] == [1, 2]
    a2 = json.loads((tmp_path / "a" / "metrics.jsonl").read_text().splitlines()[1])
    assert a2["train_loss"] == json.loads(lines[1])["train_loss"]
    ckpt = load_checkpoint(tmp_path / "b" / "last.pt")
    assert ckpt["epoch"] == 2 and ckpt["sampler"] == {"epoch": 2, "start_batch": 0, "seed": 0}
    assert json.loads(ckpt["train_config"])["preset"] == "tiny"
    assert "git_revision" in ckpt and ckpt["optimizer"]["state"]
    with pytest.raises(ValueError, match="differs"):
        train(_cfg(tmp_path / "b", resume=True, variant="AL+G2"), ds, ds)


def test_nan_loss_stops_with_epoch_step_and_scenes(tmp_path, small_graphs):
    bad = random_graph(99, num_agents=7, num_lanes=9, scenario_id="poisoned")
    fut = bad.agents.future.copy()
    vis = np.flatnonzero(bad.agents.visible)[0]
    fut[vis, 3] = np.nan
    bad_agents = bad.agents.replace(future=fut)
    bad = dataclasses.replace(bad, agents=bad_agents)
    good = SceneDataset(small_graphs)
    train(_cfg(tmp_path, epochs=3, stop_after=1), good)
    before = (tmp_path / "last.pt").read_bytes()
    poisoned = SceneDataset([*small_graphs, bad])
    with pytest.raises(NonFiniteLossError, match=r"epoch 2/3 step \d.*poisoned") as err:
        # resume with a poisoned cache: the last good checkpoint must survive untouched
        train(_cfg(tmp_path, epochs=3, resume=True, batch_scenes=5), poisoned)
    assert "last good checkpoint" in str(err.value)
    assert (tmp_path / "last.pt").read_bytes() == before


def test_checkpoint_roundtrip_weights_only(tmp_path):
    cfg = ModelConfig.preset("tiny", variant="AL+G12", mode_scores=True)
    torch.manual_seed(1)
    model = SparSceneModel(cfg)
    path = save_checkpoint(tmp_path / "m.pt", model, cfg, epoch=3)
    raw = torch.load(path, weights_only=True)
    assert raw["epoch"] == 3 and isinstance(raw["config"], str)
    loaded, cfg2 = load_model(path)
    assert cfg2 == cfg and not loaded.training
    for k, v in model.state_dict().items():
        assert torch.equal(v, loaded.state_dict()[k])
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="junk.pt"):
        load_model(tmp_path / "junk.pt")
    with pytest.raises(FileNotFoundError, match="missing.pt"):
        load_model(tmp_path / "missing.pt")


def test_cosine_schedule_endpoints_and_lr_in_metrics(tmp_path, small_graphs):
    from sparmodel.train import cosine_factor

    assert cosine_factor(0, 100, 3e-4, 1e-6) == pytest.approx(1.0)
    assert cosine_factor(50, 100, 3e-4, 1e-6) == pytest.approx(0.5 * (1 + 1e-6 / 3e-4))
    assert cosine_factor(100, 100, 3e-4, 1e-6) * 3e-4 == pytest.approx(1e-6)
    assert cosine_factor(150, 100, 3e-4, 1e-6) == cosine_factor(100, 100, 3e-4, 1e-6)
    res = train(_cfg(tmp_path, lr=3e-4, epochs=2), SceneDataset(small_graphs))
    assert res.metrics[-1]["lr"] == pytest.approx(1e-6)


def test_bf16_autocast_step_runs():
    """The AMP code path (bf16 autocast, used on CUDA) also runs on CPU."""
    batch = collate_scenes([random_graph(i) for i in range(2)])
    torch.manual_seed(0)
    model = SparSceneModel(ModelConfig.preset("tiny", mode_scores=True))
    opt = make_optimizer(model)
    stats = [train_step(model, batch, opt, 5.0, torch.bfloat16) for _ in range(2)]
    assert all(np.isfinite(s.loss) and s.num_supervised > 0 for s in stats)
