"""Timing and machine helpers shared by the benchmark tools (tools/bench_*.py,
tools/profile_build.py): wall and process-CPU time of repeated calls, the CPU model, and the
meta block and report files every tool writes the same way.

Process CPU time is what one core spends, unaffected by waiting for a shared CPU; wall time is
what a user waits. Tools report the lowest of a few runs (the least disturbed one) or the median.
"""

from __future__ import annotations

import json
import os
import platform
from collections.abc import Callable
from pathlib import Path
from typing import Any

from womd_io import atomic_write_text


def timed_runs(fn: Callable[[], object], repeat: int) -> tuple[list[float], list[float]]:
    """``(wall seconds, process CPU seconds)`` of each of ``repeat`` calls of ``fn``."""
    import time

    walls, cpus = [], []
    for _ in range(repeat):
        w, c = time.perf_counter(), time.process_time()
        fn()
        walls.append(time.perf_counter() - w)
        cpus.append(time.process_time() - c)
    return walls, cpus


def best_of(fn: Callable[[], object], repeat: int = 3) -> tuple[float, float]:
    """Lowest wall and lowest process CPU seconds over ``repeat`` calls of ``fn``."""
    walls, cpus = timed_runs(fn, repeat)
    return min(walls), min(cpus)


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``), else what ``platform`` knows."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def machine_meta(load_start: float, **extra: Any) -> dict[str, Any]:
    """The meta block of a report: CPU model, cores, the 1-minute load average when the
    measurement started (``load_start``, from ``os.getloadavg()[0]``) and now, plus ``extra``."""
    return {"cpu": cpu_model(), "cores": os.cpu_count(), **extra, "load_start": load_start,
            "load_end": os.getloadavg()[0]}  # fmt: skip


def write_report(
    meta: dict[str, Any],
    results: list[dict[str, Any]],
    table: str,
    markdown: Path | None = None,
    json_path: Path | None = None,
) -> None:
    """Print ``meta`` and the markdown ``table``; write the table and/or
    ``{"meta", "results"}`` JSON where asked."""
    print(f"{meta}\n\n{table}")
    if markdown is not None:
        atomic_write_text(markdown, table, fsync=False)
    if json_path is not None:
        atomic_write_text(
            json_path, json.dumps({"meta": meta, "results": results}, indent=1), fsync=False
        )
