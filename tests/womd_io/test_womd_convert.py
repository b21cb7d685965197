"""TFRecord -> Parquet conversion: counts, values, errors, skipping, resuming, round trips."""

from __future__ import annotations

import importlib
import os
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import crc32c
import numpy as np
import polars as pl
import pyarrow.parquet as pq
import pytest
from womd_helpers import assert_scenarios_equal
from womd_io import convert, read_scenarios, read_tfrecord_scenarios
from womd_io.atomic import temp_name
from womd_io.codec import decode_scenario, scenario_to_proto
from womd_io.convert import load_manifest
from womd_io.proto import scenario_pb2
from womd_io.tables import SCHEMAS, TABLE_NAMES, nullable
from womd_io.tfrecord import RecordError, iter_records, write_records


@pytest.fixture(scope="module")
def converted(tmp_path_factory: pytest.TempPathFactory, womd_sample_path: Path) -> Path:
    out = tmp_path_factory.mktemp("conv") / "parquet"
    report = convert([womd_sample_path], out, progress=False)
    assert report.exit_code == 0 and report.num_scenarios == 1
    return out


def table(out: Path, name: str) -> pl.DataFrame:
    return pl.read_parquet(next((out / name).glob("*.parquet")))


def test_real_sample_tables(converted: Path) -> None:
    sc = table(converted, "scenarios")
    assert sc.height == 1
    row = sc.row(0, named=True)
    assert row["scenario_id"] == "637f20cafde22ff8"
    assert (row["num_steps"], row["current_time_index"], row["sdc_track_index"]) == (91, 10, 82)
    assert (row["num_tracks"], row["num_map_features"], row["num_dynamic_map_states"]) == (
        83,
        301,
        91,
    )
    assert row["tracks_to_predict"] == [72, 43, 42] and row["record_index"] == 0

    tr = table(converted, "tracks")
    assert tr.height == 83 * 91
    per_track = tr.filter(pl.col("step") == 0)
    assert Counter(per_track["object_type"].to_list()) == {1: 70, 2: 10, 3: 3}
    assert per_track["to_predict"].sum() == 3
    assert per_track.filter(pl.col("to_predict"))["track_index"].sort().to_list() == [42, 43, 72]
    assert per_track.filter(pl.col("is_sdc"))["track_index"].to_list() == [82]
    assert per_track.filter(pl.col("track_index") == 42)["difficulty"].item() == 2
    r = tr.filter((pl.col("track_index") == 0) & (pl.col("step") == 10)).row(0, named=True)
    assert r["center_x"] == -7792.00341796875 and r["center_y"] == -6685.171875 and r["valid"]
    for name, typ in zip(SCHEMAS["tracks"].names, SCHEMAS["tracks"].types, strict=True):
        assert (
            pq.read_schema(next((converted / "tracks").glob("*.parquet"))).field(name).type == typ
        )

    mf = table(converted, "map_features")
    assert mf.height == 301
    assert Counter(mf["kind"].to_list()) == {3: 199, 4: 59, 5: 28, 7: 8, 8: 4, 9: 3}
    stop = mf.filter(pl.col("feature_id") == 594).row(0, named=True)
    assert stop["controlled_lanes"] == [213, 212, 211, 210] and stop["num_points"] == 1
    lanes = mf.filter(pl.col("kind") == 3)
    assert lanes["num_points"].sum() == 10135
    assert (lanes["x"].list.len() == lanes["num_points"]).all()
    nb = lanes.filter(pl.col("left_neighbors").list.len() > 0)["left_neighbors"][0][0]
    assert set(nb) == {"feature_id", "self_start_index", "self_end_index", "neighbor_start_index",
                       "neighbor_end_index", "boundaries"}  # fmt: skip

    sg = table(converted, "signal_states")
    assert sg.height == 1092 and sg["step"].n_unique() == 91
    assert sg.row(0, named=True)["lane_id"] == 431


def test_read_back_round_trip(converted: Path, sample_payload: bytes) -> None:
    scns = list(read_scenarios(converted))
    assert len(scns) == 1
    assert_scenarios_equal(scns[0], decode_scenario(sample_payload))
    assert scenario_to_proto(scns[0]) == scenario_pb2.Scenario.FromString(sample_payload)
    one_file = next((converted / "tracks").glob("*.parquet"))
    assert len(list(read_scenarios(one_file))) == 1


