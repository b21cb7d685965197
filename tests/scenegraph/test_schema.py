"""The declared layout (scenegraph.schema): containers, cache columns and SceneGraph.validate."""

from __future__ import annotations

import copy
import dataclasses
import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
from scenegraph.build import build_scene_graph
from scenegraph.cache import cache_schema
from scenegraph.cache_schema import cache_shapes
from scenegraph.config import GraphConfig
from scenegraph.graph import Check, GraphInvariantError, NodeSet, SceneGraph
from scenegraph.schema import CSR_FIELDS, F32, SCHEMA, Dim, Field, FieldSet, GraphSchema, Lead
from sg_checks import DIMS, assert_graphs_equal
from sg_scenes import random_scenario
from test_baselines_helpers import make_graph

CFG = GraphConfig(radius=8.0, strategy="OF")


@pytest.fixture(scope="module")
def graph() -> SceneGraph:
    g = build_scene_graph(random_scenario(3, num_lanes=15, num_agents=10), CFG)
    g.validate(DIMS)
    assert all(g.relations[r].num_edges >= 2 for r in ("A2L", "L2A", "A2A", "L2L_O"))
    return g


def test_containers_and_cache_columns_follow_the_schema(graph: SceneGraph) -> None:
    assert graph.agents.spec is SCHEMA.agents and graph.lanes.spec is SCHEMA.lanes
    assert tuple(graph.agents.arrays) == SCHEMA.agents.names
    assert tuple(graph.lanes.arrays) == SCHEMA.lanes.names
    for r in graph.relations.values():
        assert r.spec is SCHEMA.edges and tuple(r.arrays) == ("kind", "attr")
    arrow = cache_schema(CFG)
    expected = ["scenario_id", "num_agents", "num_lanes"]
    expected += [f"agent.{n}" for n in SCHEMA.agents.names] + [
        f"lane.{n}" for n in SCHEMA.lanes.names
    ]
    expected += [
        f"{r.name}.{n}" for r in SCHEMA.relations for n in ("indptr", "indices", "kind", "attr")
    ]
    assert arrow.names == expected
    # storage types follow the declared dtypes: bools as uint8, CSR as int32, the rest as is
    assert arrow.field("agent.visible").type == pa.list_(pa.uint8())
    assert arrow.field("A2L.indptr").type == pa.list_(pa.int32())
    assert arrow.field("agent.pose").type == pa.list_(pa.float64())
    assert arrow.field("lane.signal_state").type == pa.list_(pa.int8())
    shapes = json.loads(arrow.metadata[b"shapes"])
    assert shapes["agent.history"] == [11, 7] and shapes["lane.points"] == [11, 2]
    assert shapes["A2A.attr"] == [4] and shapes["A2A.indptr"] == []
    layout = json.loads(arrow.metadata[b"layout"])
    assert layout["agent.future_valid"]["dtype"] == "bool"
    assert layout["agent.future_valid"]["stored"] == "uint8"
    assert layout["A2L.indices"] == {
        "dtype": "int64", "stored": "int32", "lead": "edges",
        "meaning": CSR_FIELDS["indices"].meaning,
    }  # fmt: skip
    assert layout["agent.history"]["channels"] == ["dx", "dy", "vx", "vy", "cos", "sin", "valid"]
    cut = GraphConfig(lane_points=5, history_steps=4, future_steps=6)
    assert cache_shapes(cut)["lane.points"] == (5, 2) and cache_shapes(cut)["agent.future"] == (
        6,
        2,
    )


def test_schema_declarations_are_checked() -> None:
    with pytest.raises(ValueError, match="duplicate field"):
        SCHEMA.with_fields("lane", Field("points", F32, (2,), "again"))
    with pytest.raises(ValueError, match="public Python identifier"):
        Field("not a name", F32, (), "x")
    with pytest.raises(ValueError, match="2 channels for tail"):
        Field("xy", F32, (3,), "x", channels=("x", "y"))
    with pytest.raises(KeyError, match="no field set"):
        SCHEMA.with_fields("road", Field("width", F32, (), "m"))
    f = Field("trace", F32, (Dim.LANE_POINTS, 3), "x")
    assert f.tail_shape(CFG) == (11, 3) and f.lead is Lead.NODES and f.storage_dtype == F32
    assert Field("flag", np.bool_, (), "x").storage_dtype == np.uint8
    # extending returns a new schema; the shared one is left as it was
    ext = SCHEMA.with_fields("lane", Field("width", F32, (), "m"))
    assert "width" in ext.lanes and "width" not in SCHEMA.lanes
    assert isinstance(ext, GraphSchema) and ext.agents is SCHEMA.agents


