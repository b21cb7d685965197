"""The Arrow schema of a graph-cache shard and the conversion of one scene to and from a row.

Every scene is one single-row record batch of a fixed schema (:data:`SCHEMA_VERSION`): after
``scenario_id``, ``num_agents`` and ``num_lanes``, one list column of flat primitive values per
field of :mod:`scenegraph.schema`, named ``<node set>.<field>`` (``agent.history``,
``lane.points``) and ``<relation>.<field>`` (``A2A.indptr``, ``A2A.indices``, ``A2A.kind``,
``A2A.attr``), in schema order. The columns, their Arrow types and the trailing shapes all
follow from the :class:`~scenegraph.schema.GraphSchema`; the schema metadata records the shapes
and each column's dtype and meaning, so a reader in any framework can reshape without our code.
No pickle: reading needs pyarrow and numpy only and never runs code. Reads are zero-copy views
into the memory-mapped file (read-only arrays), except fields whose stored dtype differs
(``Field.stored``): the CSR ``indptr``/``indices``, stored as int32 and widened to int64, and
bools, stored as uint8 and viewed as bool.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pyarrow as pa

from scenegraph.cache_checks import CacheError
from scenegraph.config import GraphConfig
from scenegraph.graph import NodeSet, Relation, SceneGraph
from scenegraph.schema import CSR_FIELDS, SCHEMA, Field, GraphSchema

#: version of the shard schema and of the sidecar/manifest layout (2: CRC-32C records, seals,
#: per-scene edge counts, skipped scenes; 3: the columns follow scenegraph.schema, whose
#: layout the metadata records)
SCHEMA_VERSION = 3
FORMAT_NAME = "scenegraph-cache"
MANIFEST = "manifest.json"


def cache_shapes(cfg: GraphConfig, schema: GraphSchema = SCHEMA) -> dict[str, tuple[int, ...]]:
    """Trailing shape of every array column (the leading dimension is the node/edge count)."""
    return {c.name: c.field.tail_shape(cfg) for c in schema.columns()}


def _layout(schema: GraphSchema) -> dict[str, dict[str, Any]]:
    return {
        col: {"dtype": f.dtype.name, "stored": f.storage_dtype.name, "lead": f.lead.value,
              "meaning": f.meaning, **({"channels": list(f.channels)} if f.channels else {})}
        for col, _, f, _ in schema.columns()
    }  # fmt: skip


def cache_schema(cfg: GraphConfig, schema: GraphSchema = SCHEMA) -> pa.Schema:
    """The fixed Arrow schema of a shard file for ``cfg`` (metadata: version, config, layout)."""
    cols: list[pa.Field] = [
        pa.field("scenario_id", pa.string(), nullable=False),
        pa.field("num_agents", pa.int32(), nullable=False),
        pa.field("num_lanes", pa.int32(), nullable=False),
    ]
    cols += [
        pa.field(col, pa.list_(pa.from_numpy_dtype(f.storage_dtype)), nullable=False)
        for col, _, f, _ in schema.columns()
    ]
    meta = {
        "format": FORMAT_NAME,
        "schema_version": str(SCHEMA_VERSION),
        "config": cfg.canonical_json(),
        "config_hash": cfg.config_hash(),
        "shapes": json.dumps({k: list(v) for k, v in cache_shapes(cfg, schema).items()}),
        "relations": json.dumps({r.name: [r.src, r.dst] for r in schema.relations}),
        "layout": json.dumps(_layout(schema), sort_keys=True),
    }
    return pa.schema(cols, metadata=meta)


def _single_rows(columns: list[tuple[np.ndarray, pa.DataType]]) -> list[pa.Array]:
    """One single-row list array per ``(values, type)``; their ``[0, n]`` offsets are slices
    of one array (an offsets array per column costs more than the column's values)."""
    flats = [pa.array(np.ascontiguousarray(v).reshape(-1), type=t) for v, t in columns]
    ends = np.zeros((len(flats), 2), np.int32)
    ends[:, 1] = [len(f) for f in flats]
    offsets = pa.array(ends.reshape(-1))
    return [pa.ListArray.from_arrays(offsets.slice(2 * k, 2), f) for k, f in enumerate(flats)]


def _owner_arrays(g: SceneGraph, owner: str, f: Field) -> np.ndarray:
    if owner == g.agents.spec.name:
        return np.asarray(g.agents.arrays[f.name])
    if owner == g.lanes.spec.name:
        return np.asarray(g.lanes.arrays[f.name])
    r = g.relations[owner]
    return np.asarray(getattr(r, f.name) if f.name in CSR_FIELDS else r.arrays[f.name])


def graph_to_batch(
    g: SceneGraph, schema: pa.Schema, layout: GraphSchema = SCHEMA
) -> pa.RecordBatch:
    """One scene graph as a single-row record batch of ``schema`` (built from ``layout``)."""
    if g.num_scenes != 1:
        raise ValueError("a cache row holds one scene; got a collated graph")
    n_max = max(g.agents.num_nodes, g.lanes.num_nodes)
    for rel in layout.relations:
        r = g.relations[rel.name]
        if r.indptr.size and max(int(r.indptr[-1]), n_max) >= 2**31:
            raise ValueError(f"relation {rel.name} too large for the int32 cache layout")
    cols: list[pa.Array] = [
        pa.array([g.scenario_ids[0]], pa.string()),
        pa.array([g.agents.num_nodes], pa.int32()),
        pa.array([g.lanes.num_nodes], pa.int32()),
    ]
    cols += _single_rows(
        [
            (
                _owner_arrays(g, owner, f).astype(f.storage_dtype, copy=False),
                pa.from_numpy_dtype(f.storage_dtype),
            )
            for _, owner, f, _ in layout.columns()
        ]
    )
    return pa.RecordBatch.from_arrays(cols, schema=schema)


def _np(col: pa.Array, f: Field, shape: tuple[int, ...]) -> np.ndarray:
    # a single-row list column: its child array is exactly that row's values (offsets [0, n])
    flat = col.values if isinstance(col, pa.ListArray) else col
    out: np.ndarray = flat.to_numpy(zero_copy_only=True).reshape(shape)
    if out.dtype == f.dtype:
        return out
    if f.dtype == np.bool_ and out.dtype.itemsize == 1:
        return out.view(np.bool_)
    return out.astype(f.dtype)


def batch_to_graph(
    batch: pa.RecordBatch, shapes: dict[str, tuple[int, ...]], schema: GraphSchema = SCHEMA
) -> SceneGraph:
    """Inverse of :func:`graph_to_batch` (arrays are views into ``batch``'s buffers)."""
    if batch.num_rows != 1:
        raise CacheError(f"a cache record batch holds one scene, got {batch.num_rows} rows")
    cols = dict(zip(batch.schema.names, batch.columns, strict=True))
    sid = str(cols["scenario_id"][0].as_py())
    n = {
        schema.agents.name: int(cols["num_agents"][0].as_py()),
        schema.lanes.name: int(cols["num_lanes"][0].as_py()),
    }

    def arrays(owner: str, fields: tuple[Field, ...], lead: int | None) -> dict[str, np.ndarray]:
        return {
            f.name: _np(cols[f"{owner}.{f.name}"], f, (-1 if lead is None else lead, *shapes[f"{owner}.{f.name}"]))
            for f in fields
        }  # fmt: skip

    ag, ln = schema.agents, schema.lanes
    agents = NodeSet(ag, arrays(ag.name, ag.fields, n[ag.name]))
    lanes = NodeSet(ln, arrays(ln.name, ln.fields, n[ln.name]))
    relations = {}
    for rel in schema.relations:
        csr = arrays(rel.name, CSR_FIELDS.fields, None)
        edge = arrays(rel.name, schema.edges.fields, None)
        relations[rel.name] = Relation(
            rel.src, rel.dst, csr["indptr"], csr["indices"], spec=schema.edges, **edge
        )
    return SceneGraph(
        scenario_ids=(sid,),
        agents=agents,
        lanes=lanes,
        relations=relations,
        agent_scene=np.zeros(n[ag.name], np.int32),
        lane_scene=np.zeros(n[ln.name], np.int32),
    )
