"""``sparmodel bench``: the whole benchmark as one function, :func:`run_bench`.

For every batch size and every graph variant (:mod:`sparmodel.bench.graphs`) on the same
batches: node and edge counts, graph-building time, forward latency (median, p90), peak memory
and the output shape; then the ratios of every baseline to ours, the scaling of our latency
against our edges, the achieved FLOP/s of the largest sparse batch against a large matrix
product, and (``dtype="bf16"``) how far bf16 moves the trajectories and minADE.
"""

from __future__ import annotations

import datetime as _dt
import math
import os
import platform
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from scenegraph.graph import SceneGraph

from sparmodel.batch import GraphBatch
from sparmodel.bench.flops import flop_stats
from sparmodel.bench.graphs import VARIANTS, Radii, build_variants, equal_reach_radii, graph_summary
from sparmodel.bench.memory import cpu_peak_memory, cuda_peak_memory
from sparmodel.bench.models import (
    ModelSpec,
    build_model,
    make_forward,
    num_parameters,
    save_model_file,
)
from sparmodel.bench.scenes import (
    PAPER_SIZES,
    SceneSource,
    make_batches,
    open_pool,
    order_typical,
    paper_fit,
    select_scenes,
)
from sparmodel.bench.timing import time_interleaved
from sparmodel.blocking import BLOCKING_CHOICES, Blocking

SCHEMA = "sparmodel.bench/1"
Log = Callable[[str], None]


@dataclass(frozen=True)
class BenchOptions:
    """Everything :func:`run_bench` needs.

    ``budget_s`` caps the measured time of one (size, variant) cell (``runs`` is then a
    maximum, at least ``min_runs`` are taken); ``memory_runs`` forward passes per memory probe.
    ``variants`` a subset of :data:`sparmodel.bench.graphs.VARIANTS`, ``threads`` torch
    intra-op threads (``None``: torch's default).
    """

    out_dir: str
    source: SceneSource
    model: ModelSpec = field(default_factory=ModelSpec)
    device: str = "cpu"
    sizes: tuple[int, ...] = PAPER_SIZES
    runs: int = 50
    warmup: int = 5
    budget_s: float | None = 20.0
    min_runs: int = 3
    dtype: str = "fp32"
    variants: tuple[str, ...] = VARIANTS
    memory: bool = True
    memory_runs: int = 1
    flops: bool = True
    threads: int | None = None
    rebuild_timing: bool = True
    blocking: str = "auto"
    onnxruntime: bool = False

    def __post_init__(self) -> None:
        if not self.sizes or any(n < 1 for n in self.sizes):
            raise ValueError(f"sizes must be positive scene counts, got {self.sizes}")
        bad = [v for v in self.variants if v not in VARIANTS]
        if bad or "sparse" not in self.variants:
            raise ValueError(
                f"variants must include 'sparse' and come from {VARIANTS}, got {self.variants}"
            )
        if self.device not in ("cpu", "cuda") and not self.device.startswith("cuda:"):
            raise ValueError(f"device must be 'cpu' or 'cuda', got {self.device!r}")
        if self.dtype not in ("fp32", "bf16"):
            raise ValueError(f"dtype must be 'fp32' or 'bf16', got {self.dtype!r}")
        if self.blocking not in BLOCKING_CHOICES:
            raise ValueError(
                f"blocking must be 'auto' or one of {BLOCKING_CHOICES[1:]}, got {self.blocking!r}"
            )


def machine_info(device: torch.device) -> dict[str, Any]:
    """CPU model, core count, load, library versions and (CUDA) the card's name."""
    info: dict[str, Any] = {
        "hostname": platform.node(),
        "platform": platform.platform(),
        "python": sys.version.split()[0],
        "torch": torch.__version__,
        "cpu_model": _cpu_model(),
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
    }
    try:
        # the version from the package metadata: importing torch_geometric (2.8) runs
        # torch.jit.script at import time, which prints torch's deprecation FutureWarning
        from importlib.metadata import PackageNotFoundError, version

        info["torch_geometric"] = version("torch-geometric")
    except PackageNotFoundError:  # pragma: no cover - a dependency of sparmodel
        pass
    if device.type == "cuda":
        info["gpu_name"] = torch.cuda.get_device_name(device)
        props = torch.cuda.get_device_properties(device)
        info["gpu_memory_gib"] = props.total_memory / 2**30
        info["cuda"] = torch.version.cuda
    return info


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _sparse_rebuild_seconds(pool: Any, ids: list[str], log: Log) -> dict[str, float] | None:
    """Seconds of :func:`scenegraph.build.build_scene_graph` per scene id, or ``None`` when the
    scenarios are not readable (an external cache without its Parquet tables)."""
    if pool.parquet_dir is None:
        return None
    try:
        import womd_io
        from scenegraph.build import build_scene_graph

        reader = womd_io.read_scenarios  # type: ignore[attr-defined]
    except (ImportError, AttributeError) as e:
        log(f"graph build timing skipped: {e}")
        return None
    from scenegraph.cache import open_cache

    cfg = open_cache(pool.cache_dir).config
    want = set(ids)
    secs: dict[str, float] = {}
    for scn in reader(pool.parquet_dir):
        if scn.scenario_id not in want:
            continue
        t0 = time.perf_counter()
        build_scene_graph(scn, cfg)
        secs[scn.scenario_id] = time.perf_counter() - t0
    return secs


