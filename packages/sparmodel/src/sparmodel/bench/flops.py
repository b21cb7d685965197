"""Achieved FLOP/s of a forward pass against a large matrix product on the same device.

FLOPs are counted with :class:`torch.utils.flop_counter.FlopCounterMode`, which counts the
matrix products (``mm``, ``addmm``, ``bmm``, ... including the ones inside ``nn.GRU`` on CPU) by
their shapes: 2 FLOPs per multiply-add. Gathers, scatters, softmax and element-wise work are
not counted, so the achieved rate of a message-passing network is a lower bound of the work
done per second. The count is shape-only, so it is taken on the CPU (where ``nn.GRU``
decomposes into counted products; cuDNN's fused GRU is opaque to the counter) and divided by
the latency measured on the benchmark device. The reference is ``n x n @ n x n`` in fp32 (TF32
off on CUDA), timed like a forward: median over runs after warm-up.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import torch
from torch.utils.flop_counter import FlopCounterMode

from sparmodel.bench.timing import time_callable


@dataclass(frozen=True)
class FlopStats:
    """``forward_flops`` counted matmul FLOPs of one forward; ``forward_ms`` its median latency;
    ``achieved_flops_per_s``; ``matmul_n``, ``matmul_ms`` and ``matmul_flops_per_s`` of the
    reference product; ``fraction`` = achieved / reference; ``by_module`` FLOPs per top-level
    module of the model."""

    forward_flops: int
    forward_ms: float
    achieved_flops_per_s: float
    matmul_n: int
    matmul_ms: float
    matmul_flops_per_s: float
    fraction: float
    device: str
    by_module: dict[str, int]

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def count_flops(model: torch.nn.Module, batch: Any) -> tuple[int, dict[str, int]]:
    """Counted FLOPs of ``model(batch)`` on the CPU: ``(total, per top-level module)``.

    ``per`` has one entry per top-level child (containers summed over their members) and
    ``"unattributed"``, FLOPs the counter saw outside the module tree (e.g. a submodule called
    through a scripted or functional path).

    ``model`` and ``batch`` are moved to the CPU copies for counting when they are elsewhere
    (the caller's objects are left untouched).
    """
    dev = next(model.parameters()).device
    if dev.type != "cpu":
        import copy

        model = copy.deepcopy(model).to("cpu")
        batch = batch.to("cpu")
    with torch.inference_mode(), FlopCounterMode(display=False, depth=3) as fc:
        model(batch)
    total = int(fc.get_total_flops())
    counts = {name: int(sum(ops.values())) for name, ops in fc.get_flop_counts().items()}
    root = type(model).__name__
    per: dict[str, int] = {}
    children = sorted({n.split(".")[1] for n in counts if n.startswith(root + ".")})
    for child in children:
        own = f"{root}.{child}"
        if own in counts:  # a module with its own forward
            per[child] = counts[own]
        else:  # a container (ModuleList / ModuleDict): sum its direct members
            per[child] = sum(v for n, v in counts.items() if n.startswith(own + ".")
                             and n.count(".") == 2)  # fmt: skip
    per["unattributed"] = total - sum(per.values())
    return total, per


def matmul_rate(
    device: torch.device | str, n: int | None = None, runs: int = 10, warmup: int = 3
) -> tuple[int, float, float]:
    """``(n, median ms, FLOP/s)`` of an ``n x n`` fp32 matrix product on ``device``.

    ``n`` defaults to 2048 on CPU and 8192 on CUDA. TF32 is switched off for the measurement
    so the reference is true fp32, like the forward pass.
    """
    dev = torch.device(device)
    n = n or (8192 if dev.type == "cuda" else 2048)
    gen = torch.Generator(device="cpu").manual_seed(0)
    a = torch.randn(n, n, generator=gen).to(dev)
    b = torch.randn(n, n, generator=gen).to(dev)
    prev = torch.backends.cuda.matmul.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = False
    try:
        stats = time_callable(lambda: torch.mm(a, b), dev, runs=runs, warmup=warmup)
    finally:
        torch.backends.cuda.matmul.allow_tf32 = prev
    return n, stats.median_ms, 2.0 * n**3 / (stats.median_ms / 1e3)


def flop_stats(
    model: torch.nn.Module, batch: Any, forward_ms: float, matmul_n: int | None = None
) -> FlopStats:
    """FLOPs of ``model(batch)`` over ``forward_ms``, against :func:`matmul_rate` on its device."""
    if forward_ms <= 0:
        raise ValueError(f"forward_ms must be > 0, got {forward_ms}")
    dev = next(model.parameters()).device
    total, per = count_flops(model, batch)
    achieved = total / (forward_ms / 1e3)
    n, mm_ms, mm_rate = matmul_rate(dev, matmul_n)
    return FlopStats(
        forward_flops=total,
        forward_ms=float(forward_ms),
        achieved_flops_per_s=float(achieved),
        matmul_n=n,
        matmul_ms=float(mm_ms),
        matmul_flops_per_s=float(mm_rate),
        fraction=float(achieved / mm_rate),
        device=str(dev),
        by_module=per,
    )
