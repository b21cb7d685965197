"""Interaction study: do the SparScene variants use the interactions they are built for?

Trains ``full``, ``AL+G12`` and ``AL+G2`` (by default with the Bezier decoder and mode scores,
``--model``; run names may add options, e.g. ``full:mlp`` or ``full:positions``, see
``RUN_OPTIONS``, or change the training graphs: ``full:a2a_half``, see ``TRAIN_OPTIONS``, or
all graphs: ``full:a2a_near8``, see ``GRAPH_OPTION_PREFIX``) for
the same number of optimiser steps over ``--seeds`` on one mix of normal synthetic scenes
(``womd_io.synthetic``, ``small`` preset) and interaction probes (``womd_io.synthetic.probes``:
queue, yield, crosswalk, occluded leader), then scores the
held-out scenes (other seed streams) per family and overall with the WOMD metrics
(``sparmodel.evaluate``), next to constant velocity and each family's rule-based oracle.

Per trained model it also measures:

* ``ablate``: minFDE@8s when the A2A messages (the ``A2A`` edges) or the TiL messages (the
  ``A2L`` edges) are removed at inference: a stage without incoming edges passes its input on,
  which is exactly "zero messages";
* ``attribution``: on the probe scenes, the share of the gradient norm of the probe agent's
  mean predicted endpoint that falls on the key agent's inputs (history and size), on its own,
  and on all other agents';
* ``smoothness``: mean absolute jerk (m/s^3, third differences of the 10 Hz positions from
  the current one) of the predicted modes and of the ground truth, and the spread of the six
  endpoints (mean pairwise distance at 8 s);
* with mode scores, next to the best-of-six metrics, the ADE / FDE / miss rate of the
  highest-scored mode alone (``top1_*``, :func:`sparmodel.metrics.top_modes`);
* every metric also per probe outcome (``"queue/reacts"``, ``"queue/free"``, ...: the key
  agent forces the ego's reaction, ``ProbeScene.interacts``, or it does not), so that a family's
  error can be told apart into "missed the reaction" and "reacted for nothing".

``--keep-runs DIR`` keeps each run's training folder (``DIR/<run>_seed<k>/last.pt``, loaded by
``sparmodel.load_model``) for diagnostics after the study. A kept folder resumes from its
``last.pt`` only if it was kept for the same setup (``study_run.json``); one of another setup
is refused in one line.

Runs execute ``--jobs`` at a time in forked worker processes (one torch thread each) that share
the graphs built once by the parent; every finished run is written to ``--out`` at once (JSON,
atomic; studies running at once into one ``--out`` keep each other's runs), and a rerun skips
the runs already there.

Examples (what docs/results.md reports; the fourth round: 400 normal training scenes, and
yield probes alone)::

    uv run python tools/interaction_study.py --steps 4000 --train-normal 400 --train-probes 400 \\
        --heldout-normal 80 --heldout-probes 100 --seeds 0 1 2 --jobs 2 \\
        --out docs/results_interaction/study4_normal400.json --markdown

    uv run python tools/interaction_study.py --families yield --train-normal 0 --heldout-normal 0 \\
        --train-probes 1600 --heldout-probes 100 --steps 4000 --seeds 0 1 2 --jobs 2 \\
        --out docs/results_interaction/yield_only_4000steps.json --markdown

    uv run python tools/interaction_study.py --out docs/results_interaction/study4_normal400.json \\
        --only-markdown

The fifth round (A2A closed at the start, a control that never uses A2A, A2A cut to the 8
nearest senders), added to a copy of the fourth round's JSON::

    cp docs/results_interaction/study4_normal400.json docs/results_interaction/study5.json
    uv run python tools/interaction_study.py --steps 4000 --train-normal 400 --train-probes 400 \\
        --heldout-normal 80 --heldout-probes 100 --seeds 0 1 2 --jobs 3 \\
        --runs full:a2a_closed full:a2a_none full:a2a_near8 \\
        --out docs/results_interaction/study5.json --markdown

The sixth round: every module now draws its initial weights from a stream named after it
(``sparmodel.model``), so the variants start alike; the three variants and the A2A cap again,
into a fresh JSON (the earlier rounds' runs started from other weights)::

    uv run python tools/interaction_study.py --steps 4000 --train-normal 400 --train-probes 400 \\
        --heldout-normal 80 --heldout-probes 100 --seeds 0 1 2 --jobs 2 \\
        --runs full AL+G12 AL+G2 full:a2a_near8 \\
        --out docs/results_interaction/study6.json --markdown

The sixth round's seeds 3-5 for the three variants (scored per outcome, weights kept), into a
copy of its JSON::

    cp docs/results_interaction/study6.json docs/results_interaction/study7.json
    uv run python tools/interaction_study.py --steps 4000 --train-normal 400 --train-probes 400 \\
        --heldout-normal 80 --heldout-probes 100 --seeds 3 4 5 --jobs 2 \\
        --runs full AL+G12 AL+G2 --out docs/results_interaction/study7.json \\
        --keep-runs runs/study7 --markdown

``--probe FIELD=VALUE`` changes every family's preset (diagnostics; e.g. ``distractors=0,0``
leaves the ego, the key agent and the SDC, so the ego hears two agents instead of 3-6).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np
from _study import mean_std, read_json, save_json, setup_lines
from womd_io import atomic_write_text, exit_with_parent

FAMILIES = ("queue", "yield", "crosswalk", "occluded_leader")
GROUPS = ("normal", *FAMILIES)
#: a probe's outcome: its key agent forces the reaction (``ProbeScene.interacts``) or not
OUTCOMES = ("reacts", "free")
#: the per-outcome groups scored next to the families (``"queue/reacts"``, ...)
OUTCOME_GROUPS = tuple(f"{f}/{o}" for f in FAMILIES for o in OUTCOMES)
RUNS = ("full", "AL+G12", "AL+G2")
#: the results JSON's collections that concurrent studies into one ``--out`` add to
MERGED = ("runs", "wall_s")
#: ModelConfig overrides of every run unless ``--model`` says otherwise (docs/results.md)
DEFAULT_MODEL = ("trajectory_param=bezier", "mode_scores=true")
DT = 0.1

# the split, built by the parent before the workers fork (they read it, never write it)
_DATA: dict[str, Any] = {}


# --------------------------------------------------------------------------- data


def probe_config(family: str, items: list[str]) -> Any:
    """The family's preset with ``--probe FIELD=VALUE`` overrides (ints, floats or
    comma-separated pairs of them, e.g. ``distractors=0,0``)."""
    from womd_io import ProbeConfig

    cfg = ProbeConfig.preset(family)
    fields = {f.name for f in dataclasses.fields(ProbeConfig)} - {"family"}
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or key not in fields:
            raise SystemExit(f"--probe {item!r}: expected FIELD=VALUE with a ProbeConfig field")
        old = getattr(cfg, key)
        if isinstance(old, tuple):
            out[key] = tuple(type(o)(v) for o, v in zip(old, value.split(","), strict=True))
        else:
            out[key] = type(old)(value)
    return dataclasses.replace(cfg, **out) if out else cfg


def build_split(args: argparse.Namespace) -> dict[str, Any]:
    """Scenarios, graphs and the group of every scene, training and held-out."""
    from scenegraph import GraphConfig, build_scene_graph
    from womd_io import SynthConfig, generate_probe, generate_scenario

    gcfg = GraphConfig.preset("paper")
    small = SynthConfig.preset("small")
    out: dict[str, Any] = {}
    for part, seed, n_normal, n_probe in (
        ("train", args.data_seed, args.train_normal, args.train_probes),
        ("heldout", args.data_seed + 1000, args.heldout_normal, args.heldout_probes),
    ):
        scns: list[Any] = []
        groups: list[str] = []
        probes: list[Any] = []
        for i in range(n_normal):
            scns.append(generate_scenario(seed, small, index=i))
            groups.append("normal")
            probes.append(None)
        for fam in args.families:
            cfg = probe_config(fam, getattr(args, "probe", None) or [])
            for i in range(n_probe):
                p = generate_probe(seed, cfg, i)
                scns.append(p.scenario)
                groups.append(fam)
                probes.append(p)
        out[part] = {
            "scenarios": scns,
            "groups": groups,
            "probes": probes,
            "graphs": [build_scene_graph(s, gcfg) for s in scns],
        }
    return out


def _without(graphs: list[Any], relation: str) -> list[Any]:
    """The graphs with no edge of ``relation`` (its stage then passes its input on)."""
    from scenegraph import keep_edges

    return [keep_edges(g, relation, np.zeros(0, dtype=np.int64)) for g in graphs]


def _nearest_a2a(graphs: list[Any], k: int) -> list[Any]:
    """The graphs with each agent's A2A senders cut to its ``k`` nearest (what
    ``GraphConfig(a2a_max_senders=k)`` builds: :func:`scenegraph.nearest_senders`)."""
    from scenegraph import nearest_senders

    return [nearest_senders(g, "A2A", k) for g in graphs]


# --------------------------------------------------------------------------- scoring


def _subset(preds: Any, keep: set[str]) -> Any:
    from sparmodel import Predictions

    idx = [k for k, s in enumerate(preds.scenario_id) if s in keep]
    return Predictions(
        scenario_id=tuple(preds.scenario_id[k] for k in idx),
        object_id=preds.object_id[idx],
        trajectories=preds.trajectories[idx],
        scores=preds.scores[idx],
        steps=preds.steps,
    )


def score(preds: Any, part: dict[str, Any], top1: bool = False) -> dict[str, Any]:
    """minADE / minFDE / miss rate at 8 s per group and overall (type-averaged, WOMD); with
    ``top1`` also the ADE / FDE / miss rate of the highest-scored mode (``top1_*``)."""
    from sparmodel import evaluate_predictions

    out: dict[str, Any] = {}
    scns = part["scenarios"]
    labels = [_labels(g, p) for g, p in zip(part["groups"], part.get("probes")
                                               or [None] * len(scns), strict=True)]  # fmt: skip
    for name in (*GROUPS, *OUTCOME_GROUPS, "overall"):
        keep = {s.scenario_id for s, lab in zip(scns, labels, strict=True) if name in lab}
        if not keep:
            continue
        mm = evaluate_predictions(_subset(preds, keep), [s for s in scns if s.scenario_id in keep],
                                  with_map=False)  # fmt: skip
        r8 = next(r for r in mm.by_horizon if r.horizon_s == 8)
        out[name] = {"min_ade": r8.min_ade, "min_fde": r8.min_fde, "miss_rate": r8.miss_rate,
                     "objects": r8.num_objects}  # fmt: skip
        if top1 and preds.num_modes > 1:
            one = evaluate_predictions(_top1(_subset(preds, keep)),
                                       [s for s in scns if s.scenario_id in keep],
                                       with_map=False)  # fmt: skip
            t8 = next(r for r in one.by_horizon if r.horizon_s == 8)
            out[name].update(top1_ade=t8.min_ade, top1_fde=t8.min_fde, top1_miss_rate=t8.miss_rate)
    return out


def _labels(group: str, probe: Any) -> tuple[str, ...]:
    """The groups a scene is scored in: its own, its outcome's (probes), and ``overall``."""
    if probe is None:
        return (group, "overall")
    return (group, f"{group}/{OUTCOMES[0] if probe.interacts else OUTCOMES[1]}", "overall")


