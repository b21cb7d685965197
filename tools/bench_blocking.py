"""Forward latency of SparSceneModel under different cache blockings, on the bench's batches.

Builds (or reuses) the synthetic pool of ``sparmodel bench`` under ``--work``, takes the same
1..80-scene batches, and times one ``paper``-preset forward (inference mode) per blocking
configuration, round-robin, reporting medians and the largest trajectory difference against
the first configuration (cache blocking is exact up to float rounding of the CSR kernels).

    uv run python tools/bench_blocking.py --work runs/bench_data --scenes 1,32,80 \\
        --configs none cpu 2048,512,0 --runs 5 --threads 2

A configuration is ``none``, ``cpu`` or ``EDGES,ROWS,CSR`` (``CSR`` 0 or 1).
"""

from __future__ import annotations

import argparse
import os
import time

import torch


def parse_config(text: str):
    from sparmodel import BLOCKING_PRESETS, Blocking

    if text in BLOCKING_PRESETS:
        return Blocking.preset(text)
    try:
        edges, rows, csr = (int(x) for x in text.split(","))
    except ValueError:
        raise SystemExit(f"--configs: {text!r} is neither a preset nor EDGES,ROWS,CSR") from None
    return Blocking(edges=edges, rows=rows, csr=bool(csr))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", default="runs/bench_data", help="sparmodel bench --work folder")
    ap.add_argument("--scenes", default="1,32,80")
    ap.add_argument("--configs", nargs="+", default=["none", "cpu"])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--threads", type=int, default=0)
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)

    from sparmodel import GraphBatch
    from sparmodel.bench import (
        ModelSpec,
        SceneSource,
        build_model,
        make_batches,
        open_pool,
        order_typical,
        select_scenes,
    )

    sizes = sorted(int(s) for s in args.scenes.split(","))
    pool = open_pool(SceneSource.parse("synthetic", args.work, max(160, max(sizes))))
    order = order_typical(pool.graphs, select_scenes(pool.graphs, max(sizes)))
    batches, _ = make_batches([pool.graphs[i] for i in order], sizes)
    model, _ = build_model(ModelSpec(preset="paper"))
    configs = [(c, parse_config(c)) for c in args.configs]
    load = os.getloadavg()[0]
    print(f"threads {torch.get_num_threads()}, load average {load:.2f}")
    print("| scenes | edges | " + " | ".join(f"`{c}` ms" for c, _ in configs) + " | max diff (m) |")
    print("|---:|---:|" + "---:|" * (len(configs) + 1))
    with torch.inference_mode():
        for n in sizes:
            batch = GraphBatch.from_graph(batches[n])
            edges = sum(batch.edges[r].num_edges for r in ("A2L", "L2A", "A2A"))
            outs, times = [], {c: [] for c, _ in configs}
            for _, blocking in configs:  # warm-up, and the outputs to compare
                model.blocking = blocking
                outs.append(model(batch).trajectories)
            for _ in range(args.runs):
                for c, blocking in configs:
                    model.blocking = blocking
                    t0 = time.perf_counter()
                    model(batch)
                    times[c].append(1e3 * (time.perf_counter() - t0))
            diff = max(float((o - outs[0]).abs().max()) for o in outs)
            med = [sorted(t)[len(t) // 2] for t in times.values()]
            print(
                f"| {n} | {edges:,d} | " + " | ".join(f"{m:,.1f}" for m in med) + f" | {diff:.1e} |"
            )
    print(f"load average at the end {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
