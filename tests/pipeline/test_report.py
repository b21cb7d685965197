"""sparmodel.report: headline arithmetic, Markdown/JSON contents, pictures written as PNG."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from sparmodel import report as rep
from sparmodel.metrics import GroundTruth, compute_motion_metrics
from sparmodel.predictions import STEPS_10HZ, Predictions
from womd_io.scenario import MapFeature, MapFeatureKind, Scenario, SignalStates, Tracks

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _straight_states(n: int, speed: np.ndarray) -> np.ndarray:
    """``[n, 91, 6]`` objects driving along +x at ``speed`` m/s, 5 m apart in y."""
    t = np.arange(91) * 0.1
    s = np.zeros((n, 91, 6))
    s[..., 0] = speed[:, None] * t[None, :]
    s[..., 1] = 5.0 * np.arange(n)[:, None]
    s[..., 3] = speed[:, None]
    s[..., 5] = 1.0
    return s


def _metrics(offset: float):
    """Ground truth of 3 vehicles and a prediction displaced by ``offset`` m along x."""
    states = _straight_states(3, np.array([5.0, 10.0, 12.0]))
    gt = GroundTruth.from_states(states, np.ones(3, np.int8))
    pred = states[:, None, 11:, :2].copy()
    pred[..., 0] += offset
    return compute_motion_metrics(pred, None, gt, np.arange(3), with_map=False)


def test_headline_is_relative_min_fde_at_8s() -> None:
    model, cv = _metrics(1.0), _metrics(4.0)
    h = rep.headline(model, cv)
    assert h.model_min_fde_8s == pytest.approx(1.0)
    assert h.cv_min_fde_8s == pytest.approx(4.0)
    assert h.improvement == pytest.approx(0.75)
    assert h.reached and h.num_objects == 3
    assert "75.0 % below CV" in h.sentence()
    worse = rep.headline(cv, model)
    assert worse.improvement == pytest.approx(-3.0) and not worse.reached
    assert "does NOT reach" in worse.sentence()


def test_headline_target_boundary() -> None:
    h = rep.headline(_metrics(0.85 * 4.0), _metrics(4.0))
    assert h.improvement == pytest.approx(0.15)
    assert rep.headline(_metrics(0.86 * 4.0), _metrics(4.0)).reached is False


def test_write_metrics_markdown_and_json(tmp_path: Path) -> None:
    results = {"model": _metrics(1.0), "constant velocity": _metrics(4.0)}
    h = rep.headline(results["model"], results["constant velocity"])
    md, js = rep.write_metrics(tmp_path, results, h, {"budget": "1 min", "nan": math.nan})
    text = md.read_text()
    assert h.sentence() in text
    assert "| model | 8 s | 3 | 1.000 | 1.000 |" in text
    assert "| constant velocity | 8 s | 3 | 4.000 | 4.000 |" in text
    assert "| model | VEHICLE | 3 |" in text
    data = json.loads(js.read_text())
    assert data["headline"]["improvement"] == pytest.approx(0.75)
    assert data["info"]["nan"] is None
    rows = data["results"]["model"]["by_horizon"]
    assert [r["horizon_s"] for r in rows] == [3, 5, 8]
    assert rows[2]["min_fde"] == pytest.approx(1.0)
    assert not list(tmp_path.glob(".*tmp"))


def test_training_curve_png(tmp_path: Path) -> None:
    steps = np.arange(1, 51)
    p = rep.plot_training_curve(
        tmp_path / "c.png", steps, 10.0 / steps, [10, 50], [5.0, 3.0], cv_min_fde=6.0
    )
    assert p.read_bytes()[:8] == PNG_MAGIC
    with pytest.raises(ValueError, match="equal length"):
        rep.plot_training_curve(tmp_path / "d.png", steps, steps[:-1])
    empty = rep.plot_training_curve(tmp_path / "e.png", [], [])
    assert empty.stat().st_size > 0


def _tiny_scenario(
    speeds: tuple[float, float, float] = (8.0, 0.0, 1.2), sid: str = "tiny-1"
) -> Scenario:
    n, t = 3, 91
    states = _straight_states(n, np.array(speeds))
    f32 = np.float32
    tracks = Tracks(
        object_id=np.array([11, 22, 33], np.int64),
        object_type=np.array([1, 1, 2], np.int8),
        center_x=states[..., 0],
        center_y=states[..., 1],
        center_z=np.zeros((n, t)),
        length=np.full((n, t), 4.5, f32),
        width=np.full((n, t), 2.0, f32),
        height=np.full((n, t), 1.5, f32),
        heading=np.zeros((n, t), f32),
        velocity_x=states[..., 3].astype(f32),
        velocity_y=np.zeros((n, t), f32),
        valid=np.ones((n, t), bool),
    )
    x = np.linspace(-20, 120, 50)
    lanes = tuple(
        MapFeature(id=k, kind=MapFeatureKind.LANE,
                   points=np.stack([x, np.full_like(x, 5.0 * k), np.zeros_like(x)], 1))
        for k in range(3)
    )  # fmt: skip
    cross = MapFeature(
        id=10, kind=MapFeatureKind.CROSSWALK,
        points=np.array([[60, -3, 0], [64, -3, 0], [64, 13, 0], [60, 13, 0]], float),
    )  # fmt: skip
    stop = MapFeature(id=11, kind=MapFeatureKind.STOP_SIGN, points=np.array([[58.0, 0, 0]]))
    return Scenario(
        scenario_id=sid,
        timestamps_seconds=np.arange(t) * 0.1,
        current_time_index=10,
        sdc_track_index=0,
        tracks=tracks,
        map_features=(*lanes, cross, stop),
        signal_states=SignalStates.empty(),
        num_dynamic_map_states=t,
        tracks_to_predict=np.array([0, 2], np.int32),
        tracks_to_predict_difficulty=np.zeros(2, np.int8),
    )


def _preds(scn: Scenario, modes: int) -> Predictions:
    xy = scn.tracks.xy()[[0, 2], 11:]
    traj = np.repeat(xy[:, None], modes, axis=1) + np.arange(modes)[None, :, None, None]
    return Predictions(
        scenario_id=(scn.scenario_id,) * 2,
        object_id=np.array([11, 33]),
        trajectories=traj,
        scores=np.full((2, modes), 1.0 / modes, np.float32),
        steps=STEPS_10HZ,
    )


def test_scene_picture(tmp_path: Path) -> None:
    scn = _tiny_scenario()
    p = rep.plot_scene_predictions(tmp_path / "s.png", scn, _preds(scn, 6), _preds(scn, 1))
    assert p.read_bytes()[:8] == PNG_MAGIC
    other = Predictions(("other",), np.array([11]), np.zeros((1, 6, 80, 2)),
                        np.ones((1, 6), np.float32), STEPS_10HZ)  # fmt: skip
    with pytest.raises(ValueError, match="no predictions for scenario tiny-1"):
        rep.plot_scene_predictions(tmp_path / "x.png", scn, other)
    bad = Predictions(("tiny-1",), np.array([99]), np.zeros((1, 6, 80, 2)),
                      np.ones((1, 6), np.float32), STEPS_10HZ)  # fmt: skip
    with pytest.raises(ValueError, match=r"object ids \[99\] not among tracks"):
        rep.plot_scene_predictions(tmp_path / "y.png", scn, bad)


def test_pick_scenes_prefers_moving_objects() -> None:
    scn = _tiny_scenario()
    still = _tiny_scenario((0.0, 0.0, 0.0), "tiny-still")
    # the still scene's predictions move far: the ground truth decides, not the predictions
    far = _preds(scn, 6).trajectories * 10.0
    p = Predictions.concat(
        [
            _preds(scn, 6),
            Predictions(("tiny-still",) * 2, np.array([11, 33]), far,
                        np.ones((2, 6), np.float32), STEPS_10HZ),
        ]
    )  # fmt: skip
    assert rep.pick_scenes([still, scn], p, 1) == [1]
    assert rep.pick_scenes([still, scn], p, 5) == [1, 0]
    assert rep.pick_scenes([still, scn], p, 0) == []
    assert rep.safe_name("a/b c:d") == "a_b_c_d"
