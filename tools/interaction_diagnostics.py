"""Diagnostics of the interaction probes: is the probe solvable from the graph, and how fast?

Four checks (issue 13, docs/results.md "Diagnostics" and the seventh round):

* ``edges``: for a few probe scenes, the A2A edges that arrive at the ego (source track,
  ``[dx, dy, cos, sin]`` in the ego's frame), the key agent's last history rows (its own frame)
  and the lanes through which TiL could carry it (the key agent's A2L lanes that are also the
  ego's L2A lanes);
* ``hedge``: the best-of-six error of a predictor that never looks at another agent: six
  fixed fractions ``r_k`` of the constant-speed distance (1-D k-means of the training egos'
  travelled distance over ``speed * 8 s``), placed on the ego's lane path (which the map gives
  every variant); what best-of-six scoring grants without any interaction; and the same with
  one mode (the median fraction);
* ``mlp``: an upper bound of learnability at a CPU budget. A small MLP is trained on hand-made
  features read from the built graph, with the model's own loss (best of six, smooth L1, plus
  mode scores) and batch size, for ``--steps`` steps, once with the ego's own state only
  (speed) and once with the key agent's relative state added (relative position and heading
  from the ego<-key A2A edge or, when the key agent is occluded, from its last seen pose; its
  speed; steps since it was seen). Reported: held-out endpoint error at 8 s of the best of
  six modes (minFDE) and of the highest-scored mode (top-1), per family.

* ``reaction``: how much of the ego's reaction to the key agent a trained model predicts.
  Each held-out probe is generated twice, with the key agent forcing the reaction and not
  (``generate_probe(..., interacts=True / False)``: every other draw, the ego's history and the
  map alike), and the ego's 8 s travel (distance of the 8 s position from the current one) is
  compared: the truth's ``free - reacts`` difference against the model's, for the
  score-weighted mean over the modes and for the most likely mode. A model that ignores the
  key agent predicts the same in both scenes (ratio 0, exactly so for ``AL+G2``, which has no
  path from agents); one that reads it as the truth does, ratio 1. Best-of-six errors cannot
  show this (a hedge over both outcomes scores well on both). Models are ``last.pt`` files, e.g.
  the folders that ``interaction_study.py --keep-runs`` keeps.

Example::

    uv run python tools/interaction_diagnostics.py edges --families queue occluded_leader
    uv run python tools/interaction_diagnostics.py hedge --families queue yield crosswalk \
        occluded_leader
    uv run python tools/interaction_diagnostics.py mlp --families queue occluded_leader \\
        --train-probes 400 --steps 300
    uv run python tools/interaction_diagnostics.py reaction --families queue yield crosswalk \\
        occluded_leader --models runs/study7/*/last.pt --out reaction.json
"""

from __future__ import annotations

import argparse
import json
import math
import re
import time
from pathlib import Path
from typing import Any

import numpy as np
from _study import save_json  # tools/: the studies' atomic JSON writer
from interaction_study import FAMILIES, GRAPH_OPTION_PREFIX  # tools/: the study's run names


def _probe_graphs(families: list[str], seed: int, n: int) -> list[tuple[str, Any, Any]]:
    from scenegraph import GraphConfig, build_scene_graph
    from womd_io import ProbeConfig, generate_probe

    gcfg = GraphConfig.preset("paper")
    out = []
    for fam in families:
        cfg = ProbeConfig.preset(fam)
        for i in range(n):
            p = generate_probe(seed, cfg, i)
            out.append((fam, p, build_scene_graph(p.scenario, gcfg)))
    return out


def _node(g: Any, track: int) -> int | None:
    hit = np.flatnonzero(g.agents.track_index == track)
    return int(hit[0]) if hit.size else None


