"""Shared checks of the scenegraph tests: structural invariants and exact graph equality."""

from __future__ import annotations

import numpy as np
from scenegraph.config import GraphConfig
from scenegraph.graph import SceneGraph
from scenegraph.schema import SCHEMA

#: the trailing sizes the tests' graphs have (H = 11 history steps and lane points, F = 80)
DIMS = GraphConfig()


def check_invariants(g: SceneGraph) -> None:
    """Every invariant of :meth:`SceneGraph.validate` against this version's schema (raises
    :class:`~scenegraph.graph.GraphInvariantError` naming the one broken)."""
    g.validate(DIMS, SCHEMA)


def assert_graphs_equal(a: SceneGraph, b: SceneGraph) -> None:
    assert a.scenario_ids == b.scenario_ids
    for na, nb in ((a.agents, b.agents), (a.lanes, b.lanes)):
        assert na.spec == nb.spec
        for name in na.spec.names:
            va, vb = na.arrays[name], nb.arrays[name]
            assert va.dtype == vb.dtype, name
            np.testing.assert_array_equal(va, vb, err_msg=name)
    assert a.relations.keys() == b.relations.keys()
    for name, ra in a.relations.items():
        rb = b.relations[name]
        assert (ra.src, ra.dst) == (rb.src, rb.dst) and ra.spec == rb.spec
        for k in ("indptr", "indices", *ra.spec.names):
            va, vb = getattr(ra, k), getattr(rb, k)
            assert va.dtype == vb.dtype, (name, k)
            np.testing.assert_array_equal(va, vb, err_msg=f"{name}.{k}")
    np.testing.assert_array_equal(a.agent_scene, b.agent_scene)
    np.testing.assert_array_equal(a.lane_scene, b.lane_scene)
