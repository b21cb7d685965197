"""Write a benchmark result: JSON, a Markdown table shaped like the paper's scalability table,
and a PNG of latency and peak memory against the number of agents (matplotlib, Agg backend).

The Markdown has one column per batch size (as Tab. "Inference scalability of SparScene"):
agents, lanes, scenes, edges per relation and per agent, latency median / p90, peak memory,
output shape; then one block per baseline with its edges, latency and memory and the ratios
to ours; then graph-building times, scaling, FLOP/s and the targets.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from womd_io.atomic import atomic_path, atomic_write_bytes

from sparmodel.bench.graphs import VARIANTS

VARIANT_TITLES = {
    "sparse": "SparScene graph (ours)",
    "distance": "distance graph (L2A 30 m, A2A 50 m)",
    "equal_reach": "distance graph at equal reach",
    "dense": "dense graph (full attention over L2A and A2A; A2L ours)",
    "dense_all": "dense graph, A2L too (every agent and lane of a scene connected)",
}


def write_json(result: dict[str, Any], path: str | Path) -> Path:
    path = Path(path)
    atomic_write_bytes(path, (json.dumps(result, indent=1) + "\n").encode())
    return path


def _fmt_int(x: Any) -> str:
    return f"{int(x):,d}" if x is not None else "-"


def _fmt(x: Any, nd: int = 1) -> str:
    if x is None:
        return "-"
    return f"{float(x):,.{nd}f}"


def _ms(x: Any) -> str:
    if x is None:
        return "-"
    x = float(x)
    return f"{x:,.1f}" if x >= 10 else f"{x:.2f}"


def _mem_gib(cell: dict[str, Any]) -> str:
    m = cell.get("memory")
    return _fmt(m["peak_mb"] / 1024.0, 2) if m else "-"


def markdown_table(result: dict[str, Any]) -> str:
    """The result as Markdown (tables only; no heading above the first table)."""
    rows = result["rows"]
    cols = [str(r["scenes"]) for r in rows]
    head = "| | " + " | ".join(cols) + " |\n|---|" + "---:|" * len(cols) + "\n"

    def line(label: str, values: list[str]) -> str:
        return f"| {label} | " + " | ".join(values) + " |\n"

    mem_kind = _memory_kind(result)
    variants = [v for v in VARIANTS if v in rows[0]["variants"]]
    md = "Scale of the batches (one block-diagonal graph per column):\n\n" + head.replace(
        "| |", "| # Scenes |", 1
    )
    md += line("# Agents", [_fmt_int(r["agents"]) for r in rows])
    md += line("# Visible agents", [_fmt_int(r["visible_agents"]) for r in rows])
    md += line("# Lanes", [_fmt_int(r["lanes"]) for r in rows])
    for v in variants:
        md += f"\n**{VARIANT_TITLES[v]}**\n\n" + head.replace("| |", "| # Scenes |", 1)
        cells = [r["variants"][v] for r in rows]
        for rel in ("A2L", "L2A", "A2A"):
            md += line(f"{rel} edges", [_fmt_int(c["edges"].get(rel)) for c in cells])
        md += line(
            "L2A / A2A edges per visible agent",
            [
                f"{c['edges_per_agent']['L2A']:.1f} / {c['edges_per_agent']['A2A']:.1f}"
                for c in cells
            ],
        )
        md += line("Latency median (ms)", [_ms(c["latency"]["median_ms"]) for c in cells])
        md += line("Latency p90 (ms)", [_ms(c["latency"]["p90_ms"]) for c in cells])
        md += line("Timed runs", [str(c["latency"]["runs"]) for c in cells])
        md += line(f"Peak memory (GiB, {mem_kind})", [_mem_gib(c) for c in cells])
        md += line(
            "Forward working memory (MiB, peak minus before)",
            [_fmt(c["memory"]["forward_mb"], 0) if c.get("memory") else "-" for c in cells],
        )
        md += line(
            "Output shape", ["[" + ", ".join(map(str, c["output_shape"])) + "]" for c in cells]
        )
        if v != "sparse":
            rat = [r["ratios"][v] for r in rows]
            md += line("Edges vs ours (x)", [_fmt(x["edges"], 2) for x in rat])
            md += line("Latency vs ours (x)", [_fmt(x["latency"], 2) for x in rat])
            md += line("Memory vs ours (x)", [_fmt(x["memory"], 2) for x in rat])
    if all("onnxruntime" in r for r in rows):
        md += "\n**onnxruntime beside torch (CPU, ours, timed round-robin)**\n\n" + head.replace(
            "| |", "| # Scenes |", 1
        )
        ox = [r["onnxruntime"] for r in rows]
        md += line("torch CPU median (ms)", [_ms(c["torch_cpu"]["median_ms"]) for c in ox])
        md += line(
            "onnxruntime CPU median (ms)", [_ms(c["onnxruntime_cpu"]["median_ms"]) for c in ox]
        )
        md += line("onnxruntime vs torch (x)", [_fmt(c["ratio"], 2) for c in ox])
        md += line("max abs difference (m)", [f"{c['max_abs_diff_m']:.1e}" for c in ox])
    md += "\n**Graph building (s, CPU, separate from the forward pass)**\n\n" + head.replace(
        "| |", "| # Scenes |", 1
    )
    if any("sparse_build_s" in r for r in rows):
        md += line(
            "Ours: build_scene_graph per scene, summed",
            [_fmt(r.get("sparse_build_s"), 3) for r in rows],
        )
    md += line("Collate into one graph", [_fmt(r["collate_s"], 3) for r in rows])
    for v in variants:
        if v != "sparse":
            md += line(
                f"{v} from the collated graph", [_fmt(r["variants"][v]["build_s"], 3) for r in rows]
            )
    return md


def _memory_kind(result: dict[str, Any]) -> str:
    for r in result["rows"]:
        m = r["variants"]["sparse"].get("memory")
        if m:
            return (
                "CUDA max allocated"
                if m["kind"] == "cuda_max_allocated"
                else "peak RSS of a fresh process"
            )
    return "not measured"


def _blocking_text(b: dict[str, Any] | None) -> str:
    if not b:
        return ""
    if b.get("edges") is None and b.get("rows") is None and not b.get("csr"):
        return ", no cache blocking"
    return (
        f", cache blocking {b.get('edges')} edges / {b.get('rows')} rows"
        f"{', CSR attention kernels' if b.get('csr') else ''}"
    )


def markdown_report(result: dict[str, Any], title: str | None = None) -> str:
    """Full Markdown: machine, model, table, scaling, FLOP/s, bf16, targets."""
    m = result["machine"]
    dev = (
        m.get("gpu_name")
        or f"CPU {m['cpu_model']} ({m['cpu_count']} cores, {m['torch_threads']} torch threads)"
    )
    o = result["options"]
    md = f"# {title}\n\n" if title else ""
    md += (
        f"- Device: {dev}; torch {m['torch']}; load average at start "
        f"{_fmt((m.get('load_average') or [None])[0], 2)}, at end "
        f"{_fmt((m.get('load_average_end') or [None])[0], 2)}\n"
        f"- Model: {result['model']['source']}, {result['model']['parameters']:,d} parameters, "
        f"dtype {o['dtype']}{_blocking_text(m.get('blocking'))}\n"
        f"- Scenes: {result['scenes']['source']['kind']} ({result['scenes']['num_scenes']} in the pool, "
        f"first {max(r['scenes'] for r in result['rows'])} selected), "
        f"cache `{result['scenes']['cache_dir']}`\n"
        f"- Timing: median and p90 over up to {o['runs']} runs after {o['warmup']} warm-up runs "
        f"(at most {o['budget_s']} s measured per cell), `torch.inference_mode`\n"
        f"- Equal-reach radii (95 % of our edge lengths): A2A "
        f"{result['radii']['equal_reach_a2a_m']:.1f} m, L2A {result['radii']['equal_reach_l2a_m']:.1f} m\n"
        f"- Created {result['created_utc']}, command `{result['command']}`\n\n"
    )
    md += markdown_table(result)
    sc = result.get("scaling") or {}
    if sc:
        md += (
            f"\nScaling {sc['from_scenes']} -> {sc['to_scenes']} scenes: edges x{_fmt(sc['edge_ratio'], 1)}, "
            f"latency x{_fmt(sc['latency_ratio'], 1)} (log-log exponent {_fmt(sc['exponent'], 2)}; "
            "<= 1 means latency grows no faster than edges).\n"
        )
    fl = result.get("flops")
    if fl:
        md += (
            f"\nFLOP/s ({fl['scenes']} scenes, sparse): {fl['forward_flops'] / 1e9:,.2f} GFLOP counted "
            f"(matrix products) in {_ms(fl['forward_ms'])} ms = {fl['achieved_flops_per_s'] / 1e9:,.1f} GFLOP/s; "
            f"a {fl['matmul_n']}x{fl['matmul_n']} fp32 matmul on the same device runs at "
            f"{fl['matmul_flops_per_s'] / 1e9:,.1f} GFLOP/s, so the forward reaches "
            f"{100 * fl['fraction']:.1f} % of it.\n"
        )
    bf = result.get("bf16")
    if bf:
        md += (
            f"\nbf16 ({bf['scenes']} scenes): decoder output {bf['output_dtype']}, max displacement "
            f"from fp32 {bf['max_displacement_m'] * 100:.2f} cm, mean {bf['mean_displacement_m'] * 100:.3f} cm"
        )
        if "min_ade_shift_m" in bf:
            md += f", minADE shift {bf['min_ade_shift_m'] * 100:.3f} cm"
        md += ".\n"
    tg = result.get("targets") or {}
    if tg:
        md += "\n| Target | Limit | Measured | Met |\n|---|---:|---:|:---:|\n"
        for k, t in tg.items():
            md += f"| {k} | {_fmt(t['limit'], 2)} | {_fmt(t['value'], 3)} | {'yes' if t['met'] else 'no'} |\n"
    return md


def plot(result: dict[str, Any], path: str | Path) -> Path:
    """PNG: latency (left) and peak memory (right) against agents, one line per variant."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = result["rows"]
    variants = [v for v in VARIANTS if v in rows[0]["variants"]]
    agents = [r["agents"] for r in rows]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.2))
    for v in variants:
        med = [r["variants"][v]["latency"]["median_ms"] for r in rows]
        p90 = [r["variants"][v]["latency"]["p90_ms"] for r in rows]
        (ln,) = ax1.plot(agents, med, marker="o", label=VARIANT_TITLES[v])
        ax1.fill_between(agents, med, p90, color=ln.get_color(), alpha=0.15)
        mem = [r["variants"][v]["memory"] for r in rows]
        if all(mm for mm in mem):
            ax2.plot(
                agents, [mm["peak_mb"] / 1024.0 for mm in mem], marker="o", label=VARIANT_TITLES[v]
            )
    m = result["machine"]
    dev = m.get("gpu_name") or f"CPU: {m['cpu_model']}, {m['torch_threads']} threads"
    from matplotlib.ticker import NullFormatter, ScalarFormatter

    for ax, ylabel in (
        (ax1, "forward latency (ms, median; band to p90)"),
        (ax2, f"peak memory (GiB, {_memory_kind(result)})"),
    ):
        ax.set_xscale("log")
        ax.set_yscale("log" if ax is ax1 else "linear")
        ax.set_xlabel("agents in the batch")
        ax.set_ylabel(ylabel)
        for axis in (ax.xaxis, ax.yaxis):
            axis.set_major_formatter(ScalarFormatter())
            axis.set_minor_formatter(NullFormatter())
        ax.grid(True, which="both", alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8)
        else:
            ax.text(0.5, 0.5, "not measured", transform=ax.transAxes, ha="center")
    for r in rows:
        ax1.annotate(f"{r['scenes']} sc.", (r["agents"], r["variants"]["sparse"]["latency"]["median_ms"]),
                     textcoords="offset points", xytext=(4, -10), fontsize=7)  # fmt: skip
    fig.suptitle(f"sparmodel bench ({result['options']['dtype']}) on {dev}", fontsize=10)
    fig.tight_layout()
    path = Path(path)
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=120)
    plt.close(fig)
    return path


def write_all(result: dict[str, Any], out_dir: str | Path, stem: str = "bench") -> dict[str, Path]:
    """``<stem>.json``, ``<stem>.md`` and ``<stem>.png`` in ``out_dir``."""
    out = Path(out_dir)
    paths = {
        "json": write_json(result, out / f"{stem}.json"),
        "md": out / f"{stem}.md",
        "png": plot(result, out / f"{stem}.png"),
    }
    atomic_write_bytes(paths["md"], markdown_report(result, title="sparmodel bench").encode())
    return paths
