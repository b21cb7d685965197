"""Where ``scenegraph build`` (paper preset) spends its time per scene, and what it stores.

Usage::

    uv run python tools/profile_build.py                     # real x 64, synthetic 32
    uv run python tools/profile_build.py --real-scenes 64 --synth-scenes 32 --json out.json

Inputs as in ``tools/bench_preprocess.py``: the real WOMD sample record repeated into one shard
(copies differ only in ``scenario_id``) and WOMD-sized synthetic scenes (``womd`` preset), each
converted to Parquet with ``womd_io.convert.convert``. Then, per input, CPU milliseconds per
scene (``time.process_time``, lowest of ``--repeat`` runs, one process):

* ``scenegraph build`` whole command (``--workers 1 --no-progress``), including start-up (CPU of
  the child process, ``resource.getrusage(RUSAGE_CHILDREN)``);
* ``build_cache(..., workers=1)`` in this process (the same work after start-up);
* its stages through the public functions: Arrow tables only (``pyarrow.parquet`` reading every
  row group of the four tables), Parquet -> ``Scenario`` (``womd_io.read_scenarios``),
  ``build_scene_graph`` per scene, ``scenegraph.cache.write_shard``;
* a cProfile of one ``build_cache`` run: cumulative time of those functions and the functions
  with the most own time.

Sizes: Parquet bytes per scene (one copy of the real scene alone, as repeated copies compress
against each other; the synthetic scenes are distinct), cache Arrow bytes per scene, and cache
bytes over TFRecord bytes.
"""

from __future__ import annotations

import argparse
import cProfile
import os
import pstats
import resource
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pyarrow.parquet as pq
from _timing import best_of, machine_meta, write_report
from bench_preprocess import input_payloads
from bench_preprocess import write_shard as write_tfrecord
from scenegraph import GraphConfig, build_cache, build_scene_graph, write_shard
from womd_io import convert, read_scenarios

# cProfile entries reported by cumulative time: (file suffix, function name) -> label
PROFILED = {
    ("womd_io/reader.py", "read_scenarios"): "womd_io.read_scenarios (Parquet -> Scenario)",
    ("womd_io/tables.py", "scenarios_from_tables"): "- womd_io.tables.scenarios_from_tables",
    ("scenegraph/build.py", "build_scene_graph"): "scenegraph.build_scene_graph",
    ("scenegraph/cache.py", "graph_to_batch"): "scenegraph.cache.graph_to_batch",
}


def cpu_best(fn: Callable[[], Any], repeat: int) -> float:
    """Lowest process CPU seconds of ``repeat`` calls."""
    return best_of(fn, repeat)[1]


def read_tables(pq_dir: Path) -> None:
    for f in sorted(pq_dir.glob("*/*.parquet")):
        pf = pq.ParquetFile(f)
        for i in range(pf.metadata.num_row_groups):
            pf.read_row_group(i)


def whole_command_cpu(pq_dir: Path, out: Path) -> float:
    exe = Path(sys.executable).with_name("scenegraph")
    cli = [str(exe)] if exe.exists() else [sys.executable, "-m", "scenegraph.cli"]
    cmd = [*cli, "build", str(pq_dir), "--out", str(out), "--preset", "paper"]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    subprocess.run([*cmd, "--workers", "1", "--no-progress"], check=True, capture_output=True)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime)


def profile(pq_dir: Path, out: Path, cfg: GraphConfig, scenes: int) -> dict[str, Any]:
    prof = cProfile.Profile(time.process_time)  # CPU, not wall: the machine is shared
    prof.enable()
    build_cache(pq_dir, out, cfg, workers=1)
    prof.disable()
    stats = pstats.Stats(prof)
    raw: dict[tuple[str, int, str], tuple[int, int, float, float, dict[Any, Any]]]
    raw = stats.stats  # type: ignore[attr-defined]
    total = sum(v[2] for v in raw.values())
    cum: dict[str, float] = {}
    for (file, _, name), (_, _, _, ct, _) in raw.items():
        for (suffix, fn), label in PROFILED.items():
            if file.endswith(suffix) and name == fn:
                cum[label] = 1e3 * ct / scenes
    own = sorted(raw.items(), key=lambda kv: -kv[1][2])[:12]
    top = [
        {
            "function": f"{Path(f).parent.name}/{Path(f).name}:{n}" if f != "~" else n,
            "own_ms_per_scene": 1e3 * v[2] / scenes,
            "share": v[2] / total,
        }
        for (f, _, n), v in own
    ]
    return {"total_ms_per_scene": 1e3 * total / scenes, "cumulative": cum, "top_own": top}


