"""``scenegraph build`` from Parquet: CPU per scene of two versions of the code, side by side.

Usage::

    uv run python tools/bench_build_speed.py --before 9b7989a            # real x 64, synth 32
    uv run python tools/bench_build_speed.py --before main --repeat 5 --json out.json

The ``--before`` git ref's ``packages/`` is exported (``git archive``) into a temporary folder;
*after* is this checkout. Both read the same Parquet datasets (converted here once with
``womd_io.convert.convert``; inputs as in ``tools/profile_build.py``: the real WOMD sample
repeated with distinct ids, and WOMD-sized synthetic scenes). Every run is a fresh child process
whose ``PYTHONPATH`` puts the version's ``womd_io`` and ``scenegraph`` sources first; runs of the
two versions alternate, ``--repeat`` times each, so machine load hits both alike. Per run:

* *after start-up*: ``time.process_time`` around a second ``build_cache(PARQUET, OUT2, paper,
  workers=1)`` in the child (steady state: the first build paid the imports, including those
  ``build_cache`` does lazily, and first-call costs), as ``tools/profile_build.py`` measures it;
* *incl. start-up*: user + system CPU of the child (``RUSAGE_CHILDREN``) less that second build:
  interpreter, imports and the first build, i.e. one fresh ``scenegraph build`` of the shard.

With ``--own-parquet`` each version reads the Parquet that its own ``womd_io`` converted (the
pipeline as each version ships it: e.g. zstd files before, LZ4 + byte-stream-split files
after) instead of one dataset converted by this checkout.

Lowest of the runs, per scene. Each run also hashes the graphs in the cache's Arrow shards
(their columns, without the schema metadata, which records the cache version and layout): both
versions must write identical graphs (the tool fails otherwise), and it reports cache bytes /
TFRecord bytes.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tarfile
import tempfile
from io import BytesIO
from pathlib import Path
from typing import Any

from _timing import machine_meta, write_report
from bench_preprocess import input_payloads
from bench_preprocess import write_shard as write_tfrecord

REPO = Path(__file__).resolve().parent.parent

CHILD = """
import hashlib, json, sys, time
from pathlib import Path
import pyarrow as pa
from scenegraph.cache import build_cache
from scenegraph.config import GraphConfig
import scenegraph
pq, out = Path(sys.argv[1]), Path(sys.argv[2])
c = time.process_time()
first = build_cache(pq, out / "first", GraphConfig.preset("paper"), workers=1)
first_cpu = time.process_time() - c
c = time.process_time()
cache = build_cache(pq, out / "second", GraphConfig.preset("paper"), workers=1)
cpu = time.process_time() - c
shards = sorted(cache.glob("*.arrow"))
def content(path):  # the graphs, not the schema's version / layout metadata
    t = pa.ipc.open_file(path).read_all()
    t = t.cast(pa.schema([f.remove_metadata() for f in t.schema]))
    sink = pa.BufferOutputStream()
    with pa.ipc.new_stream(sink, t.schema) as w:
        w.write_table(t)
    return hashlib.sha256(sink.getvalue()).hexdigest()
