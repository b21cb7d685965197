"""`sparmodel` paths that load a checkpoint or a graph cache: a missing, truncated, corrupt or
wrong kind of file is one line naming it with its exit code (docs/errors.md), no traceback."""

from __future__ import annotations

import collections
import json
import re
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest
import torch
from sparmodel.checkpoint import load_checkpoint, load_model, save_checkpoint
from sparmodel.cli import app
from sparmodel.config import ModelConfig
from sparmodel.model import SparSceneModel
from womd_io.errors import InputError, IntegrityError, run_cli


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory: pytest.TempPathFactory) -> Path:
    cfg = ModelConfig.preset("tiny")
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("ck") / "model.pt"
    return save_checkpoint(path, SparSceneModel(cfg), cfg, include_rng=False)


def bad_files(ckpt: Path, d: Path) -> dict[str, tuple[Path, type, str, int]]:
    """name -> (file, exception class, message part, exit code)."""
    raw = ckpt.read_bytes()
    (d / "trunc.pt").write_bytes(raw[: len(raw) // 2])
    (d / "empty.pt").write_bytes(b"")
    (d / "json.pt").write_text(json.dumps({"model": 1}))
    with zipfile.ZipFile(d / "zip.pt", "w") as z:
        z.writestr("a.txt", "not a checkpoint")
    torch.save({"weights": torch.zeros(2)}, d / "other.pt")  # a torch file, not ours
    torch.save({"model": {}, "config": "{}", "format": 1, "x": collections.OrderedDict()},
               d / "badcfg.pt")  # fmt: skip
    return {
        "missing": (d / "nope.pt", FileNotFoundError, "does not exist", 1),
        "truncated": (d / "trunc.pt", IntegrityError, "truncated or corrupt", 4),
        "empty": (d / "empty.pt", IntegrityError, "empty file", 4),
        "json": (d / "json.pt", InputError, "not a torch checkpoint (not a zip archive)", 1),
        "zip": (d / "zip.pt", InputError, "not readable as a torch checkpoint", 1),
        "other": (d / "other.pt", InputError, "not a sparmodel checkpoint", 1),
        "badcfg": (d / "badcfg.pt", InputError, "weights do not fit its model config", 1),
    }


CASES = ["missing", "truncated", "empty", "json", "zip", "other", "badcfg"]


@pytest.mark.parametrize("case", CASES)
def test_load_errors_name_the_file(ckpt: Path, tmp_path: Path, case: str) -> None:
    path, exc, text, _ = bad_files(ckpt, tmp_path)[case]
    with pytest.raises(exc, match=re.escape(text)) as info:
        load_model(path)
    assert str(path) in str(info.value) and "\n" not in str(info.value)
    assert isinstance(info.value, FileNotFoundError | ValueError)  # what callers caught before


def test_good_checkpoint_still_loads(ckpt: Path) -> None:
    assert load_checkpoint(ckpt)["format"] == 1
    model, cfg = load_model(ckpt)
    assert cfg == ModelConfig.preset("tiny") and not model.training


def _cli(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    with pytest.raises(SystemExit) as info:
        run_cli(app, argv, prog_name="sparmodel")
    _, err = capsys.readouterr()
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    return int(info.value.code or 0), lines[0]


@pytest.mark.parametrize("case", CASES)
def test_evaluate_and_predict_one_line(ckpt: Path, tmp_path: Path, case: str, capsys) -> None:  # type: ignore[no-untyped-def]
    path, _, text, code = bad_files(ckpt, tmp_path)[case]
    got, line = _cli(["evaluate", str(path), "--cache", str(tmp_path)], capsys)
    assert got == code and str(path) in line and text in line
    argv = ["predict", str(path), "--cache", str(tmp_path), "--out", str(tmp_path / "p.parquet")]
    got, line = _cli(argv, capsys)
    assert got == code and text in line


@pytest.mark.slow
def test_console_entry_point_one_line(ckpt: Path, tmp_path: Path) -> None:
    """The real entry point (``python -m sparmodel.cli`` = ``sparmodel.cli:main``)."""
    path = bad_files(ckpt, tmp_path)["truncated"][0]
    cmd = [sys.executable, "-m", "sparmodel.cli", "evaluate", str(path), "--cache", str(tmp_path)]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert res.returncode == 4 and len(lines) == 1, res.stderr
    assert (
        lines[0]
        == f"error: checkpoint {path}: truncated or corrupt (its zip archive is unreadable)"
    )


def test_corrupt_or_old_cache_is_one_line(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    cache = tmp_path / "graphs"
    cache.mkdir()
    (cache / "manifest.json").write_text('{"format": "scenegraph-cache", "schema_ver')
    code, line = _cli(["evaluate", "--baseline", "cv", "--cache", str(cache)], capsys)
    assert code == 4 and f"{cache / 'manifest.json'}: not valid JSON" in line
    (cache / "manifest.json").write_text('{"format": "scenegraph-cache", "schema_version": 1}')
    code, line = _cli(["evaluate", "--baseline", "cv", "--cache", str(cache)], capsys)
    assert code == 4 and "schema version 1 but this scenegraph reads version 3" in line
    assert f"rebuild the cache with `scenegraph build SRC --out {tmp_path}`" in line
    argv = ["train", "--cache", str(cache), "--out", str(tmp_path / "run"), "--preset", "tiny"]
    code, line = _cli([*argv, "--no-progress", "--workers", "0", "--device", "cpu"], capsys)
    assert code == 4 and "schema version 1" in line


def test_cli_module_imports_are_light() -> None:
    """Importing the CLI (all --help and argument errors need) loads no torch/numpy/pyarrow."""
    code = (
        "import sys, sparmodel.cli; print(sorted(m for m in "
        "('numpy', 'pyarrow', 'torch', 'scipy', 'matplotlib') if m in sys.modules))"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert res.stdout.strip() == "[]"


@pytest.mark.slow
def test_bench_machine_info_prints_no_library_warning() -> None:
    """`sparmodel bench` used to import torch_geometric for its version string, which printed
    torch's "`torch.jit.script` is deprecated" FutureWarning on every run."""
    code = (
        "import torch; from sparmodel.bench.runner import machine_info; "
        "print(machine_info(torch.device('cpu'))['torch_geometric'])"
    )
    res = subprocess.run(
        [sys.executable, "-W", "error", "-c", code], capture_output=True, text=True, timeout=600
    )
    assert res.returncode == 0, res.stderr
    assert "Warning" not in res.stderr and res.stdout.strip().count(".") >= 1
