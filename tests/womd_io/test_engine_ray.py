"""``womd_io.engine`` on a local Ray (2 CPUs, one session for the module): the same bytes as
the local engine, a worker killed mid-shard retried by Ray, progress while it runs, and no
Ray process left behind."""

from __future__ import annotations

import os
import signal
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from proc_helpers import local_ray_session, tree_bytes
from womd_io import convert
from womd_io.convert import ShardJob, ShardResult, convert_job
from womd_io.engine import Engine, EngineKind, run
from womd_io.tfrecord import write_records

pytestmark = pytest.mark.slow
ray = pytest.importorskip("ray", reason="Ray is in the dev group; install it with uv sync")
NAMES = [f"training.tfrecord-0000{i}-of-00004" for i in range(4)]


@pytest.fixture(scope="module")
def local_ray() -> Iterator[Any]:
    with local_ray_session(__name__) as ray_mod:
        yield ray_mod


@pytest.fixture(scope="module")
def shards(tmp_path_factory: pytest.TempPathFactory, sample_payload: bytes) -> list[Path]:
    d = tmp_path_factory.mktemp("ray_src")
    for i, name in enumerate(NAMES):
        write_records(d / name, [sample_payload] * (2 + i % 2))
    return [d / n for n in NAMES]


@pytest.fixture(scope="module")
def local_out(tmp_path_factory: pytest.TempPathFactory, shards: list[Path]) -> Path:
    out = tmp_path_factory.mktemp("ray_local") / "pq"
    assert convert(shards, out, progress=False).exit_code == 0
    return out


def test_ray_engine_gives_the_local_bytes(
    local_ray: Any, shards: list[Path], local_out: Path, tmp_path: Path
) -> None:
    rep = convert(shards, tmp_path / "pq", workers=2, engine="ray", progress=False)
    assert rep.exit_code == 0 and [s.status for s in rep.shards] == ["done"] * 4
    assert tree_bytes(tmp_path / "pq") == tree_bytes(local_out)


def _kill_first_attempt(job: ShardJob, progress: Any) -> ShardResult:
    """Convert one shard; the first attempt at the first shard kills its worker (SIGKILL)
    after the first scene, with the shard's temporary table files open."""
    marker = Path(job[1]).parent / f"killed-{job[2]}"

    def progress_then_die(n: int) -> None:
        progress(n)
        if job[2] == NAMES[0] and not marker.exists():
            marker.write_text(str(os.getpid()))
            os.kill(os.getpid(), signal.SIGKILL)

    return convert_job(job, progress_then_die)


def test_worker_killed_mid_shard_is_retried_identically(
    local_ray: Any, shards: list[Path], local_out: Path, tmp_path: Path
) -> None:
    out = tmp_path / "pq"
    jobs: list[ShardJob] = [(str(s), str(out), s.name, "fail", 1) for s in shards]
    # first a conversion with batch size 1, so the killed attempt has written row groups
    ref = tmp_path / "ref"
    assert convert(shards, ref, batch_size=1, progress=False).exit_code == 0
    results: list[ShardResult] = []
    engine = Engine(EngineKind.RAY, workers=2, max_retries=2)
    run(
        jobs,
        _kill_first_attempt,
        engine,
        on_progress=lambda n: None,
        on_result=lambda r: results.append(r) is None,
    )
    assert sorted(r.status for r in results) == ["done"] * 4
    killed = sorted(p.name for p in tmp_path.glob("killed-*"))
    assert killed == [f"killed-{NAMES[0]}"]  # its first worker died mid-shard
    assert any(".tmp-" in p.name for p in out.rglob("*"))  # and left its temps
    # the dead workers' temps are what the next convert run sweeps; then the bytes match
    assert convert(shards, out, batch_size=1, progress=False).exit_code == 0
    assert tree_bytes(out) == tree_bytes(ref)


def test_ray_progress_arrives_while_it_runs(
    local_ray: Any, shards: list[Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    seen: list[tuple[str, int]] = []
    jobs: list[ShardJob] = [(str(s), str(tmp_path / "pq"), s.name, "fail", 64) for s in shards]
    run(
        jobs,
        convert_job,
        Engine(EngineKind.RAY, workers=2),
        on_progress=lambda n: seen.append(("scenes", n)),
        on_result=lambda r: seen.append(("shard", r.num_scenarios)) is None,
    )
    # each shard's scene count arrives as it finishes, before the next shard's result
    assert [k for k, _ in seen] == ["scenes", "shard"] * 4
    assert sum(n for k, n in seen if k == "scenes") == 10
    rep = convert(shards, tmp_path / "bar", engine="ray", progress=True)
    assert rep.exit_code == 0
    err = capsys.readouterr().err
    assert "convert" in err and "4/4" in err and "10 scenes" in err


def test_ray_with_memory_urls_is_refused(local_ray: Any, shards: list[Path]) -> None:
    from womd_io.errors import InputError

    with pytest.raises(InputError, match="memory:// exists in this process only"):
        convert(shards, "memory://ray-out", engine="ray", progress=False)


def _always_die(job: ShardJob, progress: Any) -> ShardResult:
    os.kill(os.getpid(), signal.SIGKILL)
    raise AssertionError("unreachable")


def test_a_job_whose_worker_always_dies_is_one_line(local_ray: Any, shards: list[Path]) -> None:
    from womd_io.engine import EngineError

    jobs: list[ShardJob] = [(str(shards[0]), "/nonexistent", NAMES[0], "fail", 64)]
    with pytest.raises(EngineError) as info:
        run(
            jobs,
            _always_die,
            Engine(EngineKind.RAY, workers=2, max_retries=0),
            on_progress=lambda n: None,
            on_result=lambda r: True,
            describe=lambda job: job[0],
        )
    assert str(info.value).startswith(f"{shards[0]}: Ray task failed after 0 retries: ")
    assert "\n" not in str(info.value)


def test_cli_engine_ray(
    local_ray: Any, shards: list[Path], local_out: Path, tmp_path: Path
) -> None:
    from typer.testing import CliRunner
    from womd_io.cli import app

    args = ["convert", *map(str, shards), "--out", str(tmp_path / "pq"), "--engine", "ray"]
    res = CliRunner().invoke(app, [*args, "--workers", "2", "--no-progress"])
    assert res.exit_code == 0, res.output
    assert "4 shards converted (10 scenarios" in res.output
    assert tree_bytes(tmp_path / "pq") == tree_bytes(local_out)
