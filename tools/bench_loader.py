"""Training data loading: ``SceneDataset`` + ``collate_scenes`` scenes per second per worker
process, at batch 64, with 0, 1 and 2 DataLoader workers, against what a GPU needs.

Usage::

    uv run python tools/bench_loader.py                       # real x64 and 128 synthetic
    uv run python tools/bench_loader.py --batches 12 --workers 0 1 2 --json out.json

Caches: the real WOMD sample record repeated ``--real-scenes`` times (copies differ only in
``scenario_id``) and ``--synth-scenes`` WOMD-sized synthetic scenes (``womd`` preset), each
converted (``womd_io.convert.convert``) and built (``scenegraph.cache.build_cache``, paper
preset) under a temporary folder. Loading goes through ``sparmodel.data.make_loader`` as
``sparmodel train`` uses it: ``SceneDataset(cache)`` (memory-mapped, opened in each worker),
``collate_fn=collate_scenes`` (block-diagonal ``scenegraph.collate.collate`` ->
``GraphBatch``), ``prefetch_factor=4``; the batch sampler is ``--batches`` lists of 64 indices,
shuffled per pass over the cache as ``SceneBatchSampler`` does, so one loader runs long enough
to measure (``SceneBatchSampler`` stops after one epoch of the small cache).

Reported per (cache, workers): wall scenes/s after the first batch (worker start-up and the
first prefetch excluded), and CPU seconds per scene of the worker processes
(``resource.getrusage(RUSAGE_CHILDREN)``, read after the loader's workers are joined) and of
the main process (``time.process_time``: receiving batches from workers, or all the work with
0 workers). *Scenes/s per worker* = scenes / worker CPU seconds (with 0 workers: main
process). The page cache is warm (the cache files were just written); reading a cold disk or
a network file system adds I/O not measured here.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from _timing import machine_meta, write_report
from bench_preprocess import input_payloads
from bench_preprocess import write_shard as write_tfrecord
from scenegraph import GraphConfig, build_cache
from sparmodel import SceneDataset, make_loader
from womd_io import convert

# The paper: 64 epochs over the WOMD training split (~487k scenarios) in 21 h on one GPU.
PAPER_SCENES, PAPER_EPOCHS, PAPER_HOURS = 487_000, 64, 21.0
PAPER_RATE = PAPER_SCENES * PAPER_EPOCHS / (PAPER_HOURS * 3600)


def make_cache(name: str, payloads: list[bytes], work: Path) -> Path:
    shard = write_tfrecord(work / name / "tfrecord", payloads)
    convert([shard], work / name / "parquet", workers=1, progress=False)
    return build_cache(work / name / "parquet", work / name / "cache", GraphConfig.preset("paper"))


def batches(n: int, batch: int, count: int, seed: int = 0) -> list[list[int]]:
    """``count`` batches of ``batch`` indices: passes over a fresh permutation of ``0..n-1``."""
    rng = np.random.default_rng(seed)
    flat: list[int] = []
    while len(flat) < batch * count:
        flat += rng.permutation(n).tolist()
    return [flat[i * batch : (i + 1) * batch] for i in range(count)]


def children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def run(cache: Path, workers: int, batch: int, count: int) -> dict[str, Any]:
    ds = SceneDataset(cache)
    plan = batches(len(ds), batch, count)
    child0, main0, wall0 = children_cpu(), time.process_time(), time.perf_counter()
    loader = make_loader(ds, plan, workers)  # type: ignore[arg-type]  # any batch sampler
    it = iter(loader)
    first = next(it)
    agents = int(first.num_agents) if hasattr(first, "num_agents") else -1
    t1, main1 = time.perf_counter(), time.process_time()
    for _ in it:
        pass
    wall = time.perf_counter() - t1
    main_cpu_steady = time.process_time() - main1
    del it, loader  # joins the workers, so their CPU time shows in RUSAGE_CHILDREN
    worker_cpu = children_cpu() - child0
    main_cpu = time.process_time() - main0
    scenes = batch * count
    steady = batch * (count - 1)
    per_proc_cpu = worker_cpu if workers > 0 else main_cpu
    return {
        "workers": workers,
        "scenes": scenes,
        "agents_first_batch": agents,
        "wall_scenes_per_s_steady": steady / wall,
        "total_wall_s": time.perf_counter() - wall0,
        "worker_cpu_ms_per_scene": 1e3 * worker_cpu / scenes,
        "main_cpu_ms_per_scene": 1e3 * main_cpu / scenes,
        "main_cpu_ms_per_scene_steady": 1e3 * main_cpu_steady / steady,
        "scenes_per_cpu_s_per_worker": scenes / per_proc_cpu,
    }


def markdown(results: list[dict[str, Any]]) -> str:
    lines = [
        "| cache | workers | wall scenes/s (after 1st batch) | worker CPU ms/scene | "
        "main-process CPU ms/scene | scenes per CPU-s per worker | workers for "
        f"{PAPER_RATE:.0f} scenes/s |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for r in results:
        need = PAPER_RATE / r["scenes_per_cpu_s_per_worker"]
        worker_ms = f"{r['worker_cpu_ms_per_scene']:.2f}" if r["workers"] else "-"
        lines.append(
            f"| {r['cache']} | {r['workers']} | {r['wall_scenes_per_s_steady']:.0f} | "
            f"{worker_ms} | {r['main_cpu_ms_per_scene']:.2f} | "
            f"{r['scenes_per_cpu_s_per_worker']:.0f} | {need:.2f} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n")[0],
        epilog="Example: uv run python tools/bench_loader.py --batches 12 --workers 0 1 2",
    )
    ap.add_argument("--real-scenes", type=int, default=64)
    ap.add_argument("--synth-scenes", type=int, default=128)
    ap.add_argument("--batch", type=int, default=64, help="scenes per batch (paper: 64)")
    ap.add_argument("--batches", type=int, default=12, help="batches per measurement")
    ap.add_argument("--workers", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--repeat", type=int, default=2, help="runs per setting (best kept)")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--markdown", type=Path, default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    print(
        f"paper: {PAPER_SCENES:,} scenes x {PAPER_EPOCHS} epochs / ({PAPER_HOURS:g} h x 3600 s)"
        f" = {PAPER_RATE:.1f} scenes/s",
        file=sys.stderr,
    )
    load0 = os.getloadavg()[0]
    results = []
    with tempfile.TemporaryDirectory(prefix="bench_loader_") as tmp:
        work = Path(tmp)
        caches = [
            (name, make_cache(name.split()[0], payloads, work))
            for name, payloads in input_payloads(args.real_scenes, args.synth_scenes)
        ]
        for name, cache in caches:
            for w in args.workers:
                runs = [run(cache, w, args.batch, args.batches) for _ in range(args.repeat)]
                best = max(runs, key=lambda r: r["scenes_per_cpu_s_per_worker"])
                best["cache"] = name
                best["wall_scenes_per_s_steady"] = max(r["wall_scenes_per_s_steady"] for r in runs)
                print(json.dumps(best), file=sys.stderr)
                results.append(best)
    meta = machine_meta(load0, torch=torch.__version__, paper_rate=PAPER_RATE)
    write_report(meta, results, markdown(results), args.markdown, args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