def _top1(preds: Any) -> Any:
    """The highest-scored mode of every object (``sparmodel.metrics.top_modes``)."""
    from sparmodel import Predictions, top_modes

    traj, scores = top_modes(preds.trajectories, preds.scores, 1)
    return Predictions(scenario_id=preds.scenario_id, object_id=preds.object_id,
                       trajectories=traj, scores=scores.astype(np.float32),
                       steps=preds.steps)  # fmt: skip


def _ids(part: dict[str, Any], pick: Any) -> set[str]:
    return {
        s.scenario_id for s, g in zip(part["scenarios"], part["groups"], strict=True) if pick(g)
    }


def _gt_tracks(part: dict[str, Any], preds: Any) -> tuple[np.ndarray, np.ndarray]:
    """Ground truth ``[K, 81, 2]`` (current + 80 future, global) and validity of the
    predicted objects."""
    by_id = {s.scenario_id: s for s in part["scenarios"]}
    xy = np.zeros((len(preds.scenario_id), 81, 2))
    valid = np.zeros((len(preds.scenario_id), 81), bool)
    for k, (sid, oid) in enumerate(zip(preds.scenario_id, preds.object_id, strict=True)):
        s = by_id[sid]
        t = int(np.flatnonzero(s.tracks.object_id == oid)[0])
        cur = s.current_time_index
        xy[k] = s.tracks.xy()[t, cur : cur + 81]
        valid[k] = s.tracks.valid[t, cur : cur + 81]
    return xy, valid


