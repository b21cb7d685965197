"""Training: overfitting, exact resume, NaN stop, checkpoints."""

from __future__ import annotations

import dataclasses
import json
import math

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


# -- ends: max_steps, time budget, warm-up (the demo's and the studies' training) -------------


def test_schedule_warmup_cosine_over_the_time_budget():
    from sparmodel.train import Schedule

    b = Schedule(lr=1e-3, min_lr=1e-5, time_budget_s=60.0, warmup_steps=10)
    assert b.lr_at(0, 0.0) == pytest.approx(1e-4)  # first warm-up step
    assert b.lr_at(9, 0.0) == pytest.approx(1e-3)
    assert b.lr_at(100, 30.0) == pytest.approx(1e-5 + (1e-3 - 1e-5) * 0.5)
    assert b.lr_at(100, 60.0) == pytest.approx(1e-5)
    assert b.lr_at(100, 180.0) == pytest.approx(1e-5)  # clamped past the budget
    values = [b.lr_at(50, 6.0 * f) for f in range(11)]
    assert all(x >= y for x, y in zip(values, values[1:], strict=False))
    assert not b.finished(10_000, 59.9) and b.finished(0, 60.0)
    # the nearer end sets the progress: 40 of 100 steps beats 6 of 60 seconds
    both = Schedule(lr=1e-3, min_lr=1e-5, planned_steps=100, time_budget_s=60.0)
    assert both.progress(40, 6.0) == pytest.approx(0.4) and both.progress(10, 30.0) == 0.5
    assert both.finished(100, 0.0) and not both.finished(99, 59.0)
    assert math.isclose(Schedule(1e-3, 1e-5, time_budget_s=1.0).lr_at(0, 0.0), 1e-3)
    with pytest.raises(ValueError, match="needs an end"):
        Schedule(1e-3, 1e-5)
    with pytest.raises(ValueError, match="time_budget_s"):
        TrainConfig(cache="c", out="o", time_budget_s=0)
    with pytest.raises(ValueError, match="min_lr"):
        TrainConfig(cache="c", out="o", lr=1e-4, min_lr=1e-3)
    with pytest.raises(ValueError, match="needs an end"):
        TrainConfig(cache="c", out="o", epochs=0)


def test_time_budget_stops_inside_an_epoch_with_a_resumable_checkpoint(tmp_path, small_graphs):
    from sparmodel.train import TrainHistory

    ds = SceneDataset(small_graphs)  # 4 scenes, 2 per batch: 2 steps per epoch
    hist = TrainHistory()
    # the budget is checked before every step: the first step always runs, then it is spent
    res = train(_cfg(tmp_path, epochs=0, time_budget_s=1e-9), ds, ds, on_step=hist.on_step)
    assert res.stopped == "time_budget" and res.global_step == 1 and hist.step == [1]
    assert res.train_time_s > 0 and hist.elapsed_s == [pytest.approx(res.train_time_s)]
    assert hist.epochs == 0.5 and hist.scenes_seen == 2
    (rec,) = res.metrics
    assert rec["partial"] is True and rec["global_step"] == 1 and "val_minFDE" in rec
    hist.add_validation(res.metrics)
    assert hist.val_step == [1] and hist.val_min_fde == [rec["val_minFDE"]]
    ckpt = load_checkpoint(tmp_path / "last.pt")
    assert ckpt["sampler"] == {"epoch": 0, "start_batch": 1, "seed": 0}
    assert ckpt["epoch"] == 0 and ckpt["global_step"] == 1
    assert not list(tmp_path.glob("checkpoint_epoch*.pt"))  # only whole epochs get one
    # the clock is saved: resuming the spent budget trains nothing more
    again = train(_cfg(tmp_path, epochs=0, time_budget_s=1e-9, resume=True), ds, ds)
    assert again.stopped == "time_budget" and again.metrics == [] and again.global_step == 1


