"""``scenegraph build`` and the cache readers on fsspec URLs (memory://, file://, an HTTP server
on 127.0.0.1), and faults: a missing extra, missing or refused credentials, a source shard
deleted while the build runs. The cache shards must have the bytes of a local build."""

from __future__ import annotations

import http.server
import importlib
import importlib.util
import json
import sys
import threading
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import fsspec
import pytest
from http_helpers import CountingHandler as _CountingHandler
from http_helpers import serve_folder
from scenegraph.cache import CacheError, build_cache, open_cache
from scenegraph.verify import verify_caches
from sg_build import BUILD_CFG, arrow_bytes
from sg_checks import assert_graphs_equal
from womd_io.errors import ExitCode, OutputError, run_cli

CFG = BUILD_CFG
SHARDS = ("a.tfrecord.parquet", "b.tfrecord.parquet")


def copy_to_memory(local: Path, url: str) -> None:
    fs = fsspec.filesystem("memory")
    for f in sorted(local.rglob("*")):
        if f.is_file():
            fs.pipe_file(f"{url}/{f.relative_to(local).as_posix()}", f.read_bytes())


@pytest.fixture
def memory_root() -> Iterator[str]:
    root = f"memory://sg-test-{uuid.uuid4().hex}"
    yield root
    fs = fsspec.filesystem("memory")
    if fs.exists(root[len("memory://") :]):
        fs.rm(root[len("memory://") :], recursive=True)


