"""Training throughput of SparSceneModel (scenes/s) on WOMD-sized scenes, and the extrapolated
time for the paper's schedule (64 epochs over WOMD's 487k training scenes; the paper: 21 h on
one RTX 5090, Sec. IV.A).

Scenes: ``womd_io.synthetic`` with the ``womd`` preset (about 60 agents, 190 lanes per scene,
like the real WOMD sample scenario's 55 agents and 199 lanes), built with
``GraphConfig.preset("paper")`` (radius 30 m, strategy OFF). Timed: full optimizer steps
(forward, loss, backward, clip, AdamW) on pre-collated batches; collation (numpy -> torch) is
timed separately, since DataLoader workers overlap it with training.

    uv run python tools/bench_train.py --presets cpu-small paper --batch-scenes 8 --steps 10
    uv run python tools/bench_train.py --device cuda --batch-scenes 64 --steps 30 --json out.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np
import torch

TRAIN_SCENES = 487_000  # WOMD v1 training scenarios (paper Sec. IV.A: "over 487k")
EPOCHS = 64


def make_graphs(num_scenes: int, seed: int, real: str | None = None):
    """``num_scenes`` graphs: synthetic scenes, or the real WOMD scenario(s) of ``real``
    repeated (a fixed input, unaffected by changes to the generator)."""
    from scenegraph import GraphConfig, build_scene_graph

    cfg = GraphConfig.preset("paper")
    if real is not None:
        from womd_io import read_tfrecord_scenarios

        base = [build_scene_graph(s, cfg) for s in read_tfrecord_scenarios(real)]
        return [base[i % len(base)] for i in range(num_scenes)]
    from womd_io import SynthConfig, generate_scenario

    syn = SynthConfig.preset("womd")
    return [
        build_scene_graph(generate_scenario(seed, syn, index=i), cfg) for i in range(num_scenes)
    ]


def cache_read_time(num_scenes: int, seed: int, batch_scenes: int) -> dict[str, float]:
    """Seconds per batch to read scenes from a memory-mapped graph cache and collate them
    (``SceneDataset`` + ``make_loader``, no workers), on a cache built in a temporary folder."""
    import tempfile
    from pathlib import Path

    from scenegraph import GraphConfig, build_cache
    from sparmodel import SceneBatchSampler, SceneDataset, make_loader
    from womd_io import SynthConfig, write_synthetic_shards

    with tempfile.TemporaryDirectory() as tmp:
        shards = write_synthetic_shards(
            Path(tmp) / "raw", num_scenes, 1, seed, SynthConfig.preset("womd")
        )
        cache = build_cache(shards[0].parent, Path(tmp) / "graphs", GraphConfig.preset("paper"))
        ds = SceneDataset(cache)
        loader = make_loader(ds, SceneBatchSampler(len(ds), batch_scenes, shuffle=False))
        t0 = time.perf_counter()
        n = sum(1 for _ in loader)
        per_batch = (time.perf_counter() - t0) / max(n, 1)
        size = sum(f.stat().st_size for f in Path(cache).glob("*.arrow"))
    return {
        "read_collate_s_per_batch": round(per_batch, 4),
        "cache_bytes_per_scene": int(size / num_scenes),
    }


def scene_stats(graphs) -> dict[str, float]:
    rows = np.array(
        [
            [g.agents.num_nodes, g.lanes.num_nodes, int(g.agents.visible.sum())]
            + [g.relations[k].num_edges for k in ("A2L", "L2A", "A2A")]
            for g in graphs
        ],
        dtype=np.float64,
    ).mean(0)
    keys = ("agents", "lanes", "visible", "A2L", "L2A", "A2A")
    return {k: round(float(v), 1) for k, v in zip(keys, rows, strict=True)}


def bench_preset(
    preset: str,
    graphs,
    batch_scenes: int,
    steps: int,
    warmup: int,
    device: torch.device,
    amp: bool,
    blocking: str = "auto",
) -> dict[str, float]:
    from sparmodel import (
        Blocking,
        ModelConfig,
        SparSceneModel,
        collate_scenes,
        count_parameters,
        make_optimizer,
        train_step,
    )

    torch.manual_seed(0)
    cfg = ModelConfig.preset(preset)
    model = SparSceneModel(cfg, Blocking.from_name(blocking))
    model = model.to(device)
    opt = make_optimizer(model)
    n = len(graphs)
    groups = [
        [graphs[(s * batch_scenes + j) % n] for j in range(batch_scenes)]
        for s in range(warmup + steps)
    ]
    t0 = time.perf_counter()
    batches = [collate_scenes(g) for g in groups]
    collate_s = (time.perf_counter() - t0) / len(groups)
    batches = [b.to(device) for b in batches]
    dtype = torch.bfloat16 if amp and device.type == "cuda" else None

    def sync() -> None:
        if device.type == "cuda":
            torch.cuda.synchronize()

    for b in batches[:warmup]:
        train_step(model, b, opt, 5.0, dtype)
    sync()
    t0, c0 = time.perf_counter(), time.process_time()
    for b in batches[warmup:]:
        train_step(model, b, opt, 5.0, dtype)
    sync()
    step_s = (time.perf_counter() - t0) / steps
    cpu_step_s = (time.process_time() - c0) / steps
    rate = batch_scenes / step_s
    hours = EPOCHS * TRAIN_SCENES / rate / 3600
    return {
        "preset": preset,
        "parameters": count_parameters(model)["total"],
        "batch_scenes": batch_scenes,
        "step_s": round(step_s, 4),
        "scenes_per_s": round(rate, 2),
        # CPU seconds of this process: on a shared machine the stable number (1 thread)
        "cpu_step_s": round(cpu_step_s, 4),
        "scenes_per_cpu_s": round(batch_scenes / cpu_step_s, 2),
        "hours_64_epochs_487k_per_cpu_s": round(
            EPOCHS * TRAIN_SCENES * cpu_step_s / batch_scenes / 3600, 1
        ),
        "collate_s_per_batch": round(collate_s, 4),
        "hours_64_epochs_487k": round(hours, 1),
    }


def main() -> None:
    from sparmodel import BLOCKING_CHOICES

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--presets", nargs="+", default=["cpu-small", "paper"])
    ap.add_argument("--batch-scenes", type=int, default=8)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--scenes", type=int, default=16, help="distinct synthetic scenes")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--real",
        nargs="?",
        const=os.environ.get("SPARSCENE_DATA", "../shared/data")
        + "/womd/motion_data_one_scenario.tfrecord",
        default=None,
        help="use the real WOMD sample scenario (repeated) instead of synthetic scenes",
    )
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: default)")
    ap.add_argument("--no-amp", action="store_true")
    ap.add_argument("--blocking", choices=BLOCKING_CHOICES, default="auto", help="cache blocking")
    ap.add_argument("--json", default=None, help="also write the results here")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    t0 = time.perf_counter()
    graphs = make_graphs(args.scenes, args.seed, args.real)
    build_s = time.perf_counter() - t0
    result = {
        "device": torch.cuda.get_device_name(device)
        if device.type == "cuda"
        else platform.processor() or platform.machine(),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "cpu_count": os.cpu_count(),
        "load_avg_1m_before": round(os.getloadavg()[0], 2),
        "amp_bf16": device.type == "cuda" and not args.no_amp,
        "blocking": args.blocking,
        "input": args.real or "synthetic womd preset",
        "scenes": scene_stats(graphs),
        "cache": cache_read_time(args.scenes, args.seed, args.batch_scenes),
        "synth_and_build_s": round(build_s, 2),
        "runs": [
            bench_preset(
                p,
                graphs,
                args.batch_scenes,
                args.steps,
                args.warmup,
                device,
                not args.no_amp,
                args.blocking,
            )
            for p in args.presets
        ],
        "load_avg_1m_after": round(os.getloadavg()[0], 2),
    }
    text = json.dumps(result, indent=1)
    print(text)
    if args.json:
        with open(args.json, "w") as f:
            f.write(text + "\n")


if __name__ == "__main__":
    main()
