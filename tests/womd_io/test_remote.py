"""fsspec URLs for sources and outputs (memory://, file://, an HTTP server on 127.0.0.1), and
job arrays (``--shard-index/--num-shards``): the same bytes as local paths, one-line errors."""

from __future__ import annotations

import collections
import importlib
import importlib.util
import json
import socket
import sys
import uuid
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import fsspec
import pytest
from http_helpers import CountingHandler as _CountingHandler
from http_helpers import serve_folder
from typer.testing import CliRunner
from womd_helpers import assert_scenarios_equal
from womd_io import convert, read_scenarios, read_tfrecord_scenarios
from womd_io.cli import app
from womd_io.convert import load_manifest
from womd_io.errors import ExitCode, InputError, run_cli
from womd_io.reader import PartialDatasetWarning, dataset_shards, usable_shards
from womd_io.shards import TABLE_NAMES, verify_dataset
from womd_io.storage import filesystem, location
from womd_io.tfrecord import write_records

SHARDS = ("a.tfrecord", "b.tfrecord.gz", "c.tfrecord")


@pytest.fixture(scope="module")
def local_shards(tmp_path_factory: pytest.TempPathFactory, sample_payload: bytes) -> Path:
    """Three small shards (one gzip) of the real sample, 1-2 scenes each."""
    d = tmp_path_factory.mktemp("src")
    write_records(d / SHARDS[0], [sample_payload])
    write_records(d / SHARDS[1], [sample_payload] * 2, compression="gzip")
    write_records(d / SHARDS[2], [sample_payload])
    return d


@pytest.fixture(scope="module")
def local_out(tmp_path_factory: pytest.TempPathFactory, local_shards: Path) -> Path:
    out = tmp_path_factory.mktemp("local") / "pq"
    assert convert([local_shards / s for s in SHARDS], out, progress=False).exit_code == 0
    return out


def _tables(root: str, name: str) -> dict[str, bytes]:
    fs, base = filesystem(root) if "://" in root else (None, root)
    out = {}
    for t in TABLE_NAMES:
        p = f"{base.rstrip('/')}/{t}/{name}.parquet"
        out[t] = fs.cat_file(p) if fs is not None else Path(p).read_bytes()
    return out


def assert_same_tables(root: str, local: Path) -> None:
    for s in SHARDS:
        assert _tables(root, s) == _tables(str(local), s), s


@pytest.fixture
def memory_root() -> Iterator[str]:
    root = f"memory://womd-test-{uuid.uuid4().hex}"
    yield root
    fs = fsspec.filesystem("memory")
    if fs.exists(root[len("memory://") :]):
        fs.rm(root[len("memory://") :], recursive=True)


def test_location_keeps_urls_as_strings(tmp_path: Path) -> None:
    assert (
        location("gs://bucket/x/training.tfrecord-00000") == "gs://bucket/x/training.tfrecord-00000"
    )
    assert location(f"file://{tmp_path}/a") == tmp_path / "a"
    assert location("rel/a.tfrecord") == Path("rel/a.tfrecord")


def test_memory_sources_and_output_match_local(
    memory_root: str, local_shards: Path, local_out: Path, sample_payload: bytes
) -> None:
    fs = fsspec.filesystem("memory")
    srcs = []
    for s in SHARDS:
        fs.pipe_file(f"{memory_root}/in/{s}", (local_shards / s).read_bytes())
        srcs.append(f"{memory_root}/in/{s}")
    out = f"{memory_root}/pq"
    rep = convert(srcs, out, workers=2, progress=False)  # memory:// runs in this process
    assert rep.exit_code == 0 and rep.num_scenarios == 4
    assert_same_tables(out, local_out)
    assert rep.shards[0].source == f"{memory_root}/in/{SHARDS[0]}"
    assert set(rep.shards[0].fingerprint) == {"size", "version", "crc32c"}
    remote = list(read_scenarios(out))
    assert len(remote) == 4
    for a, b in zip(remote, read_scenarios(local_out), strict=True):
        assert_scenarios_equal(a, b)
    assert all(isinstance(f, str) for f in dataset_shards(out)[0].values())
    check = verify_dataset(out)
    assert check.ok and check.shards_ok == sorted(SHARDS)
    again = convert(srcs, out, progress=False)
    assert [s.status for s in again.shards] == ["cached"] * 3
    # a table that lost bytes on the store is caught and the shard reconverted
    p = f"{out[len('memory://') :]}/tracks/{SHARDS[0]}.parquet"
    fs.pipe_file(p, fs.cat_file(p)[:-10])
    assert not verify_dataset(out).ok
    assert [s.status for s in convert(srcs, out, progress=False).shards] == [
        "done",
        "cached",
        "cached",
    ]
    assert verify_dataset(out).ok


