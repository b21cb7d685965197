"""Wall time of one small ``scenegraph build`` job on each engine and storage: local paths, a
local process pool, ``memory://`` in and out, a source served over HTTP (127.0.0.1), and a
local Ray; same Parquet shards, same machine, every run into a fresh output folder.

Usage::

    uv run python tools/bench_build_engines.py                      # 4 shards x 8 real scenes
    uv run python tools/bench_build_engines.py --shards 4 --scenes 8 --workers 2 --repeat 3

The shards repeat the real WOMD sample (``../shared/data/womd``; copy ``k`` with its own
scenario id, ``tools/bench_preprocess.real_payloads``), converted by ``womd-io convert`` first
(not timed). Ray is timed as in ``tools/bench_engines.py``: ``ray.init`` alone,
then the build on the started session (first and best of ``--repeat``). Every variant must give
the cache shards of the local build, byte for byte (checked). Prints one JSON object.
"""

from __future__ import annotations

import argparse
import functools
import http.server
import json
import os
import platform
import tempfile
import threading
import time
import uuid
from pathlib import Path
from typing import Any

from bench_engines import SAMPLE, _summary, _time
from bench_preprocess import real_payloads


def _shards(d: Path, n: int, scenes: int) -> list[Path]:
    from womd_io import write_records

    payloads = real_payloads(SAMPLE, n * scenes)
    paths = [d / f"training.tfrecord-{i:05d}-of-{n:05d}" for i in range(n)]
    d.mkdir(parents=True, exist_ok=True)
    for i, p in enumerate(paths):
        write_records(p, payloads[i * scenes : (i + 1) * scenes])
    return paths


def _arrow_bytes(cache: str | Path) -> dict[str, bytes]:
    import fsspec

    fs, base = fsspec.core.url_to_fs(str(cache))
    return {p: fs.cat_file(p) for p in sorted(fs.ls(base, detail=False)) if p.endswith(".arrow")}


def _same(a: str | Path, b: str | Path) -> bool:
    return list(_arrow_bytes(a).values()) == list(_arrow_bytes(b).values())


class _Quiet(http.server.SimpleHTTPRequestHandler):
    def log_message(self, *args: object) -> None:
        pass


def _serve(folder: Path) -> tuple[str, Any]:
    handler = functools.partial(_Quiet, directory=str(folder))
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    return f"http://127.0.0.1:{server.server_address[1]}", server


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shards", type=int, default=4)
    ap.add_argument("--scenes", type=int, default=8, help="scenes per shard")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()

    import fsspec
    from scenegraph import GraphConfig, build_cache
    from womd_io import convert, import_ray

    cfg = GraphConfig.preset("paper")
    total = args.shards * args.scenes
    tmp = Path(tempfile.mkdtemp(prefix="bench-build-engines-"))
    pq = tmp / "data" / "pq"
    assert convert(_shards(tmp / "src", args.shards, args.scenes), pq).exit_code == 0
    fresh = iter(range(10_000))
    result: dict[str, Any] = {
        "machine": f"{os.cpu_count()} cores, {platform.processor() or platform.machine()}, "
        f"Python {platform.python_version()}",
        "job": f"{args.shards} Parquet shards x {args.scenes} real scenes ({total} scenes), "
        "paper preset",
        "workers": args.workers,
    }
    ref = build_cache(pq, tmp / "ref", cfg)
    checked: list[str] = []

    def timed(name: str, build: Any) -> None:
        outs: list[Any] = []
        result[name] = _summary(_time(lambda: outs.append(build()), args.repeat), total)
        assert all(_same(o, ref) for o in outs), f"{name}: other bytes than the local build"
        checked.append(name)

    timed("local_1_worker", lambda: build_cache(pq, tmp / f"o{next(fresh)}", cfg))
    timed(
        f"local_pool_{args.workers}",
        lambda: build_cache(pq, tmp / f"o{next(fresh)}", cfg, workers=args.workers),
    )

    base = f"memory://bench-{uuid.uuid4().hex}"
    mem = fsspec.filesystem("memory")
    for f in sorted(pq.rglob("*")):
        if f.is_file():
            mem.pipe_file(f"{base}/pq/{f.relative_to(pq).as_posix()}", f.read_bytes())
    timed("memory_in_and_out", lambda: build_cache(f"{base}/pq", f"{base}/o{next(fresh)}", cfg))

    url, server = _serve(pq.parent)
    try:
        timed("http_source", lambda: build_cache(f"{url}/pq", tmp / f"o{next(fresh)}", cfg))
    finally:
        server.shutdown()

    ray = import_ray()
    t0 = time.perf_counter()
    try:
        ray.init(num_cpus=args.workers, include_dashboard=False, configure_logging=False)
    except Exception as exc:  # a loaded machine: the raylet may miss Ray's 30 s start limit
        result["ray_error"] = " ".join(str(exc).split())[:200]
    else:
        result["ray_init_s"] = round(time.perf_counter() - t0, 3)
        try:
            timed(
                f"ray_local_{args.workers}_cpus",
                lambda: build_cache(
                    pq, tmp / f"o{next(fresh)}", cfg, workers=args.workers, engine="ray"
                ),
            )
        finally:
            ray.shutdown()
    result["same_bytes_as_local"] = checked
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
