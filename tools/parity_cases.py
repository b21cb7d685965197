"""Our side of ``tools/official_parity.sh``: write the parity cases, then compare with the op.

``make OUT`` writes ``OUT/<case>.npz`` (the op's input tensors) and ``OUT/<case>.ours.json``
(``sparmodel.metrics`` on exactly the same float32 numbers) for every source (the real WOMD
sample, synthetic scenes), predictor (constant velocity, noisy, oracle) and kind (marginal,
joint). ``compare OUT`` reads the ``OUT/<case>.official.json`` files that
``tools/parity_official.py`` wrote and prints the largest absolute difference per metric.

Usage (from the repository root; the shell script runs both):
  uv run python tools/parity_cases.py make /tmp/parity/cases --synthetic 24
  uv run python tools/parity_cases.py compare /tmp/parity/cases
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np
from sparmodel import (
    EVAL_TYPES,
    GroundTruth,
    MetricsConfig,
    aggregate,
    constant_velocity_scenario,
    group_metrics,
    joint_from_marginal,
)

CFG = MetricsConfig()
STEPS = CFG.prediction_track_steps
OP_METRICS = ("min_ade", "min_fde", "miss_rate", "overlap_rate", "mean_average_precision")
PREDICTORS = ("cv", "noisy", "oracle")


def load_sources(sample: Path | None, synthetic: int) -> dict[str, list[Any]]:
    import womd_io
    from womd_io import generate_scenario

    out: dict[str, list[Any]] = {}
    if sample is not None and sample.is_file():
        out["real"] = list(womd_io.read_tfrecord_scenarios(sample))
    if synthetic:
        out["synthetic"] = [generate_scenario(2026, index=i) for i in range(synthetic)]
    return out


def predict(scn: Any, idx: np.ndarray, how: str, rng: np.random.Generator):
    """``[K, M, 16, 2]`` global predictions and ``[K, M]`` scores for tracks ``idx``."""
    cv = constant_velocity_scenario(scn, idx)[:, :, 4::5]  # [K, 1, 16, 2]
    if how == "cv":
        return cv, np.ones((len(idx), 1))
    tr = scn.tracks
    gt = tr.xy()[idx][:, STEPS]
    ok = tr.valid[idx][:, STEPS]
    scale = np.linspace(0.3, 4.0, STEPS.size)[None, None, :, None]
    if how == "noisy":
        pred = cv + rng.normal(0.0, 1.0, (len(idx), 6, STEPS.size, 2)) * scale
        score = rng.dirichlet(np.ones(6), len(idx))
        return pred, score
    base = np.where(ok[..., None], gt, cv[:, 0])[:, None]  # the truth where it exists
    pred = np.repeat(base, 6, axis=1)
    pred[:, 1:] += rng.normal(0.0, 1.0, (len(idx), 5, STEPS.size, 2)) * scale
    score = np.array([[0.5, 0.2, 0.1, 0.1, 0.05, 0.05]]).repeat(len(idx), 0)
    return pred, score


def build_case(scenarios: list[Any], how: str, joint: bool, seed: int):
    """The op's input tensors (float32, each scene shifted to a local origin)."""
    rng = np.random.default_rng(seed)
    b = len(scenarios)
    n = max(s.tracks.num_tracks for s in scenarios)
    groups = []
    for s in scenarios:
        ttp = np.asarray(s.tracks_to_predict, np.int64)
        if joint:
            ttp = ttp[:2]
            pa, sa = predict(s, ttp, how, rng)
            jt, js = joint_from_marginal(pa[None], sa[None])  # [1, k, 2, 16, 2]
            groups.append((ttp[None], jt, js))
        else:
            pa, sa = predict(s, ttp, how, rng)
            groups.append((ttp[:, None], pa[:, :, None], sa))
    g = max(x[0].shape[0] for x in groups)
    a = 2 if joint else 1
    k = max(x[1].shape[1] for x in groups)
    gt_traj = np.zeros((b, n, 91, 7), np.float32)
    gt_valid = np.zeros((b, n, 91), bool)
    obj_type = np.zeros((b, n), np.int64)
    p_traj = np.zeros((b, g, k, a, STEPS.size, 2), np.float32)
    p_score = np.zeros((b, g, k), np.float32)
    p_idx = np.zeros((b, g, a), np.int64)
    p_mask = np.zeros((b, g, a), bool)
    for i, (s, (tgt, traj, score)) in enumerate(zip(scenarios, groups, strict=True)):
        tr = s.tracks
        m = tr.num_tracks
        origin = tr.xy()[tgt[0, 0], 10]
        gt_traj[i, :m, :, 0:2] = tr.xy() - origin
        gt_traj[i, :m, :, 2] = tr.length
        gt_traj[i, :m, :, 3] = tr.width
        gt_traj[i, :m, :, 4] = tr.heading
        gt_traj[i, :m, :, 5] = tr.velocity_x
        gt_traj[i, :m, :, 6] = tr.velocity_y
        gt_valid[i, :m] = tr.valid
        obj_type[i, :m] = tr.object_type
        gg, kk = traj.shape[:2]
        p_traj[i, :gg, :kk] = traj - origin
        p_score[i, :gg, :kk] = score
        p_idx[i, :gg] = tgt
        p_mask[i, :gg] = True
    return {
        "prediction_trajectory": p_traj,
        "prediction_score": p_score,
        "ground_truth_trajectory": gt_traj,
        "ground_truth_is_valid": gt_valid,
        "prediction_ground_truth_indices": p_idx,
        "prediction_ground_truth_indices_mask": p_mask,
        "object_type": obj_type,
        # ids = track index: the op reads ``object_id[i, id]`` for objects_of_interest
        "object_id": np.broadcast_to(np.arange(n, dtype=np.int64), (b, n)).copy(),
        "scenario_id": np.array([s.scenario_id for s in scenarios]),
    }


