"""Cost of the graph-cache integrity checks (issue 10): open, ``verify=True``, ``scenegraph verify``
and the per-scene structural check, on a cache of real-scene graphs.

Usage::

    uv run python tools/bench_cache_verify.py [--shards 8] [--scenes 100] [--json out.json]

Input: the real WOMD sample scene (``../shared/data/womd`` or ``$SPARSCENE_DATA``) replicated
``--shards`` x ``--scenes`` times into TFRecord shards (distinct scenario ids), built with
``build_cache`` (paper preset). All timings are warm (the files are in the page cache), best of
three, wall clock and process CPU time; a cold read adds the disk's own read time.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

from _timing import best_of
from scenegraph import (
    GraphConfig,
    batch_to_graph,
    build_cache,
    open_cache,
    open_shard_file,
    verify_caches,
)
from womd_io import crc32c_file, decode_scenario, encode_scenario, iter_records, write_records


def _data_root() -> Path:
    env = os.environ.get("SPARSCENE_DATA")
    return Path(env) if env else Path(__file__).resolve().parents[1].parent / "shared" / "data"


def _make_sources(src: Path, shards: int, scenes: int) -> None:
    sample = _data_root() / "womd" / "motion_data_one_scenario.tfrecord"
    scn = decode_scenario(next(iter(iter_records(sample))).payload)
    for k in range(shards):
        recs = []
        for i in range(scenes):
            recs.append(encode_scenario(replace(scn, scenario_id=f"real-{k:03d}-{i:04d}")))
        write_records(src / f"part-{k:03d}.tfrecord", recs)


def run(shards: int, scenes: int, work: Path) -> dict[str, Any]:
    src = work / "src"
    src.mkdir()
    _make_sources(src, shards, scenes)
    cfg = GraphConfig.preset("paper")
    t = time.perf_counter()
    cache = build_cache(src, work / "graphs", cfg)
    build_s = time.perf_counter() - t
    files = sorted(cache.glob("shard-*.arrow"))
    nbytes = sum(f.stat().st_size for f in files)
    gb = nbytes / 1e9
    out: dict[str, Any] = {"scenes": shards * scenes, "shards": shards, "bytes": nbytes,
                           "build_s": build_s}  # fmt: skip
    for name, fn in {
        "crc32c_only": lambda: [crc32c_file(f) for f in files],
        "open": lambda: open_cache(cache),
        "open_verify": lambda: open_cache(cache, verify=True),
        "scenegraph_verify": lambda: verify_caches(cache),
    }.items():
        wall, cpu = best_of(fn)
        out[name] = {"wall_s": wall, "cpu_s": cpu, "wall_s_per_gb": wall / gb,
                     "cpu_s_per_gb": cpu / gb}  # fmt: skip
    opened = open_cache(cache)
    n = len(opened)
    wall, cpu = best_of(lambda: [opened[i] for i in range(n)])
    out["read_checked_per_scene_ms"] = {"wall": 1e3 * wall / n, "cpu": 1e3 * cpu / n}

    # the same decode as opened[i] without the per-scene checks, through the documented layout
    # (docs/formats.md: trailing shapes in the schema metadata)
    readers = [open_shard_file(f) for f in files]
    shapes = json.loads(readers[0].schema.metadata[b"shapes"])

    def unchecked() -> None:
        for i in range(n):
            batch_to_graph(readers[i // scenes].get_batch(i % scenes), shapes)

    wall, cpu = best_of(unchecked)
    out["read_unchecked_per_scene_ms"] = {"wall": 1e3 * wall / n, "cpu": 1e3 * cpu / n}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--shards", type=int, default=8)
    ap.add_argument("--scenes", type=int, default=100, help="scenes per shard")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        res = run(args.shards, args.scenes, Path(d))
    res["load_average"] = list(os.getloadavg())
    text = json.dumps(res, indent=1)
    print(text)
    if args.json:
        args.json.write_text(text + "\n")


if __name__ == "__main__":
    main()
