"""GraphBatch.from_graph: dtypes, CSR order, masks, errors."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from graph_factory import random_graph
from scenegraph.collate import collate
from sparmodel.batch import GraphBatch


def test_from_graph_types_shapes_and_csr_order():
    g = collate([random_graph(1), random_graph(2, num_agents=5)])
    b = GraphBatch.from_graph(g)
    na, nl = g.agents.num_nodes, g.lanes.num_nodes
    a = b.agents
    assert a.history.shape == (na, 11, 7) and a.history.dtype == torch.float32
    assert a.future.shape == (na, 80, 2) and a.future_valid.dtype == torch.bool
    assert a.pose.dtype == torch.float64 and b.lanes.points.shape == (nl, 11, 2)
    assert b.agent_scene.tolist() == g.agent_scene.tolist() and b.num_scenes == 2
    for name, es in b.edges.items():
        rel = g.relations[name]
        assert es.edge_index.dtype == torch.int64 and es.edge_index.shape == (2, rel.num_edges)
        tgt = es.edge_index[1]
        assert bool((tgt[1:] >= tgt[:-1]).all()), f"{name} not grouped by target"
        np.testing.assert_array_equal(es.ptr.numpy(), rel.indptr)
        np.testing.assert_array_equal(es.edge_index[0].numpy(), rel.indices)
        assert es.attr.shape == (rel.num_edges, 4) and es.kind.dtype == torch.int64
    # invisible agents receive no L2A / A2A edges
    invisible = np.flatnonzero(~g.agents.visible)
    for name in ("L2A", "A2A"):
        assert not np.isin(b.edges[name].edge_index[1].numpy(), invisible).any()
    moved = b.to("cpu")
    assert moved.edges["A2A"].edge_index.data_ptr() == b.edges["A2A"].edge_index.data_ptr()


def test_from_graph_errors_name_the_field():
    g = random_graph(3)
    rels = dict(g.relations)
    del rels["A2A"]
    with pytest.raises(ValueError, match="relation 'A2A' missing"):
        GraphBatch.from_graph(dataclasses.replace(g, relations=rels))
    bad = g.relations["L2A"].replace(indices=g.relations["L2A"].indices + 1000)
    with pytest.raises(ValueError, match="L2A source index"):
        GraphBatch.from_graph(dataclasses.replace(g, relations={**g.relations, "L2A": bad}))