def smoothness(preds: Any, part: dict[str, Any]) -> dict[str, float]:
    """Mean |jerk| (m/s^3) of the predicted modes and of the ground truth (where four
    consecutive states are valid), and the mean pairwise distance of the endpoints (m)."""
    gt, valid = _gt_tracks(part, preds)
    traj = preds.trajectories  # [K, M, 80, 2]
    full = np.concatenate([np.broadcast_to(gt[:, None, :1], (*traj.shape[:2], 1, 2)), traj], 2)
    jerk_pred = np.linalg.norm(np.diff(full, 3, axis=2), axis=-1) / DT**3
    jerk_gt = np.linalg.norm(np.diff(gt, 3, axis=1), axis=-1) / DT**3
    ok = valid[:, 3:] & valid[:, 2:-1] & valid[:, 1:-2] & valid[:, :-3]
    end = traj[:, :, -1]  # [K, M, 2]
    pair = np.linalg.norm(end[:, :, None] - end[:, None, :], axis=-1)
    m = end.shape[1]
    return {
        "jerk_pred": float(jerk_pred.mean()),
        "jerk_gt": float(jerk_gt[ok].mean()),
        "endpoint_spread": float(pair.sum((1, 2)).mean() / (m * (m - 1))) if m > 1 else math.nan,
    }


def attribution(model: Any, part: dict[str, Any]) -> dict[str, dict[str, float]]:
    """Per probe family: mean share of the gradient norm of the probe agent's mean endpoint
    w.r.t. the agent inputs (history, size) on the key agent, the probe agent and the rest
    (one scene at a time; an occluded key agent reaches the probe agent through TiL only)."""
    from sparmodel import Blocking, GraphBatch

    model.blocking = Blocking.preset("none")
    out: dict[str, dict[str, float]] = {}
    for fam in FAMILIES:
        shares: list[list[float]] = []
        for g, p, grp in zip(part["graphs"], part["probes"], part["groups"], strict=True):
            if grp != fam:
                continue
            b = GraphBatch.from_graph(g)
            hist = b.agents.history.clone().requires_grad_(True)
            static = b.agents.static.clone().requires_grad_(True)
            b = dataclasses.replace(b, agents=b.agents.replace(history=hist, static=static))
            track = g.agents.track_index
            ego = int(np.flatnonzero(track == p.ego)[0])
            key = np.flatnonzero(track == p.key_agent)
            model(b).trajectories[ego, :, -1].mean(0).norm().backward()
            assert hist.grad is not None and static.grad is not None
            norm = (hist.grad.flatten(1).norm(dim=1) ** 2 + static.grad.norm(dim=1) ** 2).sqrt()
            total = float(norm.sum()) or 1.0
            k = float(norm[int(key[0])]) if key.size else 0.0
            own = float(norm[ego])
            shares.append([k / total, own / total, (total - k - own) / total])
        if not shares:
            continue
        a = np.asarray(shares)
        out[fam] = {"key": float(a[:, 0].mean()), "own": float(a[:, 1].mean()),
                    "others": float(a[:, 2].mean())}  # fmt: skip
    model.blocking = None
    return out


def oracle_and_cv(part: dict[str, Any], probe: list[str] | None = None) -> dict[str, Any]:
    """Constant velocity per group, and each probe family's oracle (one mode)."""
    from sparmodel import STEPS_10HZ, Predictions, constant_velocity_predictions
    from womd_io import probe_oracle

    cv = score(constant_velocity_predictions(part["scenarios"]), part)
    rows = [(p, s) for p, s in zip(part["probes"], part["scenarios"], strict=True) if p]
    traj = np.stack([probe_oracle(p, probe_config(p.family.value, probe or [])) for p, _ in rows])
    oracle = Predictions(
        scenario_id=tuple(s.scenario_id for _, s in rows),
        object_id=np.array([s.tracks.object_id[p.ego] for p, s in rows], np.int64),
        trajectories=traj[:, None], scores=np.ones((len(rows), 1), np.float32),
        steps=np.asarray(STEPS_10HZ, np.int16),
    )  # fmt: skip
    probe_part = {k: [v for v, p in zip(part[k], part["probes"], strict=True) if p]
                  for k in ("scenarios", "groups", "probes")}  # fmt: skip
    orc = score(oracle, probe_part)
    return {"cv": cv, "oracle": {k: v for k, v in orc.items() if k != "overall"}}


