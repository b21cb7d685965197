"""Two `scenegraph build` processes into one output root, one killed with SIGKILL mid-shard, then
rerun: the result is byte-identical to one clean run and no temp file is left (issue 10)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from proc_helpers import tree_bytes
from scenegraph.cache import build_cache
from scenegraph.config import GraphConfig
from sg_scenes import random_scenario
from womd_io.codec import encode_scenario
from womd_io.tfrecord import write_records

CFG = GraphConfig(radius=8.0, strategy="OF")
ARGS = ["--radius", "8", "--strategy", "OF", "--no-progress"]


def _build(src: Path, out: Path, *extra: str) -> subprocess.Popen[str]:
    cmd = [sys.executable, "-m", "scenegraph.cli", "build", str(src), "--out", str(out)]
    return subprocess.Popen(
        [*cmd, *ARGS, *extra], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )


def _wait_for_temp(cache: Path, pid: int, proc: subprocess.Popen[str], timeout: float) -> Path:
    """The first temp file of ``pid`` in ``cache`` (a shard being written right now)."""
    tag = f"-{pid}-"
    end = time.monotonic() + timeout
    while time.monotonic() < end and proc.poll() is None:
        if cache.is_dir():
            hits = [p for p in cache.iterdir() if p.name.startswith(".shard-") and tag in p.name]
            if hits:
                return hits[0]
        time.sleep(0.002)
    raise AssertionError(f"no temp file of pid {pid} appeared (exit {proc.poll()})")


@pytest.mark.slow
def test_two_builders_one_killed_mid_shard_then_rerun(tmp_path: Path) -> None:
    src = tmp_path / "src"
    src.mkdir()
    for k in range(3):  # shards big enough that writing one takes a while
        scenes = [random_scenario(100 * k + i, num_lanes=24, num_agents=16) for i in range(12)]
        write_records(src / f"{k}.tfrecord", [encode_scenario(s) for s in scenes])
    build_cache(src, tmp_path / "clean", CFG)
    want = tree_bytes(tmp_path / "clean")

    out = tmp_path / "shared"
    cache = out / CFG.config_hash()[:16]
    full = _build(src, out)  # every shard
    half = _build(src, out, "--shard-index", "1", "--num-shards", "2")  # shard 1
    tmp = _wait_for_temp(cache, half.pid, half, timeout=120)
    os.kill(half.pid, signal.SIGKILL)
    half.wait()
    assert half.returncode == -signal.SIGKILL
    assert tmp.exists()  # killed mid-shard: its partial file is still there
    _, err = full.communicate(timeout=300)
    assert full.returncode == 0, err  # the other job's start-up cleanup left our temps alone

    rerun = _build(src, out, "--shard-index", "1", "--num-shards", "2")
    _, err = rerun.communicate(timeout=300)
    assert rerun.returncode == 0, err
    assert tree_bytes(out) == want  # byte-identical shards, sidecars and manifest; no temps


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc").is_dir(), reason="needs /proc to find processes")
def test_kill_9_with_workers_leaves_no_processes(tmp_path: Path) -> None:
    """`build --workers 2` killed with SIGKILL mid-shard: its spawned workers (and the resource
    tracker) exit too (``womd_io.workers.exit_with_parent``), and a rerun finishes the cache."""
    from proc_helpers import descendants, still_alive, wait_for

    src = tmp_path / "src"
    src.mkdir()
    for k in range(4):
        scenes = [random_scenario(10 * k + i, num_lanes=30, num_agents=12) for i in range(6)]
        write_records(src / f"{k}.tfrecord", [encode_scenario(s) for s in scenes])
    out = tmp_path / "out"
    proc = _build(src, out, "--workers", "2")
    seen: set[int] = set()

    def busy() -> bool:
        seen.update(descendants(proc.pid))
        cache = out / CFG.config_hash()[:16]
        writing = cache.is_dir() and any(p.name.startswith(".shard-") for p in cache.iterdir())
        return (writing and len(seen) >= 2) or proc.poll() is not None

    assert wait_for(busy, timeout=120)
    seen.update(descendants(proc.pid))
    assert proc.poll() is None, "the build ended before it could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=60)
    assert len(seen) >= 2, "the build started no worker processes"
    left = still_alive(seen, timeout=20)
    assert not left, left
    rerun = _build(src, out)
    _, err = rerun.communicate(timeout=300)
    assert rerun.returncode == 0, err
    clean = tmp_path / "clean"
    build_cache(src, clean, CFG)
    assert tree_bytes(out) == tree_bytes(clean)
