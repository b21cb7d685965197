"""``scenegraph build --engine ray`` on a local Ray (2 CPUs, one session for the module): the
bytes of the local engine, progress while it runs, a worker killed mid-shard retried by Ray,
a shard whose worker dies beyond the retries as one line and a rerun that completes it, and
no Ray process left behind."""

from __future__ import annotations

import os
import signal
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from proc_helpers import local_ray_session, still_alive
from scenegraph.cache import CacheError, build_cache, open_cache
from scenegraph.cache_build import BuildJob
from scenegraph.cache_build import build_job as real_build_job
from sg_build import BUILD_CFG, tree
from womd_io.engine import EngineError
from womd_io.errors import ExitCode, InputError, run_cli
from womd_io.integrity import temp_owner

pytestmark = pytest.mark.slow
pytest.importorskip("ray", reason="Ray is in the dev group; install it with uv sync")


@pytest.fixture(scope="module")
def local_ray() -> Iterator[Any]:
    with local_ray_session(__name__) as ray_mod:
        yield ray_mod


def test_ray_build_gives_the_local_bytes_with_progress(
    local_ray: Any, dataset: Path, local_cache: Path, tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:  # fmt: skip
    from scenegraph.cli import app

    args = ["build", str(dataset), "--out", str(tmp_path / "graphs"), "--radius", "8"]
    with pytest.raises(SystemExit) as info:
        run_cli(app, [*args, "--strategy", "OF", "--engine", "ray", "--workers", "2"])
    out = capsys.readouterr()
    assert info.value.code == 0, out.err
    assert "5 scenes" in out.out
    assert "graph shards (5 scenes)" in out.err and "100%" in out.err  # the bar on stderr
    assert tree(tmp_path / "graphs") == tree(local_cache.parent)  # every file, no temps
    with pytest.raises(InputError, match="memory:// exists in this process only"):
        build_cache("memory://sg-ray/pq", tmp_path / "m", BUILD_CFG, engine="ray")


def _die_mid_shard(job: BuildJob, progress: Any) -> Any:
    """Build one shard; after its first scene the worker building shard 0 kills itself
    (SIGKILL): once, or every time while ``die-always`` exists beside the output root."""
    arrow = Path(job[2])
    flags = arrow.parent.parent.parent

    def progress_then_die(n: int) -> None:
        progress(n)
        if arrow.name == "shard-00000.arrow" and (
            (flags / "die-always").exists() or not (flags / "killed-once").exists()
        ):
            (flags / "killed-once").write_text(str(os.getpid()))
            os.kill(os.getpid(), signal.SIGKILL)

    return real_build_job(job, progress_then_die)


def test_worker_killed_mid_shard_is_retried_identically(
    local_ray: Any, dataset: Path, local_cache: Path, tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:  # fmt: skip
    cb = sys.modules["scenegraph.cache_build"]
    monkeypatch.setattr(cb, "build_job", _die_mid_shard)  # what the driver sends to Ray
    cache = build_cache(dataset, tmp_path / "graphs", BUILD_CFG, workers=2, engine="ray")
    assert (tmp_path / "killed-once").exists()  # a worker died with shard 0 half written
    assert tree(cache.parent) == tree(local_cache.parent)  # its temps swept, the same bytes


def test_worker_dying_beyond_retries_is_one_line_and_a_rerun_completes(
    local_ray: Any, dataset: Path, local_cache: Path, tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:  # fmt: skip
    (tmp_path / "die-always").write_text("")  # as a node that is lost on every attempt
    cb = sys.modules["scenegraph.cache_build"]
    monkeypatch.setattr(cb, "build_job", _die_mid_shard)
    out = tmp_path / "graphs"
    with pytest.raises(EngineError) as info:
        build_cache(dataset, out, BUILD_CFG, workers=2, engine="ray", max_retries=0)
    line = str(info.value)
    assert "\n" not in line and info.value.exit_code == ExitCode.INPUT
    assert line.startswith(f"{dataset}/scenarios/a.tfrecord.parquet (source shard a.tfrecord")
    assert "Ray task failed after 0 retries" in line and "rerun the command" in line
    with pytest.raises(CacheError, match="incomplete, shard shard-00000.arrow"):
        open_cache(out, BUILD_CFG)  # never presented as complete
    monkeypatch.undo()
    writers = [o.pid for p in out.rglob(".*") if (o := temp_owner(p.name)) is not None]
    assert not still_alive(writers, timeout=30)  # the lost workers are gone before the rerun
    cache = build_cache(dataset, out, BUILD_CFG)  # the rerun (here in this process)
    assert tree(cache.parent) == tree(local_cache.parent)
