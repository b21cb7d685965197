"""Fast checks of the demo's pieces: CLI wiring, configuration, WOMD sample discovery, training
configuration."""

from __future__ import annotations

from pathlib import Path

import pytest
import typer
from sparmodel.demo import DemoConfig, find_womd_sample, with_overrides
from sparmodel.demo_cli import register
from typer.testing import CliRunner


def _app() -> typer.Typer:
    app = typer.Typer()

    @app.callback()
    def main() -> None:  # a group, so "demo" stays a sub-command as in sparmodel's CLI
        pass

    register(app)
    return app


def test_cli_help_has_example() -> None:
    res = CliRunner().invoke(_app(), ["demo", "--help"], env={"COLUMNS": "120"})
    assert res.exit_code == 0, res.output
    for word in ("--out", "--minutes", "--scenes", "--womd", "--seed", "Example"):
        assert word in res.output
    assert "sparmodel demo --out demo_out --minutes 3" in res.output


def test_cli_rejects_bad_values(tmp_path: Path) -> None:
    app, env = _app(), {"COLUMNS": "400"}
    res = CliRunner().invoke(app, ["demo", "--out", str(tmp_path), "--scenes", "1"], env=env)
    assert res.exit_code != 0 and "--scenes" in res.output
    missing = tmp_path / "nope.tfrecord"
    res = CliRunner().invoke(app, ["demo", "--out", str(tmp_path), "--womd", str(missing)], env=env)
    assert res.exit_code != 0 and "no such file or folder" in res.output
    assert not (tmp_path / "synthetic").exists()  # refused before any work


def test_demo_config_split_and_validation() -> None:
    cfg = DemoConfig(scenes=300)
    assert (cfg.num_train, cfg.num_heldout) == (240, 60)
    small = DemoConfig(scenes=20)
    assert (small.num_train, small.num_heldout) == (12, 8)
    assert DemoConfig(scenes=5).num_heldout == 4  # never all of them
    assert with_overrides(cfg, minutes=None, scenes=40).scenes == 40
    assert with_overrides(cfg, minutes=None).minutes == cfg.minutes
    g = cfg.graph_config()
    assert (g.radius, g.strategy, g.max_lane_length) == (30.0, "OFF", None)
    assert cfg.model_config().variant == "full"
    with pytest.raises(ValueError, match="--minutes"):
        DemoConfig(minutes=0)
    with pytest.raises(ValueError, match="--scenes"):
        DemoConfig(scenes=1)


def test_demo_trains_with_the_cpu_budget_recipe(tmp_path: Path) -> None:
    cfg = DemoConfig(minutes=2.5, batch_scenes=4, lr=2e-3, seed=3, variant="AL+G12")
    t = cfg.train_config(tmp_path / "model", tmp_path / "graphs")
    assert (t.time_budget_s, t.max_steps, t.epochs) == (150.0, None, 0)
    assert (t.batch_scenes, t.lr, t.min_lr, t.warmup_steps, t.seed) == (4, 2e-3, 1e-5, 20, 3)
    assert (t.device, t.workers, t.amp, t.progress) == ("cpu", 0, False, False)
    assert (t.logger, t.pictures, t.keep) == ("tensorboard", 0, 1)
    assert t.model_config() == cfg.model_config()
    assert (t.out, t.cache) == (str(tmp_path / "model"), str(tmp_path / "graphs"))
    assert with_overrides(cfg, max_steps=7).train_config(tmp_path, tmp_path).max_steps == 7
    with pytest.raises(ValueError, match="val_scenes"):
        DemoConfig(val_scenes=-1)


def test_find_womd_sample(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    f = tmp_path / "womd" / "motion_data_one_scenario.tfrecord"
    f.parent.mkdir()
    f.write_bytes(b"")
    assert find_womd_sample(f) == f
    assert find_womd_sample(f.parent) == f
    with pytest.raises(FileNotFoundError, match="no such file"):
        find_womd_sample(tmp_path / "missing.tfrecord")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(FileNotFoundError, match="no TFRecord file"):
        find_womd_sample(empty)
    monkeypatch.setenv("SPARSCENE_DATA", str(tmp_path))
    assert find_womd_sample() == f
    monkeypatch.setenv("SPARSCENE_DATA", str(empty))
    assert find_womd_sample() is None
    monkeypatch.delenv("SPARSCENE_DATA")
    repo = tmp_path / "repo"
    (tmp_path / "shared" / "data" / "womd").mkdir(parents=True)
    g = tmp_path / "shared" / "data" / "womd" / "motion_data_one_scenario.tfrecord"
    g.write_bytes(b"")
    assert find_womd_sample(repo_root=repo) == g


def test_demo_config_rejects_unknown_names() -> None:
    with pytest.raises(ValueError, match="unknown SynthConfig preset 'nope'"):
        DemoConfig(synth_preset="nope")
    with pytest.raises(ValueError, match="variant"):
        DemoConfig(variant="AL+G3")
    with pytest.raises(ValueError, match="strategy"):
        DemoConfig(strategy="OXF")
    with pytest.raises(ValueError, match="threads"):
        DemoConfig(threads=0)


def test_cli_help_defaults_match_config() -> None:
    res = CliRunner().invoke(_app(), ["demo", "--help"], env={"COLUMNS": "300"})
    d = DemoConfig()
    assert f"[default: {d.minutes}]" in res.output
    assert f"[default: {d.scenes}]" in res.output
    assert f"[default: {d.pictures}]" in res.output
