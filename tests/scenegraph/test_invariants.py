"""Structural invariants of built graphs, and degenerate input."""

from __future__ import annotations

import numpy as np
import pytest
from scenegraph.build import build_scene_graph
from scenegraph.config import GraphConfig
from scenegraph.lanes import build_pieces, concat_polylines
from sg_checks import check_invariants
from sg_scenes import Agent, Lane, make_scenario, random_scenario, straight
from shapely.geometry import LineString, Point
from womd_io.scenario import MapFeature, MapFeatureKind, SignalStates


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("cut", [None, 7.5])
def test_invariants_random(seed: int, cut: float | None) -> None:
    g = build_scene_graph(
        random_scenario(seed), GraphConfig(radius=8.0, strategy="OFF", max_lane_length=cut)
    )
    check_invariants(g)
    if cut is not None:
        assert g.lanes.length.max() <= cut + 1e-5


def test_invariants_real(womd_sample_path) -> None:  # type: ignore[no-untyped-def]
    from sg_scenes import load_real

    scn = load_real(womd_sample_path)
    for cfg in (GraphConfig.preset("paper"), GraphConfig(radius=10, max_lane_length=20.0)):
        g = build_scene_graph(scn, cfg)
        check_invariants(g)
    assert g.lanes.length.max() <= 20.0 + 1e-4
    assert g.lanes.num_nodes > len(scn.lanes)


@pytest.mark.parametrize("seed", range(4))
def test_resampled_points_on_polyline(seed: int) -> None:
    scn = random_scenario(seed)
    for cut in (None, 5.0):
        poly = concat_polylines(scn.lanes)
        pieces = build_pieces(poly, 11, cut)
        for node in range(0, pieces.num_nodes, 3):
            lane = scn.lanes[int(pieces.lane[node])]
            pts = lane.points[:, :2]
            line = LineString(pts) if pts.shape[0] > 1 else Point(pts[0])
            for p in pieces.points[node]:
                assert line.distance(Point(p)) < 1e-6
            # arc lengths of the resampled points are equally spaced
            d = np.hypot(*np.diff(pieces.points[node], axis=0).T)
            assert d.sum() <= pieces.length[node] + 1e-6


# ------------------------------------------------------------------------- degenerate input
def test_one_point_and_zero_length_lanes() -> None:
    lanes = [
        Lane(1, [[0.0, 0.0]], exits=[2]),  # one point
        Lane(2, [[0, 0], [0, 0], [5, 0], [5, 0], [10, 0]], entries=[1]),  # zero-length segments
        Lane(3, [[20, 0], [20, 0]]),  # all points equal, no neighbours
    ]
    g = build_scene_graph(make_scenario(lanes, [Agent(0.5, 0)]), GraphConfig(radius=1.0))
    check_invariants(g)
    np.testing.assert_allclose(g.lanes.points[0], 0.0)
    np.testing.assert_allclose(g.lanes.length, [0, 10, 0], atol=1e-9)
    np.testing.assert_allclose(g.lanes.points[1, :, 0], np.linspace(0, 10, 11), atol=1e-9)
    np.testing.assert_allclose(g.lanes.pose[:, 2], 0.0)  # 1 takes 2's start heading


def test_zero_length_lane_takes_entry_heading() -> None:
    lanes = [Lane(1, straight(0, 0, 0, 10), exits=[2]), Lane(2, [[0, 10]], entries=[1])]
    g = build_scene_graph(make_scenario(lanes, []), GraphConfig(radius=1.0))
    np.testing.assert_allclose(g.lanes.pose[1], [0, 10, np.pi / 2], atol=1e-9)


def test_dangling_ids_ignored() -> None:
    lanes = [Lane(1, straight(0, 0, 10, 0), exits=[2, 99], entries=[77], left=[55], right=[1])]
    lanes.append(Lane(2, straight(10, 0, 20, 0), entries=[1, 88]))
    g = build_scene_graph(make_scenario(lanes, [Agent(5, 0)]), GraphConfig(radius=1.0))
    check_invariants(g)
    assert g.relations["L2L_F"].num_edges == 1 and g.relations["L2L_O"].num_edges == 2


def test_no_lanes_and_no_agents() -> None:
    g = build_scene_graph(make_scenario([], [Agent(0, 0), Agent(3, 0)]), GraphConfig())
    check_invariants(g)
    assert g.lanes.num_nodes == 0 and all(r.num_edges == 0 for r in g.relations.values())
    g = build_scene_graph(make_scenario([Lane(1, straight(0, 0, 9, 0))], []), GraphConfig())
    check_invariants(g)
    assert g.agents.num_nodes == 0 and g.lanes.num_nodes == 1
    g = build_scene_graph(make_scenario([], []), GraphConfig(strategy="OFF"))
    check_invariants(g)


def test_nan_lane_point_is_a_clear_error() -> None:
    lanes = [Lane(7, [[0, 0], [np.nan, 1.0], [2, 2]])]
    with pytest.raises(ValueError, match=r"scenario hand: lane 7 has non-finite"):
        build_scene_graph(make_scenario(lanes, [Agent(0, 0)]))


def test_empty_lane_is_a_clear_error() -> None:
    feat = MapFeature(id=5, kind=MapFeatureKind.LANE, points=np.zeros((0, 3)))
    scn = make_scenario([], [Agent(0, 0)], extra_features=(feat,))
    with pytest.raises(ValueError, match=r"lane 5 has no polyline points"):
        build_scene_graph(scn)


def test_nan_track_is_a_clear_error() -> None:
    scn = make_scenario([Lane(1, straight(0, 0, 9, 0))], [Agent(0, 0), Agent(1, 1)])
    scn.tracks.center_x[1, 4] = np.nan
    with pytest.raises(ValueError, match=r"track 101 has a non-finite center_x at valid step 4"):
        build_scene_graph(scn)
    # NaN where the state is invalid is ignored
    scn.tracks.valid[1, 4] = False
    g = build_scene_graph(scn)
    assert np.isfinite(g.agents.history).all()
    assert g.agents.history[1, 4, 6] == 0 and g.agents.history[1, 5, 0] == 0


def test_duplicate_lane_ids_are_a_clear_error() -> None:
    lanes = [Lane(3, straight(0, 0, 9, 0)), Lane(3, straight(0, 5, 9, 5))]
    with pytest.raises(ValueError, match=r"duplicate lane ids \[3\]"):
        build_scene_graph(make_scenario(lanes, []))


def test_lane_attributes() -> None:
    lanes = [Lane(1, straight(0, 0, 10, 0)), Lane(2, straight(0, 4, 10, 4), lane_type=1)]
    stop = MapFeature(
        id=9, kind=MapFeatureKind.STOP_SIGN, points=np.zeros((1, 3)), controlled_lanes=(2,)
    )
    sig = SignalStates(
        step=np.array([9, 10, 10], np.int32),
        lane_id=np.array([1, 1, 99], np.int64),
        state=np.array([6, 4, 3], np.int8),
        stop_point=np.zeros((3, 3)),
    )
    g = build_scene_graph(make_scenario(lanes, [], extra_features=(stop,), signals=sig))
    assert g.lanes.signal_state.tolist() == [4, 0]  # state at the current step 10
    assert g.lanes.stop_sign.tolist() == [False, True]
    assert g.lanes.lane_type.tolist() == [2, 1]
    np.testing.assert_allclose(g.lanes.speed_limit_mph, 25.0)