def _output_shape(model: torch.nn.Module, batch: GraphBatch, dtype: str) -> list[int]:
    with torch.inference_mode():
        out = make_forward(model, batch, dtype)()  # type: ignore[arg-type]
    return list(out.trajectories.shape)


def _ratio(a: float | None, b: float | None) -> float | None:
    if a is None or b is None or b == 0:
        return None
    return float(a) / float(b)


def _scaling_exponent(x0: float, x1: float, y0: float, y1: float) -> float | None:
    if min(x0, x1, y0, y1) <= 0 or x0 == x1:
        return None
    return math.log(y1 / y0) / math.log(x1 / x0)


def _bf16_check(model: torch.nn.Module, batch: GraphBatch) -> dict[str, Any]:
    """How far bf16 moves the trajectories of ``batch`` from fp32 (metres)."""
    with torch.inference_mode():
        ref = make_forward(model, batch, "fp32")().trajectories.float()  # type: ignore[arg-type]
        low = make_forward(model, batch, "bf16")().trajectories  # type: ignore[arg-type]
    diff = (low.float() - ref).norm(dim=-1)  # [N, M, F]
    out: dict[str, Any] = {
        "output_dtype": str(low.dtype).replace("torch.", ""),
        "max_displacement_m": float(diff.max()) if diff.numel() else 0.0,
        "mean_displacement_m": float(diff.mean()) if diff.numel() else 0.0,
    }
    fut, valid = batch.agents.future.float(), batch.agents.future_valid
    sel = valid.any(dim=1)
    if bool(sel.any()):

        def min_ade(traj: torch.Tensor) -> float:
            t, f, v = traj[sel], fut[sel], valid[sel].to(traj.dtype)
            err = (t - f[:, None]).norm(dim=-1)  # [n, M, F]
            ade = (err * v[:, None]).sum(-1) / v.sum(-1, keepdim=True).clamp_min(1)
            return float(ade.min(dim=1).values.mean())

        a, b = min_ade(ref), min_ade(low.float())
        out.update({"min_ade_fp32_m": a, "min_ade_bf16_m": b, "min_ade_shift_m": abs(a - b)})
    return out


