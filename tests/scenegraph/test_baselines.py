"""Distance and dense baselines on hand-built graphs with known answers."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st
from scenegraph.baselines import (
    build_dense_graph,
    build_distance_graph,
    edge_lengths,
    equal_reach_radius,
    lane_points_global,
)
from scenegraph.geometry import edge_attr
from test_baselines_helpers import assert_csr_valid, edge_set, make_graph


def opposite_lanes_graph():
    """Two 40 m lanes 8 m apart in opposite directions, no topological connection.

    Lane 0 runs east along y = 0 from x = 0; lane 1 runs west along y = 8 from x = 40.
    Agent 0 drives east on lane 0 at x = 20, agent 1 west on lane 1 at x = 20 (8 m apart).
    """
    return make_graph(
        agent_pose=[(20.0, 0.0, 0.0), (20.0, 8.0, math.pi)],
        lane_pose=[(0.0, 0.0, 0.0), (40.0, 8.0, math.pi)],
        lane_length=40.0,
        edges={"A2L": [(0, 0), (1, 1)]},
    )


def test_opposite_lanes_10m_distance_graph_has_a2a_edges() -> None:
    # radius 10 m for both relations: the agents are 8 m apart, each lane 8 m from the other agent
    d = build_distance_graph(opposite_lanes_graph(), l2a_radius=10.0, a2a_radius=10.0)
    assert edge_set(d.relations["A2A"]) == {(0, 1), (1, 0)}
    assert edge_set(d.relations["L2A"]) == {(0, 0), (1, 0), (0, 1), (1, 1)}
    # receiver frames: agent 0 heads east, sees agent 1 8 m to its left, heading opposite
    a2a = d.relations["A2A"]
    np.testing.assert_allclose(a2a.attr[0], [0.0, 8.0, -1.0, 0.0], atol=1e-5)  # 1 -> 0
    np.testing.assert_allclose(a2a.attr[1], [0.0, 8.0, -1.0, 0.0], atol=1e-5)  # 0 -> 1
    # A2L is kept from the input
    assert edge_set(d.relations["A2L"]) == {(0, 0), (1, 1)}


def test_opposite_lanes_small_radius_distance_graph_has_no_a2a() -> None:
    # radius 5 m: 8 m apart is out of reach; each agent only hears its own lane (0 m away)
    d = build_distance_graph(opposite_lanes_graph(), l2a_radius=5.0, a2a_radius=5.0)
    assert d.relations["A2A"].num_edges == 0
    assert edge_set(d.relations["L2A"]) == {(0, 0), (1, 1)}


def test_radius_is_inclusive_and_exact() -> None:
    # agents at x = 0, 50, 100.5 on one line: 50 m pairs are in at 50 m, 50.5 m is out
    g = make_graph(
        agent_pose=[(0.0, 0.0, 0.0), (50.0, 0.0, 0.0), (100.5, 0.0, 0.0)],
        lane_pose=[(1000.0, 1000.0, 0.0)],
    )
    d = build_distance_graph(g, l2a_radius=30.0, a2a_radius=50.0)
    assert edge_set(d.relations["A2A"]) == {(0, 1), (1, 0)}
    assert d.relations["L2A"].num_edges == 0  # the lane is 1.4 km away


def test_l2a_uses_the_resampled_polyline_in_global_frame() -> None:
    # lane heading north (pi/2) from (5, 5), 100 m long: points every 10 m along x = 5.
    # The agent at (34, 50) is 29 m east of the segment (5, 45)-(5, 55), sqrt(29^2 + 5^2) =
    # 29.43 m from its nearest resampled point.
    g = make_graph(agent_pose=[(34.0, 50.0, 0.0)], lane_pose=[(5.0, 5.0, math.pi / 2)],
                   lane_length=100.0)  # fmt: skip
    pts = lane_points_global(g)
    np.testing.assert_allclose(pts[0, :, 0], 5.0, atol=1e-9)
    np.testing.assert_allclose(pts[0, :, 1], 5.0 + np.arange(11) * 10.0, atol=1e-9)
    assert build_distance_graph(g, l2a_radius=29.2).relations["L2A"].num_edges == 1
    assert build_distance_graph(g, l2a_radius=28.9).relations["L2A"].num_edges == 0
    # L2A geometry: lane pose (5, 5, pi/2) seen from the agent at (34, 50) heading east
    d = build_distance_graph(g, l2a_radius=30.0)
    np.testing.assert_allclose(d.relations["L2A"].attr[0], [-29.0, -45.0, 0.0, 1.0], atol=1e-5)
    assert edge_lengths(d, "L2A") == pytest.approx([29.0])
    # beyond the lane's end the distance is to the end point: (5, 105) from (8, 109) is 5 m
    far = make_graph(agent_pose=[(8.0, 109.0, 0.0)], lane_pose=[(5.0, 5.0, math.pi / 2)],
                     lane_length=100.0)  # fmt: skip
    assert build_distance_graph(far, l2a_radius=5.0).relations["L2A"].num_edges == 1
    assert build_distance_graph(far, l2a_radius=4.99).relations["L2A"].num_edges == 0


def test_invisible_agents_neither_send_nor_receive() -> None:
    g = make_graph(
        agent_pose=[(0.0, 0.0, 0.0), (1.0, 0.0, 0.0), (2.0, 0.0, 0.0)],
        lane_pose=[(0.0, 0.0, 0.0)],
        visible=[True, False, True],
    )
    d = build_distance_graph(g)
    assert edge_set(d.relations["A2A"]) == {(0, 2), (2, 0)}
    assert edge_set(d.relations["L2A"]) == {(0, 0), (0, 2)}
    assert d.relations["L2A"].num_dst == 3 and d.relations["A2A"].num_dst == 3


def test_scenes_of_a_collated_graph_never_connect() -> None:
    # two scenes with the same coordinates (synthetic scenes overlap in the global frame)
    g = make_graph(
        agent_pose=[(0.0, 0.0, 0.0), (5.0, 0.0, 0.0), (0.0, 0.0, 0.0), (5.0, 0.0, 0.0)],
        lane_pose=[(0.0, 0.0, 0.0), (0.0, 0.0, 0.0)],
        agent_scene=[0, 0, 1, 1],
        lane_scene=[0, 1],
    )
    d = build_distance_graph(g, l2a_radius=10.0, a2a_radius=10.0)
    assert edge_set(d.relations["A2A"]) == {(0, 1), (1, 0), (2, 3), (3, 2)}
    assert edge_set(d.relations["L2A"]) == {(0, 0), (0, 1), (1, 2), (1, 3)}


def _brute_force(g, l2a_r: float, a2a_r: float):
    """Pair by pair with shapely's point-to-linestring distance (independent of the KD-tree)."""
    vis = np.flatnonzero(g.agents.visible)
    xy = g.agents.pose[:, :2]
    lines = shapely.linestrings(lane_points_global(g))
    l2a = set()
    for a in vis:
        d = shapely.distance(shapely.points(xy[a]), lines)
        for lane in np.flatnonzero((d <= l2a_r) & (g.lane_scene == g.agent_scene[a])):
            l2a.add((int(lane), int(a)))
    a2a = set()
    for i in vis:
        for j in vis:
            same = g.agent_scene[i] == g.agent_scene[j]
            if i != j and same and np.hypot(*(xy[i] - xy[j])) <= a2a_r:
                a2a.add((int(j), int(i)))
    return l2a, a2a


