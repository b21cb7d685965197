"""Artifacts you can trust (issue 10): concurrent and killed converts, checksummed shards,
corruption, leftovers, one-line output errors, tf.Example files, unknown fields, one-pass
fingerprints, a light CLI import."""

from __future__ import annotations

import os
import random
import resource
import shutil
import signal
import subprocess
import sys
import threading
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import crc32c
import pytest
from proc_helpers import descendants, still_alive, tree_bytes, wait_for
from womd_helpers import assert_scenarios_equal
from womd_io import convert, read_scenarios, read_tfrecord_scenarios
from womd_io.atomic import temp_name
from womd_io.cli import app
from womd_io.codec import (
    DROPPED_TOP_FIELDS,
    decode_scenario,
    decode_scenario_generic,
    encode_scenario,
)
from womd_io.errors import IntegrityError, OutputError, run_cli
from womd_io.reader import PartialDatasetWarning, dataset_shards
from womd_io.shards import (
    MANIFEST_NAME,
    build_manifest,
    read_sidecar,
    shard_names,
    verify_dataset,
    write_manifest,
    write_sidecar,
)
from womd_io.tables import TABLE_NAMES
from womd_io.tfrecord import RecordError, write_records

CLI = [sys.executable, "-m", "womd_io.cli"]


# ---- fixtures and helpers ---------------------------------------------------------------


@pytest.fixture(scope="module")
def sources(tmp_path_factory: pytest.TempPathFactory, sample_payload: bytes) -> list[Path]:
    """Four shards of three distinct scenes each (the real scene under other ids)."""
    scn = decode_scenario(sample_payload)
    folder = tmp_path_factory.mktemp("src")
    out = []
    for k in range(4):
        payloads = [encode_scenario(replace(scn, scenario_id=f"s{k}-{i}")) for i in range(3)]
        out.append(folder / f"part-{k}.tfrecord")
        write_records(out[-1], payloads)
    return out


@pytest.fixture(scope="module")
def clean(tmp_path_factory: pytest.TempPathFactory, sources: list[Path]) -> Path:
    out = tmp_path_factory.mktemp("clean") / "pq"
    assert convert(sources, out, progress=False).exit_code == 0
    return out


def temps(root: Path) -> list[Path]:
    return [p for p in root.rglob(".*") if p.is_file()]


def scene_ids(root: Path) -> list[str]:
    return [s.scenario_id for s in read_scenarios(root)]


def start_convert(srcs: list[Path], out: Path, *extra: str) -> subprocess.Popen[bytes]:
    cmd = [*CLI, "convert", *map(str, srcs), "--out", str(out), "--no-progress", *extra]
    env = {**os.environ, "PYTHONWARNINGS": "default"}  # show every warning a library raises
    return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env)


def mid_shard(out: Path, pid: int) -> bool:
    """A temp table file of process ``pid`` exists: it is inside a shard."""
    return any(f"-{pid}-" in p.name for p in (out / "tracks").glob(".*"))


# ---- concurrency, kill -9, reruns -------------------------------------------------------


@pytest.mark.slow
def test_two_jobs_one_folder_kill_and_rerun_equal_a_clean_run(
    tmp_path: Path, sources: list[Path], clean: Path
) -> None:
    out = tmp_path / "shared"
    a = start_convert(sources, out)
    b = start_convert(sources[::-1], out, "--workers", "2")  # also: a normal run prints nothing
    assert wait_for(lambda: mid_shard(out, a.pid) or a.poll() is not None)
    a.send_signal(signal.SIGKILL)
    a.wait(timeout=60)
    _, b_err = b.communicate(timeout=300)
    assert b.returncode == 0 and b_err == b"", b_err  # no error, no library warning
    # rerun A's job (in this process): everything done, nothing left over
    assert convert(sources, out, progress=False).exit_code == 0
    assert temps(out) == []
    assert tree_bytes(out) == tree_bytes(clean)  # tables, sidecars and manifest
    assert scene_ids(out) == scene_ids(clean) == [f"s{k}-{i}" for k in range(4) for i in range(3)]
    assert verify_dataset(out).ok


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc").is_dir(), reason="needs /proc to find processes")
def test_kill_9_with_workers_leaves_no_processes_and_no_temps(
    tmp_path: Path, sources: list[Path], clean: Path
) -> None:
    out = tmp_path / "out"
    proc = start_convert(sources, out, "--workers", "2")
    seen: set[int] = set()

    def workers_busy() -> bool:
        seen.update(descendants(proc.pid))
        busy = [p for p in (out / "tracks").glob(".*")] if (out / "tracks").is_dir() else []
        return bool(busy) or proc.poll() is not None

    assert wait_for(workers_busy)
    seen.update(descendants(proc.pid))
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=60)
    assert seen, "the converter started no worker processes"
    left = still_alive(seen, timeout=20)
    assert not left, left
    rep = convert(sources, out, progress=False)
    assert rep.exit_code == 0
    assert temps(out) == []
    assert tree_bytes(out) == tree_bytes(clean)


