"""Hand-computed cases for every rule of the WOMD motion metrics (sparmodel.metrics)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from eval_helpers import CUR, T, make_scenario, straight_scenarios, straight_states
from sparmodel.baselines_cv import constant_velocity, constant_velocity_scenario
from sparmodel.metrics import (
    GroundTruth,
    MetricsConfig,
    TrajectoryType,
    aggregate,
    average_precision,
    boxes_overlap,
    compute_motion_metrics,
    object_metrics,
    speed_scale,
    subsample_to_2hz,
    top_modes,
    trajectory_headings,
)

CFG = MetricsConfig()
STEPS = CFG.prediction_track_steps  # 15, 20, ..., 90


def gt_of(states: np.ndarray, types=None, size=None, ids=None, scene=None) -> GroundTruth:
    n = states.shape[0]
    return GroundTruth.from_states(
        states, [1] * n if types is None else types, box_size=size, object_id=ids, scene=scene
    )


def exact_pred(states: np.ndarray, modes: int = 6) -> np.ndarray:
    """``[N, modes, 16, 2]`` copies of the ground truth at the 2 Hz steps."""
    return np.repeat(states[:, None, STEPS, :2], modes, axis=1).copy()


def test_config_matches_challenge() -> None:
    assert STEPS.tolist() == list(range(15, 91, 5))
    assert CFG.future_subsample_index.tolist() == list(range(4, 80, 5))
    assert CFG.horizons_s == (3, 5, 8)
    assert [s.measurement_step for s in CFG.step_configurations] == [5, 9, 15]
    assert [(s.lateral_miss_threshold, s.longitudinal_miss_threshold)
            for s in CFG.step_configurations] == [(1.0, 2.0), (1.8, 3.6), (3.0, 6.0)]  # fmt: skip
    with pytest.raises(ValueError, match="speed_upper_bound"):
        MetricsConfig(speed_lower_bound=5.0, speed_upper_bound=5.0)


def test_speed_scale_lower_upper_linear() -> None:
    got = speed_scale([0.0, 1.0, 1.4, 6.2, 11.0, 30.0])
    np.testing.assert_allclose(got, [0.5, 0.5, 0.5, 0.75, 1.0, 1.0])
    # linear: a quarter of the way
    np.testing.assert_allclose(speed_scale(1.4 + 0.25 * 9.6), 0.625)


def test_subsampling_uses_4_of_every_5() -> None:
    st = straight_states(0.0, 0.0, 0.0, 10.0)[None]
    full = np.repeat(st[:, None, CUR + 1 :, :2], 6, axis=1).copy()  # [1, 6, 80, 2]
    bad = np.ones(80, bool)
    bad[4::5] = False
    full[:, :, bad] += 100.0  # only the 2 Hz points are exact
    om = object_metrics(full, None, gt_of(st), [0])
    np.testing.assert_allclose(om.min_ade, 0.0, atol=1e-9)
    np.testing.assert_allclose(om.min_fde, 0.0, atol=1e-9)
    assert np.array_equal(subsample_to_2hz(full), exact_pred(st))
    with pytest.raises(ValueError, match="80 .* or 16"):
        subsample_to_2hz(np.zeros((1, 6, 40, 2)))


def test_ade_fde_hand_values() -> None:
    st = straight_states(0.0, 0.0, 0.0, 10.0)[None]
    pred = exact_pred(st, 1)
    pred[0, 0, :, 1] += np.arange(16)  # error i metres at 2 Hz step i (lateral)
    om = object_metrics(pred, None, gt_of(st), [0])
    np.testing.assert_allclose(om.min_ade[0], [2.5, 4.5, 7.5])  # mean(0..5), (0..9), (0..15)
    np.testing.assert_allclose(om.min_fde[0], [5.0, 9.0, 15.0])
    assert om.miss[0].tolist() == [1.0, 1.0, 1.0]


def test_invalid_steps_left_out_and_skip_at_invalid_horizon() -> None:
    st = straight_states(0.0, 0.0, 0.0, 10.0)[None]
    pred = exact_pred(st, 1)
    pred[0, 0, :, 0] += 1.0  # 1 m everywhere ...
    pred[0, 0, 3, 0] += 99.0  # ... except 100 m at step 30, where the truth is invalid
    st[0, 30, 5] = 0.0
    st[0, 90, 5] = 0.0  # invalid at the 8 s measurement step
    om = object_metrics(pred, None, gt_of(st), [0])
    np.testing.assert_allclose(om.min_ade[0], [1.0, 1.0, 1.0])  # ADE: over valid steps only
    assert om.min_fde[0, :2].tolist() == [1.0, 1.0]
    assert math.isnan(om.min_fde[0, 2]) and math.isnan(om.miss[0, 2])
    assert om.measured[0].tolist() == [True, True, False]
    m = aggregate(om)
    row = m.get("VEHICLE", 8)
    assert row.num_objects == 0 and math.isnan(row.min_fde) and row.min_ade == 1.0
    # an object with no valid step at all up to 3 s is skipped for minADE too
    st2 = straight_states(0.0, 0.0, 0.0, 10.0)[None]
    st2[0, 11:41, 5] = 0.0
    om2 = object_metrics(exact_pred(st2, 1), None, gt_of(st2), [0])
    assert math.isnan(om2.min_ade[0, 0]) and om2.min_ade[0, 1] == 0.0


def test_miss_rotated_into_ground_truth_heading_at_measurement_step() -> None:
    # fast (scale 1): 3 s thresholds lateral 1.0, longitudinal 2.0
    st = straight_states(0.0, 0.0, 0.0, 12.0)[None]
    j = 40  # track step of the 3 s measurement
    cases = {
        (0.0, 1.5): 1.0,  # 1.5 m across heading 0: lateral miss
        (1.5, 0.0): 0.0,  # 1.5 m along heading 0: within the 2 m longitudinal threshold
        (0.0, 0.9): 0.0,
        (2.1, 0.0): 1.0,
    }
    for (dx, dy), want in cases.items():
        pred = exact_pred(st, 1)
        pred[0, 0, 5] += (dx, dy)
        assert object_metrics(pred, None, gt_of(st), [0]).miss[0, 0] == want, (dx, dy)
    # the truth turns to heading pi/2 at step 40 only: the same offsets swap roles
    st_turn = st.copy()
    st_turn[0, j, 2] = np.pi / 2
    for (dx, dy), want in {(0.0, 1.5): 0.0, (1.5, 0.0): 1.0}.items():
        pred = exact_pred(st_turn, 1)
        pred[0, 0, 5] += (dx, dy)
        assert object_metrics(pred, None, gt_of(st_turn), [0]).miss[0, 0] == want, (dx, dy)


def test_miss_thresholds_scale_with_current_speed() -> None:
    for speed, lat, want in [
        (1.0, 0.6, 1.0),  # scale 0.5: threshold 0.5 m
        (1.0, 0.45, 0.0),
        (6.2, 0.7, 0.0),  # scale 0.75: threshold 0.75 m
        (6.2, 0.8, 1.0),
        (11.0, 0.95, 0.0),  # scale 1.0
    ]:
        st = straight_states(0.0, 0.0, 0.0, speed)[None]
        pred = exact_pred(st, 1)
        pred[0, 0, 5, 1] += lat
        assert object_metrics(pred, None, gt_of(st), [0]).miss[0, 0] == want, (speed, lat)
    # only the speed at step 10 counts
    st = straight_states(0.0, 0.0, 0.0, 1.0)[None]
    st[0, 11:, 3] = 20.0
    pred = exact_pred(st, 1)
    pred[0, 0, 5, 1] += 0.6
    assert object_metrics(pred, None, gt_of(st), [0]).miss[0, 0] == 1.0


def test_best_of_first_six_in_order_given() -> None:
    st = straight_states(0.0, 0.0, 0.0, 12.0)[None]
    pred = np.repeat(exact_pred(st, 1), 7, axis=1)
    pred[0, :, :, 1] += np.array([5, 6, 7, 8, 9, 10, 0.0])[:, None]  # only mode 6 is right
    om = object_metrics(pred, None, gt_of(st), [0])
    assert om.miss[0].tolist() == [1.0, 1.0, 1.0]
    np.testing.assert_allclose(om.min_fde[0], 5.0)  # best of the first six
    pred2 = pred[:, [0, 1, 2, 3, 6, 4, 5]]  # the good one is now fifth
    om2 = object_metrics(pred2, None, gt_of(st), [0])
    assert om2.miss[0].tolist() == [0.0, 0.0, 0.0]
    np.testing.assert_allclose(om2.min_fde[0], 0.0, atol=1e-9)
    # order counts, not score: a high score on mode 6 does not bring it back
    scores = np.array([[0.01] * 6 + [0.94]])
    assert object_metrics(pred, scores, gt_of(st), [0]).miss[0, 0] == 1.0


def test_average_over_types_not_objects() -> None:
    st = np.stack([straight_states(100.0 * i, 0.0, 0.0, 12.0) for i in range(3)])
    pred = exact_pred(st, 1)
    pred[:, 0, :, 1] += np.array([1.0, 3.0, 10.0])[:, None]
    m = compute_motion_metrics(pred, None, gt_of(st, types=[1, 1, 2]), [0, 1, 2])
    assert m.get("VEHICLE", 8).min_fde == pytest.approx(2.0)
    assert m.get("PEDESTRIAN", 8).min_fde == pytest.approx(10.0)
    assert m.get("ALL", 8).min_fde == pytest.approx(6.0)
    assert m.average.min_fde == pytest.approx(6.0)  # averaged over types, then horizons
    assert {r.object_type for r in m.rows} == {"VEHICLE", "PEDESTRIAN"}  # no empty cyclist cell
    d = json.loads(m.to_json())
    assert d["average"]["min_fde"] == pytest.approx(6.0)
    assert len(d["by_type"]) == 6 and d["num_objects"] == 3


def test_overlap_uses_top_scored_trajectory_and_valid_objects() -> None:
    a = straight_states(0.0, 0.0, 0.0, 12.0)
    b = straight_states(0.0, 10.0, 0.0, 12.0)  # 10 m to the left, same motion
    st = np.stack([a, b])
    size = np.array([[4.0, 2.0], [4.0, 2.0]])
    pred = np.repeat(exact_pred(st[:1], 1), 2, axis=1)
    pred[0, 1, :, 1] += 10.0  # mode 1 drives into b
    gt = gt_of(st, size=size)
    uniform = object_metrics(pred, None, gt, [0])
    assert uniform.overlap[0].tolist() == [0.0, 0.0, 0.0]  # uniform scores: mode 0
    top1 = object_metrics(pred, np.array([[0.2, 0.8]]), gt, [0])
    assert top1.overlap[0].tolist() == [1.0, 1.0, 1.0]
    # b not valid at the current step: never counted
    st2 = st.copy()
    st2[1, CUR, 5] = 0.0
    assert (
        object_metrics(pred, np.array([[0.2, 0.8]]), gt_of(st2, size=size), [0]).overlap.sum() == 0
    )
    # b valid only from 5 s on: overlaps count from the first valid step up to each horizon
    st3 = st.copy()
    st3[1, CUR + 1 : 60, 5] = 0.0
    om3 = object_metrics(pred, np.array([[0.2, 0.8]]), gt_of(st3, size=size), [0])
    assert om3.overlap[0].tolist() == [0.0, 1.0, 1.0]
    # other scenes never overlap
    gt_sc = gt_of(st, size=size, scene=[0, 1])
    assert object_metrics(pred, np.array([[0.2, 0.8]]), gt_sc, [0]).overlap.sum() == 0


def test_boxes_overlap_matches_shapely() -> None:
    shapely = pytest.importorskip("shapely")
    from shapely.affinity import rotate, translate
    from shapely.geometry import box

    rng = np.random.default_rng(0)
    n = 400
    ca = rng.uniform(-3, 3, (n, 2))
    cb = rng.uniform(-3, 3, (n, 2))
    ha, hb = rng.uniform(-np.pi, np.pi, n), rng.uniform(-np.pi, np.pi, n)
    sa, sb = rng.uniform(0.5, 4, (n, 2)), rng.uniform(0.5, 4, (n, 2))
    got = boxes_overlap(ca, ha, sa, cb, hb, sb)

    def poly(c, h, s):
        p = box(-s[0] / 2, -s[1] / 2, s[0] / 2, s[1] / 2)
        return translate(rotate(p, h, use_radians=True, origin=(0, 0)), c[0], c[1])

    want = np.array(
        [poly(ca[i], ha[i], sa[i]).intersection(poly(cb[i], hb[i], sb[i])).area > 1e-9
         for i in range(n)]
    )  # fmt: skip
    assert shapely.__version__
    assert 50 < want.sum() < n - 50
    assert np.array_equal(got, want)
    # touching boxes do not overlap
    assert not boxes_overlap(np.zeros(2), np.zeros(()), np.array([2.0, 2.0]),
                             np.array([2.0, 0.0]), np.zeros(()), np.array([2.0, 2.0]))  # fmt: skip


def test_predicted_box_heading_from_positions() -> None:
    traj = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [1.0, 2.0]])
    np.testing.assert_allclose(trajectory_headings(traj), [0.0, np.pi / 4, np.pi / 2, np.pi / 2])
    # circular mean across the +-pi seam
    seam = np.array([[0.0, 0.0], [-1.0, 0.01], [-2.0, 0.0]])
    assert abs(abs(trajectory_headings(seam)[1]) - np.pi) < 1e-9


def test_average_precision_matches_reference_loop() -> None:
    def reference(conf, tp, num_gt):
        order = sorted(range(len(conf)), key=lambda i: (-conf[i], tp[i]))
        prec, rec, hits = [], [], 0
        for n, i in enumerate(order):
            hits += tp[i]
            prec.append(hits / (n + 1))
            rec.append(hits / num_gt)
        hp, hr, area = prec[-1], rec[-1], 0.0
        for i in range(len(prec) - 1, -1, -1):
            if prec[i] > hp:
                area += hp * (hr - rec[i])
                hp, hr = prec[i], rec[i]
        return area + hr * hp

    assert average_precision(np.array([0.9, 0.8]), np.array([True, False]), 2) == pytest.approx(0.5)
    assert average_precision(np.array([0.9]), np.array([True]), 1) == 1.0
    rng = np.random.default_rng(1)
    for _ in range(50):
        n = int(rng.integers(1, 30))
        conf = rng.choice([0.1, 0.3, 0.5, 0.9], n)
        tp = rng.random(n) < 0.4
        g = max(1, int(tp.sum()) + int(rng.integers(0, 3)))
        assert average_precision(conf, tp, g) == pytest.approx(reference(conf, tp.astype(int), g))


def test_map_duplicates_are_false_positives() -> None:
    st = straight_states(0.0, 0.0, 0.0, 12.0)[None]
    one = compute_motion_metrics(exact_pred(st, 1), None, gt_of(st), [0])
    assert one.average.mean_average_precision == pytest.approx(1.0)
    # 6 identical right modes with equal confidence: 5 count as false positives, sorted first
    six = compute_motion_metrics(exact_pred(st, 6), None, gt_of(st), [0])
    assert six.average.mean_average_precision == pytest.approx(1 / 6)
    # a confident right mode ahead of unconfident wrong ones keeps AP 1
    pred = exact_pred(st, 3)
    pred[0, 1:, :, 1] += 20.0
    scored = compute_motion_metrics(pred, np.array([[0.8, 0.1, 0.1]]), gt_of(st), [0])
    assert scored.average.mean_average_precision == pytest.approx(1.0)


def test_trajectory_type_buckets() -> None:
    from sparmodel.metrics import _classify_tracks

    stationary = straight_states(0.0, 0.0, 0.0, 0.1)
    straight = straight_states(0.0, 0.0, 0.0, 10.0)
    left = straight.copy()
    t = np.arange(T - CUR - 1) + 1
    ang = np.minimum(t / 40, 1.0) * (np.pi / 2)
    left[CUR + 1 :, 2] = ang
    left[CUR + 1 :, 0] = 20 * np.sin(ang)
    left[CUR + 1 :, 1] = 20 * (1 - np.cos(ang))
    gt = gt_of(np.stack([stationary, straight, left]))
    got = _classify_tracks(gt, np.arange(3), CUR)
    assert got.tolist() == [TrajectoryType.STATIONARY, TrajectoryType.STRAIGHT,
                            TrajectoryType.LEFT_TURN]  # fmt: skip


def test_input_validation() -> None:
    st = straight_states(0.0, 0.0, 0.0, 10.0)[None]
    gt = gt_of(st)
    with pytest.raises(ValueError, match="non-negative"):
        object_metrics(exact_pred(st, 2), np.array([[-1.0, 2.0]]), gt, [0])
    with pytest.raises(ValueError, match="targets"):
        object_metrics(exact_pred(st, 2), None, gt, [3])
    with pytest.raises(ValueError, match="91"):
        object_metrics(exact_pred(st, 2), None, gt_of(st[:, :11]), [0])
    with pytest.raises(ValueError, match="states must be"):
        GroundTruth.from_states(np.zeros((1, 91, 5)), [1])


def test_constant_velocity_straight_line_is_exact() -> None:
    scns = straight_scenarios(2)
    gt, targets = GroundTruth.from_scenarios(scns)
    assert targets.tolist() == [0, 1, 2, 4, 5, 6]
    pred = np.concatenate([constant_velocity_scenario(s) for s in scns])
    assert pred.shape == (6, 1, 80, 2)
    m = compute_motion_metrics(pred, None, gt, targets)
    for name in ("min_ade", "min_fde", "miss_rate", "overlap_rate"):
        assert getattr(m.average, name) == pytest.approx(0.0, abs=1e-4), name
    assert m.num_objects == 6 and len(m.rows) == 9
    # a lagged state: last valid at step 8 extrapolates over 2 more steps
    p = constant_velocity(np.zeros((1, 2)), np.array([[1.0, 0.0]]), [2])
    np.testing.assert_allclose(p[0, 0, :2, 0], [0.3, 0.4])


def test_constant_velocity_misses_a_turn() -> None:
    st = straight_states(0.0, 0.0, 0.0, 10.0)
    st[CUR + 1 :, 1] = 0.05 * (np.arange(80) + 1) ** 1.5  # drifts sideways
    scn = make_scenario("turn", st[None], [1], [7], [0])
    gt, targets = GroundTruth.from_scenarios([scn])
    m = compute_motion_metrics(constant_velocity_scenario(scn), None, gt, targets)
    lateral_8s = 0.05 * 80**1.5
    assert m.get("VEHICLE", 8).min_fde == pytest.approx(lateral_8s, rel=1e-4)
    assert m.get("VEHICLE", 8).miss_rate == 1.0


def test_rich_table_renders() -> None:
    from rich.console import Console

    st = straight_states(0.0, 0.0, 0.0, 10.0)[None]
    m = compute_motion_metrics(exact_pred(st, 1), None, gt_of(st), [0])
    con = Console(record=True, width=120)
    con.print(m.table())
    text = con.export_text()
    assert "VEHICLE" in text and "AVERAGE" in text and "minFDE" in text


def test_metrics_invariant_under_rigid_motion_and_mode_permutation_of_extras() -> None:
    rng = np.random.default_rng(3)
    n = 12
    st = np.stack(
        [straight_states(*rng.uniform(-30, 30, 2), rng.uniform(-np.pi, np.pi),
                         rng.uniform(0, 15)) for _ in range(n)]
    )  # fmt: skip
    st[..., 2] += rng.normal(0, 0.2, st[..., 2].shape)  # headings not exactly along the motion
    st[:, :, 5] = rng.random((n, T)) > 0.1
    st[:, CUR, 5] = 1
    size = rng.uniform(1, 5, (n, 2))
    pred = exact_pred(st, 6) + rng.normal(0, 2.0, (n, 6, 16, 2))
    scores = rng.random((n, 6))
    types = rng.integers(1, 4, n)
    targets = np.arange(8)
    base = object_metrics(pred[:8], scores[:8], gt_of(st, types=types, size=size), targets)

    ang, shift = 1.1, np.array([5000.0, -3000.0])
    c, s = np.cos(ang), np.sin(ang)
    rot = np.array([[c, -s], [s, c]])
    st2 = st.copy()
    st2[..., 0:2] = st[..., 0:2] @ rot.T + shift
    st2[..., 3:5] = st[..., 3:5] @ rot.T
    st2[..., 2] = st[..., 2] + ang
    pred2 = pred @ rot.T + shift
    moved = object_metrics(pred2[:8], scores[:8], gt_of(st2, types=types, size=size), targets)
    for name in ("min_ade", "min_fde", "miss", "overlap"):
        np.testing.assert_allclose(
            getattr(moved, name), getattr(base, name), atol=1e-6, err_msg=name
        )
    assert np.array_equal(moved.true_positive, base.true_positive)
    assert np.array_equal(moved.trajectory_type, base.trajectory_type)
    # minADE/minFDE/MR do not depend on the order of the six modes
    perm = rng.permutation(6)
    shuffled = object_metrics(
        pred[:8, perm], scores[:8, perm], gt_of(st, types=types, size=size), targets
    )
    for name in ("min_ade", "min_fde", "miss", "overlap"):
        np.testing.assert_allclose(getattr(shuffled, name), getattr(base, name), err_msg=name)
    assert (base.min_fde[~np.isnan(base.min_fde)] >= 0).all()


def test_top_modes_selects_by_score_and_scores_the_most_likely_mode() -> None:
    # two objects, three modes; endpoint errors of the modes at 8 s: 0, 10, 20 m
    st = straight_states(0.0, 0.0, 0.0, 10.0)[None]
    gt = gt_of(st)
    truth = exact_pred(st, 1)[0, 0]  # [16, 2]
    modes = np.stack([truth + [0.0, dy] for dy in (0.0, 10.0, 20.0)])  # [3, 16, 2]
    traj = np.stack([modes, modes])  # [2, 3, 16, 2]
    scores = np.array([[0.1, 0.7, 0.2], [0.5, 0.5, 0.1]])
    top, top_score = top_modes(traj, scores, 1)
    assert top.shape == (2, 1, 16, 2)
    np.testing.assert_array_equal(top[:, 0, -1, 1] - truth[-1, 1], [10.0, 0.0])  # tie: first
    np.testing.assert_array_equal(top_score, [[0.7], [0.5]])
    two, _ = top_modes(traj, scores, 2)
    np.testing.assert_array_equal(two[0, :, -1, 1] - truth[-1, 1], [10.0, 20.0])
    # the most likely mode's FDE through the official code, beside best of three
    one = object_metrics(top[:1], None, gt, [0])
    best = object_metrics(traj[:1], scores[:1], gt, [0])
    assert one.min_fde[0, 2] == pytest.approx(10.0) and best.min_fde[0, 2] == pytest.approx(0.0)
    with pytest.raises(ValueError, match="k must be in 1..3"):
        top_modes(traj, scores, 4)