def test_distance_graph_matches_brute_force_on_random_collated_scenes() -> None:
    rng = np.random.default_rng(7)
    na, nl = 60, 40
    offset = np.array([3000.0, -2000.0, 0.0])
    ap = np.column_stack([rng.uniform(0, 150, (na, 2)), rng.uniform(-np.pi, np.pi, na)]) + offset
    lp = np.column_stack([rng.uniform(0, 150, (nl, 2)), rng.uniform(-np.pi, np.pi, nl)]) + offset
    g = make_graph(
        agent_pose=ap,
        lane_pose=lp,
        lane_length=rng.uniform(5, 60, nl),
        visible=rng.random(na) < 0.7,
        agent_scene=rng.integers(0, 3, na),
        lane_scene=rng.integers(0, 3, nl),
    )
    d = build_distance_graph(g, l2a_radius=20.0, a2a_radius=35.0)
    l2a, a2a = _brute_force(g, 20.0, 35.0)
    assert edge_set(d.relations["L2A"]) == l2a and len(l2a) > 20
    assert edge_set(d.relations["A2A"]) == a2a and len(a2a) > 50
    assert_csr_valid(d.relations["L2A"], nl)
    assert_csr_valid(d.relations["A2A"], na)
    # geometry agrees with the formula R(-theta_i)(p_j - p_i), wrap(theta_j - theta_i)
    rel = d.relations["A2A"]
    src, dst = rel.edge_index()
    np.testing.assert_allclose(rel.attr, edge_attr(ap, ap, src, dst), atol=1e-6)
    np.testing.assert_allclose(np.hypot(rel.attr[:, 0], rel.attr[:, 1]),
                               edge_lengths(d, "A2A"), rtol=1e-5)  # fmt: skip
    assert edge_lengths(d, "A2A").max() <= 35.0
    assert edge_lengths(d, "L2A").max() <= 20.0 + 1e-9
    lines = shapely.linestrings(lane_points_global(g)[d.relations["L2A"].indices])
    agents = shapely.points(g.agents.pose[d.relations["L2A"].targets(), :2])
    np.testing.assert_allclose(edge_lengths(d, "L2A"), shapely.distance(agents, lines), atol=1e-9)


