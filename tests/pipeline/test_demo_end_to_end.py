"""The demo end to end at CI size: synthetic shards -> Parquet -> graphs -> training -> metrics ->
report; a short training run must beat constant velocity on held-out synthetic scenes.

Sized for the CI budget (about a minute on 2 cores): 32 training and 8 held-out scenes of the
``small`` synthetic preset, 120 steps of 4 scenes on one CPU thread (a fixed step count, not a
time budget, so the result does not depend on how busy the machine is).
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from sparmodel.checkpoint import load_model
from sparmodel.demo import DemoConfig, DemoResult, run_demo

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory: pytest.TempPathFactory) -> DemoResult:
    out = tmp_path_factory.mktemp("demo")
    cfg = DemoConfig(
        out=out, scenes=40, synth_preset="small", num_shards=2, minutes=10.0, max_steps=120,
        batch_scenes=4, pictures=2, threads=1, seed=0,
    )  # fmt: skip
    threads = torch.get_num_threads()
    try:
        return run_demo(cfg, progress=False)
    finally:
        torch.set_num_threads(threads)


@pytest.mark.slow
def test_report_files(demo_run: DemoResult) -> None:
    rd = demo_run.report_dir
    for name in ("metrics.md", "metrics.json", "training_curve.png"):
        assert (rd / name).is_file(), name
    scenes = sorted(rd.glob("scene_*.png"))
    assert len(scenes) == 2
    for p in [rd / "training_curve.png", *scenes]:
        assert p.read_bytes()[:8] == PNG_MAGIC
    assert all(p.exists() for p in demo_run.files)
    text = (rd / "metrics.md").read_text()
    assert demo_run.headline.sentence() in text
    assert "constant velocity" in text and "| 8 s |" in text
    data = json.loads((rd / "metrics.json").read_text())
    assert data["headline"]["model_min_fde_8s"] == pytest.approx(demo_run.headline.model_min_fde_8s)
    assert set(data["results"]) == {"SparScene (this run)", "constant velocity"}
    # the stage artifacts exist where the layout says
    out = demo_run.out
    assert len(list((out / "synthetic" / "train").glob("*.tfrecord*"))) == 2
    assert (out / "parquet" / "heldout" / "manifest.json").is_file()
    assert (out / "model" / "history.json").is_file()
    # the model folder is a sparmodel train run: its records, run file and TensorBoard events
    records = [json.loads(x) for x in (out / "model" / "metrics.jsonl").read_text().splitlines()]
    assert records[-1]["global_step"] == demo_run.history.step[-1] == 120
    assert demo_run.history.val_step == [r["global_step"] for r in records]
    assert (out / "model" / "run.toml").is_file() and (out / "model" / "tensorboard").is_dir()
    assert demo_run.checkpoint == out / "model" / "last.pt"


@pytest.mark.slow
def test_training_beats_constant_velocity(demo_run: DemoResult) -> None:
    h = demo_run.headline
    assert len(demo_run.history.step) == 120
    assert demo_run.history.loss[-1] < demo_run.history.loss[0]
    assert h.num_objects > 0
    assert h.model_min_fde_8s < h.cv_min_fde_8s, h.sentence()
    cv = demo_run.cv_metrics.get("ALL", 8).min_fde
    assert h.cv_min_fde_8s == pytest.approx(cv)


@pytest.mark.slow
def test_checkpoint_reloads(demo_run: DemoResult) -> None:
    model, cfg = load_model(demo_run.checkpoint)
    assert cfg.variant == "full"
    assert sum(p.numel() for p in model.parameters()) > 0


@pytest.mark.slow
def test_real_scene_drawn_when_available(demo_run: DemoResult, womd_sample_path: Path) -> None:
    # womd_sample_path skips the test when the real sample is absent
    real = demo_run.real_scene
    assert real is not None and "error" not in real, real
    assert real["scenarios"] and real["pictures"]
    for p in real["pictures"]:
        assert Path(p).read_bytes()[:8] == PNG_MAGIC
    assert real["objects"] >= 1
