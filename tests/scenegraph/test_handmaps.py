"""Hand-built maps with known answers. Each test states its A2L radius.

Edge sets are written as ``{(sender, receiver)}`` with lanes by WOMD id and agents by index.
"""

from __future__ import annotations

import numpy as np
import pytest
from scenegraph.build import build_scene_graph
from scenegraph.config import GraphConfig
from scenegraph.graph import EdgeKind, SceneGraph
from sg_scenes import Agent, Lane, edges, make_scenario, straight


def build(lanes: list[Lane], agents: list[Agent], radius: float, strategy: str) -> SceneGraph:
    return build_scene_graph(
        make_scenario(lanes, agents), GraphConfig(radius=radius, strategy=strategy)
    )


def l2a(g: SceneGraph) -> set[tuple[int, int]]:
    """``{(lane id, agent)}``."""
    fid = g.lanes.feature_id
    return {(int(fid[s]), d) for s, d in edges(g, "L2A")}


def a2l(g: SceneGraph) -> set[tuple[int, int]]:
    """``{(agent, lane id)}``."""
    fid = g.lanes.feature_id
    return {(s, int(fid[d])) for s, d in edges(g, "A2L")}


def lanes_heard(g: SceneGraph, agent: int) -> set[int]:
    return {lane for lane, a in l2a(g) if a == agent}


# ---------------------------------------------------------------- lane chain, radius 1 m
CHAIN = [
    Lane(1, straight(0, 0, 10, 0), exits=[2]),
    Lane(2, straight(10, 0, 20, 0), entries=[1], exits=[3]),
    Lane(3, straight(20, 0, 30, 0), entries=[2], exits=[4]),
    Lane(4, straight(30, 0, 40, 0), entries=[3]),
]
CHAIN_AGENTS = [Agent(5, 0), Agent(25, 0)]  # agent 0 on lane 1, agent 1 on lane 3


@pytest.mark.parametrize(
    ("strategy", "heard0", "heard1", "a2a"),
    [
        ("", {1}, {3}, set()),
        ("F", {1, 2}, {3, 4}, set()),
        ("FF", {1, 2, 3}, {3, 4}, {(1, 0)}),  # agent 0 hears agent 1 ahead
        ("FFF", {1, 2, 3, 4}, {3, 4}, {(1, 0)}),
        ("O", {1, 2}, {2, 3, 4}, set()),
        ("OO", {1, 2, 3}, {1, 2, 3, 4}, {(1, 0), (0, 1)}),
    ],
)
def test_lane_chain(strategy: str, heard0: set, heard1: set, a2a: set) -> None:
    g = build(CHAIN, CHAIN_AGENTS, radius=1.0, strategy=strategy)
    assert a2l(g) == {(0, 1), (1, 3)}
    assert lanes_heard(g, 0) == heard0
    assert lanes_heard(g, 1) == heard1
    assert edges(g, "A2A") == a2a
    # L2L_F: row = receiving lane, sender = its exit lane (kind SUCCESSOR)
    assert edges(g, "L2L_F") == {(1, 0), (2, 1), (3, 2)}
    assert set(g.relations["L2L_F"].kind.tolist()) == {EdgeKind.SUCCESSOR}


def test_lane_chain_kinds_and_geometry() -> None:
    """Radius 1 m. L2L_O kinds: the sender is a successor/predecessor of the receiver."""
    g = build(CHAIN, CHAIN_AGENTS, radius=1.0, strategy="F")
    o = g.relations["L2L_O"]
    got = {
        (int(s), int(d)): EdgeKind(int(k)) for s, d, k in zip(*o.edge_index(), o.kind, strict=True)
    }
    assert got[(1, 0)] == EdgeKind.SUCCESSOR and got[(0, 1)] == EdgeKind.PREDECESSOR
    assert len(got) == 6
    # geometry of L2A edge lane 2 -> agent 0: lane 2 starts at (10, 0), agent at (5, 0), both
    # heading +x: dx = 5, dy = 0, cos = 1, sin = 0
    r = g.relations["L2A"]
    src, dst = r.edge_index()
    e = np.flatnonzero((src == 1) & (dst == 0))[0]
    np.testing.assert_allclose(r.attr[e], [5.0, 0.0, 1.0, 0.0], atol=1e-6)


