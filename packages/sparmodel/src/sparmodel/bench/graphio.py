"""A :class:`~scenegraph.graph.SceneGraph` as one ``.npz`` file (no pickle) for the memory probe.

The benchmark hands each batch to a separate process (:mod:`sparmodel.bench.memory_probe`) so
that the peak resident set size of one size is not polluted by another. Keys are flat:
``agents/<field>``, ``lanes/<field>``, ``rel/<name>/<field>``, ``agent_scene``, ``lane_scene``,
``scenario_ids`` (a unicode array); ``rel/<name>/meta`` holds ``[src, dst]`` node-set names.
Loading uses ``allow_pickle=False``, so reading a batch file can never run code.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scenegraph.graph import NodeSet, Relation, SceneGraph
from scenegraph.schema import CSR_FIELDS, SCHEMA
from womd_io.atomic import atomic_path


def save_graph(g: SceneGraph, path: str | Path) -> Path:
    """Write ``g`` to ``path`` (``.npz``, uncompressed) atomically; returns the path."""
    path = Path(path)
    arrays: dict[str, np.ndarray] = {
        "scenario_ids": np.asarray(g.scenario_ids, dtype=np.str_),
        "agent_scene": g.agent_scene,
        "lane_scene": g.lane_scene,
    }
    for key, nodes in (("agents", g.agents), ("lanes", g.lanes)):
        arrays |= {f"{key}/{n}": a for n, a in nodes.arrays.items()}
    for name, rel in g.relations.items():
        arrays[f"rel/{name}/indptr"] = rel.indptr
        arrays[f"rel/{name}/indices"] = rel.indices
        arrays |= {f"rel/{name}/{n}": a for n, a in rel.arrays.items()}
        arrays[f"rel/{name}/meta"] = np.asarray([rel.src, rel.dst], dtype=np.str_)
    with atomic_path(path, suffix=".tmp.npz") as tmp:
        np.savez(tmp, **arrays)  # type: ignore[arg-type]
    return path


def load_graph(path: str | Path) -> SceneGraph:
    """Read a graph written by :func:`save_graph` (``allow_pickle=False``).

    Raises ``ValueError`` naming the file and the key when a field is missing.
    """
    path = Path(path)
    with np.load(path, allow_pickle=False) as z:
        keys = set(z.files)

        def get(key: str) -> np.ndarray:
            if key not in keys:
                raise ValueError(f"{path}: graph file has no field {key!r}")
            return z[key]

        agents = NodeSet(SCHEMA.agents, {n: get(f"agents/{n}") for n in SCHEMA.agents.names})
        lanes = NodeSet(SCHEMA.lanes, {n: get(f"lanes/{n}") for n in SCHEMA.lanes.names})
        names = sorted({k.split("/")[1] for k in keys if k.startswith("rel/")})
        relations = {}
        for name in names:
            src, dst = (str(s) for s in get(f"rel/{name}/meta"))
            csr = [get(f"rel/{name}/{n}") for n in CSR_FIELDS.names]
            edge = {n: get(f"rel/{name}/{n}") for n in SCHEMA.edges.names}
            relations[name] = Relation(src, dst, csr[0], csr[1], spec=SCHEMA.edges, **edge)
        return SceneGraph(
            scenario_ids=tuple(str(s) for s in get("scenario_ids")),
            agents=agents,
            lanes=lanes,
            relations=relations,
            agent_scene=get("agent_scene"),
            lane_scene=get("lane_scene"),
        )
