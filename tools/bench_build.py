"""Benchmark of ``scenegraph build``: Parquet -> graph cache throughput, cache size, read time.

Usage::

    uv run python tools/bench_build.py [--scenes 64] [--synthetic 32] [--json out.json]
    uv run python tools/bench_build.py --real-edges docs/real_scene_edges.md   # edge table only

Inputs: (1) the real WOMD sample scene (``../shared/data/womd`` or ``$SPARSCENE_DATA``),
replicated ``--scenes`` times into one TFRecord shard (same content, distinct scenario ids);
(2) ``--synthetic`` WOMD-sized synthetic scenes (``womd_io.synthetic``, ``womd`` preset).
Each is converted to Parquet with ``womd_io.convert`` and built with ``build_cache`` (paper
preset, one worker = one core). Reported per input:

* ``end_to_end``: scenes/s of ``build_cache`` on one core (Parquet read + build + write);
* ``read_parquet`` / ``build`` / ``write``: the split of that time (each stage timed alone);
* cache bytes per scene and the source TFRecord bytes per scene (and their ratio);
* time to read one cached scene (``open_cache(...)[i]``, random ``i``, warm memory map).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from _timing import best_of
from scenegraph import GraphConfig, build_cache, build_scene_graph, open_cache, write_shard
from womd_io import (
    convert,
    decode_scenario,
    encode_scenario,
    iter_records,
    read_scenarios,
    write_records,
)


def _data_root() -> Path:
    env = os.environ.get("SPARSCENE_DATA")
    return Path(env) if env else Path(__file__).resolve().parents[1].parent / "shared" / "data"


CPU: dict[str, float] = {}


def _best(fn, repeat: int = 3, key: str = "") -> float:  # type: ignore[no-untyped-def]
    """Best-of-``repeat`` wall time of ``fn()`` in seconds; the best process CPU time goes to
    ``CPU[key]``."""
    wall, CPU[key] = best_of(fn, repeat)
    return wall


def bench_input(name: str, tfrecord: Path, work: Path, cfg: GraphConfig) -> dict:
    pq_dir = work / f"{name}-parquet"
    convert([tfrecord], pq_dir, progress=False)
    scenes = list(read_scenarios(pq_dir))
    n = len(scenes)
    out = {"input": name, "scenes": n}
    out["tfrecord_bytes_per_scene"] = tfrecord.stat().st_size / n
    g0 = build_scene_graph(scenes[0], cfg)
    out["agents_mean"] = float(
        np.mean([build_scene_graph(s, cfg).agents.num_nodes for s in scenes[:8]])
    )
    out["lanes_mean"] = float(np.mean([len(s.lanes) for s in scenes[:8]]))
    out["lane_points_mean"] = float(
        np.mean([sum(f.points.shape[0] for f in s.lanes) for s in scenes[:8]])
    )
    out["edges_scene0"] = {k: r.num_edges for k, r in g0.relations.items()}

    t_read = _best(lambda: list(read_scenarios(pq_dir)), key="read")
    graphs: list = []
    t_build = _best(
        lambda: graphs.__setitem__(slice(None), [build_scene_graph(s, cfg) for s in scenes]),
        key="build",
    )
    t_write = _best(lambda: write_shard(graphs, work / f"{name}-w.arrow", cfg), key="write")

    def e2e() -> None:
        d = work / f"{name}-cache-{time.perf_counter_ns()}"
        build_cache(pq_dir, d, cfg, workers=1)

    t_e2e = _best(e2e, key="e2e")
    out["end_to_end_scenes_per_s"] = n / t_e2e
    out["end_to_end_scenes_per_cpu_s"] = n / CPU["e2e"]
    out["read_parquet_ms_per_scene"] = 1e3 * t_read / n
    out["read_parquet_cpu_ms_per_scene"] = 1e3 * CPU["read"] / n
    out["build_ms_per_scene"] = 1e3 * t_build / n
    out["build_cpu_ms_per_scene"] = 1e3 * CPU["build"] / n
    out["build_only_scenes_per_s"] = n / t_build
    out["build_only_scenes_per_cpu_s"] = n / CPU["build"]
    out["write_ms_per_scene"] = 1e3 * t_write / n
    out["write_cpu_ms_per_scene"] = 1e3 * CPU["write"] / n
    out["load_average_1min"] = os.getloadavg()[0]

    cache_path = build_cache(pq_dir, work / f"{name}-cache", cfg)
    arrow_bytes = sum(p.stat().st_size for p in cache_path.glob("*.arrow"))
    out["cache_bytes_per_scene"] = arrow_bytes / n
    out["cache_over_tfrecord"] = out["cache_bytes_per_scene"] / out["tfrecord_bytes_per_scene"]

    cache = open_cache(cache_path)
    rng = np.random.default_rng(0)
    idx = rng.integers(0, n, size=2000)
    for i in idx[:50]:
        cache[int(i)]  # warm the memory maps
    reads, reads_cpu = [], []
    for _ in range(3):
        t, c = time.perf_counter(), time.process_time()
        for i in idx:
            cache[int(i)]
        reads.append((time.perf_counter() - t) / idx.size)
        reads_cpu.append((time.process_time() - c) / idx.size)
    out["read_cached_scene_ms"] = 1e3 * min(reads)
    out["read_cached_scene_ms_median_of_runs"] = 1e3 * statistics.median(reads)
    out["read_cached_scene_cpu_ms"] = 1e3 * min(reads_cpu)
    return out


EDGE_SETTINGS = [
    ("paper", 30.0, "OFF"),
    ("ablation", 10.0, "OFF"),
    ("", 30.0, ""),
    ("", 30.0, "F"),
    ("", 30.0, "FF"),
    ("", 30.0, "FFF"),
    ("", 30.0, "O"),
    ("", 30.0, "OF"),
    ("", 30.0, "FO"),
    ("", 30.0, "OOO"),
    ("", 10.0, ""),
    ("", 5.0, "OFF"),
    ("", 50.0, "OFF"),
]


def real_scene_edges_markdown(sample: Path) -> str:
    """The per-relation edge counts of the real WOMD sample scene, as a Markdown page."""
    scn = decode_scenario(next(iter(iter_records(sample))).payload)
    rows = []
    for preset, radius, strategy in EDGE_SETTINGS:
        g = build_scene_graph(scn, GraphConfig(radius=radius, strategy=strategy))
        e = {k: r.num_edges for k, r in g.relations.items()}
        shown = strategy or '""'
        rows.append(
            f"| {preset or '-'} | {radius:g} | `{shown}` | {e['L2L_F']} | "
            f"{e['L2L_O']} | {e['A2L']} | {e['L2A']} | {e['A2A']} |"
        )
    g = build_scene_graph(scn, GraphConfig.preset("paper"))
    a = g.agents
    return "\n".join(
        [
            "# Edge counts of the real WOMD scene",
            "",
            f"Scenario `{scn.scenario_id}` (`../shared/data/womd/{sample.name}`): "
            f"{scn.tracks.num_tracks} tracks, of which {a.num_nodes} agents (a valid history "
            f"step) and {int(a.visible.sum())} visible at the current step; "
            f"{len(scn.lanes)} lanes ({sum(f.points.shape[0] for f in scn.lanes)} polyline "
            f"points) = {g.lanes.num_nodes} lane nodes (not cut).",
            "",
            "Edges per relation for one scene (semantics in `docs/formats.md`, section "
            '"scenegraph cache", and `docs/design.md`, "The scene graph"; `L2A`/`A2A` only for visible '
            "agents, `A2A` without self loops). Regenerate with "
            "`uv run python tools/bench_build.py --real-edges docs/real_scene_edges.md`; "
            "`tests/scenegraph/test_real_scene.py` checks the table against a fresh build.",
            "",
            "| preset | radius (m) | strategy | L2L_F | L2L_O | A2L | L2A | A2A |",
            "| --- | ---: | --- | ---: | ---: | ---: | ---: | ---: |",
            *rows,
            "",
        ]
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenes", type=int, default=64, help="copies of the real scene")
    ap.add_argument("--synthetic", type=int, default=32, help="synthetic WOMD-sized scenes")
    ap.add_argument("--json", type=Path, default=None, help="write the results here")
    ap.add_argument("--real-edges", type=Path, default=None,
                    help="only write the real scene's edge-count table (Markdown) here")  # fmt: skip
    args = ap.parse_args(argv)
    if args.real_edges is not None:
        sample = _data_root() / "womd" / "motion_data_one_scenario.tfrecord"
        args.real_edges.write_text(real_scene_edges_markdown(sample))
        print(f"wrote {args.real_edges}")
        return 0
    cfg = GraphConfig.preset("paper")
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        sample = _data_root() / "womd" / "motion_data_one_scenario.tfrecord"
        if sample.is_file() and args.scenes > 0:
            scn = decode_scenario(next(iter(iter_records(sample))).payload)
            from dataclasses import replace

            payloads = [
                encode_scenario(replace(scn, scenario_id=f"{scn.scenario_id}-{k}"))
                for k in range(args.scenes)
            ]
            write_records(work / "real.tfrecord", payloads)
            results.append(bench_input(f"real WOMD sample (x{args.scenes})",
                                       work / "real.tfrecord", work, cfg))  # fmt: skip
        else:
            print(f"real sample not found at {sample}; skipped", file=sys.stderr)
        if args.synthetic > 0:
            from womd_io import generate_scenario

            payloads = [encode_scenario(generate_scenario(s)) for s in range(args.synthetic)]
            write_records(work / "synth.tfrecord", payloads)
            results.append(bench_input(f"synthetic womd preset ({args.synthetic})",
                                       work / "synth.tfrecord", work, cfg))  # fmt: skip
    for r in results:
        print(json.dumps(r, indent=1))
    if args.json is not None:
        args.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