# --------------------------------------------------------------------------- runs


def run_key(run: str, seed: int) -> str:
    return f"{run}|seed={seed}"


#: run-name options after the variant (``full:bezier``, ``full:linear`` ...) -> ModelConfig fields
RUN_OPTIONS: dict[str, dict[str, Any]] = {
    "bezier": {"trajectory_param": "bezier"},
    "positions": {"trajectory_param": "positions"},
    "mlp": {"message": "mlp"},
    "linear": {"message": "linear"},
    "scores": {"mode_scores": True},
    "noscores": {"mode_scores": False},
    "a2a_closed": {"a2a_closed_init": True},
}


#: run-name options that change the training graphs, not the model: ``full:a2a_half`` trains on
#: graphs whose A2A edges are removed from every other training scene (a fixed half of each
#: family), so that the same-lane agents of those scenes reach the ego through TiL only;
#: ``full:a2a_none`` removes them from every training scene (a control: the A2A layers are built,
#: drawing the same random numbers as ``full``, but never receive a message or a gradient; score
#: it by its ``ablate["no_A2A"]`` entry, where the held-out scenes have no A2A edges either)
TRAIN_OPTIONS = ("a2a_half", "a2a_none")
#: run-name option that changes the training *and* held-out graphs: ``full:a2a_near8`` keeps
#: only each agent's 8 nearest A2A senders (any ``a2a_near<k>``); the paper preset's A2A is
#: nearly complete on the ``small`` scenes (44 senders per visible agent of 46)
GRAPH_OPTION_PREFIX = "a2a_near"


def _a2a_cap(run: str) -> int | None:
    """``k`` of an ``a2a_near<k>`` option of ``run``, or ``None``."""
    for opt in _run_options(run):
        if opt.startswith(GRAPH_OPTION_PREFIX):
            return int(opt[len(GRAPH_OPTION_PREFIX) :])
    return None


def check_run(run: str) -> None:
    """Refuse (one line, exit 1) a run name with an unknown variant or option, before any work."""
    variant = run.partition(":")[0]
    if variant not in RUNS:
        raise SystemExit(f"--runs {run!r}: unknown variant {variant!r} (choose from {RUNS})")
    for opt in _run_options(run):
        cap = opt[len(GRAPH_OPTION_PREFIX) :] if opt.startswith(GRAPH_OPTION_PREFIX) else None
        if cap is not None and not (cap.isdigit() and int(cap) > 0):
            raise SystemExit(f"--runs {run!r}: {opt!r} needs a positive k ({GRAPH_OPTION_PREFIX}8)")
        if cap is None and opt not in RUN_OPTIONS and opt not in TRAIN_OPTIONS:
            raise SystemExit(f"--runs {run!r}: unknown option {opt!r}")


def run_graphs(run: str, graphs: list[Any]) -> list[Any]:
    """Graphs as ``run`` sees them (train and held-out): with its ``a2a_near<k>`` cap."""
    k = _a2a_cap(run)
    return graphs if k is None else _nearest_a2a(graphs, k)


def parse_overrides(items: list[str]) -> dict[str, Any]:
    """``["message=mlp", "mode_scores=true"]`` -> ModelConfig overrides (typed by the field)."""
    import dataclasses as dc

    from sparmodel import ModelConfig

    types = {f.name: f.type for f in dc.fields(ModelConfig)}
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or key not in types:
            raise SystemExit(f"--model {item!r}: expected FIELD=VALUE with a ModelConfig field")
        kind = str(types[key])
        if kind == "bool":
            out[key] = value.lower() in ("1", "true", "yes")
        elif kind == "int":
            out[key] = int(value)
        elif kind == "float":
            out[key] = float(value)
        else:
            out[key] = value
    return out


def _model_fields(run: str, overrides: dict[str, Any]) -> tuple[str, dict[str, Any]]:
    """``variant[:option[+option]]`` -> (variant, ModelConfig fields): the study's ``--model``
    overrides, then the run's options (:data:`RUN_OPTIONS`)."""
    variant = run.partition(":")[0]
    fields = dict(overrides)
    for opt in _run_options(run):
        if opt not in TRAIN_OPTIONS and not opt.startswith(GRAPH_OPTION_PREFIX):
            fields.update(RUN_OPTIONS[opt])
    return variant, fields


def _run_options(run: str) -> list[str]:
    """``"full:bezier+a2a_half"`` -> ``["bezier", "a2a_half"]``."""
    return [opt for opt in run.partition(":")[2].split("+") if opt]


