"""Parquet writer settings for ``womd-io convert``: CPU to write and to read, and bytes, per scene.

Usage::

    uv run python tools/bench_parquet_settings.py                   # 50 synthetic scenes
    uv run python tools/bench_parquet_settings.py --synth-scenes 50 --repeat 7 --json out.json

The four tables of ``--synth-scenes`` WOMD-sized synthetic scenes (``womd`` preset, seed 0) are
built once (``womd_io.tables.TableBuilder``, as ``convert`` builds them), then written to memory
with each setting as ``convert`` writes them (one ``ParquetWriter`` per table, one row group,
dictionary for ``scenario_id``, statistics for ``scenario_id`` only, page checksums), and read
back with ``pyarrow.parquet.read_table`` (page checksums verified, as the readers do). Per
setting: lowest and median CPU ms per scene over ``--repeat`` runs (``time.process_time``), bytes
per scene of the synthetic shard, and bytes of the real WOMD sample scene written alone
(``../shared/data/womd`` or ``$SPARSCENE_DATA``; one real scene, so no copies compressing
against each other). The float columns are the float/double leaves of the schemas
(coordinates, kinematics, timestamps). ``current`` is ``womd_io.convert.parquet_options``.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq
from bench_preprocess import SAMPLE, _data_root, cpu_model, synthetic_payloads
from womd_io.codec import decode_scenario_columns
from womd_io.convert import _float_columns, parquet_options
from womd_io.tables import SCHEMAS, TableBuilder
from womd_io.tfrecord import iter_records

Options = Callable[[str], dict[str, Any]]


def _base(table: str) -> dict[str, Any]:
    return {
        "use_dictionary": ["scenario_id", "source_file"]
        if table == "scenarios"
        else ["scenario_id"],
        "write_statistics": ["scenario_id"],
        "write_page_checksum": True,
    }


def _setting(codec: str, level: int | None = None, split: bool = False) -> Options:
    def opts(table: str) -> dict[str, Any]:
        out = {**_base(table), "compression": codec}
        if level is not None:
            out["compression_level"] = level
        if split:
            out["use_byte_stream_split"] = _float_columns(SCHEMAS[table]) or False
        return out

    return opts


SETTINGS: dict[str, Options] = {
    "zstd 1 (before)": _setting("zstd", 1),
    "zstd 1 + byte stream split": _setting("zstd", 1, True),
    "zstd 3 + byte stream split": _setting("zstd", 3, True),
    "lz4": _setting("lz4"),
    "lz4 + byte stream split (current)": parquet_options,
    "snappy": _setting("snappy"),
    "uncompressed": _setting("none"),
}


def tables_of(payloads: list[bytes]) -> dict[str, pa.Table]:
    builder = TableBuilder()
    for p in payloads:
        scn, cols = decode_scenario_columns(p)
        builder.add(scn, "bench", 0, 0, cols)
    return builder.flush()


def write(tables: dict[str, pa.Table], opts: Options) -> dict[str, bytes]:
    out = {}
    for t, table in tables.items():
        buf = io.BytesIO()
        with pq.ParquetWriter(buf, SCHEMAS[t], **opts(t)) as w:
            w.write_table(table, row_group_size=max(table.num_rows, 1))
        out[t] = buf.getvalue()
    return out


def read(files: dict[str, bytes]) -> None:
    for data in files.values():
        pq.read_table(io.BytesIO(data), page_checksum_verification=True)


def cpu_ms(fn: Callable[[], object], repeat: int, n: int) -> tuple[float, float]:
    runs = []
    for _ in range(repeat):
        c = time.process_time()
        fn()
        runs.append(1e3 * (time.process_time() - c) / n)
    return min(runs), statistics.median(runs)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n")[0],
        epilog="Example: uv run python tools/bench_parquet_settings.py --synth-scenes 50 --repeat 7",
    )
    ap.add_argument("--synth-scenes", type=int, default=50)
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    load0 = os.getloadavg()[0]
    n = args.synth_scenes
    synth = tables_of(synthetic_payloads(n, 0))
    sample = _data_root() / SAMPLE
    real = tables_of([next(iter(iter_records(sample))).payload]) if sample.is_file() else None
    rows = []
    for name, opts in SETTINGS.items():
        files = write(synth, opts)
        w_min, w_med = cpu_ms(lambda opts=opts: write(synth, opts), args.repeat, n)  # type: ignore[misc]
        r_min, r_med = cpu_ms(lambda files=files: read(files), args.repeat, n)  # type: ignore[misc]
        row = {
            "setting": name,
            "write_ms": [w_min, w_med],
            "read_ms": [r_min, r_med],
            "synth_bytes_per_scene": sum(map(len, files.values())) / n,
            "synth_bytes_by_table": {t: len(v) / n for t, v in files.items()},
            "real_scene_bytes": sum(map(len, write(real, opts).values())) if real else None,
        }
        print(json.dumps(row), file=sys.stderr)
        rows.append(row)
    meta = {"cpu": cpu_model(), "cores": os.cpu_count(), "pyarrow": pa.__version__,
            "load_start": load0, "load_end": os.getloadavg()[0], "scenes": n}  # fmt: skip
    print(meta)
    print()
    print(
        "| setting | write CPU ms/scene, min (median) | read CPU ms/scene, min (median) | "
        "synthetic kB/scene | real scene alone, kB |"
    )
    print("| --- | ---: | ---: | ---: | ---: |")
    for r in rows:
        real_kb = f"{r['real_scene_bytes'] / 1e3:.0f}" if r["real_scene_bytes"] else "-"
        print(
            f"| {r['setting']} | {r['write_ms'][0]:.2f} ({r['write_ms'][1]:.2f}) | "
            f"{r['read_ms'][0]:.2f} ({r['read_ms'][1]:.2f}) | "
            f"{r['synth_bytes_per_scene'] / 1e3:.0f} | {real_kb} |"
        )
    if args.json is not None:
        args.json.write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
