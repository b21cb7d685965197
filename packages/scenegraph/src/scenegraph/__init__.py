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
    cli        the `scenegraph` command (build, verify; stats and draw from inspect_commands)
"""