print(json.dumps({
    "cpu_s": cpu,
    "first_cpu_s": first_cpu,
    "sha256": [content(p) for p in shards],
    "cache_bytes": sum(p.stat().st_size for p in shards),
    "module": scenegraph.__file__,
}))
"""


def export_ref(ref: str, dest: Path) -> Path:
    """``packages/`` of git ``ref`` under ``dest``; returns ``dest``."""
    blob = subprocess.run(
        ["git", "-C", str(REPO), "archive", ref, "packages"], check=True, capture_output=True
    ).stdout
    with tarfile.open(fileobj=BytesIO(blob)) as tar:
        tar.extractall(dest, filter="data")
    return dest


CONVERT = """
import sys
from womd_io.convert import convert
assert convert([sys.argv[1]], sys.argv[2], workers=1, progress=False).exit_code == 0
"""


def _env(src_root: Path) -> dict[str, str]:
    env = dict(os.environ)
    pkgs = src_root / "packages"
    env["PYTHONPATH"] = os.pathsep.join(
        [str(pkgs / "womd_io" / "src"), str(pkgs / "scenegraph" / "src")]
    )
    return env


def convert_with(src_root: Path, shard: Path, out: Path) -> Path:
    """``shard`` converted to Parquet under ``out`` by the ``womd_io`` of ``src_root``."""
    cmd = [sys.executable, "-c", CONVERT, str(shard), str(out)]
    subprocess.run(cmd, check=True, capture_output=True, env=_env(src_root))
    return out


def child_run(src_root: Path, pq: Path, out: Path) -> dict[str, Any]:
    env = _env(src_root)
    pkgs = src_root / "packages"
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    proc = subprocess.run(
        [sys.executable, "-c", CHILD, str(pq), str(out)],
        check=True,
        capture_output=True,
        text=True,
        env=env,
    )
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    res: dict[str, Any] = json.loads(proc.stdout.strip().splitlines()[-1])
    if not res["module"].startswith(str(pkgs)):
        raise RuntimeError(f"child imported {res['module']}, not the sources under {pkgs}")
    whole = (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime)
    res["whole_cpu_s"] = whole - res["cpu_s"]  # start-up and the first build: one command
    return res


def bench_input(
    name: str,
    payloads: list[bytes],
    work: Path,
    versions: dict[str, Path],
    repeat: int,
    own_parquet: bool = False,
) -> dict[str, Any]:
    from womd_io import convert

    shard = write_tfrecord(work / name / "tfrecord", payloads)
    if own_parquet:
        pqs = {
            v: convert_with(root, shard, work / name / f"parquet-{v}")
            for v, root in versions.items()
        }
    else:
        pq = work / name / "parquet"
        convert([shard], pq, workers=1, progress=False)
        pqs = dict.fromkeys(versions, pq)
    n = len(payloads)
    runs: dict[str, list[dict[str, Any]]] = {v: [] for v in versions}
    for k in range(repeat):
        for v, root in versions.items():
            runs[v].append(child_run(root, pqs[v], work / name / f"out-{v}-{k}"))
    hashes = {v: {tuple(r["sha256"]) for r in rs} for v, rs in runs.items()}
    if len({h for hs in hashes.values() for h in hs}) != 1:
        raise RuntimeError(f"{name}: the versions wrote different cache bytes: {hashes}")
    res: dict[str, Any] = {"input": name, "scenes": n, "identical_bytes": True}
    for v, rs in runs.items():
        res[v] = {
            "cpu_ms_after_startup": [1e3 * r["cpu_s"] / n for r in rs],
            "cpu_ms_incl_startup": [1e3 * r["whole_cpu_s"] / n for r in rs],
            "parquet_bytes_per_scene": sum(p.stat().st_size for p in pqs[v].rglob("*.parquet")) / n,
        }
    tf_bytes = shard.stat().st_size
    res["cache_over_tfrecord"] = runs["after"][0]["cache_bytes"] / tf_bytes
    return res


def markdown(results: list[dict[str, Any]], before: str) -> str:
    lines = [
        "| input | version | CPU ms/scene after start-up (min; all runs) | "
        "CPU ms/scene incl. start-up (min) | speed-up after start-up | cache / TFRecord | "
        "Parquet read, kB/scene |",
        "| --- | --- | ---: | ---: | ---: | ---: | ---: |",
    ]
    for r in results:
        b = min(r["before"]["cpu_ms_after_startup"])
        for v in ("before", "after"):
            after = r[v]["cpu_ms_after_startup"]
            runs = ", ".join(f"{x:.1f}" for x in after)
            label = f"before ({before})" if v == "before" else "after (this branch)"
            lines.append(
                f"| {r['input']} | {label} | **{min(after):.2f}** ({runs}) | "
                f"{min(r[v]['cpu_ms_incl_startup']):.1f} | {b / min(after):.2f}x | "
                f"{r['cache_over_tfrecord']:.3f} | {r[v]['parquet_bytes_per_scene'] / 1e3:.0f} |"
            )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n")[0],
        epilog="Example: uv run python tools/bench_build_speed.py --before 9b7989a --repeat 3",
    )
    ap.add_argument("--before", default="main", help="git ref of the baseline code")
    ap.add_argument("--real-scenes", type=int, default=64, help="copies of the real record")
    ap.add_argument("--synth-scenes", type=int, default=32, help="synthetic scenes (0: none)")
    ap.add_argument("--synth-seed", type=int, default=0)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--own-parquet", action="store_true",
                    help="each version reads the Parquet its own womd_io converted")  # fmt: skip
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    load0 = os.getloadavg()[0]
    with tempfile.TemporaryDirectory(prefix="bench_build_speed_") as tmp:
        work = Path(tmp)
        versions = {"before": export_ref(args.before, work / "before"), "after": REPO}
        results = [
            bench_input(name, payloads, work, versions, args.repeat, args.own_parquet)
            for name, payloads in input_payloads(
                args.real_scenes, args.synth_scenes, args.synth_seed
            )
        ]
    meta = machine_meta(load0, before=args.before, own_parquet=args.own_parquet)
    write_report(meta, results, markdown(results, args.before), json_path=args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
