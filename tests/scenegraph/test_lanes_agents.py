"""Lane resampling, lane frame, cutting with topology carry-over; agent features."""

from __future__ import annotations

import numpy as np
import pytest
from scenegraph.build import build_scene_graph
from scenegraph.config import GraphConfig
from scenegraph.graph import EdgeKind
from sg_scenes import Agent, Lane, edges, make_scenario, straight


def test_resampling_and_lane_frame() -> None:
    # an L-shaped lane: 10 m along +y, then 10 m along -x; arc length 20 m
    pts = [[5, 5], [5, 10], [5, 15], [0, 15], [-5, 15]]
    g = build_scene_graph(make_scenario([Lane(1, pts)], []), GraphConfig())
    ln = g.lanes
    np.testing.assert_allclose(ln.pose[0], [5, 5, np.pi / 2], atol=1e-12)
    assert ln.length[0] == pytest.approx(20.0)
    # in the lane frame: x along the first segment (+y global), y to its left (-x global)
    want = [[2 * k, 0] for k in range(6)] + [[10, 2 * k] for k in range(1, 6)]
    np.testing.assert_allclose(ln.points[0], want, atol=1e-5)


def test_cutting_topology_carry_over() -> None:
    """Lane 1 (0..25 m) cut at 10 m into 3 pieces of 8.33 m; exits to lane 2 (25..30 m, not
    cut); lane 0 enters lane 1; lane 3 is a left neighbour of lane 1 along its last 10 m only."""
    lanes = [
        Lane(0, straight(-5, 0, 0, 0, 6), exits=[1]),
        Lane(
            1,
            straight(0, 0, 25, 0, 26),
            entries=[0],
            exits=[2],
            left=[3],
            neighbor_ranges={3: (15, 25, 0, 10)},
        ),  # fmt: skip
        Lane(2, straight(25, 0, 30, 0, 6), entries=[1]),
        Lane(3, straight(15, 3.5, 25, 3.5, 11), right=[1], neighbor_ranges={1: (0, 10, 15, 25)}),
    ]
    g = build_scene_graph(make_scenario(lanes, []), GraphConfig(max_lane_length=10.0))
    ln = g.lanes
    assert ln.feature_id.tolist() == [0, 1, 1, 1, 2, 3]
    assert ln.piece.tolist() == [0, 0, 1, 2, 0, 0]
    np.testing.assert_allclose(ln.length, [5, 25 / 3, 25 / 3, 25 / 3, 5, 10], atol=1e-9)
    np.testing.assert_allclose(ln.pose[1:4, 0], [0, 25 / 3, 50 / 3], atol=1e-9)
    # F (sender = exit lane of the receiver): 0 <- 1.0, 1.0 <- 1.1, 1.1 <- 1.2, 1.2 <- 2
    assert edges(g, "L2L_F") == {(1, 0), (2, 1), (3, 2), (4, 3)}
    o = g.relations["L2L_O"]
    kinds = {(int(s), int(d)): int(k) for s, d, k in zip(*o.edge_index(), o.kind, strict=True)}
    # lane 3 covers arc 15..25 of lane 1: pieces 1.1 (8.3..16.7) and 1.2 (16.7..25)
    assert kinds[(5, 2)] == EdgeKind.LEFT and kinds[(5, 3)] == EdgeKind.LEFT
    assert (5, 1) not in kinds
    assert kinds[(2, 5)] == EdgeKind.RIGHT and kinds[(3, 5)] == EdgeKind.RIGHT
    assert (1, 5) not in kinds
    assert kinds[(0, 1)] == EdgeKind.PREDECESSOR and kinds[(3, 4)] == EdgeKind.PREDECESSOR
    assert kinds[(2, 1)] == EdgeKind.SUCCESSOR and kinds[(1, 2)] == EdgeKind.PREDECESSOR


