"""Throughput of the WOMD metrics (sparmodel.metrics) and of the predictions/submission I/O.

Random WOMD-sized scenes: ``--tracks`` tracks of which ``--targets`` are tracks_to_predict, 91
steps, 6 modes at 10 Hz. Prints one Markdown table row per stage.

Usage: uv run python tools/bench_metrics.py --scenes 200
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
from sparmodel import (
    STEPS_10HZ,
    GroundTruth,
    Predictions,
    SubmissionHeader,
    aggregate,
    object_metrics,
    read_predictions,
    read_submission,
    write_predictions,
    write_submission,
)


def make(scenes: int, tracks: int, targets: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    n = scenes * tracks
    t = np.arange(91) * 0.1
    h = rng.uniform(-np.pi, np.pi, n)
    v = rng.uniform(0, 15, n)
    x0 = rng.uniform(0, 200, n) + 5000
    y0 = rng.uniform(0, 200, n) - 3000
    st = np.zeros((n, 91, 6))
    st[..., 0] = x0[:, None] + np.cos(h)[:, None] * v[:, None] * t
    st[..., 1] = y0[:, None] + np.sin(h)[:, None] * v[:, None] * t
    st[..., 2] = h[:, None]
    st[..., 3] = (np.cos(h) * v)[:, None]
    st[..., 4] = (np.sin(h) * v)[:, None]
    st[..., 5] = rng.random((n, 91)) > 0.05
    st[:, 10, 5] = 1
    size = np.stack([rng.uniform(1, 5, n), rng.uniform(0.5, 2.5, n)], -1)
    gt = GroundTruth.from_states(
        st, rng.integers(1, 4, n), size, np.arange(n), np.repeat(np.arange(scenes), tracks)
    )
    tgt = (np.arange(scenes)[:, None] * tracks + np.arange(targets)[None]).reshape(-1)
    pred = st[tgt][:, None, 11:, :2] + rng.normal(0, 2, (tgt.size, 6, 80, 2))
    scores = rng.random((tgt.size, 6))
    return gt, tgt, pred, scores


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenes", type=int, default=200)
    ap.add_argument("--tracks", type=int, default=100)
    ap.add_argument("--targets", type=int, default=8)
    args = ap.parse_args()
    gt, tgt, pred, scores = make(args.scenes, args.tracks, args.targets)
    k = tgt.size
    print(f"{args.scenes} scenes x {args.tracks} tracks, {k} objects x 6 modes")
    print("| stage | seconds | objects/s |")
    print("| --- | --- | --- |")

    def row(name: str, fn) -> object:
        t0 = time.perf_counter()
        out = fn()
        dt = time.perf_counter() - t0
        print(f"| {name} | {dt:.3f} | {k / dt:,.0f} |")
        return out

    om = row("object_metrics (ADE/FDE/MR/overlap)", lambda: object_metrics(pred, scores, gt, tgt))
    row("aggregate (incl. mAP)", lambda: aggregate(om))
    preds = Predictions(
        scenario_id=tuple(f"s{int(s)}" for s in gt.scene[tgt]),
        object_id=gt.object_id[tgt],
        trajectories=pred,
        scores=scores.astype(np.float32),
        steps=STEPS_10HZ,
    )
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "p.parquet"
        row("write_predictions (Parquet, 10 Hz)", lambda: write_predictions(p, preds))
        row("read_predictions", lambda: read_predictions(p))
        req: dict[str, list[int]] = {}
        for s, o in preds.keys():
            req.setdefault(s, []).append(o)
        hdr = SubmissionHeader("a@b.c", "bench", ("x",), "y", "1K")
        b = Path(d) / "s.bin"
        row("write_submission", lambda: write_submission(b, preds, hdr, req))
        row("read_submission", lambda: read_submission(b))


if __name__ == "__main__":
    main()