def training_graphs(run: str, graphs: list[Any]) -> list[Any]:
    """The training graphs of ``run``: as built, or with :data:`TRAIN_OPTIONS` applied."""
    options = _run_options(run)
    if "a2a_none" in options:
        return _without(graphs, "A2A")
    if "a2a_half" not in options:
        return graphs
    cut = _without(graphs[1::2], "A2A")
    return [cut[i // 2] if i % 2 else g for i, g in enumerate(graphs)]


def _model_config(run: str, preset: str, overrides: dict[str, Any]) -> Any:
    from sparmodel import ModelConfig

    variant, fields = _model_fields(run, overrides)
    return ModelConfig.preset(preset, variant=variant, **fields)


def run_folder(keep: Path, run: str, seed: int) -> Path:
    """Where ``--keep-runs`` keeps a run's training folder (``last.pt`` holds its weights)."""
    return keep / f"{run.replace(':', '_').replace('+', '_')}_seed{seed}"


#: what a kept run folder was trained for (a folder of another study is never resumed)
RUN_MARKER = "study_run.json"


def claim_run_folder(keep: Path, run: str, seed: int, setup: dict[str, Any]) -> Path:
    """Create (or reuse) the kept folder of ``run`` / ``seed``; SystemExit (one line) when it
    was kept for another study setup, whose ``last.pt`` must not be resumed."""
    folder = run_folder(keep, run, seed)
    marker = folder / RUN_MARKER
    text = json.dumps(setup, sort_keys=True, default=str) + "\n"
    if marker.exists() and marker.read_text() != text:
        raise SystemExit(f"--keep-runs: {folder} holds a run of another setup ({marker}); "
                         "use another DIR")  # fmt: skip
    folder.mkdir(parents=True, exist_ok=True)
    if not marker.exists():
        atomic_write_text(marker, text, fsync=False)  # a killed study leaves it whole or absent
    return folder


def _train(
    run: str, seed: int, steps: int, batch: int, lr: float, preset: str,
    overrides: dict[str, Any], keep: Path | None = None, target_weight: float = 1.0,
) -> Any:  # fmt: skip
    """``sparmodel.train`` (the demo's CPU recipe) for ``steps`` steps on the training graphs
    in memory, in a temporary run folder or, with ``keep``, in :func:`run_folder` (kept; a
    folder that holds ``last.pt``, e.g. of a killed study, resumes from it, bit-exact);
    returns (model in eval mode, history of the steps run here, ``sparmodel.TrainResult``)."""
    import contextlib
    import tempfile

    from sparmodel import SceneDataset, TrainConfig, TrainHistory, train

    variant, fields = _model_fields(run, overrides)
    hist = TrainHistory()
    folder: contextlib.AbstractContextManager[Any] = (
        contextlib.nullcontext(str(run_folder(keep, run, seed))) if keep is not None
        else tempfile.TemporaryDirectory(prefix="interaction_study_")
    )  # fmt: skip
    with folder as tmp:
        cfg = TrainConfig.cpu_budget(
            "in-memory", tmp, preset=preset, variant=variant, model_overrides=fields,
            max_steps=steps, batch_scenes=batch, lr=lr, seed=seed, target_weight=target_weight,
            resume=(Path(tmp) / "last.pt").exists(),
        )  # fmt: skip
        graphs = training_graphs(run, run_graphs(run, _DATA["train"]["graphs"]))
        result = train(cfg, SceneDataset(graphs), on_step=hist.on_step)
    return result.model.eval(), hist, result


def train_and_score(
    run: str, seed: int, steps: int, batch: int, lr: float, preset: str,
    overrides: dict[str, Any], keep: Path | None = None, target_weight: float = 1.0,
) -> dict:  # fmt: skip
    """One run (in a worker): train, score, ablate, attribute, smoothness."""
    import torch
    from sparmodel import predict_all

    torch.set_num_threads(1)
    he = {**_DATA["heldout"], "graphs": run_graphs(run, _DATA["heldout"]["graphs"])}
    t0 = time.perf_counter()
    model, hist, result = _train(
        run, seed, steps, batch, lr, preset, overrides, keep, target_weight
    )
    train_s = time.perf_counter() - t0
    if len(hist.step) < result.global_step:  # resumed: the run's own clock spans the sessions
        train_s = result.train_time_s
    preds = predict_all(model, he["graphs"], 8)
    rec: dict[str, Any] = {
        "run": run, "seed": seed, "steps": result.global_step, "epochs": hist.epochs,
        "model": model.config.to_dict(), "train_s": train_s,
        "final_loss": float(np.mean(hist.loss[-20:])) if hist.loss else None,
        "metrics": score(preds, he, top1=model.config.mode_scores),
        "smoothness": {name: smoothness(_subset(preds, ids), he) for name, ids in (
            ("normal", _ids(he, lambda g: g == "normal")),
            ("probes", _ids(he, lambda g: g != "normal"))) if ids},
    }  # fmt: skip
    cfg = model.config
    ablate = {}
    if cfg.use_a2a:
        ablate["no_A2A"] = score(predict_all(model, _without(he["graphs"], "A2A"), 8), he,
                                 top1=cfg.mode_scores)  # fmt: skip
    if cfg.use_til:
        ablate["no_TiL"] = score(predict_all(model, _without(he["graphs"], "A2L"), 8), he,
                                 top1=cfg.mode_scores)  # fmt: skip
    rec["ablate"] = ablate
    rec["attribution"] = attribution(model, he)
    return rec


# --------------------------------------------------------------------------- io


def _load(path: Path) -> dict[str, Any]:
    if path.exists():
        return read_json(path, "--out")
    return {"runs": {}, "reference": None, "setup": {}}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--train-normal", type=int, default=40, help="normal training scenes")
    ap.add_argument("--train-probes", type=int, default=400, help="training scenes per family")
    ap.add_argument("--heldout-normal", type=int, default=40)
    ap.add_argument("--heldout-probes", type=int, default=40, help="held-out scenes per family")
    ap.add_argument("--data-seed", type=int, default=0)
    ap.add_argument("--steps", type=int, default=400, help="optimiser steps per run (all runs)")
    ap.add_argument("--batch-scenes", type=int, default=8)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--target-weight", type=float, default=1.0,
                    help="loss weight of the tracks_to_predict agents (every probe's ego; up "
                    "to 8 per normal scene) against 1 for the other agents (TrainConfig)")  # fmt: skip
    ap.add_argument("--preset", default="cpu-small", help="ModelConfig preset")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument(
        "--runs",
        nargs="+",
        default=list(RUNS),
        help="VARIANT[:OPTION[+OPTION]] with options "
        + ", ".join((*RUN_OPTIONS, *TRAIN_OPTIONS, f"{GRAPH_OPTION_PREFIX}<k>"))
        + f" (default: {' '.join(RUNS)})",
    )
    ap.add_argument("--model", nargs="*", default=list(DEFAULT_MODEL), metavar="FIELD=VALUE",
                    help="ModelConfig overrides of every run (default: "
                    f"{' '.join(DEFAULT_MODEL)}; none: --model with no value)")  # fmt: skip
    ap.add_argument("--families", nargs="+", default=list(FAMILIES), choices=list(FAMILIES),
                    help="probe families in the split (e.g. one family alone, with "
                    "--train-normal 0 --heldout-normal 0)")  # fmt: skip
    ap.add_argument("--probe", nargs="*", default=[], metavar="FIELD=VALUE",
                    help="ProbeConfig overrides of every family's preset (diagnostics, e.g. "
                    "distractors=0,0: no vehicles besides the ego, the key agent and the SDC)")  # fmt: skip
    ap.add_argument("--jobs", type=int, default=2, help="runs in parallel (one thread each)")
    ap.add_argument("--out", type=Path, default=Path("docs/results_interaction/study.json"))
    ap.add_argument("--keep-runs", type=Path, default=None, metavar="DIR",
                    help="keep each run's training folder in DIR/<run>_seed<k> (its last.pt "
                    "loads with sparmodel.load_model; diagnostics)")  # fmt: skip
    ap.add_argument("--markdown", action="store_true", help="print the result tables")
    ap.add_argument("--only-markdown", action="store_true", help="print tables, train nothing")
    ap.add_argument("--against", type=Path, default=None, metavar="JSON",
                    help="with --only-markdown: also each run against the same run and seed "
                    "of this other study JSON (e.g. another recipe)")  # fmt: skip
    args = ap.parse_args(argv)

    data = _load(args.out)
    if args.only_markdown:
        if args.against is not None and not args.against.is_file():
            raise SystemExit(f"--against: no study JSON at {args.against}")
        other = read_json(args.against, "--against") if args.against is not None else None
        print(markdown(data))
        if other is not None:
            print("\n".join(against_lines(data, other, args.against.name)))
        return 0
    setup = {k: getattr(args, k) for k in ("train_normal", "train_probes", "heldout_normal",
             "heldout_probes", "data_seed", "steps", "batch_scenes", "lr", "preset")}  # fmt: skip
    if args.families != list(FAMILIES):
        setup["families"] = args.families
    if args.probe:
        setup["probe"] = args.probe
    if not args.target_weight > 0:
        raise SystemExit(f"--target-weight must be > 0, got {args.target_weight}")
    if args.target_weight != 1.0:  # absent from the setups of the earlier rounds
        setup["target_weight"] = args.target_weight
    for run in args.runs:
        check_run(run)
    overrides = parse_overrides(args.model)
    for run in args.runs:
        _model_config(run, args.preset, overrides)  # a bad run name fails before any work
    if overrides:
        setup["model"] = overrides
    if data.get("setup") and data["setup"] != setup:
        print(f"{args.out} holds runs of another setup; use another --out", file=sys.stderr)
        return 2
    data["setup"] = setup
    import torch

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    _DATA.update(build_split(args))
    print(f"data + graphs: {time.perf_counter() - t0:.0f} s", flush=True)
    ref = data.get("reference")
    if ref is None or not any(g in ref["cv"] for g in OUTCOME_GROUPS):  # older JSON: add them
        data["reference"] = oracle_and_cv(_DATA["heldout"], args.probe)
        save_json(args.out, data, merge=MERGED)
    # the three variants first (seed by seed), the decoder option last
    variants = [r for r in args.runs if ":" not in r]
    options = [r for r in args.runs if ":" in r]
    todo = [(r, s) for group in (variants, options) for s in args.seeds for r in group
            if run_key(r, s) not in data["runs"]]  # fmt: skip
    if args.keep_runs is not None:
        for r, s in todo:
            claim_run_folder(args.keep_runs, r, s, {**setup, "run": r, "seed": s})
    t_all = time.perf_counter()
    # a worker ends with the study (kill -9 included) instead of training on into --keep-runs
    with ProcessPoolExecutor(max_workers=args.jobs, mp_context=get_context("fork"),
                             initializer=exit_with_parent, initargs=(os.getpid(),)) as pool:  # fmt: skip
        futs = {
            pool.submit(train_and_score, r, s, args.steps, args.batch_scenes, args.lr,
                        args.preset, overrides, args.keep_runs, args.target_weight): (r, s)
            for r, s in todo
        }  # fmt: skip
        for k, fut in enumerate(as_completed(futs)):
            r, s = futs[fut]
            rec = fut.result()
            data["runs"][run_key(r, s)] = rec
            save_json(args.out, data, merge=MERGED)
            m = rec["metrics"]
            groups = " ".join(f"{g} {v['min_fde']:.3f}" for g, v in m.items())
            print(f"[{k + 1}/{len(todo)}] {run_key(r, s)}: minFDE@8s {groups} "
                  f"({rec['train_s']:.0f} s, {time.perf_counter() - t_all:.0f} s total)",
                  flush=True)  # fmt: skip
    data.setdefault("wall_s", {})[time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())] = (
        time.perf_counter() - t0
    )
    save_json(args.out, data, merge=MERGED)
    if args.markdown:
        print(markdown(data))
    return 0