# ---------------------------------------------------------------- fork and merge, radius 1 m
FORK_MERGE = [
    Lane(1, straight(0, 0, 10, 0), exits=[2, 3]),  # fork: 1 -> 2 (up) and 1 -> 3 (down)
    Lane(2, straight(10, 0, 20, 5), entries=[1]),
    Lane(3, straight(10, 0, 20, -5), entries=[1]),
    Lane(4, straight(100, 5, 110, 0), exits=[6]),  # merge: 4 and 5 -> 6
    Lane(5, straight(100, -5, 110, 0), exits=[6]),
    Lane(6, straight(110, 0, 120, 0), entries=[4, 5]),
]
FORK_AGENTS = [Agent(5, 0), Agent(18, 4), Agent(18, -4), Agent(101, 4.5), Agent(101, -4.5),
               Agent(118, 0)]  # fmt: skip


def test_fork_and_merge() -> None:
    g = build(FORK_MERGE, FORK_AGENTS, radius=1.0, strategy="F")
    assert a2l(g) == {(0, 1), (1, 2), (2, 3), (3, 4), (4, 5), (5, 6)}
    assert lanes_heard(g, 0) == {1, 2, 3}  # both branches of the fork
    assert lanes_heard(g, 3) == {4, 6} and lanes_heard(g, 4) == {5, 6}
    # F: the agents before the fork hear both branches; both merging agents hear lane 6
    assert edges(g, "A2A") == {(1, 0), (2, 0), (5, 3), (5, 4)}
    # FO: after the merge lane, an O hop back reaches the other merging lane
    g = build(FORK_MERGE, FORK_AGENTS, radius=1.0, strategy="FO")
    assert lanes_heard(g, 3) == {4, 5, 6}
    assert (4, 3) in edges(g, "A2A") and (3, 4) in edges(g, "A2A")


# ---------------------------------------------------------------- neighbours, radius 1 m
PARALLEL = [
    Lane(1, straight(0, 0, 30, 0), left=[2]),
    Lane(2, straight(0, 3.5, 30, 3.5), right=[1]),
]


def test_parallel_neighbours() -> None:
    agents = [Agent(10, 0), Agent(12, 3.5)]
    g = build(PARALLEL, agents, radius=1.0, strategy="O")
    o = g.relations["L2L_O"]
    kinds = {(int(s), int(d)): int(k) for s, d, k in zip(*o.edge_index(), o.kind, strict=True)}
    assert kinds == {(1, 0): EdgeKind.LEFT, (0, 1): EdgeKind.RIGHT}
    assert edges(g, "A2A") == {(0, 1), (1, 0)}
    for strategy in ("", "F", "FF"):
        assert edges(build(PARALLEL, agents, 1.0, strategy), "A2A") == set()


# ------------------------------------------- opposite directions 8 m apart, radius 2 m
def test_opposite_lanes_unconnected() -> None:
    lanes = [Lane(1, straight(0, 0, 50, 0)), Lane(2, straight(50, 8, 0, 8))]
    agents = [Agent(20, 0, 0.0), Agent(22, 8, np.pi)]
    for strategy in ("", "F", "FFF", "O", "OF", "OFF", "OOO"):
        g = build(lanes, agents, radius=2.0, strategy=strategy)
        assert a2l(g) == {(0, 1), (1, 2)}
        assert edges(g, "A2A") == set(), strategy
        assert l2a(g) == {(1, 0), (2, 1)}


# --------------------------------------------- far upstream merge, radius 2 m
UPSTREAM = [
    Lane(10, straight(0, -40, 100, -20), exits=[11]),  # ramp, first part
    Lane(11, straight(100, -20, 200, 0), entries=[10], exits=[12]),  # ramp, second part
    Lane(20, straight(0, 0, 200, 0), exits=[12]),  # main road
    Lane(12, straight(200, 0, 300, 0), entries=[11, 20]),  # after the merge
]


def test_far_upstream_merge() -> None:
    behind, ahead = Agent(10, -38), Agent(250, 0)  # 240 m apart
    agents = [behind, ahead]
    for strategy in ("F",):
        assert edges(build(UPSTREAM, agents, 2.0, strategy), "A2A") == set()
    for strategy in ("FF", "FFF", "FFFF"):
        g = build(UPSTREAM, agents, 2.0, strategy)
        # the agent ahead (1) sends to the one far behind (0); never the other way with F only
        assert edges(g, "A2A") == {(1, 0)}, strategy
        assert 12 in lanes_heard(g, 0)
        assert lanes_heard(g, 1) == {12}


