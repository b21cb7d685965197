"""A :class:`~scenegraph.graph.SceneGraph` as one ``.npz`` file (no pickle) for the memory probe.

The benchmark hands each batch to a separate process (:mod:`sparmodel.bench.memory_probe`) so
that the peak resident set size of one size is not polluted by another. Keys are flat:
``agents/<field>``, ``lanes/<field>``, ``rel/<name>/<field>``, ``agent_scene``, ``lane_scene``,
``scenario_ids`` (a unicode array); ``rel/<name>/meta`` holds ``[src, dst]`` node-set names.
Loading uses ``allow_pickle=False``, so reading a batch file can never run code.
"""

from __future__ import annotations

from dataclasses import fields
from pathlib import Path

import numpy as np
from scenegraph.graph import AgentNodes, LaneNodes, Relation, SceneGraph
from womd_io.atomic import atomic_path

_REL_FIELDS = ("indptr", "indices", "kind", "attr")


def save_graph(g: SceneGraph, path: str | Path) -> Path:
    """Write ``g`` to ``path`` (``.npz``, uncompressed) atomically; returns the path."""
    path = Path(path)
    arrays: dict[str, np.ndarray] = {
        "scenario_ids": np.asarray(g.scenario_ids, dtype=np.str_),
        "agent_scene": g.agent_scene,
        "lane_scene": g.lane_scene,
    }
    for f in fields(AgentNodes):
        arrays[f"agents/{f.name}"] = getattr(g.agents, f.name)
    for f in fields(LaneNodes):
        arrays[f"lanes/{f.name}"] = getattr(g.lanes, f.name)
    for name, rel in g.relations.items():
        for rf in _REL_FIELDS:
            arrays[f"rel/{name}/{rf}"] = getattr(rel, rf)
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

        agents = AgentNodes(**{f.name: get(f"agents/{f.name}") for f in fields(AgentNodes)})
        lanes = LaneNodes(**{f.name: get(f"lanes/{f.name}") for f in fields(LaneNodes)})
        names = sorted({k.split("/")[1] for k in keys if k.startswith("rel/")})
        relations = {}
        for name in names:
            src, dst = (str(s) for s in get(f"rel/{name}/meta"))
            relations[name] = Relation(
                src=src, dst=dst, **{f: get(f"rel/{name}/{f}") for f in _REL_FIELDS}
            )
        return SceneGraph(
            scenario_ids=tuple(str(s) for s in get("scenario_ids")),
            agents=agents,
            lanes=lanes,
            relations=relations,
            agent_scene=get("agent_scene"),
            lane_scene=get("lane_scene"),
        )