def test_max_steps_stop_mid_epoch_then_resume_equals_straight(tmp_path, small_graphs):
    """A run cut at step 3 (inside epoch 2) and resumed to step 5 equals 5 steps straight, bit
    for bit (a flat lr, so the two invocations' schedules agree)."""
    ds = SceneDataset(small_graphs)
    flat = dict(epochs=0, lr=3e-3, min_lr=3e-3)
    straight = train(_cfg(tmp_path / "a", max_steps=5, **flat), ds)
    assert straight.stopped == "max_steps" and straight.global_step == 5
    assert [(m["epoch"], m.get("partial", False)) for m in straight.metrics] == [
        (1, False), (2, False), (3, True)
    ]  # fmt: skip
    first = train(_cfg(tmp_path / "b", max_steps=3, **flat), ds)
    assert first.global_step == 3 and first.metrics[-1]["partial"] is True
    resumed = train(_cfg(tmp_path / "b", max_steps=5, resume=True, **flat), ds)
    assert resumed.global_step == 5
    sa, sb = straight.model.state_dict(), resumed.model.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert resumed.metrics[-1]["train_loss"] == straight.metrics[-1]["train_loss"]


def test_train_cli_defaults_are_the_train_config_defaults():
    """One source of truth: every TrainConfig field is a flag (or set through --config / the
    model flags) and --help shows the dataclass default."""
    import typer
    from sparmodel.cli import _TRAIN_FLAGS, app

    fields = {f.name: f for f in dataclasses.fields(TrainConfig)}
    assert set(fields) - set(_TRAIN_FLAGS) == {"model_overrides", "resume"}
    params = {p.name: p for p in typer.main.get_command(app).commands["train"].params}
    for name in _TRAIN_FLAGS:
        if name in ("cache", "out"):
            continue
        f = fields[name]
        shown = "none" if f.default is None else str(f.default)
        assert params[name].show_default == shown, name
        assert params[name].default is None, name  # unset flags leave the dataclass default
    assert (params["preset"].show_default, params["workers"].show_default) == ("paper", "2")


def test_target_weight_reweights_the_step_and_reaches_the_training_loop(tmp_path, small_graphs):
    """train_step's loss is sum_i w_i L_i / sum_i w_i with w = target_weight on the
    tracks_to_predict agents; TrainConfig.target_weight reaches the loop; 1 is the plain mean."""
    from sparmodel.loss import per_mode_errors, supervised_mask

    batch = collate_scenes([random_graph(i, num_agents=7, num_lanes=8) for i in range(3)])
    a = batch.agents
    sup = supervised_mask(a.visible, a.future_valid)
    ttp = a.to_predict[sup]
    assert 0 < int(ttp.sum()) < int(sup.sum())  # both kinds in the batch
    losses = {}
    for w in (1.0, 4.0):
        torch.manual_seed(0)
        model = SparSceneModel(ModelConfig.preset("tiny"))
        with torch.no_grad():
            out = model.eval()(batch)
            per = per_mode_errors(out.trajectories[sup], a.future[sup], a.future_valid[sup])
            per = per.min(-1).values
        weights = torch.where(ttp, w, 1.0)
        step = train_step(model, batch, make_optimizer(model), target_weight=w)
        want = float((per * weights).sum() / weights.sum())
        assert step.loss == pytest.approx(want, rel=1e-5)
        losses[w] = step.loss
    assert losses[4.0] != pytest.approx(losses[1.0], rel=1e-3)
    ds = SceneDataset(small_graphs)
    plain = train(_cfg(tmp_path / "plain", epochs=1), ds)
    weighted = train(_cfg(tmp_path / "weighted", epochs=1, target_weight=5.0), ds)
    assert plain.metrics[0]["train_loss"] != weighted.metrics[0]["train_loss"]
    with pytest.raises(ValueError, match="target_weight must be > 0"):
        TrainConfig(cache="c", out="o", epochs=1, target_weight=0.0)
