"""Cost of womd_io's integrity checks: ``womd-io verify`` (CRC-32C of every byte) and the
reader's ``check="size"`` (default) against ``check="crc"``, per GB of Parquet.

Usage::

    uv run python tools/bench_integrity.py SAMPLE.tfrecord --shards 4 --scenes 32 --work /tmp/bi

The sample's scene is repeated ``scenes`` times in each of ``shards`` shards, converted once,
then each check is timed three times (warm page cache; a cold read is bounded by the disk).
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable
from pathlib import Path

from _timing import timed_runs
from womd_io import (
    convert,
    dataset_shards,
    iter_records,
    read_scenarios,
    verify_dataset,
    write_records,
)


def timed(fn: Callable[[], object], repeat: int = 3) -> float:
    """Median wall seconds of ``repeat`` calls."""
    return statistics.median(timed_runs(fn, repeat)[0])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sample", type=Path)
    ap.add_argument("--shards", type=int, default=4)
    ap.add_argument("--scenes", type=int, default=32)
    ap.add_argument("--work", type=Path, default=Path("/tmp/bench_integrity"))
    args = ap.parse_args()
    payload = next(iter_records(args.sample)).payload
    srcs = []
    for k in range(args.shards):
        srcs.append(args.work / "src" / f"b-{k}.tfrecord")
        if not srcs[-1].exists():
            srcs[-1].parent.mkdir(parents=True, exist_ok=True)
            write_records(srcs[-1], [payload] * args.scenes)
    out = args.work / "pq"
    t0 = time.perf_counter()
    rep = convert(srcs, out, progress=False)
    conv = time.perf_counter() - t0
    assert rep.exit_code == 0
    res = verify_dataset(out)
    assert res.ok, res.problems
    gb = res.bytes_checked / 1e9
    verify_s = timed(lambda: verify_dataset(out))
    list_size = timed(lambda: dataset_shards(out))
    list_crc = timed(lambda: dataset_shards(out, check="crc"))
    read_size = timed(lambda: sum(1 for _ in read_scenarios(out)), repeat=1)
    read_crc = timed(lambda: sum(1 for _ in read_scenarios(out, check="crc")), repeat=1)
    n = args.shards * args.scenes
    print(f"dataset: {n} scenes, {args.shards} shards, {res.bytes_checked / 1e6:.1f} MB Parquet")
    print(f"convert (or rerun skip check): {conv:.2f} s")
    print(f"womd-io verify: {verify_s:.3f} s = {verify_s / gb:.2f} s/GB")
    print(
        f"open, check=size: {list_size * 1e3:.2f} ms; check=crc: {list_crc:.3f} s = {list_crc / gb:.2f} s/GB"
    )
    print(f"read_scenarios all: size {read_size:.2f} s, crc {read_crc:.2f} s "
          f"(+{(read_crc - read_size) / max(read_size, 1e-9) * 100:.1f}%)")  # fmt: skip


if __name__ == "__main__":
    main()
