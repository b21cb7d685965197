"""Peak RSS of one forward pass in a fresh process (run by :func:`sparmodel.bench.memory.cpu_peak_memory`).

``python -m sparmodel.bench.memory_probe --graph BATCH.npz --model MODEL.pt [--runs 2]
[--threads N] [--dtype fp32|bf16]`` prints one JSON line: ``peak_rss_mb`` (``VmHWM``, the
high-water mark of the probe's own address space, see :func:`peak_rss_kib`), ``rss_before_forward_mb`` (psutil RSS after loading the interpreter,
torch, the model and the batch), ``num_agents``, ``output_shape``.
"""

from __future__ import annotations

import argparse
import json
import resource
import sys

import psutil
import torch

from sparmodel.batch import GraphBatch
from sparmodel.bench.graphio import load_graph
from sparmodel.bench.models import load_model_file, make_forward
from sparmodel.blocking import BLOCKING_CHOICES, Blocking


def peak_rss_kib() -> int:
    """Peak RSS of this process's own address space in KiB.

    Linux: ``VmHWM`` of ``/proc/self/status``. Not ``ru_maxrss``: the kernel folds the RSS of
    the address space replaced by ``exec`` (a copy of the parent's, after ``fork``) into it, so a
    probe started by a large parent would report at least the parent's RSS. Elsewhere
    ``ru_maxrss`` (KiB on Linux, bytes on macOS).
    """
    try:
        for line in open("/proc/self/status", encoding="ascii"):
            if line.startswith("VmHWM:"):
                return int(line.split()[1])
    except OSError:
        pass
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return int(peak // 1024) if sys.platform == "darwin" else int(peak)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sparmodel.bench.memory_probe", description=__doc__)
    p.add_argument("--graph", required=True, help="batch .npz from sparmodel.bench.graphio")
    p.add_argument("--model", required=True, help="model file from sparmodel.bench.models")
    p.add_argument("--runs", type=int, default=2)
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: torch default)")
    p.add_argument("--dtype", choices=("fp32", "bf16"), default="fp32")
    p.add_argument("--blocking", choices=BLOCKING_CHOICES, default="auto", help="cache blocking")
    args = p.parse_args(argv)
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    model = load_model_file(args.model, "cpu")
    model.blocking = Blocking.from_name(args.blocking)
    batch = GraphBatch.from_graph(load_graph(args.graph))
    proc = psutil.Process()
    before = proc.memory_info().rss
    shape: list[int] = []
    fwd = make_forward(model, batch, args.dtype)
    with torch.inference_mode():
        for _ in range(max(args.runs, 1)):
            out = fwd()
            shape = list(out.trajectories.shape)
            del out
    peak_kib = peak_rss_kib()
    print(
        json.dumps(
            {
                "peak_rss_mb": peak_kib / 1024.0,
                "rss_before_forward_mb": before / (1024.0 * 1024.0),
                "num_agents": batch.num_agents,
                "output_shape": shape,
            }
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
