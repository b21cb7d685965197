"""scenegraph: WOMD scenes as sparse heterogeneous graphs (agents, lanes), cached as a standalone
artifact readable with pyarrow and numpy alone (no torch at import time).

Modules (one concept each)::

    schema     the data layout, declared once: every field of every node set and relation
    graph      SceneGraph (validate()), NodeSet, Relation, EdgeKind (the data contract)
    config     GraphConfig (frozen; presets "paper", "ablation"; config_hash())
    build      build_scene_graph(scenario, config) -> SceneGraph
    scene_input  SceneInput: the arrays the build reads (from a Scenario or Parquet columns)
    agents     agent history / future features in the agent frame
    lanes      arc-length resampling, lane frame, cutting into pieces
    topology   L2L_F, L2L_O from the WOMD lane topology
    kdtree     A2L alignment (KD-tree radius query over the original lane points)
    reach      strategy-string reach and the expanded L2A / A2A (sparse boolean products)
    geometry   edge attributes [dx, dy, cos, sin] in the receiver's frame
    collate    collate(graphs) -> one block-diagonal SceneGraph
    cache      open_cache / GraphCache (reading), re-exports build_cache
    cache_schema / cache_build / cache_checks
               the shard schema; building (concurrent, resumable); seals and scene checks
    verify     verify_caches (`scenegraph verify`: CRC-32C and structure of every shard)
    export     to_scipy, to_networkx, to_pyg
    prune      keep_edges, nearest_senders: cut a relation of a built (or cached) graph
    cli        the `scenegraph` command (build, verify; stats and draw from inspect_commands)

Public API (``from scenegraph import ...``; everything else is internal)::

    GraphConfig, build_scene_graph, SceneInput, SceneGraph, NodeSet, Relation, GraphSchema, SCHEMA, Field,
    EdgeKind, RELATIONS, collate, build_cache, write_shard, open_cache, GraphCache, CacheError,
    OnError, open_shard_file, batch_to_graph, read_manifest, SCHEMA_VERSION, verify_caches,
    VerifyReport, to_scipy, to_networkx, to_pyg, edge_counts, EDGE_COUNT_COLUMNS, compute_stats,
    EdgeStats, Setting, keep_edges, nearest_senders

Names are imported on first use (PEP 562), so ``import scenegraph`` loads neither numpy nor
pyarrow (and never torch). ``scenegraph.collate`` is the function even once the submodule of
that name is loaded; ``import scenegraph.collate as m`` therefore binds the function too (use
``importlib.import_module`` for the module).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from womd_io.lazy import export_lazily

if TYPE_CHECKING:
    from scenegraph.build import build_scene_graph
    from scenegraph.cache import (
        SCHEMA_VERSION,
        CacheError,
        GraphCache,
        OnError,
        batch_to_graph,
        build_cache,
        open_cache,
        open_shard_file,
        read_manifest,
        write_shard,
    )
    from scenegraph.collate import collate
    from scenegraph.config import GraphConfig
    from scenegraph.export import to_networkx, to_pyg, to_scipy
    from scenegraph.graph import Check, GraphInvariantError, NodeSet, Relation, SceneGraph
    from scenegraph.prune import keep_edges, nearest_senders
    from scenegraph.scene_input import SceneInput
    from scenegraph.schema import (
        RELATIONS,
        SCHEMA,
        EdgeKind,
        Field,
        FieldSet,
        GraphSchema,
        RelationSpec,
    )
    from scenegraph.stats import EDGE_COUNT_COLUMNS, EdgeStats, Setting, compute_stats, edge_counts
    from scenegraph.verify import VerifyReport, verify_caches

#: public name -> defining module
_EXPORTS = {
    "build_scene_graph": "scenegraph.build",
    **dict.fromkeys(
        ("SCHEMA_VERSION", "CacheError", "GraphCache", "OnError", "batch_to_graph",
         "build_cache", "open_cache", "open_shard_file", "read_manifest", "write_shard"),
        "scenegraph.cache",
    ),
    "collate": "scenegraph.collate",
    "GraphConfig": "scenegraph.config",
    **dict.fromkeys(("to_networkx", "to_pyg", "to_scipy"), "scenegraph.export"),
    **dict.fromkeys(
        ("Check", "GraphInvariantError", "NodeSet", "Relation", "SceneGraph"),
        "scenegraph.graph",
    ),
    **dict.fromkeys(
        ("RELATIONS", "SCHEMA", "EdgeKind", "Field", "FieldSet", "GraphSchema", "RelationSpec"),
        "scenegraph.schema",
    ),
    "SceneInput": "scenegraph.scene_input",
    **dict.fromkeys(("keep_edges", "nearest_senders"), "scenegraph.prune"),
    **dict.fromkeys(
        ("EDGE_COUNT_COLUMNS", "EdgeStats", "Setting", "compute_stats", "edge_counts"),
        "scenegraph.stats",
    ),
    **dict.fromkeys(("VerifyReport", "verify_caches"), "scenegraph.verify"),
}  # fmt: skip

export_lazily(__name__, _EXPORTS)

__all__ = [
    "EDGE_COUNT_COLUMNS",
    "RELATIONS",
    "SCHEMA",
    "SCHEMA_VERSION",
    "Check",
    "CacheError",
    "EdgeKind",
    "EdgeStats",
    "Field",
    "FieldSet",
    "GraphCache",
    "GraphConfig",
    "GraphInvariantError",
    "GraphSchema",
    "NodeSet",
    "OnError",
    "Relation",
    "RelationSpec",
    "SceneGraph",
    "SceneInput",
    "Setting",
    "VerifyReport",
    "batch_to_graph",
    "build_cache",
    "build_scene_graph",
    "collate",
    "compute_stats",
    "edge_counts",
    "keep_edges",
    "nearest_senders",
    "open_cache",
    "open_shard_file",
    "read_manifest",
    "to_networkx",
    "to_pyg",
    "to_scipy",
    "verify_caches",
    "write_shard",
]