# --------------------------------------------------------------------------- tables


def columns(data: dict[str, Any]) -> tuple[str, ...]:
    """The table columns of a study JSON: the groups it scores (:data:`GROUPS`), then overall."""
    ref = data.get("reference") or {}
    present = set(ref["cv"]) if ref else {c for x in data.get("runs", {}).values()
                                          for c in x["metrics"]}  # fmt: skip
    return tuple(c for c in (*GROUPS, "overall") if c in present)


def markdown(data: dict[str, Any]) -> str:
    """The result tables of a study JSON."""
    runs = list(data.get("runs", {}).values())
    ref = data.get("reference") or {}
    lines: list[str] = []
    # the variants in the paper's order, then the other run names
    names = [r for r in ("full", "AL+G12", "AL+G2") if any(x["run"] == r for x in runs)]
    names += sorted({x["run"] for x in runs} - set(names))
    top1 = any("top1_fde" in x["metrics"].get("overall", {}) for x in runs)
    cols = columns(data)
    fams = tuple(c for c in FAMILIES if c in cols)
    tables = [("min_fde", "minFDE@8s (m)"), ("miss_rate", "miss rate @8s")]
    if top1:
        tables += [("top1_fde", "most likely mode (top-1) FDE@8s (m)"),
                   ("top1_miss_rate", "most likely mode (top-1) miss rate @8s")]  # fmt: skip
    for metric, title in tables:
        lines += [f"### {title}, mean ± sample std over seeds", "",
                  "| predictor | seeds | " + " | ".join(cols) + " |", "|---|---|" + "---|" * len(cols)]  # fmt: skip
        if ref:
            cv = ref["cv"]
            base = metric.replace("top1_fde", "min_fde").replace("top1_", "")
            lines.append(
                "| constant velocity | - | " + " | ".join(f"{cv[c][base]:.3f}" for c in cols) + " |"
            )
            orc = ref["oracle"]
            base = metric.replace("top1_fde", "min_fde").replace("top1_", "")
            lines.append("| probe oracle (1 mode) | - | " + " | ".join(
                f"{orc[c][base]:.3f}" if c in orc else "-" for c in cols) + " |")  # fmt: skip
        for r in names:
            sel = [x for x in runs if x["run"] == r and metric in x["metrics"]["overall"]]
            if sel:
                seeds = ",".join(str(x["seed"]) for x in sorted(sel, key=lambda x: x["seed"]))
                cells = [mean_std([x["metrics"][c][metric] for x in sel]) for c in cols]
                lines.append(f"| {r} | {seeds} | " + " | ".join(cells) + " |")
        lines.append("")
    if ref:
        lines.append("Objects per column: " + ", ".join(
            f"{c} {ref['cv'][c]['objects']}" for c in cols) + ".")  # fmt: skip
        lines.append("")
    lines += outcome_lines(runs, names, ref, fams)
    lines += ["### Messages removed at inference (minFDE@8s, m; mean over seeds)", "",
              "| model | removed | " + " | ".join(cols) + " |", "|---|---|" + "---|" * len(cols)]  # fmt: skip
    for r in names:
        sel = [x for x in runs if x["run"] == r]
        if not sel:
            continue
        for key in ("min_fde", "top1_fde") if top1 else ("min_fde",):
            if key not in sel[0]["metrics"]["overall"]:
                continue
            tag = "" if key == "min_fde" else " (top-1)"

            def cell(m: dict[str, Any], c: str, key: str = key) -> float:
                return m[c][key]

            lines.append(f"| {r}{tag} | nothing | " + " | ".join(
                mean_std([cell(x["metrics"], c) for x in sel]) for c in cols) + " |")  # fmt: skip
            for name in ("no_A2A", "no_TiL"):
                if name in sel[0]["ablate"]:
                    lines.append(f"| {r}{tag} | {name[3:]} | " + " | ".join(
                        mean_std([cell(x["ablate"][name], c) for x in sel]) for c in cols) + " |")  # fmt: skip
    lines.append("")
    lines += ["### Gradient attribution of the probe agent's endpoint (share of the gradient norm "
              "on the key agent / own inputs; mean over seeds)", "",
              "| model | " + " | ".join(fams) + " |", "|---|" + "---|" * len(fams)]  # fmt: skip
    for r in names:
        sel = [x for x in runs if x["run"] == r]
        if sel:
            cells = []
            for f in fams:
                k = np.mean([x["attribution"][f]["key"] for x in sel])
                o = np.mean([x["attribution"][f]["own"] for x in sel])
                cells.append(f"{k:.3f} / {o:.3f}")
            lines.append(f"| {r} | " + " | ".join(cells) + " |")
    lines.append("")
    lines += ["### Smoothness and diversity (held-out; normal scenes / probe scenes)", "",
              "| model | minFDE@8s overall | mean abs jerk, modes (m/s³) | ground truth (m/s³) "
              "| endpoint spread (m) | train s |", "|---|---|---|---|---|---|"]  # fmt: skip
    for r in names:
        sel = [x for x in runs if x["run"] == r]
        if sel:

            def both(key: str, sel: list[dict[str, Any]] = sel) -> str:
                return " / ".join(mean_std([x["smoothness"][g][key] for x in sel
                                       if g in x["smoothness"]]) for g in ("normal", "probes"))  # fmt: skip

            lines.append(
                f"| {r} | {mean_std([x['metrics']['overall']['min_fde'] for x in sel])} | "
                f"{both('jerk_pred')} | {both('jerk_gt')} | {both('endpoint_spread')} | "
                f"{np.mean([x['train_s'] for x in sel]):.0f} |"
            )
    lines.append("")
    per_seed = sorted({x["seed"] for x in runs})
    if per_seed:
        lines += [f"Per seed minFDE@8s (m), {' / '.join((*fams, 'overall'))}:", "",
                  "| seed | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]  # fmt: skip
        for s in per_seed:
            row = []
            for r in names:
                m = [x for x in runs if x["run"] == r and x["seed"] == s]
                row.append(" / ".join(f"{m[0]['metrics'][c]['min_fde']:.2f}"
                                      for c in (*fams, "overall")) if m else "-")  # fmt: skip
            lines.append(f"| {s} | " + " | ".join(row) + " |")
        lines.append("")
    lines += paired_gaps(runs, cols)
    lines += setup_lines(data)
    return "\n".join(lines)


def outcome_lines(
    runs: list[dict[str, Any]], names: list[str], ref: dict[str, Any], fams: tuple[str, ...]
) -> list[str]:
    """Table lines: per probe family, minFDE@8s (mean over seeds) on the scenes whose key agent
    forces the reaction / does not (:data:`OUTCOMES`), for the references, every run, its
    most likely mode and its runs with messages removed; runs scored before the split are left
    out."""
    have = [x for x in runs if any(g in x["metrics"] for g in OUTCOME_GROUPS)]
    if not have or not fams:
        return []
    lines = ["### By outcome: minFDE@8s (m) where the key agent forces the reaction / where it "
             "does not, mean over seeds", "",
             "| predictor | seeds | " + " | ".join(fams) + " |", "|---|---|" + "---|" * len(fams)]  # fmt: skip

    def cells(metrics: list[dict[str, Any]], key: str) -> str:
        return " | ".join(" / ".join(
            f"{np.mean([m[f'{f}/{o}'][key] for m in metrics]):.2f}" if all(
                f"{f}/{o}" in m for m in metrics) else "-" for o in OUTCOMES)
            for f in fams)  # fmt: skip

    for label, src in (("constant velocity", "cv"), ("probe oracle (1 mode)", "oracle")):
        if ref and any(g in ref.get(src, {}) for g in OUTCOME_GROUPS):
            lines.append(f"| {label} | - | {cells([ref[src]], 'min_fde')} |")
    for r in names:
        sel = sorted((x for x in have if x["run"] == r), key=lambda x: x["seed"])
        if not sel:
            continue
        seeds = ",".join(str(x["seed"]) for x in sel)
        lines.append(f"| {r} | {seeds} | {cells([x['metrics'] for x in sel], 'min_fde')} |")
        if "top1_fde" in sel[0]["metrics"]["overall"]:
            lines.append(f"| {r} (top-1) | {seeds} | "
                         f"{cells([x['metrics'] for x in sel], 'top1_fde')} |")  # fmt: skip
        for name in ("no_A2A", "no_TiL"):
            if name in sel[0]["ablate"]:
                lines.append(f"| {r}, {name[3:]} removed | {seeds} | "
                             f"{cells([x['ablate'][name] for x in sel], 'min_fde')} |")  # fmt: skip
    return [*lines, ""]


#: the variant pairs whose per-seed differences the targets of issue 13 are about
PAIRS = (("AL+G12", "AL+G2"), ("full", "AL+G12"), ("full", "AL+G2"))


def paired_gaps(runs: list[dict[str, Any]], cols: tuple[str, ...]) -> list[str]:
    """Table lines: per variant pair (:data:`PAIRS`, then every optioned run such as
    ``full:a2a_near8`` against each plain variant) and column, the mean over the common seeds
    of ``minFDE(a) - minFDE(b)`` (m), relative to ``b``'s mean, and each seed's gap. Paired by
    seed (same data and batch order; the same initial weights only for the modules both build
    before their first difference, see docs/results.md, fifth round)."""
    fde = {(x["run"], x["seed"]): x["metrics"] for x in runs}
    optioned = sorted({r for r, _ in fde if ":" in r})
    lines = ["Paired by seed, minFDE@8s difference (m; relative to the second; each seed's gap):",
             "", "| pair | seeds | " + " | ".join(cols) + " |", "|---|---|" + "---|" * len(cols)]  # fmt: skip
    header = len(lines)
    for a, b in (*PAIRS, *((o, v) for o in optioned for v in RUNS)):
        row = _gap_row(f"{a} - {b}", _by_seed(fde, a), _by_seed(fde, b), cols)
        lines += [row] if row else []
    return [*lines, ""] if len(lines) > header else []


def _by_seed(fde: dict[tuple[str, int], Any], run: str) -> dict[int, Any]:
    return {s: m for (r, s), m in fde.items() if r == run}


def _gap_row(label: str, a: dict[int, Any], b: dict[int, Any], cols: tuple[str, ...]) -> str:
    """One table row of per-seed minFDE@8s gaps ``a - b`` over the seeds both have ("" if
    none): the mean (m), relative to ``b``'s mean, and each seed's gap."""
    seeds = sorted(set(a) & set(b))
    if not seeds:
        return ""
    cells = []
    for c in cols:
        gap = np.array([a[s][c]["min_fde"] - b[s][c]["min_fde"] for s in seeds])
        ref = np.mean([b[s][c]["min_fde"] for s in seeds])
        each = " ".join(f"{g:+.2f}" for g in gap)
        cells.append(f"{gap.mean():+.3f} ({100 * gap.mean() / ref:+.1f} %) [{each}]")
    return f"| {label} | {','.join(map(str, seeds))} | " + " | ".join(cells) + " |"


def against_lines(data: dict[str, Any], other: dict[str, Any], name: str) -> list[str]:
    """Table lines: every run of ``data`` against the same run of another study ``other``
    (e.g. the same variants trained with another recipe), paired by seed, minFDE@8s gaps."""
    mine = {(x["run"], x["seed"]): x["metrics"] for x in data.get("runs", {}).values()}
    theirs = {(x["run"], x["seed"]): x["metrics"] for x in other.get("runs", {}).values()}
    cols = columns(data)
    lines = [f"Paired by seed against {name}, minFDE@8s difference (m; relative to {name}; "
             "each seed's gap):", "", "| run | seeds | " + " | ".join(cols) + " |",
             "|---|---|" + "---|" * len(cols)]  # fmt: skip
    header = len(lines)
    for run in (*RUNS, *sorted({r for r, _ in mine} - set(RUNS))):
        row = _gap_row(run, _by_seed(mine, run), _by_seed(theirs, run), cols)
        lines += [row] if row else []
    return [*lines, ""] if len(lines) > header else []


if __name__ == "__main__":
    raise SystemExit(main())
