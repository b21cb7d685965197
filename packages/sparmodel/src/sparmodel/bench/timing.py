"""Forward-pass latency: median and p90 over many runs after warm-up.

Every run is one full ``model(batch)`` under :func:`torch.inference_mode`. On CUDA each run is
timed with a pair of CUDA events and the stream is synchronised after it (so the time is the
GPU's, not the launch's); on CPU with :func:`time.perf_counter`. ``runs`` is a maximum: when
``budget_s`` is given, timing stops once the measured runs have used that much time and at
least ``min_runs`` were taken (so a slow dense baseline does not dominate a benchmark).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch


@dataclass(frozen=True)
class LatencyStats:
    """Latency of one (model, batch, device) cell in milliseconds.

    ``times_ms`` holds every measured run (after ``warmup`` unmeasured ones).
    """

    median_ms: float
    p90_ms: float
    mean_ms: float
    min_ms: float
    max_ms: float
    runs: int
    warmup: int
    device: str
    times_ms: tuple[float, ...]

    def __post_init__(self) -> None:
        if self.runs != len(self.times_ms) or self.runs < 1:
            raise ValueError(
                f"LatencyStats: runs={self.runs} but {len(self.times_ms)} times were given"
            )

    def to_dict(self, with_times: bool = False) -> dict[str, Any]:
        d = asdict(self)
        if with_times:
            d["times_ms"] = list(self.times_ms)
        else:
            d.pop("times_ms")
        return d

    @staticmethod
    def from_times(times_ms: list[float], warmup: int, device: str) -> LatencyStats:
        t = np.asarray(times_ms, dtype=np.float64)
        if t.size == 0:
            raise ValueError("LatencyStats.from_times: no measured runs")
        return LatencyStats(
            median_ms=float(np.median(t)),
            p90_ms=float(np.percentile(t, 90)),
            mean_ms=float(t.mean()),
            min_ms=float(t.min()),
            max_ms=float(t.max()),
            runs=int(t.size),
            warmup=int(warmup),
            device=device,
            times_ms=tuple(float(x) for x in t),
        )


def _time_one_call(fn: Callable[[], object], cuda: bool) -> float:
    """Milliseconds of one call: CUDA events (synchronised) on GPU, ``perf_counter`` on CPU."""
    if cuda:
        start = torch.cuda.Event(enable_timing=True)
        end = torch.cuda.Event(enable_timing=True)
        start.record()
        fn()
        end.record()
        end.synchronize()
        return float(start.elapsed_time(end))
    t0 = time.perf_counter()
    fn()
    return (time.perf_counter() - t0) * 1e3


def time_callable(
    fn: Callable[[], Any],
    device: torch.device | str,
    runs: int = 50,
    warmup: int = 5,
    budget_s: float | None = None,
    min_runs: int = 3,
) -> LatencyStats:
    """Time ``fn()`` (one forward pass) ``runs`` times after ``warmup`` calls.

    ``fn`` runs inside :func:`torch.inference_mode`. ``budget_s`` caps the total measured time
    (at least ``min(min_runs, runs)`` runs are always taken; warm-up does not count).
    """
    if runs < 1:
        raise ValueError(f"runs must be >= 1, got {runs}")
    if warmup < 0:
        raise ValueError(f"warmup must be >= 0, got {warmup}")
    dev = torch.device(device)
    cuda = dev.type == "cuda"
    times: list[float] = []
    with torch.inference_mode():
        for _ in range(warmup):
            fn()
        if cuda:
            torch.cuda.synchronize(dev)
        spent = 0.0
        floor = min(min_runs, runs)
        for i in range(runs):
            ms = _time_one_call(fn, cuda)
            times.append(ms)
            spent += ms / 1e3
            if budget_s is not None and spent >= budget_s and i + 1 >= floor:
                break
    return LatencyStats.from_times(times, warmup=warmup, device=str(dev))


def time_forward(
    model: torch.nn.Module,
    batch: Any,
    runs: int = 50,
    warmup: int = 5,
    budget_s: float | None = None,
    min_runs: int = 3,
    dtype: str = "fp32",
) -> LatencyStats:
    """Latency of one forward of ``model`` on ``batch`` (already on the model's device).

    ``dtype`` is ``fp32`` or ``bf16`` (see :func:`sparmodel.bench.models.make_forward`).
    """
    from sparmodel.bench.models import make_forward

    fn = make_forward(model, batch, dtype)  # type: ignore[arg-type]
    return time_callable(
        fn, _device_of(model), runs=runs, warmup=warmup, budget_s=budget_s, min_runs=min_runs
    )


def _device_of(model: torch.nn.Module) -> torch.device:
    for p in model.parameters():
        return p.device
    return torch.device("cpu")


def timed(fn: Callable[[], Any]) -> tuple[Any, float]:
    """``(fn(), seconds)`` by wall clock (for graph building, which runs on the CPU)."""
    t0 = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t0


def time_interleaved(
    fns: dict[str, Callable[[], Any]],
    device: torch.device | str,
    runs: int = 50,
    warmup: int = 5,
    budget_s: float | None = None,
    min_runs: int = 3,
    warmup_cap_s: float = 2.0,
) -> dict[str, LatencyStats]:
    """Time several forward passes round-robin: run ``k`` of every callable, then run ``k + 1``.

    On a machine shared with other work, load changes over seconds; interleaving spreads it
    evenly over the compared graphs, so their latency *ratios* stay fair even when absolute
    times drift. A callable leaves the rotation after ``runs`` runs, or once its measured time
    reaches ``budget_s`` with at least ``min(min_runs, runs)`` runs. Warm-up of a callable stops
    early once its warm-up runs took ``warmup_cap_s`` seconds (a dense graph at 80 scenes on a
    CPU takes seconds per pass; one warm-up pass is then enough).
    """
    if runs < 1 or warmup < 0:
        raise ValueError(f"need runs >= 1 and warmup >= 0, got {runs}, {warmup}")
    dev = torch.device(device)
    cuda = dev.type == "cuda"
    floor = min(min_runs, runs)
    times: dict[str, list[float]] = {k: [] for k in fns}
    spent = dict.fromkeys(fns, 0.0)
    warmups = dict.fromkeys(fns, 0)
    with torch.inference_mode():
        for k, fn in fns.items():
            t0 = time.perf_counter()
            for _ in range(warmup):
                fn()
                warmups[k] += 1
                if cuda:
                    torch.cuda.synchronize(dev)
                if time.perf_counter() - t0 >= warmup_cap_s:
                    break
        active = list(fns)
        while active:
            for k in list(active):
                fn = fns[k]
                ms = _time_one_call(fn, cuda)
                times[k].append(ms)
                spent[k] += ms / 1e3
                n = len(times[k])
                if n >= runs or (budget_s is not None and spent[k] >= budget_s and n >= floor):
                    active.remove(k)
    return {
        k: LatencyStats.from_times(v, warmup=warmups[k], device=str(dev)) for k, v in times.items()
    }