def test_cleanup_keeps_a_live_jobs_temps_and_removes_dead_ones(
    tmp_path: Path, sources: list[Path]
) -> None:
    out = tmp_path / "out"
    assert convert(sources[:1], out, progress=False).exit_code == 0
    live = out / "tracks" / (temp_name("part-1.tfrecord.parquet") + "live.tmp")
    live.write_bytes(b"being written by a live job")
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    dead_name = temp_name("part-2.tfrecord.parquet").replace(f"-{os.getpid()}-", f"-{proc.pid}-")
    dead = out / "tracks" / (dead_name + "dead.tmp")
    dead.write_bytes(b"left by a killed job")
    assert convert(sources[:1], out, progress=False).exit_code == 0
    assert live.exists() and not dead.exists()


def test_concurrent_manifest_writers_lose_no_entry(tmp_path: Path) -> None:
    root = tmp_path / "ds"
    (root / "shards").mkdir(parents=True)
    barrier = threading.Barrier(8)

    def job(i: int) -> None:
        barrier.wait()
        write_sidecar(root, f"x{i}", {"status": "failed", "error": f"job {i}", "files": {}})
        write_manifest(root)

    threads = [threading.Thread(target=job, args=(i,)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    import json

    on_disk = json.loads((root / MANIFEST_NAME).read_text())
    assert sorted(on_disk["shards"]) == sorted(f"x{i}" for i in range(8))
    assert on_disk == build_manifest(root)


# ---- failed shards are not served -------------------------------------------------------


def run_main(args: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    """The console entry point in this process: (exit code, stderr + stdout)."""
    with pytest.raises(SystemExit) as exc:
        run_cli(app, args, prog_name="womd-io")
    out = capsys.readouterr()
    return int(exc.value.code or 0), out.err + out.out


def test_failed_reconversion_is_not_served(
    tmp_path: Path, sources: list[Path], capsys: pytest.CaptureFixture[str]
) -> None:
    srcs = [shutil.copy(s, tmp_path / s.name) for s in sources[:2]]
    out = tmp_path / "out"
    assert convert(srcs, out, progress=False).exit_code == 0
    data = bytearray(Path(srcs[1]).read_bytes())
    data[200] ^= 0xFF  # inside record 0's payload: checksum mismatch
    Path(srcs[1]).write_bytes(bytes(data))
    rep = convert(srcs, out, progress=False)
    assert rep.exit_code == 1
    side = read_sidecar(out, "part-1.tfrecord")
    assert side is not None and side["status"] == "failed" and side["files"] == {}
    assert not any((out / t / "part-1.tfrecord.parquet").exists() for t in TABLE_NAMES)
    with pytest.raises(
        IntegrityError, match=r"1 shard\(s\) not usable: .*part-1.tfrecord.json: status failed"
    ):
        list(read_scenarios(out))
    with pytest.raises(IntegrityError, match="part-1.tfrecord"):
        dataset_shards(out)
    with pytest.warns(PartialDatasetWarning, match="part-1.tfrecord"):
        got = [s.scenario_id for s in read_scenarios(out, allow_partial=True)]
    assert got == ["s0-0", "s0-1", "s0-2"]
    code, err = run_main(["info", str(out)], capsys)
    assert code == 4 and err.count("\n") == 1 and "part-1.tfrecord" in err
    code, text = run_main(["info", str(out), "--allow-partial", "--json"], capsys)
    assert code == 0 and text.startswith("warning: ") and '"scenarios": 3' in text
    assert build_manifest(out)["shards"]["part-1.tfrecord"]["files"] == {}


def test_unfinished_shard_is_not_served(tmp_path: Path, clean: Path) -> None:
    out = tmp_path / "pq"
    shutil.copytree(clean, out)
    (out / "shards" / "part-2.tfrecord.json").unlink()  # killed before its commit record
    with pytest.raises(IntegrityError, match=r"part-2.tfrecord.json: missing"):
        dataset_shards(out)
    with pytest.warns(PartialDatasetWarning):
        assert len(dataset_shards(out, allow_partial=True)) == 3


# ---- corruption of every artifact kind ---------------------------------------------------

KINDS = [
    *(f"{t}/part-1.tfrecord.parquet" for t in TABLE_NAMES),
    "shards/part-1.tfrecord.json",
    MANIFEST_NAME,
]


def damages(rng: random.Random, size: int) -> Iterator[tuple[str, int, int]]:
    """Seeded damage: three 8-byte flips at random offsets and a truncation."""
    for _ in range(3):
        yield "flip", rng.randrange(0, max(size - 8, 1)), 8
    yield "truncate", rng.randrange(1, size), 0


def damage(path: Path, how: str, at: int, n: int) -> None:
    data = bytearray(path.read_bytes())
    if how == "flip":
        for i in range(at, min(at + n, len(data))):
            data[i] ^= 0xFF
        path.write_bytes(bytes(data))
    else:
        path.write_bytes(bytes(data[:at]))


@pytest.mark.parametrize("kind", KINDS)
def test_damage_is_a_named_error_or_a_correct_reconvert(
    tmp_path: Path, clean: Path, sources: list[Path], kind: str
) -> None:
    rng = random.Random(f"issue-10 {kind}")
    one = Path("scenarios/part-1.tfrecord.parquet")  # read the damaged shard only
    want = list(read_scenarios(clean / one))
    clean_bytes = tree_bytes(clean)
    for n, (how, at, k) in enumerate(damages(rng, (clean / kind).stat().st_size)):
        out = tmp_path / f"d{n}"
        shutil.copytree(clean, out)
        damage(out / kind, how, at, k)
        what = f"{kind} {how} at {at}"
        # default reader (size check + Parquet page checksums): a named error or the same data
        try:
            got = list(read_scenarios(out / one))
        except IntegrityError as exc:
            assert "\n" not in str(exc) and "part-1.tfrecord" in str(exc), what
        else:
            assert len(got) == len(want), what
            for g, w in zip(got, want, strict=True):
                assert_scenarios_equal(g, w)
        # full check: always a named error for a shard artifact; the manifest is not read
        if kind == MANIFEST_NAME:
            assert [s.scenario_id for s in read_scenarios(out / one, check="crc")] == [
                w.scenario_id for w in want
            ]
        else:
            with pytest.raises(IntegrityError, match="part-1.tfrecord") as exc_info:
                list(read_scenarios(out / one, check="crc"))
            assert "\n" not in str(exc_info.value)
        check = verify_dataset(out)
        assert not check.ok and all("\n" not in p for p in check.problems), what
        assert any("part-1.tfrecord" in p or MANIFEST_NAME in p for p in check.problems), what
        if n == 0 or how == "truncate":  # a rerun repairs it to the clean bytes
            assert convert(sources, out, progress=False).exit_code == 0, what
            assert tree_bytes(out) == clean_bytes, what
        shutil.rmtree(out)


# ---- item 5: output errors are one line with an exit code --------------------------------


def run_cli_proc(
    args: list[str], limit_fsize: int | None = None
) -> subprocess.CompletedProcess[str]:
    def limit() -> None:
        if limit_fsize is not None:
            resource.setrlimit(resource.RLIMIT_FSIZE, (limit_fsize, limit_fsize))

    return subprocess.run(
        [*CLI, *args], capture_output=True, text=True, timeout=180, preexec_fn=limit
    )


def assert_one_line(res: subprocess.CompletedProcess[str], code: int, *needles: str) -> None:
    assert res.returncode == code, (res.returncode, res.stderr)
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), res.stderr
    assert "Traceback" not in res.stderr + res.stdout
    for s in needles:
        assert s in lines[0], (s, lines[0])


def unwritable_dir(tmp_path: Path) -> Path:
    if os.geteuid() != 0:
        d = tmp_path / "ro"
        d.mkdir()
        d.chmod(0o500)
        return d / "out"
    if Path("/sys").is_dir():  # root may write anywhere on a normal file system
        return Path("/sys/womd_io_test_out")
    pytest.skip("running as root without /sys: no folder is unwritable")


def test_out_not_writable(tmp_path: Path, sources: list[Path]) -> None:
    out = unwritable_dir(tmp_path)
    res = run_cli_proc(["convert", str(sources[0]), "--out", str(out), "--no-progress"])
    assert_one_line(res, 3, str(out), "cannot create the output folder")


def test_out_is_a_file(tmp_path: Path, sources: list[Path]) -> None:
    out = tmp_path / "file"
    out.write_text("x")
    res = run_cli_proc(["convert", str(sources[0]), "--out", str(out), "--no-progress"])
    assert_one_line(res, 3, str(out), "not a folder")


def test_out_holds_a_graph_cache_nothing_created(tmp_path: Path, sources: list[Path]) -> None:
    out = tmp_path / "graphs"
    (out / "0123456789abcdef").mkdir(parents=True)
    (out / "0123456789abcdef" / "manifest.json").write_text('{"format": "scenegraph-cache"}')
    before = sorted(p.name for p in out.rglob("*"))
    res = run_cli_proc(["convert", str(sources[0]), "--out", str(out), "--no-progress"])
    assert_one_line(res, 3, "graph cache", str(out))
    assert sorted(p.name for p in out.rglob("*")) == before


def test_two_sources_with_one_name(tmp_path: Path, sources: list[Path]) -> None:
    (tmp_path / "a").mkdir()
    other = Path(shutil.copy(sources[1], tmp_path / "a" / sources[0].name))
    res = run_cli_proc(
        ["convert", str(sources[0]), str(other), "--out", str(tmp_path / "o"), "--no-progress"]
    )
    assert_one_line(res, 2, "share the file name", sources[0].name)
    assert not (tmp_path / "o").exists()


def test_same_name_from_another_file_is_refused(
    tmp_path: Path, sources: list[Path], clean: Path
) -> None:
    out = tmp_path / "pq"
    shutil.copytree(clean, out)
    (tmp_path / "b").mkdir()
    other = Path(shutil.copy(sources[1], tmp_path / "b" / sources[0].name))
    res = run_cli_proc(["convert", str(other), "--out", str(out), "--no-progress"])
    assert_one_line(res, 3, "was converted from", str(sources[0]))
    assert tree_bytes(out) == tree_bytes(clean)


def test_write_failure_file_size_limit(tmp_path: Path, sources: list[Path]) -> None:
    out = tmp_path / "o"
    res = run_cli_proc(["convert", str(sources[0]), "--out", str(out), "--no-progress"], 64 * 1024)
    assert_one_line(res, 3, "disk full or file size limit reached", str(out))
    assert temps(out) == []
    assert not list(out.glob("*/*.parquet")) and not list((out / "shards").iterdir())


# ---- item 7: the tf.Example variant -------------------------------------------------------


def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        out.append(b | (0x80 if n else 0))
        if not n:
            return bytes(out)


def _len_field(num: int, payload: bytes) -> bytes:
    return _varint(num << 3 | 2) + _varint(len(payload)) + payload


def tf_example(features: dict[str, list[float]]) -> bytes:
    """A ``tf.train.Example`` with float features (``Feature.float_list`` = 2, packed)."""
    entries = b""
    for key, vals in features.items():
        floats = b"".join(__import__("struct").pack("<f", v) for v in vals)
        feature = _len_field(2, _len_field(1, floats))
        entries += _len_field(1, _len_field(1, key.encode()) + _len_field(2, feature))
    return _len_field(1, entries)


@pytest.mark.parametrize("mode", ["fail", "skip"])
def test_tf_example_variant_is_named_and_not_converted(tmp_path: Path, mode: str) -> None:
    ex = tf_example({"roadgraph_samples/xyz": [1.0, 2.0, 3.0], "state/current/x": [4.0]})
    src = tmp_path / "training_tfexample.tfrecord-00000-of-01000"
    write_records(src, [ex, ex])
    rep = convert([src], tmp_path / "out", on_error=mode, progress=False)  # type: ignore[arg-type]
    assert rep.exit_code == 1
    err = rep.shards[0].error or ""
    assert err.startswith(f"{src}: record 0 at byte 0: a tf.train.Example")
    assert "roadgraph_samples/xyz" in err and "uncompressed/scenario/" in err
    assert not list((tmp_path / "out").glob("*/*.parquet"))
    with pytest.raises(RecordError, match="tf.train.Example"):
        next(read_tfrecord_scenarios(src))


# ---- item 8: unknown top-level fields -----------------------------------------------------


def test_unknown_top_level_fields_survive_the_round_trip(
    tmp_path: Path, sample_payload: bytes
) -> None:
    extra = _len_field(20, b"holdout-only") + _varint(21 << 3) + _varint(7)
    lidar = _len_field(12, b"\x0a\x03abc")  # compressed_frame_laser_data: dropped on purpose
    src = tmp_path / "x.tfrecord"
    write_records(src, [sample_payload + extra, sample_payload + lidar + extra])
    assert convert([src], tmp_path / "out", progress=False).exit_code == 0
    back = list(read_scenarios(tmp_path / "out"))
    assert [s.extra_fields for s in back] == [extra, extra]
    assert encode_scenario(back[0]) == sample_payload + extra  # byte-identical
    assert encode_scenario(back[1]) == sample_payload + extra  # only field 12 dropped
    assert decode_scenario_generic(sample_payload + lidar + extra).extra_fields == extra
    assert decode_scenario(sample_payload).extra_fields == b""
    assert DROPPED_TOP_FIELDS == {12, 13}


# ---- item 9: one pass over each source ----------------------------------------------------


@pytest.mark.parametrize("compression", [None, "gzip"])
def test_fingerprint_comes_from_the_conversion_pass(
    tmp_path: Path, sample_payload: bytes, monkeypatch: pytest.MonkeyPatch, compression: str | None
) -> None:
    conv = sys.modules["womd_io.convert"]  # (womd_io.convert is the function)
    stat_only = conv.fingerprint

    def no_second_pass(*args: object, with_hash: bool = True, **kwargs: object) -> object:
        if with_hash:
            raise AssertionError("the source was read a second time for its fingerprint")
        return stat_only(*args, with_hash=False)  # type: ignore[arg-type]

    src = tmp_path / "one.tfrecord"
    integrity = sys.modules["womd_io.integrity"]
    crc_of = integrity.crc32c_file

    def no_source_read(path: Path) -> str:  # the output tables are still hashed
        if Path(path) == src:
            raise AssertionError("the source was read a second time for its fingerprint")
        return crc_of(path)

    monkeypatch.setattr(conv, "fingerprint", no_second_pass)
    monkeypatch.setattr(integrity, "crc32c_file", no_source_read)
    write_records(src, [sample_payload] * 2, compression=compression)  # type: ignore[arg-type]
    # also a truncated tail (skip mode stops reading records there; the hash covers it all)
    src.write_bytes(src.read_bytes() + b"\x00" * 5)
    rep = convert([src], tmp_path / "out", on_error="skip", progress=False)
    assert rep.shards[0].num_scenarios == 2
    assert rep.shards[0].fingerprint["crc32c"] == f"{crc32c.crc32c(src.read_bytes()):08x}"


# ---- layout and CLI start-up ---------------------------------------------------------------


def test_old_layout_is_refused(tmp_path: Path, sources: list[Path]) -> None:
    out = tmp_path / "old"
    (out / "scenarios").mkdir(parents=True)
    (out / MANIFEST_NAME).write_text(
        '{"format": "womd_io.parquet", "schema_version": 1, "shards": {}}'
    )
    with pytest.raises(OutputError, match="schema version 1"):
        convert(sources[:1], out, progress=False)
    with pytest.raises(IntegrityError, match="older womd_io"):
        dataset_shards(out)


def test_shard_names_and_table_names_agree(clean: Path) -> None:
    from womd_io import shards, tables

    assert shards.TABLE_NAMES == tables.TABLE_NAMES
    assert shard_names(clean) == [f"part-{k}.tfrecord" for k in range(4)]


def test_cli_import_loads_no_heavy_module() -> None:
    code = (
        "import sys, womd_io, womd_io.cli\n"
        "heavy = [m for m in ('numpy', 'pyarrow', 'polars', 'google.protobuf') if m in sys.modules]\n"
        "assert not heavy, heavy\n"
        "from womd_io import convert, Scenario\n"
        "assert callable(convert) and 'numpy' in sys.modules\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr


def test_help_and_usage_errors_are_quick_paths() -> None:
    res = subprocess.run([*CLI, "--help"], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0 and "--debug" in res.stdout and "verify" in res.stdout
    res = subprocess.run([*CLI, "convert", "--bogus"], capture_output=True, text=True, timeout=120)
    assert res.returncode == 2 and "Traceback" not in res.stderr
