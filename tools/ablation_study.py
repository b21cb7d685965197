"""Synthetic accuracy study: constant velocity vs the SparScene variants, and the graph sweeps.

On one fixed synthetic split (training scenes from ``--data-seed``, held-out scenes from another
seed stream, see :func:`womd_io.synthetic.shards.write_synthetic_split`) this trains, for the
same number of optimiser steps (= the same epochs, as the paper's ablations use the same schedule
for every variant), with :func:`sparmodel.train.train` and the demo's CPU recipe
(:meth:`sparmodel.config.TrainConfig.cpu_budget`):

* ``variants``: ``AL+G2``, ``AL+G12`` and ``full`` at radius 30 m / ``OFF`` over ``--seeds``;
  constant velocity is scored once (it has no seed);
* ``radius``: ``full`` at A2L radius 5 / 10 / 30 / 50 m with ``OFF`` (paper Fig. "Number of edges
  against A2L radius");
* ``strategy``: ``full`` with ``F``, ``FFF``, ``O``, ``OF``, ``OFF``, ``OOO`` at 10 m (paper
  Fig. "... against lane topology search strategy");

and reports minADE / minFDE / miss rate at 3 / 5 / 8 s (WOMD official definitions,
:mod:`sparmodel.metrics`, exact ground truth from the Parquet scenes) and, for every graph
config, the mean edges per held-out scene of each relation (:func:`scenegraph.stats.edge_counts`).

Results are appended run by run to ``--out`` (JSON; a rerun skips finished runs), and
``--markdown`` prints the tables that ``docs/results.md`` quotes.

Example (what docs/results.md reports)::

    uv run python tools/ablation_study.py --work runs/ablation --steps 600 --seeds 0 1 2 \
        --parts variants radius strategy --out docs/results_ablation.json --markdown
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from _study import mean_std, save_json, setup_lines

VARIANTS = ("AL+G2", "AL+G12", "full")
RADII = (5.0, 10.0, 30.0, 50.0)
STRATEGIES = ("F", "FFF", "O", "OF", "OFF", "OOO")
RELATIONS = ("L2L_F", "L2L_O", "A2L", "L2A", "A2A")


def _metrics_dict(mm: Any) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for r in mm.by_horizon:
        out[f"{r.horizon_s}s"] = {
            "min_ade": r.min_ade, "min_fde": r.min_fde, "miss_rate": r.miss_rate,
            "objects": r.num_objects,
        }  # fmt: skip
    a = mm.average
    out["mean"] = {"min_ade": a.min_ade, "min_fde": a.min_fde, "miss_rate": a.miss_rate}
    out["by_type_8s"] = {
        r.object_type: {"min_fde": r.min_fde, "objects": r.num_objects}
        for r in mm.rows
        if r.horizon_s == 8
    }
    return out


def _load(path: Path) -> dict[str, Any]:
    if path.exists():
        return json.loads(path.read_text())
    return {"runs": {}, "edges": {}, "cv": None, "setup": {}}


def run_key(variant: str, radius: float, strategy: str, seed: int) -> str:
    return f"{variant}|r={radius:g}|{strategy}|seed={seed}"


def plan(
    parts: list[str], seeds: list[int], variants: tuple[str, ...] | list[str] = VARIANTS
) -> list[tuple[str, float, str, int]]:
    """The (variant, radius, strategy, seed) runs of ``parts``, without duplicates, in order."""
    runs: list[tuple[str, float, str, int]] = []
    if "variants" in parts:
        runs += [(v, 30.0, "OFF", s) for s in seeds for v in variants]
    if "strategy" in parts:
        runs += [("full", 10.0, st, seeds[0]) for st in STRATEGIES]
    if "radius" in parts:  # 30 m last: the variants job (run beside this one) has it already
        runs += [("full", r, "OFF", seeds[0]) for r in sorted(RADII, key=lambda r: r == 30.0)]
    seen: set[tuple[str, float, str, int]] = set()
    out = []
    for r in runs:
        if r not in seen:
            seen.add(r)
            out.append(r)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--work", type=Path, default=Path("runs/ablation"), help="data + caches")
    ap.add_argument("--train-scenes", type=int, default=240)
    ap.add_argument("--heldout-scenes", type=int, default=60)
    ap.add_argument("--data-seed", type=int, default=0)
    ap.add_argument("--synth-preset", default="womd")
    ap.add_argument("--steps", type=int, default=600, help="optimiser steps per run")
    ap.add_argument("--batch-scenes", type=int, default=8)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--preset", default="cpu-small", help="ModelConfig preset")
    ap.add_argument("--overrides", default="{}", help="ModelConfig overrides as JSON")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--parts", nargs="+", default=["variants", "radius", "strategy"],
                    choices=["variants", "radius", "strategy"])  # fmt: skip
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    ap.add_argument(
        "--variants",
        nargs="+",
        default=list(VARIANTS),
        choices=list(VARIANTS),
        help="variants of the 'variants' part, in this order",
    )
    ap.add_argument(
        "--save-predictions",
        type=Path,
        default=None,
        help="write each run's held-out predictions (Parquet) into this folder",
    )
    ap.add_argument("--out", type=Path, default=Path("docs/results_ablation.json"))
    ap.add_argument("--markdown", action="store_true", help="print the result tables")
    ap.add_argument("--only-markdown", action="store_true", help="print tables, train nothing")
    ap.add_argument(
        "--merge",
        type=Path,
        nargs="*",
        default=[],
        help="with --only-markdown: more result files (e.g. of parallel jobs)",
    )
    ap.add_argument(
        "--skip-from",
        type=Path,
        nargs="*",
        default=[],
        help="skip runs already finished in these result files (parallel jobs)",
    )
    ap.add_argument(
        "--compare",
        type=Path,
        default=None,
        help="analyse the predictions saved in this folder (see --save-predictions) "
        "by trajectory type and constant-velocity error, vehicles only; trains nothing",
    )
    args = ap.parse_args(argv)

    if args.compare is not None:
        print(compare_predictions(args.compare, args.work / "parquet" / "heldout"))
        return 0
    data = _load(args.out)
    if args.only_markdown:
        for extra in args.merge:
            more = _load(extra)
            data["runs"].update(more["runs"])
            data["edges"].update(more["edges"])
            data["cv"] = data["cv"] or more["cv"]
            data["setup"] = data["setup"] or more["setup"]
        print(markdown(data))
        return 0

    import torch
    from scenegraph import EDGE_COUNT_COLUMNS, GraphConfig, collate, edge_counts
    from sparmodel import (
        evaluate_constant_velocity,
        evaluate_predictions,
        load_graphs,
        predict_all,
    )
    from womd_io import SynthConfig, convert, read_scenarios, write_synthetic_split

    if args.threads:
        torch.set_num_threads(args.threads)
    work: Path = args.work
    pq_train, pq_held = work / "parquet" / "train", work / "parquet" / "heldout"
    if not (pq_held / "manifest.json").exists() or not (pq_train / "manifest.json").exists():
        t0 = time.perf_counter()
        tr, he = write_synthetic_split(
            work / "synthetic", args.train_scenes, args.heldout_scenes, args.data_seed,
            SynthConfig.preset(args.synth_preset),
        )  # fmt: skip
        convert(tr, pq_train, progress=False).raise_for_failure()
        convert(he, pq_held, progress=False).raise_for_failure()
        print(f"data: {len(tr)} + {len(he)} shards in {time.perf_counter() - t0:.0f} s", flush=True)
    scenarios = list(read_scenarios(pq_held))
    setup = {
        "train_scenes": args.train_scenes, "heldout_scenes": len(scenarios),
        "data_seed": args.data_seed, "synth_preset": args.synth_preset, "steps": args.steps,
        "batch_scenes": args.batch_scenes, "lr": args.lr, "preset": args.preset,
        "overrides": json.loads(args.overrides), "threads": torch.get_num_threads(),
    }  # fmt: skip
    if data.get("setup") and {k: data["setup"].get(k) for k in setup if k != "threads"} != {
        k: v for k, v in setup.items() if k != "threads"
    }:
        print(f"{args.out} holds runs of another setup; use another --out", file=sys.stderr)
        return 2
    data["setup"] = setup
    if data.get("cv") is None:
        data["cv"] = _metrics_dict(evaluate_constant_velocity(scenarios, with_map=False))
        save_json(args.out, data, merge=("runs", "edges"))

    graphs: dict[tuple[float, str], tuple[list[Any], list[Any]]] = {}

    def get_graphs(radius: float, strategy: str) -> tuple[list[Any], list[Any]]:
        key = (radius, strategy)
        if key not in graphs:
            graphs.clear()  # keep one config in memory
            gcfg = GraphConfig.preset("paper", radius=radius, strategy=strategy)
            t0 = time.perf_counter()
            g_tr = load_graphs(pq_train, work / "graphs" / "train", gcfg)
            g_he = load_graphs(pq_held, work / "graphs" / "heldout", gcfg)
            ekey = f"r={radius:g}|{strategy}"
            if ekey not in data["edges"]:
                counts = edge_counts(collate(g_he)).mean(axis=0)
                data["edges"][ekey] = {
                    c: float(v) for c, v in zip(EDGE_COUNT_COLUMNS, counts, strict=True)
                }
                save_json(args.out, data, merge=("runs", "edges"))
            print(f"graphs {gcfg.describe()}: {time.perf_counter() - t0:.0f} s", flush=True)
            graphs[key] = (g_tr, g_he)
        return graphs[key]

    overrides = json.loads(args.overrides)
    todo = plan(args.parts, args.seeds, args.variants)
    for k, (variant, radius, strategy, seed) in enumerate(todo):
        key = run_key(variant, radius, strategy, seed)
        if key in data["runs"] or any(key in _load(f)["runs"] for f in args.skip_from):
            continue
        g_tr, g_he = get_graphs(radius, strategy)
        t0 = time.perf_counter()
        model, hist = _train(args, variant, overrides, seed, g_tr)
        train_s = time.perf_counter() - t0
        preds = predict_all(model, g_he, 8)
        mm = evaluate_predictions(preds, scenarios, with_map=False)
        if args.save_predictions is not None:
            from sparmodel import write_predictions

            name = key.replace("|", "_").replace("=", "").replace("+", "")
            write_predictions(args.save_predictions / f"{name}.parquet", preds)
        rec: dict[str, Any] = {
            "variant": variant, "radius": radius, "strategy": strategy, "seed": seed,
            "train_s": train_s, "steps": len(hist.step), "epochs": hist.epochs,
            "final_loss": float(np.mean(hist.loss[-20:])), "metrics": _metrics_dict(mm),
        }  # fmt: skip
        data["runs"][key] = rec
        save_json(args.out, data, merge=("runs", "edges"))
        print(
            f"[{k + 1}/{len(todo)}] {key}: minFDE@8s {rec['metrics']['8s']['min_fde']:.3f} m "
            f"(CV {data['cv']['8s']['min_fde']:.3f}) in {train_s:.0f} s", flush=True,
        )  # fmt: skip
    if args.markdown:
        print(markdown(data))
    return 0


def _train(
    args: argparse.Namespace, variant: str, overrides: dict[str, Any], seed: int, graphs: list
) -> tuple[Any, Any]:
    """``sparmodel.train.train`` (the demo's CPU recipe) for ``--steps`` steps on ``graphs`` in
    memory, in a temporary run folder; returns (model in eval mode, its TrainHistory)."""
    import tempfile

    from sparmodel import SceneDataset, TrainConfig, TrainHistory, train

    hist = TrainHistory()
    with tempfile.TemporaryDirectory(prefix="ablation_study_") as tmp:
        cfg = TrainConfig.cpu_budget(
            str(args.work / "graphs" / "train"), tmp, preset=args.preset, variant=variant,
            model_overrides=overrides, max_steps=args.steps, batch_scenes=args.batch_scenes,
            lr=args.lr, seed=seed,
        )  # fmt: skip
        model = train(cfg, SceneDataset(graphs), on_step=hist.on_step).model
    return model.eval(), hist


# --------------------------------------------------------------------------- analysis


def compare_predictions(folder: Path, heldout: Path) -> str:
    """minFDE@8s of the vehicles of every saved predictions file, split by the WOMD trajectory
    type of the ground truth and by how far constant velocity misses (a proxy for how much the
    object's future depends on the map and on other agents: braking, queues, turns)."""
    from sparmodel import (
        GroundTruth,
        TrajectoryType,
        constant_velocity_scenario,
        object_metrics,
        read_predictions,
    )
    from womd_io import ObjectType, read_scenarios

    scenarios = list(read_scenarios(heldout))
    gt, targets = GroundTruth.from_scenarios(scenarios)
    cv = np.concatenate([constant_velocity_scenario(s) for s in scenarios])
    cvm = object_metrics(cv, None, gt, targets)
    key_index = {
        (scenarios[int(gt.scene[t])].scenario_id, int(gt.object_id[t])): k
        for k, t in enumerate(targets.tolist())
    }
    veh = cvm.object_type == int(ObjectType.VEHICLE)
    cv_fde = cvm.min_fde[:, 2]
    ttype = cvm.trajectory_type
    groups: dict[str, Any] = {
        "all vehicles": veh,
        "stationary": veh & (ttype == TrajectoryType.STATIONARY),
        "straight": veh & np.isin(ttype, [TrajectoryType.STRAIGHT, TrajectoryType.STRAIGHT_LEFT,
                                          TrajectoryType.STRAIGHT_RIGHT]),
        "turns": veh & np.isin(ttype, [TrajectoryType.LEFT_TURN, TrajectoryType.RIGHT_TURN,
                                       TrajectoryType.LEFT_U_TURN, TrajectoryType.RIGHT_U_TURN]),
        "CV err < 2 m": veh & (cv_fde < 2.0),
        "CV err 2-10 m": veh & (cv_fde >= 2.0) & (cv_fde < 10.0),
        "CV err >= 10 m": veh & (cv_fde >= 10.0),
    }  # fmt: skip
    names = list(groups)
    lines = [
        "| predictions | " + " | ".join(f"{n} ({int(np.sum(groups[n] & ~np.isnan(cv_fde)))})"
                                       for n in names) + " |",
        "|---|" + "---|" * len(names),
    ]  # fmt: skip

    def row(label: str, fde: Any) -> str:
        cells = []
        for n in names:
            sel = groups[n] & ~np.isnan(fde)
            cells.append(f"{np.mean(fde[sel]):.3f}" if sel.any() else "-")
        return f"| {label} | " + " | ".join(cells) + " |"

    lines.append(row("constant velocity", cv_fde))
    for f in sorted(folder.glob("*.parquet")):
        p = read_predictions(f)
        order = np.asarray([key_index[k] for k in p.keys()])
        fde = np.full(len(targets), np.nan)
        om = object_metrics(p.trajectories, p.scores, gt, targets[order])
        fde[order] = om.min_fde[:, 2]
        lines.append(row(f.stem, fde))
    return "\n".join(lines)


# --------------------------------------------------------------------------- tables


def markdown(data: dict[str, Any]) -> str:
    """The result tables (Markdown) of a results JSON."""
    runs = list(data.get("runs", {}).values())
    cv = data.get("cv")
    lines: list[str] = []
    hz = ("3s", "5s", "8s")
    head = (
        "| predictor | seeds | "
        + " | ".join(f"minADE@{h} | minFDE@{h} | MR@{h}" for h in hz)
        + " |"
    )
    lines += ["### Variants (radius 30 m, OFF), mean ± sample std over seeds", "", head,
              "|" + "---|" * (2 + 3 * len(hz))]  # fmt: skip
    if cv is not None:
        cv_cells = " | ".join(
            f"{cv[h]['min_ade']:.3f} | {cv[h]['min_fde']:.3f} | {cv[h]['miss_rate']:.3f}"
            for h in hz
        )
        lines.append(f"| constant velocity | - | {cv_cells} |")
    for v in VARIANTS:
        sel = [r for r in runs if r["variant"] == v and r["radius"] == 30.0
               and r["strategy"] == "OFF"]  # fmt: skip
        if not sel:
            continue
        cells = " | ".join(
            " | ".join(mean_std([r["metrics"][h][m] for r in sel])
                       for m in ("min_ade", "min_fde", "miss_rate"))
            for h in hz
        )  # fmt: skip
        seeds = ",".join(str(r["seed"]) for r in sel)
        lines.append(f"| {v} | {seeds} | {cells} |")
    lines.append("")
    types = ("VEHICLE", "PEDESTRIAN", "CYCLIST")
    lines += ["minFDE@8s by object type (mean ± std over seeds; objects in brackets):", "",
              "| predictor | " + " | ".join(types) + " |", "|---|" + "---|" * len(types)]  # fmt: skip
    if cv is not None:
        type_cells = [
            f"{cv['by_type_8s'][t]['min_fde']:.3f} ({cv['by_type_8s'][t]['objects']})"
            if t in cv["by_type_8s"] else "-"
            for t in types
        ]  # fmt: skip
        lines.append("| constant velocity | " + " | ".join(type_cells) + " |")
    for v in VARIANTS:
        sel = [r for r in runs if r["variant"] == v and r["radius"] == 30.0
               and r["strategy"] == "OFF"]  # fmt: skip
        if sel:
            type_cells = [
                mean_std([r["metrics"]["by_type_8s"].get(t, {}).get("min_fde") for r in sel])
                for t in types
            ]
            lines.append(f"| {v} | " + " | ".join(type_cells) + " |")
    lines.append("")
    per_seed = [r for r in runs if r["radius"] == 30.0 and r["strategy"] == "OFF"]
    if per_seed:
        lines += ["Per seed minFDE@8s (m):", "", "| seed | " + " | ".join(VARIANTS) + " |",
                  "|---|" + "---|" * len(VARIANTS)]  # fmt: skip
        for s in sorted({r["seed"] for r in per_seed}):
            row = []
            for v in VARIANTS:
                m = [r for r in per_seed if r["seed"] == s and r["variant"] == v]
                row.append(f"{m[0]['metrics']['8s']['min_fde']:.3f}" if m else "-")
            lines.append(f"| {s} | " + " | ".join(row) + " |")
        lines.append("")
    edges = data.get("edges", {})

    def sweep(title: str, keys: list[tuple[float, str]], label: str) -> None:
        rows = []
        for radius, st in keys:
            ek = f"r={radius:g}|{st}"
            rr = [r for r in runs if r["variant"] == "full" and r["radius"] == radius
                  and r["strategy"] == st]  # fmt: skip
            e = edges.get(ek)
            if e is None and not rr:
                continue
            ecells = " | ".join(f"{e[c]:.0f}" if e else "-" for c in RELATIONS)
            fde = mean_std([r["metrics"]["8s"]["min_fde"] for r in rr]) if rr else "-"
            ade = mean_std([r["metrics"]["8s"]["min_ade"] for r in rr]) if rr else "-"
            t = f"{np.mean([r['train_s'] for r in rr]):.0f}" if rr else "-"
            name = f"{radius:g} m" if label == "radius" else st
            rows.append(f"| {name} | {ecells} | {ade} | {fde} | {t} |")
        if rows:
            lines.extend([f"### {title}", "",
                          f"| {label} | " + " | ".join(RELATIONS)
                          + " | minADE@8s | minFDE@8s | train s |",
                          "|" + "---|" * (len(RELATIONS) + 4), *rows, ""])  # fmt: skip

    sweep("A2L radius sweep (full, OFF): mean edges per held-out scene and errors",
          [(r, "OFF") for r in RADII], "radius")  # fmt: skip
    sweep("Strategy sweep (full, radius 10 m): mean edges per held-out scene and errors",
          [(10.0, s) for s in STRATEGIES], "strategy")  # fmt: skip
    lines += setup_lines(data)
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