def key_features(p: Any, g: Any) -> np.ndarray:
    """``[8]``: ego speed; key agent relative x, y (ego frame, /50 m), cos, sin of the relative
    heading, key speed along its heading (/10 m/s), steps since seen (/10), whether an A2A edge
    ego<-key exists. Read from the scenario at its last valid step (the graph's A2A edge holds
    the same pose for a visible key agent)."""
    tr, cur = p.scenario.tracks, p.scenario.current_time_index
    e, k = p.ego, p.key_agent
    seen = int(np.flatnonzero(tr.valid[k, : cur + 1])[-1])
    xy = tr.xy()
    c, s = np.cos(tr.heading[e, cur]), np.sin(tr.heading[e, cur])
    d = xy[k, seen] - xy[e, cur]
    rel = np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]])
    dh = float(tr.heading[k, seen] - tr.heading[e, cur])
    vk = float(np.hypot(tr.velocity_x[k, seen], tr.velocity_y[k, seen]))
    ve = float(np.hypot(tr.velocity_x[e, cur], tr.velocity_y[e, cur]))
    ego, key = _node(g, e), _node(g, k)
    a2a = g.relations["A2A"]
    direct = ego is not None and key is not None and key in a2a.indices[
        a2a.indptr[ego] : a2a.indptr[ego + 1]]  # fmt: skip
    return np.array([ve / 10, rel[0] / 50, rel[1] / 50, np.cos(dh), np.sin(dh), vk / 10,
                     (cur - seen) / 10, float(direct)], np.float32)  # fmt: skip


def cmd_edges(args: argparse.Namespace) -> None:
    np.set_printoptions(precision=3, suppress=True, linewidth=140)
    for fam, p, g in _probe_graphs(args.families, args.seed, args.scenes):
        ego, key = _node(g, p.ego), _node(g, p.key_agent)
        assert ego is not None
        a2a, a2l, l2a = g.relations["A2A"], g.relations["A2L"], g.relations["L2A"]
        s, e = a2a.indptr[ego], a2a.indptr[ego + 1]
        print(f"{fam} scene {p.scenario.scenario_id} interacts={p.interacts}")
        src = g.agents.track_index[a2a.indices[s:e]]
        for t, attr in zip(src, a2a.attr[s:e].reshape(-1, 4), strict=True):
            tag = " <- key agent" if t == p.key_agent else ""
            print(f"  A2A ego <- track {t}: [dx dy cos sin] = {attr}{tag}")
        if key is None:
            print("  key agent not in the graph")
            continue
        print(
            f"  key history, last 3 rows [dx dy vx vy cos sin valid]:\n{g.agents.history[key, -3:]}"
        )
        key_lanes = a2l.targets()[a2l.indices == key]
        ego_lanes = l2a.indices[l2a.indptr[ego] : l2a.indptr[ego + 1]]
        both = np.intersect1d(key_lanes, ego_lanes)
        print(
            f"  key A2L lanes {len(key_lanes)}, ego L2A lanes {len(ego_lanes)}, shared {len(both)}"
        )


def _ego_path(p: Any) -> tuple[np.ndarray, np.ndarray, float]:
    """The ego's current and future positions ``[81, 2]``, their arc lengths ``[81]`` and its
    current speed."""
    tr, cur = p.scenario.tracks, p.scenario.current_time_index
    xy = tr.xy()[p.ego, cur:]
    arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
    return xy, arc, float(np.hypot(tr.velocity_x[p.ego, cur], tr.velocity_y[p.ego, cur]))


def _kmeans_1d(x: np.ndarray, k: int, iters: int = 100) -> np.ndarray:
    c = np.quantile(x, (np.arange(k) + 0.5) / k)
    for _ in range(iters):
        lab = np.abs(x[:, None] - c[None]).argmin(1)
        c = np.array([x[lab == j].mean() if (lab == j).any() else c[j] for j in range(k)])
    return np.sort(c)


def _on_path(p: Any, cfg: Any, ahead: np.ndarray) -> np.ndarray:
    """Global points ``[k, 2]`` at ``ahead`` metres along the ego's lane path (the family's map
    path, extended straight past its end) from its current position."""
    from womd_io import points_along, probe_ego_path

    c, s = np.cos(p.rotation), np.sin(p.rotation)
    r = np.array([[c, -s], [s, c]])
    path = probe_ego_path(cfg.family, cfg.piece_length)
    seg = np.diff(path, axis=0)
    cum = np.concatenate([[0.0], np.cumsum(np.hypot(seg[:, 0], seg[:, 1]))])
    dense = np.linspace(0.0, cum[-1], int(cum[-1] / 0.05) + 1)
    pts, _ = points_along(path, dense)
    tr, cur = p.scenario.tracks, p.scenario.current_time_index
    here = (tr.xy()[p.ego, cur] - p.offset) @ r
    s_now = float(dense[np.argmin(np.hypot(*(pts - here).T))])
    out, _ = points_along(path, s_now + ahead)
    return out @ r.T + p.offset