def test_node_set_names_its_fields(graph: SceneGraph) -> None:
    arrays = dict(graph.lanes.arrays)
    del arrays["signal_state"]
    with pytest.raises(ValueError, match=r"lane fields: missing \['signal_state'\]"):
        NodeSet(SCHEMA.lanes, arrays)
    with pytest.raises(ValueError, match=r"not in the schema \['signal'\]"):
        NodeSet(SCHEMA.lanes, {**graph.lanes.arrays, "signal": graph.lanes.signal_state})
    with pytest.raises(AttributeError, match="has no field 'lane_signal'"):
        _ = graph.lanes.lane_signal
    with pytest.raises(AttributeError, match="immutable"):
        graph.lanes.points = graph.lanes.points  # type: ignore[misc]
    assert graph.lanes.replace(stop_sign=~graph.lanes.stop_sign).stop_sign.sum() == (
        (~graph.lanes.stop_sign).sum()
    )


def _rel(g: SceneGraph, name: str, **changes: np.ndarray) -> SceneGraph:
    return dataclasses.replace(
        g, relations={**g.relations, name: g.relations[name].replace(**changes)}
    )


def _swap_first_row(g: SceneGraph, name: str) -> SceneGraph:
    r = g.relations[name]
    row = int(np.flatnonzero(np.diff(r.indptr) >= 2)[0])
    idx = r.indices.copy()
    a, b = r.indptr[row], r.indptr[row + 1]
    idx[a:b] = idx[a:b][::-1]
    return _rel(g, name, indices=idx)


def _dup_first_row(g: SceneGraph, name: str) -> SceneGraph:
    r = g.relations[name]
    row = int(np.flatnonzero(np.diff(r.indptr) >= 2)[0])
    idx = r.indices.copy()
    idx[r.indptr[row] + 1] = idx[r.indptr[row]]
    return _rel(g, name, indices=idx)


def _self_loop(g: SceneGraph) -> SceneGraph:
    r = g.relations["A2A"]
    row = int(np.flatnonzero(np.diff(r.indptr) >= 1)[0])
    idx = r.indices.copy()
    idx[r.indptr[row]] = row
    # keep the row sorted and unique so that only the self loop is wrong
    lo, hi = r.indptr[row], r.indptr[row + 1]
    idx[lo:hi] = np.sort(idx[lo:hi])
    assert np.unique(idx[lo:hi]).size == hi - lo
    return _rel(g, "A2A", indices=idx)


def _invisible_receiver(g: SceneGraph) -> SceneGraph:
    receiver = int(g.relations["L2A"].targets()[0])
    vis = g.agents.visible.copy()
    vis[receiver] = False
    return dataclasses.replace(g, agents=g.agents.replace(visible=vis))


def _nan(g: SceneGraph) -> SceneGraph:
    fut = g.agents.future.copy()
    fut[0, 0, 0] = np.nan
    return dataclasses.replace(g, agents=g.agents.replace(future=fut))


CASES = {
    "dtype": (lambda g: dataclasses.replace(
        g, agents=g.agents.replace(history=g.agents.history.astype(np.float64))),
        r"dtype: agent\.history is float64, the schema says float32"),
    "shape": (lambda g: dataclasses.replace(
        g, lanes=g.lanes.replace(points=g.lanes.points[:, :5])),
        r"shape: lane\.points has shape \(\d+, 5, 2\), expected \(\d+, 11, 2\)"),
    "finite": (_nan, r"finite: agent\.future holds non-finite values"),
    "relations": (lambda g: dataclasses.replace(
        g, relations={k: v for k, v in g.relations.items() if k != "A2A"}),
        r"relations: .* the schema has"),
    "CSR": (lambda g: _rel(g, "A2L", indptr=g.relations["A2L"].indptr[::-1].copy()),
            r"CSR: A2L\.indptr is not a row pointer"),
    "sender range": (lambda g: _rel(g, "L2A", indices=g.relations["L2A"].indices + 1000),
                     r"sender range: L2A\.indices outside \[0, \d+\)"),
    "sorted": (lambda g: _swap_first_row(g, "L2L_O"), r"sorted rows: L2L_O: senders not sorted"),
    "duplicate": (lambda g: _dup_first_row(g, "A2L"), r"sorted rows: A2L: .* or duplicated"),
    "self loop": (_self_loop, r"no self loops: A2A: a node sends to itself"),
    "receiver": (_invisible_receiver, r"visible receivers: L2A: an invisible agent receives"),
    "kind dtype": (lambda g: _rel(g, "L2L_F", kind=g.relations["L2L_F"].kind.astype(np.int64)),
                   r"dtype: L2L_F\.kind is int64, the schema says int8"),
    "scene": (lambda g: dataclasses.replace(g, lane_scene=g.lane_scene + 1),
              r"scene index: lane_scene outside \[0, 1\)"),
}  # fmt: skip