def test_memory_output_failed_upload_never_serves_a_mix(
    memory_root: str, local_shards: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The old sidecar goes before the tables are uploaded, the new one comes last: an upload
    that dies between them leaves a shard that readers refuse, and a rerun completes it."""
    conv = importlib.import_module("womd_io.convert")  # the module, not the function

    out = f"{memory_root}/pq"
    src = local_shards / SHARDS[0]
    assert convert([src], out, progress=False).exit_code == 0
    calls = collections.Counter[str]()
    real_put = conv.put_file

    def flaky_put(local: Path, dest: object) -> None:
        calls["put"] += 1
        if calls["put"] == 3:
            raise conv.OutputError(f"{dest}: cannot write: connection reset")
        real_put(local, dest)  # type: ignore[arg-type]

    monkeypatch.setattr(conv, "put_file", flaky_put)
    monkeypatch.setattr(conv, "_is_done", lambda *a: None)  # force a reconversion
    with pytest.raises(conv.OutputError, match="connection reset"):
        convert([src], out, progress=False)
    with pytest.raises(Exception, match="missing"):
        list(read_scenarios(out))
    monkeypatch.undo()
    assert [s.status for s in convert([src], out, progress=False).shards] == ["done"]
    assert len(list(read_scenarios(out))) == 1


def test_file_urls_take_the_local_path(tmp_path: Path, local_shards: Path, local_out: Path) -> None:
    srcs = [f"file://{local_shards / s}" for s in SHARDS]
    rep = convert(srcs, f"file://{tmp_path}/pq", progress=False)
    assert rep.exit_code == 0 and rep.out_dir == tmp_path / "pq"
    assert_same_tables(str(tmp_path / "pq"), local_out)
    assert set(rep.shards[0].fingerprint) == {"size", "mtime_ns", "crc32c"}
    assert len(list(read_scenarios(f"file://{tmp_path}/pq"))) == 4


@pytest.fixture(scope="module")
def http_root(local_shards: Path) -> Iterator[str]:
    """An HTTP server on 127.0.0.1 serving the shards (no range requests)."""
    with serve_folder(local_shards) as url:
        yield url


def test_http_sources_streamed_once(
    http_root: str, tmp_path: Path, local_shards: Path, local_out: Path
) -> None:
    _CountingHandler.gets.clear()
    rep = convert([f"{http_root}/{s}" for s in SHARDS], tmp_path / "pq", progress=False)
    assert rep.exit_code == 0, [s.error for s in rep.shards]
    assert_same_tables(str(tmp_path / "pq"), local_out)
    assert _CountingHandler.gets == {f"/{s}": 1 for s in SHARDS}  # one pass per shard
    local_side = json.loads((local_out / "shards" / f"{SHARDS[1]}.json").read_text())
    assert rep.shards[1].fingerprint["crc32c"] == local_side["fingerprint"]["crc32c"]
    assert rep.shards[1].source == f"{http_root}/{SHARDS[1]}"
    _CountingHandler.gets.clear()  # the command line too: no listing GET before the stream
    res = CliRunner().invoke(
        app,
        ["convert", f"{http_root}/{SHARDS[0]}", "--out", str(tmp_path / "cli"), "--no-progress"],
    )
    assert res.exit_code == 0, res.output
    res = CliRunner().invoke(app, ["info", f"{http_root}/{SHARDS[0]}", "--json"])
    assert res.exit_code == 0 and json.loads(res.output)["scenarios"] == 1, res.output
    assert _CountingHandler.gets == {f"/{SHARDS[0]}": 2}  # one stream each: convert, info
    (scn,) = read_tfrecord_scenarios(f"{http_root}/{SHARDS[0]}")
    (ref,) = read_tfrecord_scenarios(local_shards / SHARDS[0])
    assert_scenarios_equal(scn, ref)


def _closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _cli(args: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    with pytest.raises(SystemExit) as info:
        run_cli(app, args)
    return int(info.value.code or 0), capsys.readouterr().err


def test_unreachable_url_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    url = f"http://127.0.0.1:{_closed_port()}/training.tfrecord-00000"
    code, err = _cli(["convert", url, "--out", str(tmp_path / "pq"), "--no-progress"], capsys)
    assert code == ExitCode.INPUT
    lines = [ln for ln in err.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1 and lines[0].startswith(f"error: {url}: ")
    assert "connect" in lines[0].lower() or "not reachable" in lines[0]
    code, err = _cli(["info", url], capsys)
    assert code == ExitCode.INPUT and err.count("\n") == 1 and url in err


@pytest.mark.parametrize(
    ("url", "package", "extra"), [("gs://b/x.tfrecord", "gcsfs", "gcs"), ("s3://b/x", "s3fs", "s3")]
)
def test_missing_protocol_package_names_the_extra(
    url: str,
    package: str,
    extra: str,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # as if the package were not installed (s3fs is, in the dev group): unimportable, and
    # fsspec's class for the protocol forgotten
    monkeypatch.setitem(sys.modules, package, None)
    registry = importlib.import_module("fsspec.registry")
    monkeypatch.delitem(registry._registry, url.split(":", 1)[0], raising=False)
    with pytest.raises(InputError, match=rf"womd-io\[{extra}\]"):
        filesystem(url)
    code, err = _cli(["info", url], capsys)
    assert code == ExitCode.INPUT and err.count("\n") == 1
    assert err.startswith(f"error: {url}: the ") and f"needs {package}" in err


def test_job_array_tasks_fill_one_output(
    tmp_path: Path, local_shards: Path, local_out: Path
) -> None:
    srcs = [local_shards / s for s in reversed(SHARDS)]  # any order: tasks sort by name
    out = tmp_path / "pq"
    got = []
    for i in range(2):
        rep = convert(srcs, out, progress=False, shard_index=i, num_shards=2)
        got.append([s.name for s in rep.shards])
    assert got == [[SHARDS[0], SHARDS[2]], [SHARDS[1]]]
    assert_same_tables(str(out), local_out)
    assert (out / "manifest.json").read_bytes() == (local_out / "manifest.json").read_bytes()
    with pytest.raises(InputError, match="shard index"):
        convert(srcs, out, progress=False, shard_index=2, num_shards=2)


def test_cli_job_array_and_remote_out(
    memory_root: str, local_shards: Path, local_out: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = f"{memory_root}/pq"
    for i in range(3):
        args = [str(local_shards), "--out", out, "--shard-index", str(i), "--num-shards", "3"]
        code, _ = _cli(["convert", *args, "--no-progress"], capsys)
        assert code == 0
    assert_same_tables(out, local_out)
    code, _ = _cli(["verify", out], capsys)
    assert code == 0
    res = CliRunner().invoke(app, ["info", out, "--json"])  # in this process: memory:// is here
    assert res.exit_code == 0, res.output
    assert json.loads(res.output)["scenarios"] == 4 and json.loads(res.output)["shards"] == 3
    code, err = _cli(
        ["convert", str(local_shards), "--out", out, "--shard-index", "3", "--num-shards", "3"],
        capsys,
    )
    assert code == ExitCode.USAGE_OR_PARTIAL and "shard index" in err


def test_engine_options_and_missing_ray(
    tmp_path: Path,
    local_shards: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    from womd_io.engine import Engine, import_ray

    base = ["convert", str(local_shards), "--out", str(tmp_path / "pq")]
    code, err = _cli([*base, "--engine", "spark"], capsys)
    assert code == ExitCode.USAGE_OR_PARTIAL and "--engine" in err
    code, err = _cli([*base, "--ray-address", "auto"], capsys)
    assert code == ExitCode.USAGE_OR_PARTIAL and "needs --engine ray" in err
    with pytest.raises(ValueError, match="workers"):
        Engine(workers=0)
    monkeypatch.setitem(sys.modules, "ray", None)  # as if Ray were not installed
    with pytest.raises(InputError, match=r"womd-io\[ray\]"):
        import_ray()
    code, err = _cli([*base, "--engine", "ray", "--no-progress"], capsys)
    assert code == ExitCode.INPUT and "womd-io[ray]" in err and err.count("\n") == 1


@pytest.mark.parametrize("where", ["local", "memory"])
def test_source_deleted_mid_run_is_one_line_and_a_rerun_completes(
    where: str, local_shards: Path, local_out: Path, tmp_path: Path, memory_root: str,
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str],
) -> None:  # fmt: skip
    """The second source disappears after the run listed it: its shard fails with one line
    naming it, the dataset does not serve it, and with the file back a rerun completes."""
    conv = importlib.import_module("womd_io.convert")
    base = str(tmp_path / "src") if where == "local" else f"{memory_root}/src"
    fs, root = fsspec.core.url_to_fs(base)
    fs.makedirs(root, exist_ok=True)
    for s in SHARDS:
        fs.pipe_file(f"{root}/{s}", (local_shards / s).read_bytes())
    srcs = [f"{base}/{s}" for s in SHARDS]
    out = str(tmp_path / "pq") if where == "local" else f"{memory_root}/pq"
    real = conv.convert_job

    def delete_second(job: Any, progress: Any) -> Any:
        if job[2] == SHARDS[1]:
            fs.rm_file(f"{root}/{SHARDS[1]}")
        return real(job, progress)

    monkeypatch.setattr(conv, "convert_job", delete_second)
    code, err = _cli(["convert", *srcs, "--out", out, "--no-progress"], capsys)
    lines = [ln for ln in err.splitlines() if ln.startswith("error:")]
    assert code == ExitCode.INPUT and len(lines) == 1, err
    assert lines[0].startswith(f"error: {srcs[1]}: cannot read: ")
    assert lines[0].endswith("; restore it and rerun (shards already converted are kept)")
    # the shard of the missing source is never served (a local run writes nothing for it, a
    # remote one a sidecar saying failed), and the run stopped there (on_error=fail)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PartialDatasetWarning)
        assert [s.name for s in usable_shards(out, allow_partial=True)] == [SHARDS[0]]
    assert load_manifest(out)["shards"].get(SHARDS[1], {"status": "failed"})["status"] == "failed"
    monkeypatch.undo()
    fs.pipe_file(f"{root}/{SHARDS[1]}", (local_shards / SHARDS[1]).read_bytes())
    code, _ = _cli(["convert", *srcs, "--out", out, "--no-progress"], capsys)
    assert code == 0
    assert_same_tables(out, local_out)
