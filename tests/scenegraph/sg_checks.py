"""Shared checks of the scenegraph tests: structural invariants and exact graph equality."""

from __future__ import annotations

from dataclasses import fields

import numpy as np
from scenegraph.graph import RELATIONS, AgentNodes, LaneNodes, SceneGraph


def check_invariants(g: SceneGraph) -> None:
    n = {"agent": g.agents.num_nodes, "lane": g.lanes.num_nodes}
    for name, r in g.relations.items():
        assert (r.src, r.dst) == RELATIONS[name]
        assert r.indptr.dtype == np.int64 and r.indices.dtype == np.int64
        assert r.kind.dtype == np.int8 and r.attr.dtype == np.float32
        assert r.indptr.shape == (n[r.dst] + 1,) and r.indptr[0] == 0
        assert np.all(np.diff(r.indptr) >= 0) and r.indptr[-1] == r.num_edges
        assert r.attr.shape == (r.num_edges, 4) and r.kind.shape == (r.num_edges,)
        assert np.isfinite(r.attr).all()
        if r.num_edges:
            assert r.indices.min() >= 0 and r.indices.max() < n[r.src]
        rows = r.targets()
        key = rows * max(n[r.src], 1) + r.indices
        assert np.all(np.diff(key) > 0), f"{name}: not sorted within rows or duplicated"
        if r.src == r.dst:
            assert not np.any(rows == r.indices), f"{name}: self loop"
    vis = g.agents.visible
    for name in ("L2A", "A2A"):
        r = g.relations[name]
        assert vis[r.targets()].all(), f"{name}: an invisible agent receives"
    assert vis[g.relations["A2A"].indices].all()
    a = g.agents
    assert a.history.shape == (n["agent"], 11, 7) and a.future.shape == (n["agent"], 80, 2)
    assert g.lanes.points.shape == (n["lane"], 11, 2)
    for arr in (a.history, a.future, a.static, g.lanes.points):
        assert np.isfinite(arr).all()


def assert_graphs_equal(a: SceneGraph, b: SceneGraph) -> None:
    assert a.scenario_ids == b.scenario_ids
    for cls, na, nb in ((AgentNodes, a.agents, b.agents), (LaneNodes, a.lanes, b.lanes)):
        for f in fields(cls):
            va, vb = getattr(na, f.name), getattr(nb, f.name)
            assert va.dtype == vb.dtype, f.name
            np.testing.assert_array_equal(va, vb, err_msg=f.name)
    assert a.relations.keys() == b.relations.keys()
    for name, ra in a.relations.items():
        rb = b.relations[name]
        assert (ra.src, ra.dst) == (rb.src, rb.dst)
        for k in ("indptr", "indices", "kind", "attr"):
            va, vb = getattr(ra, k), getattr(rb, k)
            assert va.dtype == vb.dtype, (name, k)
            np.testing.assert_array_equal(va, vb, err_msg=f"{name}.{k}")
    np.testing.assert_array_equal(a.agent_scene, b.agent_scene)
    np.testing.assert_array_equal(a.lane_scene, b.lane_scene)