def test_kept_relations_and_nodes_are_the_inputs() -> None:
    g = make_graph(
        agent_pose=[(0.0, 0.0, 0.0)],
        lane_pose=[(0.0, 0.0, 0.0), (20.0, 0.0, 0.0)],
        edges={"A2L": [(0, 0)], "L2L_F": [(1, 0)], "L2L_O": [(1, 0), (0, 1)]},
    )
    for d in (build_distance_graph(g), build_dense_graph(g)):
        for name in ("A2L", "L2L_F", "L2L_O"):
            assert d.relations[name] is g.relations[name]
        assert d.agents is g.agents and d.lanes is g.lanes
        assert d.scenario_ids == g.scenario_ids


def test_bad_radius_is_a_clear_error() -> None:
    g = opposite_lanes_graph()
    with pytest.raises(ValueError, match="l2a_radius must be a positive"):
        build_distance_graph(g, l2a_radius=0.0)
    with pytest.raises(ValueError, match="a2a_radius must be a positive"):
        build_distance_graph(g, a2a_radius=float("nan"))


def test_empty_graphs() -> None:
    g = make_graph(agent_pose=np.zeros((0, 3)), lane_pose=np.zeros((0, 3)))
    for d in (build_distance_graph(g), build_dense_graph(g)):
        assert d.relations["L2A"].num_edges == 0 and d.relations["A2A"].num_edges == 0
        assert d.relations["L2A"].indptr.tolist() == [0]
    one = make_graph(agent_pose=[(0.0, 0.0, 0.0)], lane_pose=np.zeros((0, 3)))
    assert build_distance_graph(one).relations["A2A"].num_edges == 0
    assert build_dense_graph(one).relations["A2A"].indptr.tolist() == [0, 0]


def test_dense_graph_counts_per_scene_blocks() -> None:
    rng = np.random.default_rng(3)
    # 3 scenes, nodes interleaved (not contiguous by scene) to exercise the block arithmetic
    a_scene = np.array([0, 1, 2, 0, 1, 1, 2, 0, 0, 2, 1])
    l_scene = np.array([2, 0, 1, 1, 0, 2, 2, 1, 0])
    visible = np.array([1, 1, 0, 1, 1, 0, 1, 1, 0, 1, 1], bool)
    g = make_graph(
        agent_pose=rng.normal(size=(a_scene.size, 3)),
        lane_pose=rng.normal(size=(l_scene.size, 3)),
        visible=visible,
        agent_scene=a_scene,
        lane_scene=l_scene,
    )
    d = build_dense_graph(g)
    nvis = np.bincount(a_scene[visible], minlength=3)
    nlanes = np.bincount(l_scene, minlength=3)
    assert d.relations["L2A"].num_edges == int((nlanes * nvis).sum()) == 3 * 3 + 3 * 3 + 3 * 2
    assert d.relations["A2A"].num_edges == int((nvis * (nvis - 1)).sum()) == 6 + 6 + 2
    want_l2a = {
        (lane, a)
        for a in np.flatnonzero(visible)
        for lane in range(l_scene.size)
        if l_scene[lane] == a_scene[a]
    }
    want_a2a = {
        (j, i)
        for i in np.flatnonzero(visible)
        for j in np.flatnonzero(visible)
        if i != j and a_scene[i] == a_scene[j]
    }
    assert edge_set(d.relations["L2A"]) == want_l2a
    assert edge_set(d.relations["A2A"]) == want_a2a
    assert_csr_valid(d.relations["L2A"], l_scene.size)
    assert_csr_valid(d.relations["A2A"], a_scene.size)
    rel = d.relations["L2A"]
    src, dst = rel.edge_index()
    np.testing.assert_allclose(
        rel.attr, edge_attr(g.lanes.pose, g.agents.pose, src, dst), atol=1e-6
    )
    assert d.relations["A2L"] is g.relations["A2L"]  # kept unless asked for

    # A2L dense as well: every visible agent -> every lane of its scene
    full = build_dense_graph(g, relations=("A2L", "L2A", "A2A"))
    a2l = full.relations["A2L"]
    assert a2l.num_edges == int((nlanes * nvis).sum())
    assert edge_set(a2l) == {(a, lane) for lane, a in want_l2a}
    assert_csr_valid(a2l, a_scene.size)
    src, dst = a2l.edge_index()
    np.testing.assert_allclose(
        a2l.attr, edge_attr(g.agents.pose, g.lanes.pose, src, dst), atol=1e-6
    )
    assert (a2l.src, a2l.dst) == ("agent", "lane")
    assert edge_set(full.relations["L2A"]) == want_l2a
    only_a2l = build_dense_graph(g, relations=("A2L",))
    assert only_a2l.relations["L2A"] is g.relations["L2A"]
    with pytest.raises(ValueError, match="relations must be a non-empty subset"):
        build_dense_graph(g, relations=("L2L_F",))
    with pytest.raises(ValueError, match="relations must be a non-empty subset"):
        build_dense_graph(g, relations=())