def cmd_hedge(args: argparse.Namespace) -> None:
    from womd_io import ProbeConfig, generate_probe

    result: dict[str, Any] = {}
    for fam in args.families:
        cfg = ProbeConfig.preset(fam)
        train = [_ego_path(generate_probe(args.seed, cfg, i)) for i in range(args.train_probes)]
        ratio = np.array([arc[-1] / max(v * 8.0, 0.1) for _, arc, v in train])
        row: dict[str, Any] = {}
        for k in (1, 6):
            centres = _kmeans_1d(ratio, k) if k > 1 else np.median(ratio, keepdims=True)
            fde = []
            for i in range(args.heldout_probes):
                probe = generate_probe(args.seed + 1000, cfg, i)
                xy, _, v = _ego_path(probe)
                pts = _on_path(probe, cfg, centres * v * 8.0)
                fde.append(np.hypot(*(pts - xy[-1]).T).min())
            row[f"modes={k}"] = {"minFDE@8s": float(np.mean(fde)), "fractions": centres.tolist()}
        result[fam] = row
        print(fam, json.dumps(row), flush=True)
    if args.out:
        save_json(Path(args.out), result)


def _targets(p: Any, g: Any) -> np.ndarray:
    ego = _node(g, p.ego)
    return np.asarray(g.agents.future[ego], np.float32)  # [80, 2], ego frame


def cmd_mlp(args: argparse.Namespace) -> None:
    import torch
    from sparmodel import trajectory_loss
    from torch import nn

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    train = _probe_graphs(args.families, args.seed, args.train_probes)
    held = _probe_graphs(args.families, args.seed + 1000, args.heldout_probes)

    def arrays(rows: list[tuple[str, Any, Any]]) -> tuple[torch.Tensor, torch.Tensor, list[str]]:
        x = np.stack([key_features(p, g) for _, p, g in rows])
        y = np.stack([_targets(p, g) for _, p, g in rows])
        return torch.from_numpy(x), torch.from_numpy(y), [f for f, _, _ in rows]

    xtr, ytr, _ = arrays(train)
    xhe, yhe, fhe = arrays(held)
    print(f"data: {time.perf_counter() - t0:.0f} s", flush=True)
    result: dict[str, Any] = {}
    for name, cols in (("own state only", [0]), ("own + key agent", list(range(8)))):
        torch.manual_seed(args.seed)
        m, f = 6, 80
        net = nn.Sequential(nn.Linear(len(cols), 128), nn.ReLU(), nn.Linear(128, 128),
                            nn.ReLU(), nn.Linear(128, m * (2 * f + 1)))  # fmt: skip
        opt = torch.optim.AdamW(net.parameters(), lr=1e-3)
        rng = np.random.default_rng(args.seed)
        for _ in range(args.steps):
            idx = torch.from_numpy(rng.choice(len(xtr), args.batch, replace=False))
            out = net(xtr[idx][:, cols]).view(-1, m, 2 * f + 1)
            traj, scores = out[..., : 2 * f].reshape(-1, m, f, 2) * 10, out[..., -1]
            valid = torch.ones(len(idx), f, dtype=torch.bool)
            lo = trajectory_loss(traj, ytr[idx], valid, torch.ones(len(idx), dtype=torch.bool),
                                 scores, distributed=False)  # fmt: skip
            opt.zero_grad()
            lo.loss.backward()
            opt.step()
        with torch.no_grad():
            out = net(xhe[:, cols]).view(-1, m, 2 * f + 1)
            traj, scores = out[..., : 2 * f].reshape(-1, m, f, 2) * 10, out[..., -1]
            fde = (traj[:, :, -1] - yhe[:, None, -1]).norm(dim=-1)  # [K, M]
            best = fde.min(1).values
            top1 = fde.gather(1, scores.argmax(1, keepdim=True))[:, 0]
        row = {}
        for fam in args.families:
            sel = torch.tensor([x == fam for x in fhe])
            row[fam] = {
                "minFDE@8s": float(best[sel].mean()),
                "top1_FDE@8s": float(top1[sel].mean()),
            }
        result[name] = row
        print(name, json.dumps(row), flush=True)
    result["setup"] = {k: getattr(args, k) for k in ("families", "train_probes", "heldout_probes",
                       "steps", "batch", "seed")}  # fmt: skip
    result["wall_s"] = time.perf_counter() - t0
    if args.out:
        save_json(Path(args.out), result)


