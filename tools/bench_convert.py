"""Benchmark of ``womd-io convert``: scenes per second per core, end to end (TFRecord bytes ->
decoded scenes -> Parquet files on disk), on the real WOMD sample and on synthetic shards.

Usage::

    uv run python tools/bench_convert.py                     # real sample x 200, synthetic 2 x 100
    uv run python tools/bench_convert.py --repeat 5 --write-docs
    uv run python tools/bench_convert.py --baseline main   # before/after, same run


Per core = scenes / CPU seconds of the converting process (``time.process_time``), which is
what one core sustains; wall-clock rates are printed too (they drop when the machine is shared).
The real sample is one ~1 MB scenario; it is repeated ``--real-scenes`` times into one shard.
``--write-docs`` replaces the ``## womd_io conversion`` section of ``docs/benchmarks.md``.

``--baseline REF`` also converts the same shards with the ``womd_io`` sources of git ref
``REF`` (exported with ``git archive`` into a temporary folder and put first on
``PYTHONPATH``), alternating baseline and current code in fresh processes, one conversion
per process after a warm-up conversion, and reports CPU milliseconds per scene of both.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
from _timing import cpu_model, timed_runs
from womd_io import convert, decode_scenario, iter_records, write_records
from womd_io.codec import decode_scenario_columns, decode_scenario_generic
from womd_io.convert import parquet_options
from womd_io.proto import scenario_pb2
from womd_io.tables import scenarios_to_tables

ROOT = Path(__file__).resolve().parent.parent
SAMPLE = "womd/motion_data_one_scenario.tfrecord"
HEADING = "## womd_io conversion"


def stages(payloads: list[bytes], repeat: int) -> dict[str, float]:
    """Median CPU milliseconds per scene of each stage, on ``payloads``."""
    n = len(payloads)
    out: dict[str, float] = {}
    _, c = timed_runs(lambda: [decode_scenario_columns(p) for p in payloads], repeat)
    out["decode (fast path, columns)"] = statistics.median(c) / n * 1e3
    _, c = timed_runs(lambda: [decode_scenario(p) for p in payloads], repeat)
    out["decode_scenario (fast path, objects)"] = statistics.median(c) / n * 1e3
    _, c = timed_runs(lambda: [scenario_pb2.Scenario.FromString(p) for p in payloads], repeat)
    out["upb parse only (floor)"] = statistics.median(c) / n * 1e3
    few = payloads[: max(1, min(n, 10))]
    _, c = timed_runs(lambda: [decode_scenario_generic(p) for p in few], 1)
    out["decode_scenario_generic (upb, field by field)"] = c[0] / len(few) * 1e3
    parts = [decode_scenario_columns(p) for p in payloads]
    scns = [s for s, _ in parts]
    cols = [m for _, m in parts]
    _, c = timed_runs(lambda: scenarios_to_tables(scns, None, cols), repeat)
    out["build Arrow tables"] = statistics.median(c) / n * 1e3
    tables = scenarios_to_tables(scns, None, cols)
    with tempfile.TemporaryDirectory() as d:

        def write() -> None:
            for name, t in tables.items():
                # the settings convert writes with (womd_io.convert.parquet_options)
                pq.write_table(t, Path(d) / f"{name}.parquet", **parquet_options(name))

        _, c = timed_runs(write, repeat)
    out["write Parquet (convert's settings)"] = statistics.median(c) / n * 1e3
    return out


def end_to_end(shards: list[Path], repeat: int, workers: int = 1) -> dict[str, float]:
    """Convert ``shards`` ``repeat`` times into fresh folders; scenes/s per core and wall."""
    rates_cpu, rates_wall = [], []
    scenes = 0
    for _ in range(repeat):
        d = Path(tempfile.mkdtemp(prefix="bench_convert_"))
        try:
            w, c = time.perf_counter(), time.process_time()
            ch = resource.getrusage(resource.RUSAGE_CHILDREN)
            rep = convert(shards, d / "out", workers=workers, progress=False)
            wall, cpu = time.perf_counter() - w, time.process_time() - c
            ch2 = resource.getrusage(resource.RUSAGE_CHILDREN)
            # worker processes (reaped when the pool shuts down) count as well
            cpu += (ch2.ru_utime + ch2.ru_stime) - (ch.ru_utime + ch.ru_stime)
            assert rep.exit_code == 0, [s.error for s in rep.shards]
            scenes = rep.num_scenarios
            rates_cpu.append(scenes / cpu)
            rates_wall.append(scenes / wall)
            out_bytes = sum(f.stat().st_size for f in (d / "out").rglob("*.parquet"))
        finally:
            shutil.rmtree(d, ignore_errors=True)
    res = {
        "scenes": scenes,
        "wall_best": max(rates_wall),
        "wall_median": statistics.median(rates_wall),
        "out_bytes_per_scene": out_bytes / max(scenes, 1),
    }
    res["cpu_best"] = max(rates_cpu)
    res["cpu_median"] = statistics.median(rates_cpu)
    return res


_E2E_SNIPPET = """
import json, shutil, sys, tempfile, time
from pathlib import Path
from womd_io import convert
from womd_io.proto import scenario_pb2
src = [Path(p) for p in sys.argv[2:]]
warm = Path(sys.argv[1])
d = Path(tempfile.mkdtemp(prefix="bench_convert_ab_"))
try:
    convert([warm], d / "warm", progress=False)  # start-up and first-use costs
    w, c = time.perf_counter(), time.process_time()
    rep = convert(src, d / "out", progress=False)
    cpu, wall = time.process_time() - c, time.perf_counter() - w
    assert rep.exit_code == 0
    print(json.dumps({"scenes": rep.num_scenarios, "cpu": cpu, "wall": wall}))