def cli(args: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    from scenegraph.cli import app

    with pytest.raises(SystemExit) as info:
        run_cli(app, args)
    out = capsys.readouterr()
    return int(info.value.code or 0), out.out, out.err


def test_memory_source_and_cache_match_local(
    dataset: Path, local_cache: Path, memory_root: str, capsys: pytest.CaptureFixture[str]
) -> None:
    copy_to_memory(dataset, f"{memory_root}/pq")
    done: list[tuple[int, int]] = []
    cache = build_cache(
        f"{memory_root}/pq", f"{memory_root}/graphs", CFG, workers=2, progress=lambda *a: done.append(a)
    )  # fmt: skip
    assert cache == f"{memory_root}/graphs/{CFG.config_hash()[:16]}"
    assert done == [(1, 2), (2, 2)]  # memory:// runs in this process, one shard after another
    assert arrow_bytes(cache) == arrow_bytes(local_cache)
    remote, ref = open_cache(f"{memory_root}/graphs", CFG, verify=True), open_cache(local_cache)
    assert remote.scenario_ids == ref.scenario_ids and len(remote) == 5
    for i in range(len(ref)):
        assert_graphs_equal(remote[i], ref[i])
    side = json.loads(fsspec.filesystem("memory").cat_file(f"{cache}/shard-00000.json"))
    files = side["source"]["files"]
    assert set(files["scenarios/a.tfrecord.parquet"]) == {"size", "version", "crc32c"}
    report = verify_caches(f"{memory_root}/graphs")
    assert report.ok and report.shards == 2 and report.scenes == 5, report.problems
    # a rerun reuses every shard; a shard that lost bytes on the store is caught and rebuilt
    done.clear()
    build_cache(
        f"{memory_root}/pq", f"{memory_root}/graphs", CFG, progress=lambda *a: done.append(a)
    )
    assert done == []
    fs = fsspec.filesystem("memory")
    fs.pipe_file(f"{cache}/shard-00001.arrow", fs.cat_file(f"{cache}/shard-00001.arrow")[:-9])
    assert not verify_caches(f"{memory_root}/graphs").ok
    with pytest.raises(CacheError, match="shard-00001.arrow"):
        open_cache(cache)
    build_cache(
        f"{memory_root}/pq", f"{memory_root}/graphs", CFG, progress=lambda *a: done.append(a)
    )
    assert done == [(1, 1)] and arrow_bytes(cache) == arrow_bytes(local_cache)
    # the command line: build and verify on URLs
    args = ["build", f"{memory_root}/pq", "--out", f"{memory_root}/cli", "--radius", "8"]
    code, out, err = cli([*args, "--strategy", "OF", "--no-progress"], capsys)
    assert code == 0 and "5 scenes" in out, err
    code, out, err = cli(["verify", f"{memory_root}/cli"], capsys)
    assert code == 0 and "2 shard(s), 5 scenes" in out and "all intact" in out, err


def test_file_urls_take_the_local_path(dataset: Path, local_cache: Path, tmp_path: Path) -> None:
    cache = build_cache(f"file://{dataset}", f"file://{tmp_path}/graphs", CFG)
    assert cache == tmp_path / "graphs" / CFG.config_hash()[:16]  # a Path: the local code
    assert arrow_bytes(cache) == arrow_bytes(local_cache)
    manifest = json.loads((cache / "manifest.json").read_text())
    assert manifest["source_input"] == str(dataset)  # the same identity as the plain path
    assert len(open_cache(f"file://{tmp_path}/graphs")) == 5
    assert verify_caches(f"file://{tmp_path}/graphs").ok


@pytest.fixture(scope="module")
def http_root(dataset: Path) -> Iterator[str]:
    """An HTTP server on 127.0.0.1 serving the dataset's folder (no range requests)."""
    with serve_folder(dataset.parent) as url:
        yield url


def test_http_source_streams_each_file_once(
    http_root: str, local_cache: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    _CountingHandler.gets.clear()
    cache = build_cache(f"{http_root}/pq", tmp_path / "graphs", CFG)
    assert arrow_bytes(cache) == arrow_bytes(local_cache)
    tables = {p: n for p, n in _CountingHandler.gets.items() if p.endswith(".parquet")}
    assert len(tables) == 8 and set(tables.values()) == {1}, tables  # 2 shards x 4 tables
    _CountingHandler.gets.clear()
    code, out, err = cli(["build", f"{http_root}/pq", "--out", str(tmp_path / "graphs"),
                          "--radius", "8", "--strategy", "OF", "--no-progress"], capsys)  # fmt: skip
    assert code == 0 and "5 scenes" in out, err
    # the rerun reused both shards and the open checked the sources: no table was read again
    assert not [p for p in _CountingHandler.gets if p.endswith(".parquet")]
    assert open_cache(tmp_path / "graphs").manifest["source_input"] == f"{http_root}/pq"


# ------------------------------------------------------------------------------- faults
def _as_if_missing(monkeypatch: pytest.MonkeyPatch, package: str, protocol: str) -> None:
    """Make ``package`` unimportable and forget fsspec's class for ``protocol``."""
    monkeypatch.setitem(sys.modules, package, None)
    registry = importlib.import_module("fsspec.registry")
    monkeypatch.delitem(registry._registry, protocol, raising=False)


@pytest.mark.parametrize(
    ("url", "package", "extra"),
    [("gs://womd/pq", "gcsfs", "gcs"), ("s3://womd/training.tfrecord-00000", "s3fs", "s3")],
)
def test_missing_extra_is_one_line(
    url: str, package: str, extra: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:  # fmt: skip
    _as_if_missing(monkeypatch, package, url.split(":", 1)[0])
    for args in (["build", url, "--out", str(tmp_path)], ["verify", url]):
        code, _, err = cli(args, capsys)
        assert code == ExitCode.INPUT and err.count("\n") == 1, err
        assert err.startswith(f"error: {url}") and f"needs {package}" in err
        assert f"womd-io[{extra}]" in err
    code, _, err = cli(["build", str(tmp_path), "--out", f"{url}-graphs"], capsys)
    assert code == ExitCode.INPUT and f"needs {package}" in err and err.count("\n") == 1


class _Refusing(http.server.BaseHTTPRequestHandler):
    """An S3 endpoint that refuses every request (as a bucket does anonymous access)."""

    def _deny(self) -> None:
        body = b"<Error><Code>AccessDenied</Code><Message>Access Denied</Message></Error>"
        self.send_response(403)
        self.send_header("Content-Type", "application/xml")
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    do_GET = do_HEAD = do_PUT = do_POST = _deny

    def log_message(self, *args: object) -> None:
        pass


@pytest.fixture
def s3_endpoint(monkeypatch: pytest.MonkeyPatch) -> Iterator[Callable[[bool], None]]:
    """An S3 endpoint on 127.0.0.1 and an environment with no AWS credentials; the callable
    picks anonymous access (refused by the endpoint) or signed access (no credentials)."""
    if importlib.util.find_spec("s3fs") is None:
        pytest.skip("s3fs is in the dev group; install it with uv sync")
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _Refusing)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    endpoint = f"http://127.0.0.1:{server.server_address[1]}"
    for key in [k for k in list(__import__("os").environ) if k.startswith("AWS_")]:
        monkeypatch.delenv(key)
    monkeypatch.setenv("AWS_SHARED_CREDENTIALS_FILE", "/nonexistent")
    monkeypatch.setenv("AWS_CONFIG_FILE", "/nonexistent")
    monkeypatch.setenv("AWS_EC2_METADATA_DISABLED", "true")  # no 169.254.169.254 probe

    def use(anon: bool) -> None:
        conf = {"anon": anon, "client_kwargs": {"endpoint_url": endpoint}}
        monkeypatch.setitem(fsspec.config.conf, "s3", conf)
        fsspec.filesystem("s3").clear_instance_cache()

    yield use
    server.shutdown()
    server.server_close()


@pytest.mark.parametrize("anon", [False, True], ids=["no-credentials", "anonymous-refused"])
def test_missing_or_refused_credentials_name_the_shard(
    anon: bool, s3_endpoint: Callable[[bool], None], tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:  # fmt: skip
    s3_endpoint(anon)
    shard = "s3://womd/training/training.tfrecord-00000-of-01000"
    code, _, err = cli(["build", shard, "--out", str(tmp_path / "graphs")], capsys)
    assert code == ExitCode.INPUT and err.count("\n") == 1, err
    assert err.startswith(f"error: {shard}: cannot read: ")
    assert "credentials missing or refused: set AWS_ACCESS_KEY_ID" in err
    assert ("Unable to locate credentials" in err) != anon  # botocore's words for no keys
    # convert: the same line, as the shard's failure
    from womd_io.cli import app as womd_app

    with pytest.raises(SystemExit) as info:
        run_cli(womd_app, ["convert", shard, "--out", str(tmp_path / "pq"), "--no-progress"])
    err = capsys.readouterr().err
    assert info.value.code == ExitCode.INPUT and shard in err
    assert "credentials missing or refused" in err


@pytest.mark.parametrize("where", ["local", "memory"])
def test_source_shard_deleted_mid_run(
    where: str, dataset: Path, local_cache: Path, tmp_path: Path, memory_root: str,
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str],
) -> None:  # fmt: skip
    """The second shard's tracks table disappears after the build listed the sources: one
    line naming the shard, no complete-looking cache; restored, a rerun finishes identical."""
    if where == "local":
        src: str = str(tmp_path / "pq")
        __import__("shutil").copytree(dataset, src)
        out: str = str(tmp_path / "graphs")
    else:
        src, out = f"{memory_root}/pq", f"{memory_root}/graphs"
        copy_to_memory(dataset, src)
    fs, base = fsspec.core.url_to_fs(src)
    victim = f"{base}/tracks/b.tfrecord.parquet"
    kept = fs.cat_file(victim)
    cb = importlib.import_module("scenegraph.cache_build")
    real = cb.build_job

    def delete_before_b(job: Any, progress: Any) -> Any:
        if job[1].name == SHARDS[1]:
            fs.rm_file(victim)
        return real(job, progress)

    monkeypatch.setattr(cb, "build_job", delete_before_b)
    code, out_text, err = cli(["build", src, "--out", out, "--radius", "8", "--strategy", "OF",
                               "--no-progress"], capsys)  # fmt: skip
    assert code == ExitCode.INPUT and err.count("\n") == 1, err
    assert f"source shard {SHARDS[1]}" in err and "rerun `scenegraph build`" in err
    assert "tracks/b.tfrecord.parquet" in err or "scenarios/b.tfrecord.parquet" in err
    with pytest.raises(CacheError, match=r"incomplete, shard shard-00001.arrow \(source b"):
        open_cache(out, CFG)
    monkeypatch.undo()
    fs.pipe_file(victim, kept)
    cache = build_cache(src, out, CFG)
    assert arrow_bytes(cache) == arrow_bytes(local_cache) and len(open_cache(cache)) == 5


def test_failed_upload_never_serves_a_mix(
    dataset: Path, local_cache: Path, memory_root: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A remote shard is committed by its sidecar, uploaded last, after the old one is gone:
    an upload that dies in between leaves a shard that readers refuse; a rerun completes it."""
    out = f"{memory_root}/graphs"
    cache = build_cache(dataset, out, CFG)
    fs = fsspec.filesystem("memory")
    arrow = f"{cache}/shard-00000.arrow"
    fs.pipe_file(arrow, fs.cat_file(arrow)[:-5])  # damaged on the store: the rerun redoes it
    stage = importlib.import_module("scenegraph.cache_stage")
    real_put = stage.put_file

    def put_fails_on_arrow(local: Path, dest: Any) -> None:
        if str(dest).endswith(".arrow"):
            raise OutputError(f"{dest}: cannot write: connection reset")
        real_put(local, dest)

    monkeypatch.setattr(stage, "put_file", put_fails_on_arrow)
    with pytest.raises(OutputError, match="shard-00000.arrow: cannot write: connection reset"):
        build_cache(dataset, out, CFG)
    with pytest.raises(CacheError, match="incomplete, shard shard-00000.arrow"):
        open_cache(out, CFG)
    monkeypatch.undo()
    build_cache(dataset, out, CFG)
    assert arrow_bytes(cache) == arrow_bytes(local_cache) and len(open_cache(out, CFG)) == 5


def test_stats_and_draw_lookup_read_remote_sources(
    dataset: Path, http_root: str, memory_root: str, tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:  # fmt: skip
    from scenegraph.inspect_commands import find_scenario, iter_source

    ids = [s.scenario_id for s in iter_source(dataset)]
    copy_to_memory(dataset, f"{memory_root}/pq")
    assert [s.scenario_id for s in iter_source(f"{memory_root}/pq")] == ids
    assert [s.scenario_id for s in iter_source(f"{http_root}/pq")] == ids
    assert find_scenario(f"{http_root}/pq", ids[3]).scenario_id == ids[3]
    code, _, err = cli(["stats", f"{memory_root}/pq", "--radius", "8", "--strategy", "OF",
                        "--scenes", "1", "--no-equal-reach", "--no-dense", "--json",
                        str(tmp_path / "s.json")], capsys)  # fmt: skip
    assert code == 0, err
    assert json.loads((tmp_path / "s.json").read_text())["scenes"] == 1


def test_engine_options_and_missing_ray(
    dataset: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:  # fmt: skip
    base = ["build", str(dataset), "--out", str(tmp_path / "graphs")]
    code, _, err = cli([*base, "--engine", "spark"], capsys)
    assert code == ExitCode.USAGE_OR_PARTIAL and "--engine must be local or ray" in err
    code, _, err = cli([*base, "--ray-address", "auto"], capsys)
    assert code == ExitCode.USAGE_OR_PARTIAL and "--ray-address needs --engine ray" in err
    code, _, err = cli(["build", str(tmp_path / "nothing"), "--out", str(tmp_path)], capsys)
    assert code == ExitCode.USAGE_OR_PARTIAL and "does not exist" in err
    monkeypatch.setitem(sys.modules, "ray", None)  # as if Ray were not installed
    code, _, err = cli([*base, "--engine", "ray", "--no-progress"], capsys)
    assert code == ExitCode.INPUT and err.count("\n") == 1 and "womd-io[ray]" in err
    assert not (tmp_path / "graphs").exists()  # refused before any work