def _travel(trajectories: np.ndarray, start: np.ndarray) -> np.ndarray:
    """``[..., T, 2]`` global positions -> ``[...]`` distance of the last one from ``start``."""
    return np.hypot(*(trajectories[..., -1, :] - start).T).T


def reaction_pairs(family: str, seed: int, n: int) -> dict[bool, list[tuple[Any, Any]]]:
    """Probes ``0..n-1`` of ``seed`` generated both ways: ``interacts`` -> [(probe, graph)]."""
    from scenegraph import GraphConfig, build_scene_graph
    from womd_io import ProbeConfig, generate_probe

    gcfg, cfg = GraphConfig.preset("paper"), ProbeConfig.preset(family)
    out: dict[bool, list[tuple[Any, Any]]] = {}
    for inter in (True, False):
        probes = [generate_probe(seed, cfg, i, interacts=inter) for i in range(n)]
        out[inter] = [(p, build_scene_graph(p.scenario, gcfg)) for p in probes]
    return out


def reaction(model: Any, pairs: dict[bool, list[tuple[Any, Any]]]) -> dict[str, float]:
    """The mean ``free - reacts`` 8 s travel of the ego (m): ``truth``, ``mean`` (score-weighted
    over the modes), ``top1`` (the most likely mode), ``shortest`` (the mode that travels least),
    and ``mean_ratio`` / ``top1_ratio``, the model's share of the truth's difference; also each
    one's mean travel per outcome (``truth_reacts``, ``mean_free``, ...)."""
    from sparmodel import predict_all

    _check_pairs(pairs)
    travel: dict[str, dict[bool, np.ndarray]] = {
        "truth": {},
        "mean": {},
        "top1": {},
        "shortest": {},
    }
    for inter, rows in pairs.items():
        preds = predict_all(model, [g for _, g in rows], 8)
        probes = [p for p, _ in rows]
        ids = [(p.scenario.scenario_id, int(p.scenario.tracks.object_id[p.ego])) for p in probes]
        if list(zip(preds.scenario_id, preds.object_id.tolist(), strict=True)) != ids:
            raise ValueError("reaction: the predictions are not one per probe's ego, in order")
        if not all(p.scenario.tracks.valid[p.ego, p.scenario.current_time_index + 80]
                   for p in probes):  # fmt: skip
            raise ValueError("reaction: a probe's ego has no valid state at 8 s")
        path = np.stack([_ego_path(p)[0] for p in probes])  # [n, 81, 2]: now, then 80 steps
        start, truth = path[:, 0], path[:, 80]
        modes = _travel(preds.trajectories, start[:, None])  # [n, M]
        w = preds.scores / preds.scores.sum(1, keepdims=True)
        travel["truth"][inter] = np.hypot(*(truth - start).T)
        travel["mean"][inter] = (w * modes).sum(1)
        travel["top1"][inter] = modes[np.arange(len(rows)), preds.scores.argmax(1)]
        travel["shortest"][inter] = modes.min(1)
    out = {k: float(np.mean(v[False] - v[True])) for k, v in travel.items()}
    for k, v in travel.items():
        out.update({f"{k}_reacts": float(np.mean(v[True])), f"{k}_free": float(np.mean(v[False]))})
    out.update({f"{k}_ratio": out[k] / out["truth"] if out["truth"] else math.nan
                for k in ("mean", "top1")})  # fmt: skip
    return out


def _check_pairs(pairs: dict[bool, list[tuple[Any, Any]]]) -> None:
    """ValueError unless ``pairs[True][i]`` and ``pairs[False][i]`` are one probe both ways."""
    for (a, _), (b, _) in zip(pairs[True], pairs[False], strict=True):
        if a.scenario.scenario_id != b.scenario.scenario_id or not a.interacts or b.interacts:
            raise ValueError(
                f"reaction: {a.scenario.scenario_id} and {b.scenario.scenario_id} are not one "
                "probe with and without the reaction"
            )