@pytest.mark.parametrize("case", sorted(CASES))
def test_validate_names_the_broken_invariant(graph: SceneGraph, case: str) -> None:
    breaks, message = CASES[case]
    bad = breaks(graph)
    with pytest.raises(GraphInvariantError, match=message) as info:
        bad.validate(DIMS)
    assert str(info.value).startswith(f"scene graph ['{graph.scenario_ids[0]}']: ")
    assert "\n" not in str(info.value)
    # each level catches its own invariants and those below it, and none above
    levels = {"relations": Check.CSR, "CSR": Check.CSR, "sender range": Check.CSR,
              "dtype": Check.LAYOUT, "shape": Check.LAYOUT, "kind dtype": Check.LAYOUT}  # fmt: skip
    for level in Check:
        if level >= levels.get(case, Check.FULL):
            with pytest.raises(GraphInvariantError, match=message):
                bad.validate(DIMS, level=level)
        else:
            bad.validate(DIMS, level=level)


def test_validate_visible_senders_and_trailing_dims() -> None:
    g = make_graph(
        agent_pose=[(0.0, 0.0, 0.0), (5.0, 0.0, 0.0)],
        lane_pose=[(0.0, 0.0, 0.0)],
        visible=[False, True],
        edges={"A2A": [(0, 1)]},
    )
    with pytest.raises(GraphInvariantError, match="visible senders: A2A: an invisible agent sends"):
        g.validate()
    ok = make_graph(agent_pose=[(0.0, 0.0, 0.0)], lane_pose=[(0.0, 0.0, 0.0)])
    ok.validate(DIMS)
    ok.validate()  # without dims only the fixed trailing sizes are checked
    with pytest.raises(
        GraphInvariantError, match=r"agent\.history has shape \(1, 11, 7\), expected \(1, 4, 7\)"
    ):
        ok.validate(GraphConfig(history_steps=4))


def test_validate_against_another_schema(graph: SceneGraph) -> None:
    ext = SCHEMA.with_fields("lane", Field("width", F32, (), "lane width (m)"))
    with pytest.raises(GraphInvariantError, match="schema: node set 'lane' differs"):
        graph.validate(DIMS, ext)
    widened = dataclasses.replace(
        graph,
        lanes=NodeSet(
            ext.lanes,
            {**graph.lanes.arrays, "width": np.full(graph.lanes.num_nodes, 3.5, np.float32)},
        ),
    )
    widened.validate(DIMS, ext)
    assert widened.schema == ext
    other = FieldSet("lane", SCHEMA.lanes.fields[::-1])
    reordered = dataclasses.replace(graph, lanes=NodeSet(other, dict(graph.lanes.arrays)))
    reordered.validate(DIMS)  # consistent with its own schema ...
    with pytest.raises(GraphInvariantError, match="schema: node set 'lane' differs"):
        reordered.validate(DIMS, SCHEMA)  # ... but not this version's


def test_copy_round_trip(graph: SceneGraph) -> None:
    """deepcopy (and so the DataLoader's worker transport) keeps every field and the schema."""
    back = copy.deepcopy(graph)
    assert_graphs_equal(back, graph)
    assert back.relations["A2L"].src == "agent" and back.lanes.spec == SCHEMA.lanes


def test_formats_doc_lists_every_column() -> None:
    """docs/formats.md's shard table names every column of the schema with its stored type."""
    text = (Path(__file__).resolve().parents[2] / "docs" / "formats.md").read_text()
    table = text.split("### Shard file schema", 1)[1].split("###", 1)[0]
    rows = {}
    for line in table.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 4 and cells[0].startswith("`"):
            for col in cells[0].replace("`", "").split(","):
                rows[col.strip()] = cells[1].split(" ")[0]
    arrow = cache_schema(CFG)
    for col, owner, f, _ in SCHEMA.columns():
        key = col if owner in ("agent", "lane") else f"<R>.{f.name}"
        assert rows.get(key) == f.storage_dtype.name, (col, rows.get(key))
        assert arrow.field(col).type.value_type == pa.from_numpy_dtype(f.storage_dtype)
    documented = {k for k in rows if k.startswith(("agent.", "lane."))}
    assert documented == {c for c, o, _, _ in SCHEMA.columns() if o in ("agent", "lane")}