def test_writer_settings_lz4_and_byte_stream_split(converted: Path) -> None:
    """Every column chunk is LZ4 (LZ4_RAW); exactly the float columns are byte-stream split."""
    for t in TABLE_NAMES:
        md = pq.ParquetFile(next((converted / t).glob("*.parquet"))).metadata
        rg = md.row_group(0)
        for k in range(rg.num_columns):
            col = rg.column(k)
            assert col.compression == "LZ4", (t, col.path_in_schema)
            is_float = col.physical_type in ("FLOAT", "DOUBLE")
            assert ("BYTE_STREAM_SPLIT" in col.encodings) == is_float, (t, col.path_in_schema)


def test_datasets_written_with_zstd_still_read_the_same(
    tmp_path: Path, womd_sample_path: Path, converted: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Datasets converted before the writer moved to LZ4 + byte stream split (zstd level 1,
    plain floats) and to required columns (every field nullable; same schema version) read
    back field by field as the new ones do."""
    conv = importlib.import_module("womd_io.convert")  # the package's `convert` is the function
    old = {"compression": "zstd", "compression_level": 1, "write_statistics": ["scenario_id"],
           "write_page_checksum": True}  # fmt: skip
    monkeypatch.setattr(conv, "_PARQUET_OPTS", old)
    monkeypatch.setattr(conv, "_float_columns", lambda schema: [])
    legacy = {t: nullable(schema) for t, schema in SCHEMAS.items()}
    flush = conv.TableBuilder.flush
    monkeypatch.setattr(conv, "SCHEMAS", legacy)
    monkeypatch.setattr(
        conv.TableBuilder, "flush", lambda b: {t: x.cast(legacy[t]) for t, x in flush(b).items()}
    )
    report = convert([womd_sample_path], tmp_path / "old", progress=False)
    assert report.exit_code == 0
    col = pq.ParquetFile(next((tmp_path / "old" / "tracks").glob("*.parquet"))).metadata
    assert col.row_group(0).column(9).compression == "ZSTD"
    assert "BYTE_STREAM_SPLIT" not in col.row_group(0).column(9).encodings
    old_x = pq.read_schema(next((tmp_path / "old" / "map_features").glob("*.parquet"))).field("x")
    assert old_x.nullable and old_x.type.value_field.nullable
    new_x = pq.read_schema(next((converted / "map_features").glob("*.parquet"))).field("x")
    assert not new_x.nullable and not new_x.type.value_field.nullable
    (old_scn,) = read_scenarios(tmp_path / "old")
    (new_scn,) = read_scenarios(converted)
    assert_scenarios_equal(old_scn, new_scn)
    for t in TABLE_NAMES:
        a = pl.read_parquet(next((tmp_path / "old" / t).glob("*.parquet")))
        b = pl.read_parquet(next((converted / t).glob("*.parquet")))
        assert a.equals(b), t


def test_manifest(converted: Path, womd_sample_path: Path) -> None:
    m = load_manifest(converted)
    entry = m["shards"][womd_sample_path.name]
    assert entry["status"] == "done" and entry["num_scenarios"] == 1 and entry["skipped"] == []
    assert entry["fingerprint"]["size"] == womd_sample_path.stat().st_size
    assert entry["fingerprint"]["crc32c"] == f"{crc32c.crc32c(womd_sample_path.read_bytes()):08x}"
    assert entry["rows"] == {
        "scenarios": 1,
        "tracks": 7553,
        "map_features": 301,
        "signal_states": 1092,
    }
    assert set(entry["files"]) == set(TABLE_NAMES)


def make_shard(path: Path, payloads: list[bytes], compression: str | None = None) -> Path:
    write_records(path, payloads, compression=compression)  # type: ignore[arg-type]
    return path


def no_temp_files(out: Path) -> bool:
    return not [p for p in out.rglob(".*") if p.is_file()]


def test_gzip_and_multi_shard_workers(tmp_path: Path, sample_payload: bytes) -> None:
    a = make_shard(tmp_path / "a.tfrecord.gz", [sample_payload] * 2, "gzip")
    b = make_shard(tmp_path / "b.tfrecord", [sample_payload])
    rep = convert([a, b], tmp_path / "out", workers=2, progress=False)
    assert rep.exit_code == 0 and rep.num_scenarios == 3
    assert [s.status for s in rep.shards] == ["done", "done"]
    scns = list(read_scenarios(tmp_path / "out"))
    assert len(scns) == 3
    assert_scenarios_equal(scns[2], decode_scenario(sample_payload))
    assert no_temp_files(tmp_path / "out")


def corrupt_payload(path: Path, record_offset: int) -> None:
    data = bytearray(path.read_bytes())
    data[record_offset + 12 + 100] ^= 0xFF
    path.write_bytes(bytes(data))


def test_on_error_fail_and_skip(tmp_path: Path, sample_payload: bytes) -> None:
    shard = make_shard(
        tmp_path / "bad.tfrecord", [sample_payload, b"\xff\xff\xff", sample_payload, sample_payload]
    )
    off2 = 16 + len(sample_payload) + 16 + 3
    corrupt_payload(shard, off2)
    rep = convert([shard], tmp_path / "strict", progress=False)
    assert rep.exit_code == 1
    err = rep.shards[0].error
    assert err is not None and "\n" not in err
    assert err.startswith(
        f"{shard}: record 1 at byte {16 + len(sample_payload)}: undecodable Scenario proto"
    )
    assert not list((tmp_path / "strict" / "tracks").glob("*.parquet")) and no_temp_files(
        tmp_path / "strict"
    )

    rep = convert([shard], tmp_path / "lenient", on_error="skip", progress=False)
    assert rep.exit_code == 2 and rep.num_scenarios == 2
    skipped = load_manifest(tmp_path / "lenient")["shards"]["bad.tfrecord"]["skipped"]
    assert [(s["index"], s["offset"]) for s in skipped] == [
        (1, 16 + len(sample_payload)),
        (2, off2),
    ]
    assert "undecodable" in skipped[0]["error"] and "checksum" in skipped[1]["error"]
    assert table(tmp_path / "lenient", "scenarios")["record_index"].to_list() == [0, 3]
    # a strict rerun does not accept the lenient result
    assert convert([shard], tmp_path / "lenient", progress=False).exit_code == 1


def test_truncated_shard_skip_keeps_the_head(tmp_path: Path, sample_payload: bytes) -> None:
    shard = make_shard(tmp_path / "cut.tfrecord", [sample_payload] * 3)
    shard.write_bytes(shard.read_bytes()[:-1000])
    rep = convert([shard], tmp_path / "out", on_error="skip", progress=False)
    assert rep.exit_code == 2 and rep.num_scenarios == 2
    (sk,) = rep.shards[0].skipped
    assert (
        sk["index"] == 2
        and "truncated record" in sk["error"]
        and "rest of the file skipped" in sk["error"]
    )


@pytest.mark.parametrize(
    ("content", "reason"),
    [(b"", "empty file"), (b"plain text, not a record file\n" * 4, "not a TFRecord file")],
)
def test_bad_files_fail_in_both_modes(tmp_path: Path, content: bytes, reason: str) -> None:
    src = tmp_path / "src.tfrecord"
    src.write_bytes(content)
    for mode in ("fail", "skip"):
        rep = convert([src], tmp_path / mode, on_error=mode, progress=False)  # type: ignore[arg-type]
        assert rep.exit_code == 1
        assert (
            rep.shards[0].error
            == f"{src}: record 0 at byte 0: " + rep.shards[0].error.split(": ", 2)[2]
        )
        assert reason in rep.shards[0].error


def test_read_tfrecord_scenarios_names_the_record(tmp_path: Path, sample_payload: bytes) -> None:
    shard = make_shard(tmp_path / "x.tfrecord", [sample_payload, b"\x0b"])
    it = read_tfrecord_scenarios(shard)
    assert next(it).scenario_id == "637f20cafde22ff8"
    with pytest.raises(
        RecordError, match=rf"x.tfrecord: record 1 at byte {16 + len(sample_payload)}: undecodable"
    ):
        next(it)


def test_resume_skips_done_shards_and_cleans_partial_state(
    tmp_path: Path, sample_payload: bytes
) -> None:
    srcs = [make_shard(tmp_path / f"s{i}.tfrecord", [sample_payload] * (i + 1)) for i in range(3)]
    out = tmp_path / "out"
    assert convert(srcs, out, progress=False).exit_code == 0
    mtimes = {p: p.stat().st_mtime_ns for p in out.rglob("*.parquet")}
    # simulate a run killed while converting s2: no sidecar (its commit record), a temp file
    # of a dead writer on this host and a stale file
    (out / "shards" / "s2.tfrecord.json").unlink()
    (
        out
        / "tracks"
        / (
            temp_name("s2.tfrecord.parquet").replace(f"-{os.getpid()}-", f"-{dead_pid()}-")
            + "x.tmp"
        )
    ).write_bytes(b"PAR1 half written")
    (out / "tracks" / "s2.tfrecord.parquet").write_bytes(b"PAR1 half")
    rep = convert(srcs, out, progress=False)
    assert [s.status for s in rep.shards] == ["cached", "cached", "done"]
    assert no_temp_files(out)
    for p, t in mtimes.items():
        if "s2" not in p.name:
            assert p.stat().st_mtime_ns == t  # untouched
    assert len(list(read_scenarios(out))) == 6
    # touching a source keeps it done (same content hash); changing its bytes redoes it
    os.utime(srcs[0], ns=(time.time_ns(), time.time_ns() + 10**9))
    assert [s.status for s in convert(srcs, out, progress=False).shards] == ["cached"] * 3
    make_shard(srcs[0], [sample_payload] * 2)
    assert [s.status for s in convert(srcs, out, progress=False).shards] == [
        "done",
        "cached",
        "cached",
    ]
    assert len(list(read_scenarios(out))) == 7


def dead_pid() -> int:
    """The pid of a process that has exited (and been reaped)."""
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_resume_after_kill(tmp_path: Path, sample_payload: bytes) -> None:
    srcs = [make_shard(tmp_path / f"k{i}.tfrecord", [sample_payload] * 6) for i in range(6)]
    out = tmp_path / "out"
    cmd = [
        sys.executable,
        "-m",
        "womd_io.cli",
        "convert",
        *map(str, srcs),
        "--out",
        str(out),
        "--no-progress",
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    killed = False
    while time.time() < deadline and proc.poll() is None:
        try:
            done = len(load_manifest(out)["shards"])
        except (ValueError, FileNotFoundError):
            done = 0
        if done >= 1:
            break
        time.sleep(0.02)
    if proc.poll() is None:  # mid-run (or, on a very slow machine, before the first shard)
        proc.send_signal(signal.SIGKILL)
        killed = True
    proc.wait(timeout=60)
    first = len(load_manifest(out)["shards"])
    rep = convert(srcs, out, progress=False)
    assert rep.exit_code == 0
    statuses = [s.status for s in rep.shards]
    assert statuses.count("cached") == first
    if killed and first < 6:
        assert "done" in statuses
    assert no_temp_files(out)
    scns = list(read_scenarios(out))
    assert len(scns) == 36
    assert_scenarios_equal(scns[-1], decode_scenario(sample_payload))


def test_duplicate_shard_names_rejected(tmp_path: Path, sample_payload: bytes) -> None:
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    a = make_shard(tmp_path / "a" / "x.tfrecord", [sample_payload])
    b = make_shard(tmp_path / "b" / "x.tfrecord", [sample_payload])
    with pytest.raises(ValueError, match="share the file name"):
        convert([a, b], tmp_path / "out", progress=False)


def test_empty_scenarios_table_shapes(tmp_path: Path) -> None:
    # a shard whose only record is skipped still yields (empty) files for every table
    src = make_shard(tmp_path / "one_bad.tfrecord", [b"\x0b"])
    rep = convert([src], tmp_path / "out", on_error="skip", progress=False)
    assert rep.exit_code == 2
    for t in TABLE_NAMES:
        f = tmp_path / "out" / t / "one_bad.tfrecord.parquet"
        assert pq.read_table(f).num_rows == 0 and pq.read_schema(f).equals(SCHEMAS[t])
    assert list(read_scenarios(tmp_path / "out")) == []
    assert np.all(True)


def test_synthetic_round_trip(tmp_path: Path) -> None:
    synthetic = pytest.importorskip("womd_io.synthetic")
    shards = synthetic.write_synthetic_shards(tmp_path / "syn", num_scenes=2, num_shards=1, seed=3)
    rep = convert(shards, tmp_path / "out", progress=False)
    assert rep.exit_code == 0 and rep.num_scenarios == 2
    originals = [
        scenario_pb2.Scenario.FromString(p) for p in (r.payload for r in iter_records(shards[0]))
    ]
    back = list(read_scenarios(tmp_path / "out"))
    assert [scenario_to_proto(s) for s in back] == originals
    for s, r in zip(back, iter_records(shards[0]), strict=True):
        assert_scenarios_equal(s, decode_scenario(r.payload))


def test_batches_are_aligned_row_groups(tmp_path: Path, sample_payload: bytes) -> None:
    src = make_shard(tmp_path / "b.tfrecord", [sample_payload] * 5)
    rep = convert([src], tmp_path / "out", batch_size=2, progress=False)
    assert rep.exit_code == 0
    for t in TABLE_NAMES:
        assert (
            pq.ParquetFile(tmp_path / "out" / t / "b.tfrecord.parquet").metadata.num_row_groups == 3
        )
    assert [s.scenario_id for s in read_scenarios(tmp_path / "out")] == ["637f20cafde22ff8"] * 5


def test_test_split_and_validation_like_records_convert(
    tmp_path: Path, sample_payload: bytes
) -> None:
    """An 11-step scenario (test split: no futures) and one with lidar/camera fields
    (training/validation records carry them; we drop them) convert side by side."""
    from dataclasses import replace

    from womd_io.codec import STATE_FIELDS
    from womd_io.scenario import SignalStates, Tracks

    full = decode_scenario(sample_payload)
    t = 11
    tr = full.tracks
    ss = full.signal_states
    keep = ss.step < t
    short = replace(
        full,
        scenario_id="test-split-like",
        timestamps_seconds=full.timestamps_seconds[:t],
        tracks=Tracks(
            object_id=tr.object_id,
            object_type=tr.object_type,
            **{n: getattr(tr, n)[:, :t] for n in STATE_FIELDS},
            present=None if tr.present is None else tr.present[:, :t],
        ),
        signal_states=SignalStates(
            ss.step[keep], ss.lane_id[keep], ss.state[keep], ss.stop_point[keep]
        ),
        num_dynamic_map_states=t,
    )
    lidar = b"\x62\x05\x0a\x03abc" + sample_payload + b"\x6a\x02\x08\x01"  # fields 12 and 13
    src = make_shard(
        tmp_path / "mixed.tfrecord", [scenario_to_proto(short).SerializeToString(), lidar]
    )
    rep = convert([src], tmp_path / "out", progress=False)
    assert rep.exit_code == 0
    sc = table(tmp_path / "out", "scenarios")
    assert sc["num_steps"].to_list() == [11, 91]
    tracks = table(tmp_path / "out", "tracks")
    assert tracks.filter(pl.col("scenario_id") == "test-split-like").height == 83 * 11
    assert tracks.filter(pl.col("scenario_id") == "637f20cafde22ff8")["step"].max() == 90
    back = list(read_scenarios(tmp_path / "out"))
    assert_scenarios_equal(back[0], short)
    assert scenario_to_proto(back[1]) == scenario_pb2.Scenario.FromString(sample_payload)


def test_raise_for_failure_names_the_failed_shard(tmp_path: Path) -> None:
    from womd_io.convert import ConvertReport, ShardResult
    from womd_io.errors import InputError

    ok = ShardResult(name="a", source="/data/a.tfrecord", status="done")
    bad = ShardResult(name="b", source="/data/b.tfrecord", status="failed", error="record 3: bad")
    assert ConvertReport(tmp_path, [ok]).raise_for_failure().shards == [ok]
    with pytest.raises(
        InputError, match=r"shard /data/b.tfrecord failed \(record 3: bad\); 1 of 2"
    ):
        ConvertReport(tmp_path, [ok, bad]).raise_for_failure()
