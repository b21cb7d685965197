"""TFRecord framing: round trips, gzip, laziness and every bad-input case."""

from __future__ import annotations

import gzip
import struct
from pathlib import Path

import crc32c
import pytest
from womd_io.tfrecord import (
    RecordError,
    count_records,
    encode_record,
    iter_records,
    masked_crc32c,
    write_records,
)

PAYLOADS = [b"", b"a", b"hello world" * 100, bytes(range(256)) * 40]


def offsets_of(payloads: list[bytes]) -> list[int]:
    out, off = [], 0
    for p in payloads:
        out.append(off)
        off += 16 + len(p)
    return out


def test_masked_crc_matches_definition() -> None:
    # CRC-32C check value (RFC 3720 B.4): crc32c(b"123456789") == 0xE3069283
    assert crc32c.crc32c(b"123456789") == 0xE3069283
    crc = 0xE3069283
    expected = (((crc >> 15) | (crc << 17)) + 0xA282EAD8) & 0xFFFFFFFF
    assert masked_crc32c(b"123456789") == expected


def test_real_sample_frames(womd_sample_path: Path) -> None:
    recs = list(iter_records(womd_sample_path))
    assert len(recs) == 1
    assert recs[0].index == 0 and recs[0].offset == 0
    assert len(recs[0].payload) == womd_sample_path.stat().st_size - 16


@pytest.mark.parametrize("compression", [None, "gzip"])
def test_round_trip(tmp_path: Path, compression: str | None) -> None:
    path = tmp_path / "x.tfrecord"
    assert write_records(path, PAYLOADS, compression=compression) == len(PAYLOADS)  # type: ignore[arg-type]
    if compression:
        assert path.read_bytes()[:2] == b"\x1f\x8b"
        assert gzip.decompress(path.read_bytes()) == b"".join(encode_record(p) for p in PAYLOADS)
    recs = list(iter_records(path))
    assert [r.payload for r in recs] == PAYLOADS
    assert [r.index for r in recs] == list(range(len(PAYLOADS)))
    assert [r.offset for r in recs] == offsets_of(PAYLOADS)
    assert count_records(path) == len(PAYLOADS)
    assert [p.name for p in tmp_path.iterdir()] == ["x.tfrecord"]  # no temp file left


def test_write_is_atomic_on_failure(tmp_path: Path) -> None:
    path = tmp_path / "x.tfrecord"
    write_records(path, [b"old"])

    def boom():
        yield b"new"
        raise RuntimeError("generator failed")

    with pytest.raises(RuntimeError):
        write_records(path, boom())
    assert [r.payload for r in iter_records(path)] == [b"old"]
    assert [p.name for p in tmp_path.iterdir()] == ["x.tfrecord"]


def test_lazy_iteration_reads_one_record_at_a_time(tmp_path: Path) -> None:
    path = tmp_path / "x.tfrecord"
    write_records(path, [b"first", b"second"])
    data = bytearray(path.read_bytes())
    data[-5] ^= 0xFF  # corrupt the second payload
    path.write_bytes(bytes(data))
    it = iter_records(path)
    assert next(it).payload == b"first"  # the bad second record is not read yet
    with pytest.raises(RecordError):
        next(it)


def one_line(err: RecordError, path: Path, index: int, offset: int) -> str:
    msg = str(err)
    assert "\n" not in msg
    assert msg.startswith(f"{path}: record {index} at byte {offset}: ")
    assert (err.index, err.offset, err.path) == (index, offset, str(path))
    return msg


def test_empty_file(tmp_path: Path) -> None:
    path = tmp_path / "empty.tfrecord"
    path.write_bytes(b"")
    with pytest.raises(RecordError) as ei:
        list(iter_records(path))
    assert "empty file" in one_line(ei.value, path, 0, 0)


def test_not_a_tfrecord(tmp_path: Path) -> None:
    path = tmp_path / "notes.txt"
    path.write_text("this is just a text file, long enough to hold a header\n" * 3)
    with pytest.raises(RecordError) as ei:
        list(iter_records(path))
    assert "not a TFRecord file" in one_line(ei.value, path, 0, 0)


def test_short_garbage_file(tmp_path: Path) -> None:
    path = tmp_path / "short.bin"
    path.write_bytes(b"abc")
    with pytest.raises(RecordError) as ei:
        list(iter_records(path))
    assert "truncated header" in one_line(ei.value, path, 0, 0)


def test_payload_crc_mismatch(tmp_path: Path) -> None:
    path = tmp_path / "x.tfrecord"
    write_records(path, PAYLOADS)
    data = bytearray(path.read_bytes())
    off = offsets_of(PAYLOADS)[2]
    data[off + 12 + 5] ^= 0x01  # a byte of record 2's payload
    path.write_bytes(bytes(data))
    with pytest.raises(RecordError) as ei:
        list(iter_records(path))
    assert "payload checksum (CRC32C) mismatch" in one_line(ei.value, path, 2, off)
    # framing intact: with on_corrupt the record is reported and the rest read
    seen: list[RecordError] = []
    recs = list(iter_records(path, on_corrupt=seen.append))
    assert [r.index for r in recs] == [0, 1, 3]
    assert [(e.index, e.offset) for e in seen] == [(2, off)]


def test_length_crc_mismatch_later_record(tmp_path: Path) -> None:
    path = tmp_path / "x.tfrecord"
    write_records(path, PAYLOADS)
    data = bytearray(path.read_bytes())
    off = offsets_of(PAYLOADS)[1]
    data[off + 8] ^= 0x01  # the length checksum of record 1
    path.write_bytes(bytes(data))
    with pytest.raises(RecordError) as ei:
        list(iter_records(path, on_corrupt=lambda e: None))
    assert "length checksum mismatch" in one_line(ei.value, path, 1, off)


@pytest.mark.parametrize("cut", [3, 10, 100])
def test_truncated(tmp_path: Path, cut: int) -> None:
    path = tmp_path / "x.tfrecord"
    write_records(path, PAYLOADS)
    data = path.read_bytes()
    path.write_bytes(data[:-cut])
    last = offsets_of(PAYLOADS)[-1]
    with pytest.raises(RecordError) as ei:
        list(iter_records(path))
    msg = one_line(ei.value, path, 3, last)
    assert f"truncated record: 10240-byte payload needs 10256 bytes, {10256 - cut} left" in msg


def test_truncated_gzip(tmp_path: Path) -> None:
    path = tmp_path / "x.tfrecord.gz"
    write_records(path, PAYLOADS, compression="gzip")
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(RecordError) as ei:
        list(iter_records(path))
    msg = str(ei.value)
    assert msg.startswith(f"{path}: record ") and "\n" not in msg


def test_header_layout() -> None:
    rec = encode_record(b"xyz")
    length, lcrc = struct.unpack("<QI", rec[:12])
    assert length == 3 and lcrc == masked_crc32c(rec[:8])
    assert rec[12:15] == b"xyz"
    assert struct.unpack("<I", rec[15:])[0] == masked_crc32c(b"xyz")


def test_bad_compression_argument(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="compression"):
        write_records(tmp_path / "x", [b""], compression="zlib")  # type: ignore[arg-type]
