"""Where the forward pass spends its time: per-module wall time and a torch.profiler op table.

``python -m sparmodel.bench.profile --graph BATCH.npz [--preset paper] [--runs 5]`` (a batch
file from :func:`sparmodel.bench.graphio.save_graph`), or :func:`module_times` /
:func:`op_table` from Python. Module times come from forward pre/post hooks on every module down
to ``depth`` (synchronising CUDA around each), so nested modules are included in their parents;
the op table is :meth:`torch.profiler.profile.key_averages` sorted by self time.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import defaultdict
from typing import Any

import torch


def module_times(
    model: torch.nn.Module, batch: Any, runs: int = 5, warmup: int = 1, depth: int = 2
) -> dict[str, float]:
    """Mean milliseconds per forward spent inside each named module (to ``depth`` levels),
    plus ``"forward"`` for the whole pass. Hooks are removed afterwards."""
    dev = next(model.parameters()).device
    sync = (lambda: torch.cuda.synchronize(dev)) if dev.type == "cuda" else (lambda: None)
    starts: dict[str, list[float]] = defaultdict(list)
    total: dict[str, float] = defaultdict(float)
    handles = []
    for name, mod in model.named_modules():
        if not name or name.count(".") >= depth:
            continue

        def pre(_m: Any, _a: Any, name: str = name) -> None:
            sync()
            starts[name].append(time.perf_counter())

        def post(_m: Any, _a: Any, _o: Any, name: str = name) -> None:
            sync()
            total[name] += time.perf_counter() - starts[name].pop()

        handles.append(mod.register_forward_pre_hook(pre))
        handles.append(mod.register_forward_hook(post))
    try:
        with torch.inference_mode():
            for _ in range(warmup):
                model(batch)
            total.clear()
            sync()
            t0 = time.perf_counter()
            for _ in range(runs):
                model(batch)
            sync()
            whole = time.perf_counter() - t0
    finally:
        for h in handles:
            h.remove()
    out = {k: 1e3 * v / runs for k, v in total.items()}
    out["forward"] = 1e3 * whole / runs
    return dict(sorted(out.items(), key=lambda kv: -kv[1]))


def op_table(model: torch.nn.Module, batch: Any, runs: int = 3, row_limit: int = 25) -> str:
    """torch.profiler table of ``runs`` forwards, sorted by self CPU (or CUDA) time."""
    from torch.profiler import ProfilerActivity, profile

    dev = next(model.parameters()).device
    acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if dev.type == "cuda" else [])
    with torch.inference_mode():
        model(batch)
        with profile(activities=acts) as prof:
            for _ in range(runs):
                model(batch)
            if dev.type == "cuda":
                torch.cuda.synchronize(dev)
    key = "self_cuda_time_total" if dev.type == "cuda" else "self_cpu_time_total"
    return str(prof.key_averages().table(sort_by=key, row_limit=row_limit))


def main(argv: list[str] | None = None) -> int:
    from sparmodel.batch import GraphBatch
    from sparmodel.bench.graphio import load_graph
    from sparmodel.bench.models import ModelSpec, build_model

    p = argparse.ArgumentParser(prog="python -m sparmodel.bench.profile", description=__doc__)
    p.add_argument("--graph", required=True)
    p.add_argument("--preset", default="paper")
    p.add_argument("--ckpt", default=None)
    p.add_argument("--device", default="cpu")
    p.add_argument("--runs", type=int, default=5)
    p.add_argument("--depth", type=int, default=2)
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: default)")
    args = p.parse_args(argv)
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    model, _ = build_model(ModelSpec(preset=args.preset, ckpt=args.ckpt), args.device)
    batch = GraphBatch.from_graph(load_graph(args.graph), args.device)
    print(f"agents {batch.num_agents}, lanes {batch.num_lanes}, "
          + ", ".join(f"{k} {e.num_edges}" for k, e in batch.edges.items()))  # fmt: skip
    for name, ms in module_times(model, batch, runs=args.runs, depth=args.depth).items():
        print(f"{ms:10.2f} ms  {name}")
    print(op_table(model, batch, runs=max(1, args.runs // 2)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
