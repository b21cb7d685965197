"""tools/gpu_check.sh and tools/bench_gpu.sh share their preamble (tools/gpu_env.sh). Without a
GPU here, their CPU path runs with a stand-in interpreter that records each call, so the shell
logic (arguments, device choice, one-line failures) is checked in seconds."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
TOOLS = ROOT / "tools"
SCRIPTS = ("gpu_check.sh", "bench_gpu.sh")
no_gpu = pytest.mark.skipif(shutil.which("nvidia-smi") is not None, reason="a GPU is present")


def _bash(*args: str | Path, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        ["bash", *map(str, args)], capture_output=True, text=True, timeout=120,
        env={**os.environ, **(env or {})},
    )  # fmt: skip


def _fake_python(tmp_path: Path) -> tuple[Path, Path]:
    """An executable that appends its arguments to calls.txt and succeeds."""
    calls = tmp_path / "calls.txt"
    fake = tmp_path / "python"
    fake.write_text(f'#!/bin/sh\necho "$*" | head -c 300 >> {calls}; echo >> {calls}\nexit 0\n')
    fake.chmod(0o755)
    return fake, calls


def test_scripts_parse() -> None:
    for name in ("gpu_env.sh", *SCRIPTS):
        res = _bash("-n", TOOLS / name)
        assert res.returncode == 0, (name, res.stderr)


@pytest.mark.parametrize("script", SCRIPTS)
def test_usage_and_missing_python_fail_in_one_line(script: str, tmp_path: Path) -> None:
    res = _bash(TOOLS / script)
    assert res.returncode == 2 and res.stderr.count("\n") == 1
    assert res.stderr.startswith("usage: ") and "OUT_DIR" in res.stderr
    res = _bash(TOOLS / script, tmp_path / "out", env={"PYTHON": str(tmp_path / "nope")})
    assert res.returncode == 2
    assert res.stderr == f"no python at {tmp_path / 'nope'} (run 'uv sync' first or set PYTHON)\n"


@no_gpu
@pytest.mark.parametrize(
    ("script", "var"), [(SCRIPTS[0], "GPU_CHECK_DEVICE"), (SCRIPTS[1], "BENCH_DEVICE")]
)
def test_asking_for_cuda_without_a_gpu_fails_in_one_line(script: str, var: str, tmp_path) -> None:
    fake, calls = _fake_python(tmp_path)
    res = _bash(TOOLS / script, tmp_path / "out", env={"PYTHON": str(fake), var: "cuda"})
    assert res.returncode == 2
    assert res.stderr == f"{var}=cuda but no usable CUDA device (nvidia-smi and torch.cuda)\n"
    assert not calls.exists()  # failed before running anything
    res = _bash(TOOLS / script, tmp_path / "out", env={"PYTHON": str(fake), var: "tpu"})
    assert (res.returncode, res.stderr) == (2, f"{var} must be auto, cuda or cpu, got 'tpu'\n")


@no_gpu
def test_bench_gpu_cpu_path(tmp_path: Path) -> None:
    fake, calls = _fake_python(tmp_path)
    out = tmp_path / "rel"
    res = _bash(TOOLS / "bench_gpu.sh", out, env={"PYTHON": str(fake)})
    assert res.returncode == 0, res.stderr
    assert (out / "gpu.txt").read_text() == "no CUDA device: CPU fallback (short run)\n"
    env = (out / "env.txt").read_text().splitlines()
    assert [line.split(":")[0] for line in env[:3]] == ["date_utc", "git", "cpu"]
    log = (out / "log.txt").read_text()
    assert "no CUDA device, CPU fallback" in log and "fp32 exit 0" in log and "bf16 exit 0" in log
    bench = [c for c in calls.read_text().splitlines() if c.startswith("-m sparmodel.bench")]
    assert len(bench) == 2
    assert "--device cpu --scenes 1,2 --preset paper --source synthetic" in bench[0]
    assert f"--work {out}/data" in bench[0] and "--variants sparse,dense" in bench[0]
    assert "--dtype bf16 --variants sparse" in bench[1]


@no_gpu
def test_gpu_check_cpu_path(tmp_path: Path) -> None:
    fake, calls = _fake_python(tmp_path)
    out = tmp_path / "check"
    res = _bash(TOOLS / "gpu_check.sh", out, env={"PYTHON": str(fake), "GPU_CHECK_DEVICE": "cpu"})
    assert res.returncode == 0, res.stderr
    steps = (out / "steps.md").read_text().splitlines()
    assert [s.split("|")[1].strip() for s in steps] == [
        "data", "train_first_half", "train_resume", "syncs", "evaluate", "predict", "viz",
        "export", "onnx_check", "bench_gpu",
    ]  # fmt: skip
    summary = (out / "summary.md").read_text()
    assert "- device: cpu; card: none (CPU:" in summary and "result: PASS" in summary
    made = calls.read_text().splitlines()
    train = [c for c in made if c.startswith("-m sparmodel.cli train")]
    assert len(train) == 2 and "--preset tiny" in train[0] and "--device cpu" in train[0]
    # bench_gpu.sh ran on the device gpu_check chose, with the short CPU settings
    assert any(
        c.startswith("-m sparmodel.bench --device cpu --scenes 1 --preset tiny") for c in made
    )
