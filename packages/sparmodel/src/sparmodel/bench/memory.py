"""Peak memory of one forward pass.

* CUDA: :func:`torch.cuda.max_memory_allocated` after :func:`torch.cuda.reset_peak_memory_stats`,
  in this process (the allocator's peak is per device and resettable).
* CPU: the peak resident set size of a *separate* process per batch
  (:mod:`sparmodel.bench.memory_probe`), because the RSS high-water mark never goes down:
  measured in the benchmark process, every size would report the largest one seen so far. The
  probe reads ``VmHWM`` (its own address space), not ``ru_maxrss``, which on Linux also holds
  the RSS of the parent's address space copied at ``fork`` (it made every size report the
  benchmark process's own RSS in a first version).
  The probe reports the peak (``ru_maxrss``), the RSS just before the first forward (interpreter,
  torch, model and batch loaded) and their difference, the forward's own working memory.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
from scenegraph.graph import SceneGraph

from sparmodel.bench.graphio import save_graph

MIB = 1024.0 * 1024.0


@dataclass(frozen=True)
class MemoryStats:
    """Peak memory of a forward pass in MiB.

    ``kind`` is ``"cuda_max_allocated"`` or ``"cpu_peak_rss"``. ``peak_mb`` is the headline
    (CUDA: max allocated during the forward; CPU: peak RSS of the probe process);
    ``baseline_mb`` what was held before the forward (CUDA: allocated; CPU: RSS) and
    ``forward_mb = peak_mb - baseline_mb``.
    """

    kind: str
    peak_mb: float
    baseline_mb: float
    forward_mb: float
    device: str

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def cuda_peak_memory(model: torch.nn.Module, batch: Any, runs: int = 1) -> MemoryStats:
    """Max allocated CUDA memory during ``runs`` forward passes (inference mode)."""
    dev = next(model.parameters()).device
    if dev.type != "cuda":
        raise ValueError(f"cuda_peak_memory needs a CUDA model, got device {dev}")
    torch.cuda.synchronize(dev)
    torch.cuda.empty_cache()
    torch.cuda.reset_peak_memory_stats(dev)
    base = torch.cuda.memory_allocated(dev)
    with torch.inference_mode():
        for _ in range(max(runs, 1)):
            model(batch)
    torch.cuda.synchronize(dev)
    peak = torch.cuda.max_memory_allocated(dev)
    return MemoryStats(
        kind="cuda_max_allocated",
        peak_mb=peak / MIB,
        baseline_mb=base / MIB,
        forward_mb=(peak - base) / MIB,
        device=str(dev),
    )


def cpu_peak_memory(
    graph: SceneGraph | str | Path,
    model_file: str | Path,
    runs: int = 2,
    threads: int | None = None,
    dtype: str = "fp32",
    blocking: str = "auto",
    timeout_s: float = 600.0,
    workdir: str | Path | None = None,
) -> MemoryStats:
    """Peak RSS of a fresh ``python -m sparmodel.bench.memory_probe`` on ``graph``.

    ``graph`` is a :class:`SceneGraph` (written to a temporary ``.npz`` first) or the path of
    one written by :func:`sparmodel.bench.graphio.save_graph`. Raises ``RuntimeError`` with the
    probe's stderr when it fails.
    """
    tmpdir = None
    if isinstance(graph, SceneGraph):
        tmpdir = tempfile.TemporaryDirectory(prefix="bench_mem_", dir=workdir)
        graph_path = save_graph(graph, Path(tmpdir.name) / "batch.npz")
    else:
        graph_path = Path(graph)
    for what, f in (("batch", graph_path), ("model", Path(model_file))):
        if not f.is_file():
            raise FileNotFoundError(f"memory probe: {what} file {f} does not exist")
    try:
        cmd = [
            sys.executable,
            "-m",
            "sparmodel.bench.memory_probe",
            "--graph",
            str(graph_path),
            "--model",
            str(model_file),
            "--runs",
            str(runs),
            "--threads",
            str(threads if threads is not None else torch.get_num_threads()),
            "--dtype",
            dtype,
            "--blocking",
            blocking,
        ]
        env = dict(os.environ)
        env.setdefault("PYTHONWARNINGS", "ignore")
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, env=env)
        if proc.returncode != 0:
            raise RuntimeError(
                f"memory probe failed (exit {proc.returncode}) on {graph_path}:\n{proc.stderr[-4000:]}"
            )
        lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
        if not lines:
            raise RuntimeError(
                f"memory probe printed no JSON on {graph_path}:\n{proc.stdout[-2000:]}"
            )
        out = json.loads(lines[-1])
        return MemoryStats(
            kind="cpu_peak_rss",
            peak_mb=float(out["peak_rss_mb"]),
            baseline_mb=float(out["rss_before_forward_mb"]),
            forward_mb=float(out["peak_rss_mb"]) - float(out["rss_before_forward_mb"]),
            device="cpu",
        )
    finally:
        if tmpdir is not None:
            tmpdir.cleanup()