def test_dense_contains_every_distance_graph() -> None:
    g = opposite_lanes_graph()
    dense = build_dense_graph(g)
    dist = build_distance_graph(g, l2a_radius=1e4, a2a_radius=1e4)
    for name in ("L2A", "A2A"):
        assert edge_set(dist.relations[name]) == edge_set(dense.relations[name])


def test_equal_reach_radius_on_known_lengths() -> None:
    # agent 0 at the origin hears agents 1..20 placed at distances 1..20 m
    n = 20
    poses = [(0.0, 0.0, 0.0)] + [
        (k * math.cos(k), k * math.sin(k), 0.3 * k) for k in range(1, n + 1)
    ]
    g = make_graph(
        agent_pose=poses,
        lane_pose=[(0.0, 0.0, 0.0)],
        edges={"A2A": [(k, 0) for k in range(1, n + 1)]},
    )
    np.testing.assert_allclose(np.sort(edge_lengths(g, "A2A")), np.arange(1, n + 1), atol=1e-9)
    # 95 % of 20 lengths = 19 edges covered: the 19th smallest length
    assert equal_reach_radius(g) == pytest.approx(19.0)
    assert equal_reach_radius(g, quantile=0.5) == pytest.approx(10.0)
    assert equal_reach_radius(g, quantile=1.0) == pytest.approx(20.0)
    r = equal_reach_radius(g)
    covered = build_distance_graph(g, a2a_radius=r).relations["A2A"]
    assert len(edge_set(g.relations["A2A"]) & edge_set(covered)) >= 0.95 * n


def test_equal_reach_radius_errors() -> None:
    g = opposite_lanes_graph()
    with pytest.raises(ValueError, match="has no A2A edges"):
        equal_reach_radius(g)
    with pytest.raises(ValueError, match=r"quantile must be in \(0, 1\]"):
        equal_reach_radius(g, quantile=0.0)
    with pytest.raises(ValueError, match="relation must be 'A2A' or 'L2A'"):
        edge_lengths(g, "A2L")


def test_opposite_lanes_from_a_scenario_sparse_2m_none_distance_10m_one() -> None:
    # The case, built by the real builder: opposite-direction lanes 8 m apart without
    # any topological connection. Sparse graph at A2L radius 2 m: each agent aligns to its own
    # lane only, so no strategy connects them; the 10 m distance graph does.
    from scenegraph.build import build_scene_graph
    from scenegraph.config import GraphConfig
    from sg_scenes import Agent, Lane, make_scenario, straight

    scn = make_scenario(
        [Lane(1, straight(0.0, 0.0, 40.0, 0.0)), Lane(2, straight(40.0, 8.0, 0.0, 8.0))],
        [Agent(20.0, 0.0, 0.0, speed=5.0), Agent(20.0, 8.0, math.pi, speed=5.0)],
    )
    for strategy in ("", "F", "OFF", "OOO"):
        g = build_scene_graph(scn, GraphConfig(radius=2.0, strategy=strategy))
        assert edge_set(g.relations["A2L"]) == {(0, 0), (1, 1)}
        assert g.relations["A2A"].num_edges == 0, strategy
        d = build_distance_graph(g, l2a_radius=10.0, a2a_radius=10.0)
        assert edge_set(d.relations["A2A"]) == {(0, 1), (1, 0)}
        assert edge_set(d.relations["L2A"]) == {(0, 0), (1, 0), (0, 1), (1, 1)}
        assert_csr_valid(d.relations["A2A"], 2)
        # same geometry convention as the sparse graph: agent 1 is 8 m to agent 0's left
        np.testing.assert_allclose(d.relations["A2A"].attr[0], [0.0, 8.0, -1.0, 0.0], atol=1e-4)
        assert d.relations["A2L"] is g.relations["A2L"]