def test_cut_exact_multiple() -> None:
    g = build_scene_graph(
        make_scenario([Lane(1, straight(0, 0, 30, 0))], []), GraphConfig(max_lane_length=10.0)
    )
    np.testing.assert_allclose(g.lanes.length, [10, 10, 10], atol=1e-9)


def test_agent_history_features() -> None:
    """Agent heading +45 deg at 10 m/s, valid at every step: in its own frame it moves along +x
    by 1 m per step; the first step has no displacement."""
    h = np.pi / 4
    g = build_scene_graph(make_scenario([], [Agent(100, 200, h, speed=10.0)]), GraphConfig())
    a = g.agents
    np.testing.assert_allclose(a.pose[0], [100, 200, h], atol=1e-6)
    hist = a.history[0]
    np.testing.assert_allclose(hist[0, :2], [0, 0])
    np.testing.assert_allclose(hist[1:, 0], 1.0, atol=1e-5)
    np.testing.assert_allclose(hist[:, 1], 0.0, atol=1e-5)
    np.testing.assert_allclose(hist[:, 2:4], [[10, 0]] * 11, atol=1e-4)
    np.testing.assert_allclose(hist[:, 4:7], [[1, 0, 1]] * 11, atol=1e-6)
    np.testing.assert_allclose(a.future[0, :, 0], np.arange(1, 81), atol=1e-4)
    assert a.future_valid.all() and a.visible[0] and a.is_sdc[0] and a.to_predict[0]
    np.testing.assert_allclose(a.static[0], [4.5, 2.0, 1.5])


def test_agent_frame_at_last_valid_step_and_masks() -> None:
    scn = make_scenario([], [Agent(0, 0, 0.0, speed=10.0), Agent(5, 5, visible=False)])
    tr = scn.tracks
    tr.valid[0, 10] = False  # agent 0 invalid now: frame at step 9
    tr.valid[0, 4] = False
    tr.valid[0, 50:] = False
    g = build_scene_graph(scn, GraphConfig())
    a = g.agents
    np.testing.assert_allclose(a.pose[0], [-1.0, 0.0, 0.0], atol=1e-9)  # x at step 9
    assert not a.visible[0]
    hist = a.history[0]
    assert hist[4, 6] == 0 and hist[10, 6] == 0 and hist[3, 6] == 1
    np.testing.assert_allclose(hist[[4, 10], :6], 0.0)  # invalid steps: everything zero
    np.testing.assert_allclose(hist[[0, 5], :2], 0.0)  # no displacement without a predecessor
    np.testing.assert_allclose(hist[[0, 5], 2:6], [[10, 0, 1, 0]] * 2, atol=1e-5)
    np.testing.assert_allclose(hist[6, :2], [1.0, 0.0], atol=1e-6)
    assert a.future_valid[0, :39].all() and not a.future_valid[0, 39:].any()
    np.testing.assert_allclose(a.future[0, 39:], 0.0)
    # a track valid only in the future is not an agent
    scn2 = make_scenario([], [Agent(0, 0), Agent(1, 1)])
    scn2.tracks.valid[1, :11] = False
    assert build_scene_graph(scn2).agents.num_nodes == 1


def test_test_split_without_future() -> None:
    """WOMD test split: 11 steps per track, no futures."""
    from dataclasses import replace

    scn = make_scenario([Lane(1, straight(0, 0, 20, 0))], [Agent(5, 0, speed=3.0)])
    tr = scn.tracks
    short = replace(
        tr,
        **{
            k: getattr(tr, k)[:, :11]
            for k in (
                "center_x",
                "center_y",
                "center_z",
                "length",
                "width",
                "height",
                "heading",
                "velocity_x",
                "velocity_y",
                "valid",
            )
        },  # fmt: skip
    )
    scn = replace(scn, tracks=short, timestamps_seconds=scn.timestamps_seconds[:11])
    g = build_scene_graph(scn, GraphConfig())
    assert g.agents.future.shape == (1, 80, 2) and not g.agents.future_valid.any()
    assert g.relations["L2A"].num_edges == 1
