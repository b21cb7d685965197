"""Wall time of one small ``womd-io convert`` job on each engine and storage: the local process
pool vs a local Ray, and local paths vs ``memory://`` (fsspec), same shards, same machine.

Usage::

    uv run python tools/bench_engines.py                       # 8 shards x 8 real scenes
    uv run python tools/bench_engines.py --shards 8 --scenes 8 --workers 2 --repeat 3

The shards repeat the real WOMD sample (``../shared/data/womd``, one ~1 MB scenario). Ray is
timed twice: ``ray.init`` alone, and the conversion on the started session (its first run
includes starting and warming the workers, so the best of ``--repeat`` runs is reported as well
as the first). Every run converts into a fresh output folder. Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import tempfile
import time
import uuid
from pathlib import Path
from typing import Any

from _timing import timed_runs

ROOT = Path(__file__).resolve().parent.parent
SAMPLE = ROOT.parent / "shared" / "data" / "womd" / "motion_data_one_scenario.tfrecord"


def _shards(d: Path, n: int, scenes: int) -> list[Path]:
    from womd_io import iter_records, write_records

    payload = next(iter_records(SAMPLE)).payload
    paths = [d / f"training.tfrecord-{i:05d}-of-{n:05d}" for i in range(n)]
    for p in paths:
        write_records(p, [payload] * scenes)
    return paths


def _time(fn: Any, repeat: int) -> list[float]:
    return timed_runs(fn, repeat)[0]


def _summary(times: list[float], scenes: int) -> dict[str, Any]:
    return {
        "first_s": round(times[0], 3),
        "best_s": round(min(times), 3),
        "median_s": round(statistics.median(times), 3),
        "scenes_per_s_best": round(scenes / min(times), 1),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shards", type=int, default=8)
    ap.add_argument("--scenes", type=int, default=8, help="scenes per shard")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()

    import fsspec
    from womd_io import convert, import_ray

    total = args.shards * args.scenes
    tmp = Path(tempfile.mkdtemp(prefix="bench-engines-"))
    srcs = _shards(tmp / "src", args.shards, args.scenes)
    fresh = iter(range(10_000))
    result: dict[str, Any] = {
        "machine": f"{os.cpu_count()} cores, {platform.processor() or platform.machine()}, "
        f"Python {platform.python_version()}",
        "job": f"{args.shards} shards x {args.scenes} real scenes ({total} scenes)",
        "workers": args.workers,
    }

    def local(workers: int) -> None:
        convert(srcs, tmp / f"out{next(fresh)}", workers=workers, progress=False)

    result["local_1_worker"] = _summary(_time(lambda: local(1), args.repeat), total)
    result[f"local_pool_{args.workers}"] = _summary(
        _time(lambda: local(args.workers), args.repeat), total
    )

    mem = fsspec.filesystem("memory")
    base = f"memory://bench-{uuid.uuid4().hex}"
    msrcs = [f"{base}/src/{p.name}" for p in srcs]
    for p, u in zip(srcs, msrcs, strict=True):
        mem.pipe_file(u, p.read_bytes())

    def memory() -> None:
        convert(msrcs, f"{base}/out{next(fresh)}", progress=False)

    result["memory_1_worker"] = _summary(_time(memory, args.repeat), total)

    ray = import_ray()
    t0 = time.perf_counter()
    ray.init(num_cpus=args.workers, include_dashboard=False, configure_logging=False)
    result["ray_init_s"] = round(time.perf_counter() - t0, 3)

    def on_ray() -> None:
        convert(srcs, tmp / f"out{next(fresh)}", workers=args.workers, engine="ray", progress=False)

    try:
        result[f"ray_local_{args.workers}_cpus"] = _summary(_time(on_ray, args.repeat), total)
    finally:
        ray.shutdown()
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