def test_baselines_on_collated_built_graphs() -> None:
    # two built scenes, identical coordinates, collated block-diagonally by SG-CORE's collate:
    # the baselines of the batch are the per-scene baselines shifted by the node offsets
    from scenegraph.build import build_scene_graph
    from scenegraph.collate import collate, node_offsets
    from scenegraph.config import GraphConfig
    from sg_scenes import Agent, Lane, make_scenario, straight

    chain = [
        Lane(1, straight(0, 0, 20, 0), exits=[2]),
        Lane(2, straight(20, 0, 40, 0), entries=[1]),
    ]
    scn_a = make_scenario(chain, [Agent(5, 0), Agent(30, 0), Agent(12, 6)], scenario_id="a")
    scn_b = make_scenario(chain[:1], [Agent(2, 0), Agent(9, 1)], scenario_id="b")
    graphs = [build_scene_graph(s, GraphConfig(radius=2.0, strategy="F")) for s in (scn_a, scn_b)]
    batch = collate(graphs)
    ao, lo = node_offsets(graphs, "agent"), node_offsets(graphs, "lane")
    for fn in (lambda g: build_distance_graph(g, 10.0, 20.0), build_dense_graph):
        whole = fn(batch)
        parts = [fn(g) for g in graphs]
        for name, (src_off, dst_off) in {"L2A": (lo, ao), "A2A": (ao, ao)}.items():
            want = {
                (s + int(src_off[b]), t + int(dst_off[b]))
                for b, p in enumerate(parts)
                for s, t in edge_set(p.relations[name])
            }
            assert edge_set(whole.relations[name]) == want
            cat = np.concatenate([p.relations[name].attr for p in parts])
            np.testing.assert_array_equal(whole.relations[name].attr, cat)
    dense = build_dense_graph(batch)
    assert dense.relations["L2A"].num_edges == 2 * 3 + 1 * 2
    assert dense.relations["A2A"].num_edges == 3 * 2 + 2 * 1
    assert equal_reach_radius(batch) == pytest.approx(
        np.quantile(
            np.concatenate([edge_lengths(g, "A2A") for g in graphs]), 0.95, method="inverted_cdf"
        )
    )


@settings(max_examples=15, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    phi=st.floats(-math.pi, math.pi),
    tx=st.floats(-1e4, 1e4),
    ty=st.floats(-1e4, 1e4),
)
def test_distance_graph_is_invariant_to_a_rigid_motion(seed, phi, tx, ty) -> None:
    # moving the whole scene (up to 10 km, any rotation) changes neither the edge sets nor
    # the edge geometry in the receivers' frames
    rng = np.random.default_rng(seed)
    na, nl = 25, 15
    ap = np.column_stack([rng.uniform(0, 80, (na, 2)), rng.uniform(-np.pi, np.pi, na)])
    lp = np.column_stack([rng.uniform(0, 80, (nl, 2)), rng.uniform(-np.pi, np.pi, nl)])
    rot = np.array([[math.cos(phi), -math.sin(phi)], [math.sin(phi), math.cos(phi)]])

    def move(p):
        return np.column_stack([p[:, :2] @ rot.T + [tx, ty], p[:, 2] + phi])

    kw = {"lane_length": rng.uniform(5, 40, nl), "visible": rng.random(na) < 0.8}
    g0 = make_graph(agent_pose=ap, lane_pose=lp, **kw)
    g1 = make_graph(agent_pose=move(ap), lane_pose=move(lp), **kw)
    # (a pair within ~1e-12 m of a radius could flip under float64 rounding: probability ~0)
    d0, d1 = build_distance_graph(g0, 15.0, 25.0), build_distance_graph(g1, 15.0, 25.0)
    for name in ("L2A", "A2A"):
        r0, r1 = d0.relations[name], d1.relations[name]
        assert edge_set(r0) == edge_set(r1) and r0.num_edges > 0
        np.testing.assert_allclose(r0.attr, r1.attr, atol=1e-4)