def bench_input(name: str, payloads: list[bytes], work: Path, repeat: int) -> dict[str, Any]:
    cfg = GraphConfig.preset("paper")
    shard = write_tfrecord(work / name / "tfrecord", payloads)
    pq_dir = work / name / "parquet"
    convert([shard], pq_dir, workers=1, progress=False)
    one = work / name / "parquet-one"
    convert([write_tfrecord(work / name / "tf-one", payloads[:1])], one, progress=False)
    n = len(payloads)
    ms = 1e3 / n
    scenes = list(read_scenarios(pq_dir))
    graphs = [build_scene_graph(s, cfg) for s in scenes]
    runs = iter(range(10**6))
    res: dict[str, Any] = {"input": name, "scenes": n}
    res["whole_command_cpu_ms"] = ms * min(
        whole_command_cpu(pq_dir, work / name / f"cli-{k}") for k in range(repeat)
    )
    res["build_cache_cpu_ms"] = ms * cpu_best(
        lambda: build_cache(pq_dir, work / name / f"bc-{next(runs)}", cfg, workers=1), repeat
    )
    res["arrow_tables_only_cpu_ms"] = ms * cpu_best(lambda: read_tables(pq_dir), repeat)
    res["parquet_to_scenario_cpu_ms"] = ms * cpu_best(lambda: list(read_scenarios(pq_dir)), repeat)
    res["build_scene_graph_cpu_ms"] = ms * cpu_best(
        lambda: [build_scene_graph(s, cfg) for s in scenes], repeat
    )
    res["write_shard_cpu_ms"] = ms * cpu_best(
        lambda: write_shard(graphs, work / name / f"w-{next(runs)}.arrow", cfg), repeat
    )
    res["profile"] = profile(pq_dir, work / name / "profiled", cfg, n)
    cache = build_cache(pq_dir, work / name / "sized", cfg)
    tf_bytes = shard.stat().st_size / n
    res["tfrecord_bytes_per_scene"] = tf_bytes
    res["parquet_bytes_per_scene"] = sum(p.stat().st_size for p in pq_dir.rglob("*")) / n
    res["parquet_bytes_one_scene_alone"] = sum(p.stat().st_size for p in one.rglob("*"))
    res["cache_bytes_per_scene"] = sum(p.stat().st_size for p in cache.glob("*.arrow")) / n
    res["cache_dir_bytes_per_scene"] = sum(p.stat().st_size for p in cache.rglob("*")) / n
    res["cache_over_tfrecord"] = res["cache_bytes_per_scene"] / tf_bytes
    res["tracks_mean"] = sum(s.tracks.num_tracks for s in scenes) / n
    res["agents_mean"] = sum(g.agents.num_nodes for g in graphs) / n
    res["lanes_mean"] = sum(g.lanes.num_nodes for g in graphs) / n
    res["edges_mean"] = sum(r.num_edges for g in graphs for r in g.relations.values()) / n
    return res


def markdown(results: list[dict[str, Any]]) -> str:
    names = [r["input"] for r in results]
    head = "| CPU ms per scene | " + " | ".join(names) + " |"
    lines = [head, "| --- |" + " ---: |" * len(results)]
    rows = [
        ("`scenegraph build` whole command, incl. start-up", "whole_command_cpu_ms"),
        ("`build_cache(..., workers=1)` (after start-up)", "build_cache_cpu_ms"),
        ("- Parquet -> `Scenario` (`read_scenarios`)", "parquet_to_scenario_cpu_ms"),
        ("  - of which Arrow tables only (pyarrow reads)", "arrow_tables_only_cpu_ms"),
        ("- graph construction (`build_scene_graph`)", "build_scene_graph_cpu_ms"),
        ("- cache write (`write_shard`)", "write_shard_cpu_ms"),
    ]
    for label, key in rows:
        lines.append(f"| {label} | " + " | ".join(f"{r[key]:.2f}" for r in results) + " |")
    for label, key, fmt in [
        ("TFRecord bytes per scene", "tfrecord_bytes_per_scene", "{:,.0f}"),
        ("Parquet bytes per scene (shard of N)", "parquet_bytes_per_scene", "{:,.0f}"),
        ("Parquet bytes, one scene alone", "parquet_bytes_one_scene_alone", "{:,.0f}"),
        ("cache Arrow bytes per scene", "cache_bytes_per_scene", "{:,.0f}"),
        ("cache / TFRecord", "cache_over_tfrecord", "{:.3f}"),
        ("tracks / agents / lanes / edges per scene", "", ""),
    ]:
        if not key:
            vals = [
                f"{r['tracks_mean']:.1f} / {r['agents_mean']:.1f} / {r['lanes_mean']:.1f} / "
                f"{r['edges_mean']:,.0f}"
                for r in results
            ]
        else:
            vals = [fmt.format(r[key]) for r in results]
        lines.append(f"| {label} | " + " | ".join(vals) + " |")
    for r in results:
        p = r["profile"]
        lines += ["", f"cProfile of one `build_cache` run, {r['input']} "
                  f"({p['total_ms_per_scene']:.1f} ms per scene under the profiler):", "",
                  "| function (cumulative) | ms per scene |", "| --- | ---: |"]  # fmt: skip
        lines += [f"| {k} | {v:.2f} |" for k, v in p["cumulative"].items()]
        lines += ["", "| function (own time) | ms per scene | share |", "| --- | ---: | ---: |"]
        lines += [
            f"| `{t['function']}` | {t['own_ms_per_scene']:.2f} | {100 * t['share']:.1f} % |"
            for t in p["top_own"]
        ]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n")[0],
        epilog="Example: uv run python tools/profile_build.py --real-scenes 64 --synth-scenes 32",
    )
    ap.add_argument("--real-scenes", type=int, default=64, help="copies of the real record")
    ap.add_argument("--synth-scenes", type=int, default=32, help="synthetic scenes (0: none)")
    ap.add_argument("--synth-seed", type=int, default=0)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--markdown", type=Path, default=None)
    args = ap.parse_args(argv)
    load0 = os.getloadavg()[0]
    with tempfile.TemporaryDirectory(prefix="profile_build_") as tmp:
        work = Path(tmp)
        results = [
            bench_input(name, payloads, work, args.repeat)
            for name, payloads in input_payloads(
                args.real_scenes, args.synth_scenes, args.synth_seed
            )
        ]
    write_report(machine_meta(load0), results, markdown(results), args.markdown, args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