def cmd_reaction(args: argparse.Namespace) -> None:
    from sparmodel import load_model

    labels = [Path(path).parent.name for path in args.models]
    if len(set(labels)) != len(labels):
        raise SystemExit("reaction: two --models share a folder name (the label of a run)")
    if any(GRAPH_OPTION_PREFIX in label for label in labels):
        raise SystemExit(
            f"reaction: scores on the paper graphs; {GRAPH_OPTION_PREFIX}<k> runs saw others"
        )

    try:  # every checkpoint before any work; a bad one is one line naming it
        models = [load_model(path)[0] for path in args.models]
    except (OSError, ValueError) as exc:
        raise SystemExit(f"reaction: {exc}") from None
    pairs = {f: reaction_pairs(f, args.seed, args.heldout_probes) for f in args.families}
    result: dict[str, Any] = {}
    for model, label in zip(models, labels, strict=True):
        result[label] = {f: reaction(model, pairs[f]) for f in args.families}
        print(label, " ".join(f"{f} {r['mean_ratio']:.3f}/{r['top1_ratio']:.3f}"
                              for f, r in result[label].items()), flush=True)  # fmt: skip
    groups: dict[str, list[str]] = {}
    for label in result:
        groups.setdefault(re.sub(r"_seed\d+$", "", label), []).append(label)
    print("\n| model | runs | " + " | ".join(args.families) + " |")
    print("|---|---|" + "---|" * len(args.families))
    for name, labels in groups.items():
        cells = []
        for f in args.families:
            m = [result[lab][f]["mean_ratio"] for lab in labels]
            t = [result[lab][f]["top1_ratio"] for lab in labels]
            cells.append(f"{np.mean(m):.3f} ± {np.std(m, ddof=1) if len(m) > 1 else 0:.3f} / "
                         f"{np.mean(t):.3f} ± {np.std(t, ddof=1) if len(t) > 1 else 0:.3f}")  # fmt: skip
        print(f"| {name} | {len(labels)} | " + " | ".join(cells) + " |")
    truth = {f: next(iter(result.values()))[f]["truth"] for f in args.families} if result else {}
    print("truth free - reacts (m): " + ", ".join(f"{f} {v:.1f}" for f, v in truth.items()))
    if args.out:
        setup = {
            "families": args.families,
            "seed": args.seed,
            "heldout_probes": args.heldout_probes,
        }
        save_json(Path(args.out), {"models": result, "setup": setup})


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    e = sub.add_parser("edges", help="the ego's A2A edges and the key agent's features")
    e.add_argument("--scenes", type=int, default=3, help="scenes per family")
    h = sub.add_parser("hedge", help="best of six without looking at other agents")
    h.add_argument("--train-probes", type=int, default=400, help="training scenes per family")
    h.add_argument("--heldout-probes", type=int, default=40)
    h.add_argument("--out", default=None, help="JSON file for the result")
    m = sub.add_parser("mlp", help="learnability bound: MLP on hand-made key-agent features")
    m.add_argument("--train-probes", type=int, default=400, help="training scenes per family")
    m.add_argument("--heldout-probes", type=int, default=40)
    m.add_argument("--steps", type=int, default=300)
    m.add_argument("--batch", type=int, default=8, help="egos per step")
    m.add_argument("--out", default=None, help="JSON file for the result")
    r = sub.add_parser("reaction", help="share of the ego's reaction a trained model predicts")
    r.add_argument("--models", nargs="+", required=True, help="checkpoints (last.pt)")
    r.add_argument("--heldout-probes", type=int, default=100, help="probe pairs per family")
    r.add_argument("--out", default=None, help="JSON file for the result")
    for p in (e, h, m, r):
        p.add_argument("--families", nargs="+", default=["queue", "occluded_leader"],
                       choices=FAMILIES)  # fmt: skip
        # the interaction study's held-out scenes are data seed + 1000
        p.add_argument("--seed", type=int, default=1000 if p is r else 0)
    args = ap.parse_args(argv)
    {"edges": cmd_edges, "hedge": cmd_hedge, "mlp": cmd_mlp, "reaction": cmd_reaction}[args.cmd](
        args
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