def ours(case: dict[str, np.ndarray]) -> dict[str, Any]:
    """``sparmodel.metrics`` on the case's own float32 inputs."""
    gtt = case["ground_truth_trajectory"].astype(np.float64)
    b, n = gtt.shape[:2]
    gt = GroundTruth(
        xy=gtt[..., 0:2].reshape(b * n, 91, 2),
        heading=gtt[..., 4].reshape(b * n, 91),
        velocity=gtt[..., 5:7].reshape(b * n, 91, 2),
        length=gtt[..., 2].reshape(b * n, 91),
        width=gtt[..., 3].reshape(b * n, 91),
        valid=case["ground_truth_is_valid"].reshape(b * n, 91),
        object_type=case["object_type"].reshape(-1),
        object_id=case["object_id"].reshape(-1),
        scene=np.repeat(np.arange(b), n),
    )
    mask = case["prediction_ground_truth_indices_mask"].all(-1)  # [B, G]
    bi, gi = np.nonzero(mask)
    tgt = case["prediction_ground_truth_indices"][bi, gi] + (bi * n)[:, None]
    traj = case["prediction_trajectory"][bi, gi].astype(np.float64)  # [K, M, A, 16, 2]
    score = case["prediction_score"][bi, gi].astype(np.float64)
    om = group_metrics(traj, score, gt, tgt, CFG)
    m = aggregate(om, CFG, joint=tgt.shape[1] == 2)
    out: dict[str, Any] = {}
    for t in EVAL_TYPES:
        for h in CFG.horizons_s:
            try:
                row = m.get(t, h)
            except KeyError:
                continue
            out[f"{t.name}/{h}"] = {
                name: getattr(row, name) for name in (*OP_METRICS, "soft_mean_average_precision")
            }
    return out


def make(out: Path, sample: Path | None, synthetic: int) -> None:
    out.mkdir(parents=True, exist_ok=True)
    for src, scenarios in load_sources(sample, synthetic).items():
        for how in PREDICTORS:
            for joint in (False, True):
                name = f"{src}-{how}-{'joint' if joint else 'marginal'}"
                case = build_case(scenarios, how, joint, seed=len(name))
                np.savez(out / f"{name}.npz", **case)
                (out / f"{name}.ours.json").write_text(json.dumps(ours(case), indent=1))
                print(f"wrote {name} ({len(scenarios)} scenes)")


def compare(out: Path) -> int:
    rows = []
    worst = 0.0
    for ours_path in sorted(out.glob("*.ours.json")):
        name = ours_path.name[: -len(".ours.json")]
        off_path = out / f"{name}.official.json"
        if not off_path.is_file():
            print(f"error: {off_path} missing (run tools/parity_official.py)", file=sys.stderr)
            return 1
        a, o = json.loads(ours_path.read_text()), json.loads(off_path.read_text())
        diffs = dict.fromkeys(OP_METRICS, 0.0)
        empty = 0
        for cell, vals in o.items():
            mine = a.get(cell)
            for metric in OP_METRICS:
                v = vals[metric]
                if mine is None or mine[metric] is None or math.isnan(mine[metric]):
                    empty += v != -1.0  # a cell the op reports (0 when empty), we leave NaN
                    continue
                diffs[metric] = max(diffs[metric], abs(mine[metric] - v))
        worst = max(worst, *diffs.values())
        rows.append((name, len(a), diffs, empty))
    print("| case | cells | " + " | ".join(OP_METRICS) + " | op-only values |")
    print("| --- | --- |" + " --- |" * (len(OP_METRICS) + 1))
    for name, cells, diffs, empty in rows:
        vals = " | ".join(f"{diffs[m]:.1e}" for m in OP_METRICS)
        print(f"| {name} | {cells} | {vals} | {empty} |")
    print(f"largest difference over all cases and metrics: {worst:.2e}")
    return 0 if worst <= 1e-5 else 2


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("action", choices=("make", "compare"))
    ap.add_argument("out", type=Path)
    ap.add_argument(
        "--sample", type=Path, default=Path("../shared/data/womd/motion_data_one_scenario.tfrecord")
    )
    ap.add_argument("--synthetic", type=int, default=24, help="synthetic scenes")
    args = ap.parse_args()
    if args.action == "make":
        make(args.out, args.sample, args.synthetic)
        return 0
    return compare(args.out)


if __name__ == "__main__":
    raise SystemExit(main())
