"""Benchmark and statistics of the synthetic scene generator (``womd_io.synthetic``).

Generates ``--scenes`` scenes of a preset in one process and prints, as Markdown, the
generation speed (wall and CPU time per scene, scenes per second), the time to serialize
a scene to a Scenario proto, and per-scene statistics: tracks, tracks with a valid history
step, tracks valid at the current step, lanes, lane points, tracks to predict.

Example::

    uv run python tools/bench_synthetic.py --preset womd --scenes 200 --seed 0
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np
from womd_io import SynthConfig, generate_scenario


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--preset", default="womd", choices=SynthConfig.preset_names())
    ap.add_argument("--scenes", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--proto", type=int, default=20, help="scenes also serialized to protos")
    args = ap.parse_args()
    cfg = SynthConfig.preset(args.preset)
    generate_scenario(args.seed, cfg, index=args.scenes + 1)  # warm-up (imports, caches)
    rows = []
    wall0, cpu0 = time.perf_counter(), time.process_time()
    scenes = []
    for i in range(args.scenes):
        s = generate_scenario(args.seed, cfg, index=i)
        v = s.tracks.valid
        lanes = s.lanes
        rows.append(
            (
                s.tracks.num_tracks,
                int(v[:, : s.current_time_index + 1].any(axis=1).sum()),
                int(v[:, s.current_time_index].sum()),
                len(lanes),
                sum(f.points.shape[0] for f in lanes),
                len(s.tracks_to_predict),
                len(s.map_features),
            )
        )
        if i < args.proto:
            scenes.append(s)
    wall = time.perf_counter() - wall0
    cpu = time.process_time() - cpu0
    enc = float("nan")
    nbytes = float("nan")
    if scenes:
        try:
            from womd_io import encode_scenario
        except ImportError:  # pragma: no cover - protobuf not installed
            encode_scenario = None
        if encode_scenario is not None:
            t0 = time.perf_counter()
            sizes = [len(encode_scenario(s)) for s in scenes]
            enc = (time.perf_counter() - t0) / len(scenes)
            nbytes = float(np.mean(sizes))
    a = np.array(rows, dtype=float)
    names = ["tracks", "valid history step", "valid now (step 10)", "lanes", "lane points",
             "tracks to predict", "map features"]  # fmt: skip
    print(f"preset `{args.preset}`, {args.scenes} scenes, seed {args.seed}; "
          f"{platform.processor() or platform.machine()}, {os.cpu_count()} logical CPUs, "
          f"load average {os.getloadavg()[0]:.1f}")  # fmt: skip
    print()
    print("| generation | value |")
    print("| --- | --- |")
    print(f"| wall time per scene | {1000 * wall / args.scenes:.1f} ms |")
    print(f"| CPU time per scene | {1000 * cpu / args.scenes:.1f} ms |")
    print(f"| scenes per second (wall, one process) | {args.scenes / wall:.1f} |")
    print(f"| encode_scenario per scene | {1000 * enc:.1f} ms ({nbytes / 1e6:.2f} MB) |")
    print()
    print("| per scene | mean | min | p10 | median | p90 | max | total |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for j, name in enumerate(names):
        c = a[:, j]
        p10, med, p90 = np.percentile(c, [10, 50, 90])
        print(f"| {name} | {c.mean():.1f} | {c.min():.0f} | {p10:.0f} | {med:.0f} | {p90:.0f} "
              f"| {c.max():.0f} | {c.sum():.0f} |")  # fmt: skip


if __name__ == "__main__":
    main()