# --------------------------------------------- no loops: F never reaches entry lanes
def test_forward_never_reaches_entry_lanes() -> None:
    """Radius 1 m. In a loop-free map, F hops from a lane never reach its entry lanes."""
    rng = np.random.default_rng(0)
    n = 30
    lanes = []
    for i in range(n):  # a random DAG: exits only to higher ids
        exits = sorted(set(rng.integers(i + 1, n + 1, size=2).tolist()) - {n}) if i < n - 1 else []
        lanes.append(Lane(i, straight(10 * i, 0, 10 * i + 8, 0), exits=exits))
    for ln in lanes:
        ln.entries = [m.id for m in lanes if ln.id in m.exits]
    agents = [Agent(10 * i + 4, 0) for i in range(n)]
    for strategy in ("F", "FF", "FFF", "FFFFF"):
        g = build(lanes, agents, 1.0, strategy)
        heard = {a: lanes_heard(g, a) for a in range(n)}
        for a in range(n):
            assert not heard[a] & set(lanes[a].entries), (strategy, a)
            assert all(lane >= a for lane in heard[a])


# --------------------------------------------- "" = same lane only
def test_empty_strategy_same_lane_only() -> None:
    """Radius 1 m: agents 0 and 1 share lane 1, agent 2 is alone on lane 2 (its successor)."""
    lanes = [Lane(1, straight(0, 0, 30, 0), exits=[2]), Lane(2, straight(30, 0, 60, 0))]
    agents = [Agent(5, 0), Agent(20, 0), Agent(45, 0)]
    g = build(lanes, agents, 1.0, "")
    assert edges(g, "A2A") == {(0, 1), (1, 0)}
    assert l2a(g) == {(1, 0), (1, 1), (2, 2)}


# --------------------------------------------- OF and FO differ
#  lane 5 (left neighbour of 1)   lane 4 (left neighbour of 2)
#  lane 1 ----> lane 2 ----> lane 3
#  lane 7 ------^ (also an entry lane of 2)
OF_FO = [
    Lane(1, straight(0, 0, 10, 0), exits=[2], left=[5]),
    Lane(2, straight(10, 0, 20, 0), entries=[1, 7], exits=[3], left=[4]),
    Lane(3, straight(20, 0, 30, 0), entries=[2]),
    Lane(4, straight(10, 3.5, 20, 3.5), entries=[5], right=[2]),
    Lane(5, straight(0, 3.5, 10, 3.5), exits=[4], right=[1]),
    Lane(7, straight(0, -5, 10, 0), exits=[2]),
]


def test_of_and_fo_differ() -> None:
    """Radius 1 m. Agent 0 on lane 1, agent 1 on lane 5, agent 2 on lane 7 (far end)."""
    agents = [Agent(5, 0), Agent(5, 3.5), Agent(1, -4.5)]
    of = build(OF_FO, agents, 1.0, "OF")
    fo = build(OF_FO, agents, 1.0, "FO")
    # OF(1): O -> {2, 5}, then F -> {3 (from 2), 4 (from 5)}
    assert lanes_heard(of, 0) == {1, 2, 3, 4, 5}
    # FO(1): F -> {2}, then O from 2 -> {1, 3, 4, 7}
    assert lanes_heard(fo, 0) == {1, 2, 3, 4, 7}
    assert (1, 0) in edges(of, "A2A") and (2, 0) not in edges(of, "A2A")
    assert (2, 0) in edges(fo, "A2A") and (1, 0) not in edges(fo, "A2A")


def test_invisible_agents_only_in_a2l() -> None:
    """Radius 1 m: an agent not valid now keeps A2L (last valid position) but gets no
    L2A and no A2A edges."""
    agents = [Agent(5, 0), Agent(6, 0, visible=False, speed=2.0)]
    g = build(CHAIN, agents, 1.0, "OFF")
    assert not g.agents.visible[1] and g.agents.visible[0]
    np.testing.assert_allclose(g.agents.pose[1, :2], [6, 0], atol=1e-9)
    assert (1, 1) in a2l(g)
    assert all(a == 0 for _, a in l2a(g))
    assert edges(g, "A2A") == set()