finally:
    shutil.rmtree(d, ignore_errors=True)
"""


def export_womd_io(ref: str, dest: Path) -> Path:
    """The ``womd_io`` package sources of git ref ``ref``, exported under ``dest``."""
    sub = "packages/womd_io/src"
    arch = subprocess.run(
        ["git", "-C", str(ROOT), "archive", "--format=tar", ref, sub],
        capture_output=True,
        check=True,
    ).stdout
    dest.mkdir(parents=True, exist_ok=True)
    subprocess.run(["tar", "-x", "-C", str(dest)], input=arch, check=True)
    return dest / sub


def compare(shards: list[Path], warm: Path, base_src: Path, repeat: int) -> dict[str, list[float]]:
    """CPU ms per scene of ``convert(shards)``, baseline sources vs current, alternating."""
    out: dict[str, list[float]] = {"baseline": [], "current": []}
    for _ in range(repeat):
        for name in ("baseline", "current"):
            env = dict(os.environ)
            if name == "baseline":
                env["PYTHONPATH"] = str(base_src) + os.pathsep + env.get("PYTHONPATH", "")
            cmd = [sys.executable, "-c", _E2E_SNIPPET, str(warm), *map(str, shards)]
            res = subprocess.run(cmd, capture_output=True, text=True, env=env, check=True)
            r = json.loads(res.stdout.strip().splitlines()[-1])
            out[name].append(r["cpu"] / r["scenes"] * 1e3)
    return out


def scene_stats(shards: list[Path]) -> dict[str, float]:
    tr, vis, lanes, pts, sig, size = [], [], [], [], [], []
    for s in shards:
        for rec in iter_records(s):
            scn = decode_scenario(rec.payload)
            tr.append(scn.tracks.num_tracks)
            vis.append(
                int(scn.tracks.valid[:, min(scn.current_time_index, scn.num_steps - 1)].sum())
            )
            lanes.append(len(scn.lanes))
            pts.append(sum(f.points.shape[0] for f in scn.map_features))
            sig.append(len(scn.signal_states))
            size.append(len(rec.payload))
    return {
        "tracks": float(np.mean(tr)),
        "visible": float(np.mean(vis)),
        "lanes": float(np.mean(lanes)),
        "points": float(np.mean(pts)),
        "signals": float(np.mean(sig)),
        "kb": float(np.mean(size)) / 1e3,
    }


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--real-scenes", type=int, default=200, help="copies of the real sample in its shard"
    )
    ap.add_argument(
        "--synth-scenes", type=int, default=100, help="synthetic scenes per shard (0: skip)"
    )
    ap.add_argument("--synth-shards", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument(
        "--data",
        type=Path,
        default=Path(os.environ.get("SPARSCENE_DATA", ROOT.parent / "shared" / "data")),
    )
    ap.add_argument("--write-docs", action="store_true", help="update docs/benchmarks.md")
    ap.add_argument(
        "--baseline", metavar="REF", help="git ref to compare with (e.g. main), same shards"
    )
    args = ap.parse_args()

    work = Path(tempfile.mkdtemp(prefix="bench_convert_src_"))
    lines: list[str] = []
    try:
        sample = args.data / SAMPLE
        payload = next(iter_records(sample)).payload
        real = work / "real.tfrecord"
        write_records(real, [payload] * args.real_scenes)
        print(f"real sample: {len(payload):,} bytes, {args.real_scenes} copies", flush=True)
        st = stages([payload] * min(args.real_scenes, 50), args.repeat)
        e2e_real = end_to_end([real], args.repeat)
        print(st, e2e_real, flush=True)

        synth: dict[str, object] | None = None
        if args.synth_scenes > 0:
            try:
                from womd_io import write_synthetic_shards
            except ImportError as exc:  # generator not available
                print(f"synthetic generator unavailable: {exc}")
            else:
                t = time.perf_counter()
                shards = write_synthetic_shards(
                    work / "synth", args.synth_scenes * args.synth_shards, args.synth_shards, seed=0
                )
                gen_s = time.perf_counter() - t
                stats = scene_stats(shards)
                e2e_syn = end_to_end(shards, args.repeat)
                e2e_par = (
                    end_to_end(shards, 1, workers=args.synth_shards)
                    if args.synth_shards > 1
                    else None
                )
                payloads = [r.payload for r in iter_records(shards[0])][:50]
                synth = {
                    "stats": stats,
                    "e2e": e2e_syn,
                    "par": e2e_par,
                    "stages": stages(payloads, args.repeat),
                    "gen_s": gen_s,
                }
                print(synth, flush=True)

        ab: dict[str, dict[str, list[float]]] = {}
        if args.baseline:
            base_src = export_womd_io(args.baseline, work / "baseline")
            ab["real"] = compare([real], real, base_src, args.repeat)
            if synth is not None:
                ab["synthetic"] = compare(shards, shards[0], base_src, args.repeat)
            print(ab, flush=True)

        cmd = "uv run python tools/bench_convert.py " + " ".join(sys.argv[1:])
        lines += [
            HEADING,
            "",
            f"`{cmd.strip()}` (`tools/bench_convert.py`). Machine: {os.cpu_count()} cores of an "
            f"{cpu_model()}, Python {platform.python_version()}, shared with other jobs while it ran. "
            "End to end = TFRecord read + CRC checks + decode + Arrow tables + Parquet files "
            "on disk + manifest, one worker process (`convert(..., workers=1)`). "
            "*Per core* is scenes per CPU-second of that process; *wall* is scenes per "
            f"wall-clock second (lower when other jobs share the cores). {args.repeat} runs each; "
            "best and median.",
            "",
            "| input | scenes | per core, best | per core, median | wall, best | wall, median | Parquet kB/scene |",
            "| --- | --- | --- | --- | --- | --- | --- |",
            f"| real sample (`{SAMPLE}`, {len(payload) / 1e3:.0f} kB) x {args.real_scenes} | {e2e_real['scenes']} | "
            f"{e2e_real['cpu_best']:.1f} | {e2e_real['cpu_median']:.1f} | {e2e_real['wall_best']:.1f} | "
            f"{e2e_real['wall_median']:.1f} | {e2e_real['out_bytes_per_scene'] / 1e3:.0f} |",
        ]
        if synth is not None:
            e = synth["e2e"]
            s = synth["stats"]
            lines.append(
                f"| synthetic (`womd-io synth`, seed 0), {args.synth_shards} shards | {e['scenes']} | "  # type: ignore[index]
                f"{e['cpu_best']:.1f} | {e['cpu_median']:.1f} | {e['wall_best']:.1f} | {e['wall_median']:.1f} | "  # type: ignore[index]
                f"{e['out_bytes_per_scene'] / 1e3:.0f} |"  # type: ignore[index]
            )
            if synth["par"]:
                p = synth["par"]
                lines += [
                    "",
                    f"With `--workers {args.synth_shards}` over the {args.synth_shards} synthetic shards "
                    f"(one run; includes starting the worker processes, which import numpy/pyarrow): "
                    f"{p['wall_best']:.1f} scenes/s wall, {p['cpu_best']:.1f} scenes per CPU-second "  # type: ignore[index]
                    "summed over all processes (below the single-process rate because the start-up of "
                    "the spawned workers and of the progress-queue manager is amortized over only "
                    f"{args.synth_scenes} scenes per shard). Wall-clock scaling cannot be shown on a "
                    f"2-core machine that other jobs keep busy (load average {os.getloadavg()[0]:.1f} "
                    "at the end of this run).",
                ]
            lines += [
                "",
                f"Synthetic scenes (mean per scene): {s['tracks']:.0f} tracks, {s['visible']:.0f} valid at the "  # type: ignore[index]
                f"current step, {s['lanes']:.0f} lanes, {s['points']:,.0f} map points, {s['signals']:,.0f} "  # type: ignore[index]
                f"signal lane states, {s['kb']:.0f} kB serialized; the real sample has 83 tracks, 199 lanes, "  # type: ignore[index]
                "19,636 map points, 1,092 signal lane states, 953 kB.",
            ]
        if ab:
            lines += [
                "",
                f"Before/after in the same run (`--baseline {args.baseline}`): CPU ms per scene "
                "of `convert(...)` in one process, after a warm-up conversion of the first shard; the "
                f"{args.repeat} baseline and current runs alternate, each in a fresh process.",
                "",
                "| input | baseline runs (ms/scene) | current runs (ms/scene) | speed-up (medians) |",
                "| --- | --- | --- | --- |",
            ]
            for name, r in ab.items():
                b, c = r["baseline"], r["current"]
                lines.append(
                    f"| {name} | {' / '.join(f'{x:.1f}' for x in b)} | "
                    f"{' / '.join(f'{x:.1f}' for x in c)} | "
                    f"{statistics.median(b) / statistics.median(c):.2f}x |"
                )
        lines += ["", "CPU milliseconds per scene by stage (median; one process):", ""]
        head = "| stage | real sample |" + (" synthetic |" if synth else "")
        lines += [head, "| --- | --- |" + (" --- |" if synth else "")]
        for k, v in st.items():
            row = f"| {k} | {v:.2f} |"
            if synth:
                row += f" {synth['stages'][k]:.2f} |"  # type: ignore[index]
            lines.append(row)
        lines += [
            "",
            "The fast decoder (`womd_io.codec.decode_scenario`) walks the wire format itself: the "
            "~7,500 `ObjectState` records of a scene are located in lockstep over all tracks (one "
            "numpy step per time step), the ~20,000 `MapPoint` records by a vectorized run scan "
            "(consecutive records of equal size are checked in one numpy step), and both are "
            "copied out as rows of a structured array (the two state layouts and the point "
            "layout WOMD writes); the other fields of all map features (lane scalars, entry / "
            "exit lanes, neighbours, boundary segments, line types, stop-sign lanes) are found "
            "with per-byte field-size tables and `start + size` chains over all features at "
            "once (`womd_io.wire`), signal lane states are decoded vectorized too. No upb call "
            "and no Python object per feature. Any layout it does not expect sends the record "
            "to upb + the field-by-field path (`decode_scenario_generic`), and the tests check "
            "the two against each other. The Parquet size of the real sample is small because "
            "its 200 identical copies compress against each other; the synthetic scenes give the "
            "realistic size (about 55% of the TFRecord bytes).",
            "",
        ]
    finally:
        shutil.rmtree(work, ignore_errors=True)
    text = "\n".join(lines)
    print(text)
    if args.write_docs:
        doc = ROOT / "docs" / "benchmarks.md"
        old = doc.read_text() if doc.exists() else "# Benchmarks\n"
        if HEADING in old:
            a = old.index(HEADING)
            z = old.find("\n## ", a + len(HEADING))
            new = old[:a] + text + (old[z + 1 :] if z >= 0 else "")
        else:
            new = old.rstrip("\n") + "\n\n" + text
        tmp = doc.with_suffix(".md.tmp")
        tmp.write_text(new)
        os.replace(tmp, doc)
        print(f"updated {doc}")


if __name__ == "__main__":
    main()