def run_bench(opts: BenchOptions, log: Log = print) -> dict[str, Any]:
    """Run the benchmark; returns the result (written to JSON by :mod:`sparmodel.bench.report`)."""
    t_start = time.perf_counter()
    if opts.threads:
        torch.set_num_threads(opts.threads)
    device = torch.device(opts.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise RuntimeError("--device cuda asked for, but torch sees no CUDA device")
    out_dir = Path(opts.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    machine = machine_info(device)

    pool = open_pool(opts.source, log)
    largest = max(opts.sizes)
    if largest > len(pool.graphs):
        raise ValueError(
            f"the largest batch needs {largest} scenes but the source has {len(pool.graphs)}"
        )
    order = order_typical(pool.graphs, select_scenes(pool.graphs, largest))
    graphs = [pool.graphs[i] for i in order]
    ids = [g.scenario_ids[0] for g in graphs]
    batches, collate_s = make_batches(graphs, sorted(opts.sizes))
    radii: Radii = equal_reach_radii(batches[largest])
    log(
        f"{len(pool.graphs)} scenes available, {largest} selected; equal-reach radii "
        f"A2A {radii.equal_a2a:.1f} m, L2A {radii.equal_l2a:.1f} m"
    )
    rebuild = _sparse_rebuild_seconds(pool, ids, log) if opts.rebuild_timing else None

    model, config = build_model(opts.model, device)
    model.blocking = Blocking.from_name(opts.blocking)
    machine["blocking"] = asdict(model.blocking or Blocking.for_device(device))
    model_file = save_model_file(model, config, out_dir / ".bench_model.pt")

    onnx_row = None
    if opts.onnxruntime:
        from sparmodel.bench.onnx_row import OnnxRow

        log("exporting the model to ONNX for the onnxruntime CPU row")
        onnx_row = OnnxRow(model, batches[min(opts.sizes)], out_dir)
    rows: list[dict[str, Any]] = []
    flops_result: dict[str, Any] | None = None
    bf16_result: dict[str, Any] | None = None
    try:
        for n in sorted(opts.sizes):
            g = batches[n]
            variants, build_s = build_variants(g, radii, opts.variants)
            row: dict[str, Any] = {
                "scenes": n,
                "agents": g.agents.num_nodes,
                "visible_agents": int(np.count_nonzero(g.agents.visible)),
                "lanes": g.lanes.num_nodes,
                "collate_s": collate_s[n],
                "variants": {},
            }
            if rebuild is not None and all(i in rebuild for i in ids[:n]):
                row["sparse_build_s"] = float(sum(rebuild[i] for i in ids[:n]))
            if n == 80 or n == largest:
                row["paper_fit"] = paper_fit(g)
            row["variants"] = _measure_row(
                model, variants, build_s, n, device, model_file, opts, log
            )
            if onnx_row is not None:
                row["onnxruntime"] = onnx_row.measure(
                    variants["sparse"], opts.runs, opts.warmup, opts.budget_s, opts.min_runs
                )
                ox = row["onnxruntime"]
                log(f"{n:>3} scenes onnxruntime CPU median "
                    f"{ox['onnxruntime_cpu']['median_ms']:9.2f} ms vs torch CPU "
                    f"{ox['torch_cpu']['median_ms']:9.2f} ms, max diff {ox['max_abs_diff_m']:.1e} m")  # fmt: skip
            if n == largest:
                batch = GraphBatch.from_graph(variants["sparse"], device)
                if opts.flops:
                    log(f"counting FLOPs of the {n}-scene forward")
                    med = row["variants"]["sparse"]["latency"]["median_ms"]
                    flops_result = {"scenes": n, **flop_stats(model, batch, med).to_dict()}
                if opts.dtype == "bf16":
                    bf16_result = {"scenes": n, **_bf16_check(model, batch)}
                del batch
            row["ratios"] = _row_ratios(row)
            rows.append(row)
    finally:
        model_file.unlink(missing_ok=True)
        if onnx_row is not None:
            onnx_row.close()

    machine["load_average_end"] = list(os.getloadavg()) if hasattr(os, "getloadavg") else None
    return {
        "schema": SCHEMA,
        "created_utc": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "command": " ".join(sys.argv),
        "options": _jsonable(asdict(opts)),
        "machine": machine,
        "model": {
            "source": opts.model.describe(),
            "parameters": num_parameters(model),
            "config": config.to_dict(),
        },
        "scenes": {**pool.describe(), "selected_ids": ids},
        "radii": radii.to_dict(),
        "rows": rows,
        "scaling": _scaling(rows),
        "flops": flops_result,
        "bf16": bf16_result,
        "targets": _targets(rows, device, opts),
        "wall_s": time.perf_counter() - t_start,
    }


def _measure_row(
    model: torch.nn.Module,
    variants: dict[str, SceneGraph],
    build_s: dict[str, float],
    n: int,
    device: torch.device,
    model_file: Path,
    opts: BenchOptions,
    log: Log,
) -> dict[str, dict[str, Any]]:
    """All variants of one batch size: latencies timed round-robin (:func:`time_interleaved`),
    then memory per variant (CUDA in process, CPU in a fresh probe process)."""
    batches = {v: GraphBatch.from_graph(g, device) for v, g in variants.items()}
    shapes = {v: _output_shape(model, b, opts.dtype) for v, b in batches.items()}
    fns = {v: make_forward(model, b, opts.dtype) for v, b in batches.items()}  # type: ignore[arg-type]
    lats = time_interleaved(
        fns,
        device,
        runs=opts.runs,
        warmup=opts.warmup,
        budget_s=opts.budget_s,
        min_runs=opts.min_runs,
    )
    del fns
    cells: dict[str, dict[str, Any]] = {}
    for v, g in variants.items():
        summary = graph_summary(g)
        mem: dict[str, Any] | None = None
        if opts.memory:
            if device.type == "cuda":
                mem = cuda_peak_memory(model, batches[v], runs=opts.memory_runs).to_dict()
            else:
                mem = cpu_peak_memory(
                    g, model_file, runs=opts.memory_runs, threads=torch.get_num_threads(),
                    dtype=opts.dtype, blocking=opts.blocking, workdir=opts.out_dir,
                ).to_dict()  # fmt: skip
        lat = lats[v]
        mem_txt = f", peak {mem['peak_mb']:.0f} MiB" if mem else ""
        log(
            f"{n:>3} scenes {v:<11} edges {summary['edges']['model_total']:>9,d}  "
            f"median {lat.median_ms:9.2f} ms  p90 {lat.p90_ms:9.2f} ms ({lat.runs} runs){mem_txt}"
        )
        cells[v] = {
            "edges": summary["edges"],
            "edges_per_agent": summary["edges_per_agent"],
            "build_s": build_s[v],
            "latency": lat.to_dict(with_times=True),
            "memory": mem,
            "output_shape": shapes[v],
        }
    del batches
    return cells


def _row_ratios(row: dict[str, Any]) -> dict[str, dict[str, float | None]]:
    """Every baseline against ours: ``edges`` (A2L + L2A + A2A), ``latency`` (median),
    ``memory`` (peak), and ``latency_over_edges`` = latency ratio / edge ratio."""
    ours = row["variants"]["sparse"]
    out: dict[str, dict[str, float | None]] = {}
    for v, cell in row["variants"].items():
        if v == "sparse":
            continue
        er = _ratio(cell["edges"]["model_total"], ours["edges"]["model_total"])
        lr = _ratio(cell["latency"]["median_ms"], ours["latency"]["median_ms"])
        mr = None
        if cell["memory"] and ours["memory"]:
            mr = _ratio(cell["memory"]["peak_mb"], ours["memory"]["peak_mb"])
        out[v] = {
            "edges": er,
            "latency": lr,
            "memory": mr,
            "latency_over_edges": _ratio(lr, er),
        }
    return out


def _scaling(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Growth of our latency against our edges from the smallest to the largest batch:
    exponents ``d log(latency) / d log(edges)`` (<= 1: latency grows no faster than edges)."""
    if len(rows) < 2:
        return {}
    a, b = rows[0], rows[-1]
    sa, sb = a["variants"]["sparse"], b["variants"]["sparse"]
    ea, eb = sa["edges"]["model_total"], sb["edges"]["model_total"]
    la, lb = sa["latency"]["median_ms"], sb["latency"]["median_ms"]
    per_step = []
    for r0, r1 in zip(rows[:-1], rows[1:], strict=True):
        s0, s1 = r0["variants"]["sparse"], r1["variants"]["sparse"]
        per_step.append(
            {
                "from_scenes": r0["scenes"],
                "to_scenes": r1["scenes"],
                "edge_ratio": _ratio(s1["edges"]["model_total"], s0["edges"]["model_total"]),
                "latency_ratio": _ratio(s1["latency"]["median_ms"], s0["latency"]["median_ms"]),
            }
        )
    return {
        "from_scenes": a["scenes"],
        "to_scenes": b["scenes"],
        "edge_ratio": _ratio(eb, ea),
        "latency_ratio": _ratio(lb, la),
        "latency_per_edge_ratio": _ratio(_ratio(lb, la), _ratio(eb, ea)),
        "exponent": _scaling_exponent(ea, eb, la, lb),
        "steps": per_step,
    }


def _targets(
    rows: list[dict[str, Any]], device: torch.device, opts: BenchOptions
) -> dict[str, Any]:
    """Issue 6's targets for this device, each with its measured value and ``met``."""
    by_n = {r["scenes"]: r for r in rows}
    out: dict[str, Any] = {}
    cpu = device.type == "cpu"
    one_ms, big = (30.0, (3000.0, 3.0)) if cpu else (5.0, (54.0, 2.9))

    def lat(n: int) -> float:
        return float(by_n[n]["variants"]["sparse"]["latency"]["median_ms"])

    if 1 in by_n:
        out["one_scene_ms"] = {"limit": one_ms, "value": lat(1), "met": lat(1) <= one_ms}
    if 80 in by_n:
        r = by_n[80]
        out["eighty_scenes_ms"] = {"limit": big[0], "value": lat(80), "met": lat(80) <= big[0]}
        mem = r["variants"]["sparse"]["memory"]
        if mem:
            gb = mem["peak_mb"] / 1024.0
            out["eighty_scenes_peak_gib"] = {"limit": big[1], "value": gb, "met": gb <= big[1]}
        # the dense graph connects "all agents and lanes of a scene": dense_all; the
        # dense graph that keeps our A2L is reported beside it
        for variant in ("dense_all", "dense"):
            ratio = r["ratios"].get(variant, {}).get("latency")
            if ratio is not None:
                out[f"{variant}_slowdown_80"] = {"limit": 3.0, "value": ratio, "met": ratio >= 3.0}
        if "equal_reach" in r["ratios"]:
            er = r["ratios"]["equal_reach"]
            if er["latency"] is not None and er["edges"]:
                # ours / theirs: latency ratio within 25 % of the edge ratio
                dev = abs(er["edges"] / er["latency"] - 1.0) if er["latency"] else None
                out["equal_reach_latency_tracks_edges"] = {
                    "limit": 0.25,
                    "value": dev,
                    "met": dev is not None and dev <= 0.25,
                }
    sc = _scaling(rows)
    if sc.get("exponent") is not None:
        out["latency_grows_no_faster_than_edges"] = {
            "limit": 1.0,
            "value": sc["exponent"],
            "met": sc["exponent"] <= 1.0,
        }
    return out


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, Path):
        return str(x)
    return x
