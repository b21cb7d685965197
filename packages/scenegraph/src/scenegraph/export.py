"""Exports of a :class:`~scenegraph.graph.SceneGraph` to scipy, networkx and PyTorch Geometric.

* :func:`to_scipy`: ``{relation: csr_array [N_dst, N_src]}`` (row = receiver).
* :func:`to_networkx`: a ``networkx.MultiDiGraph`` with nodes ``("agent", i)`` / ``("lane", j)``
  and one edge ``src -> dst`` per relation edge, keyed by relation name.
* :func:`to_pyg`: a ``torch_geometric.data.HeteroData`` with node stores ``agent`` and ``lane``
  and edge stores ``(src, relation, dst)``, e.g. ``("lane", "L2A", "agent")``, holding
  ``edge_index`` ``[2, E]`` (row 0 = source, PyG's convention), ``edge_attr`` ``[E, 4]`` and
  ``edge_kind`` ``[E]``. ``torch_geometric.data.Batch.from_data_list([to_pyg(g) for g in gs])``
  equals ``to_pyg(collate(gs))`` (same edges in the same order; PyG's ``batch`` vectors equal
  our ``agent_scene`` / ``lane_scene``). torch is imported inside the function only.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Literal

import networkx as nx
import numpy as np
import scipy.sparse as sp

from scenegraph.graph import SceneGraph

if TYPE_CHECKING:  # pragma: no cover
    from torch_geometric.data import HeteroData

#: integer code arrays exported as int64 (ready for embedding lookups)
_LONG_FIELDS = {"object_type", "lane_type", "signal_state", "object_id", "feature_id"}


def to_scipy(g: SceneGraph, values: Literal["ones", "kind"] = "ones") -> dict[str, sp.csr_array]:
    """Every relation as ``csr_array`` ``[N_dst, N_src]``; data is 1 or the edge kind code."""
    sizes = {"agent": g.agents.num_nodes, "lane": g.lanes.num_nodes}
    out: dict[str, sp.csr_array] = {}
    for name, r in g.relations.items():
        data = np.ones(r.num_edges, np.int8) if values == "ones" else r.kind.copy()
        out[name] = sp.csr_array(
            (data, r.indices.copy(), r.indptr.copy()), shape=(sizes[r.dst], sizes[r.src])
        )
    return out


def to_networkx(g: SceneGraph) -> nx.MultiDiGraph:
    """A ``MultiDiGraph``: node ``(type, index)`` with pose ``x, y, heading`` and ids; edge
    ``(src, dst, key=relation)`` with ``kind`` (int) and ``attr`` (``[dx, dy, cos, sin]``)."""
    out = nx.MultiDiGraph(scenario_ids=g.scenario_ids)
    a, ln = g.agents, g.lanes
    out.add_nodes_from(
        (
            ("agent", i),
            {
                "x": float(a.pose[i, 0]),
                "y": float(a.pose[i, 1]),
                "heading": float(a.pose[i, 2]),
                "object_id": int(a.object_id[i]),
                "object_type": int(a.object_type[i]),
                "visible": bool(a.visible[i]),
                "scene": int(g.agent_scene[i]),
            },
        )
        for i in range(a.num_nodes)
    )
    out.add_nodes_from(
        (
            ("lane", j),
            {
                "x": float(ln.pose[j, 0]),
                "y": float(ln.pose[j, 1]),
                "heading": float(ln.pose[j, 2]),
                "feature_id": int(ln.feature_id[j]),
                "piece": int(ln.piece[j]),
                "scene": int(g.lane_scene[j]),
            },
        )
        for j in range(ln.num_nodes)
    )
    for name, r in g.relations.items():
        src, dst = r.edge_index()
        out.add_edges_from(
            (
                (r.src, int(s)),
                (r.dst, int(d)),
                name,
                {"kind": int(k), "attr": tuple(map(float, at))},
            )
            for s, d, k, at in zip(src, dst, r.kind, r.attr, strict=True)
        )
    return out


def to_pyg(g: SceneGraph) -> HeteroData:
    """A ``torch_geometric.data.HeteroData`` (see the module docstring for the stores)."""
    import warnings

    try:
        import torch

        with warnings.catch_warnings():
            # torch_geometric 2.8 runs torch.jit.script at import time, which torch >= 2.10
            # deprecates with a FutureWarning that is not the user's to act on
            warnings.filterwarnings("ignore", r"`torch\.jit\.script` is deprecated", FutureWarning)
            from torch_geometric.data import HeteroData
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError(
            "to_pyg needs torch and torch_geometric (pip install 'scenegraph[pyg]')"
        ) from e

    def tensor(name: str, arr: np.ndarray) -> Any:
        arr = np.ascontiguousarray(arr)
        if name in _LONG_FIELDS:
            arr = arr.astype(np.int64)
        return torch.from_numpy(arr.copy())

    data = HeteroData()
    for store, nodes, scene in (
        ("agent", g.agents, g.agent_scene),
        ("lane", g.lanes, g.lane_scene),
    ):
        for name, arr in nodes.arrays.items():
            data[store][name] = tensor(name, arr)
        data[store].num_nodes = int(nodes.num_nodes)
        if g.num_scenes > 1:
            data[store].batch = torch.from_numpy(scene.astype(np.int64))
    for name, r in g.relations.items():
        es = data[r.src, name, r.dst]
        es.edge_index = torch.from_numpy(r.edge_index())
        es.edge_attr = torch.from_numpy(r.attr.copy())
        es.edge_kind = torch.from_numpy(r.kind.astype(np.int64))
    data.scenario_id = g.scenario_ids[0] if g.num_scenes == 1 else list(g.scenario_ids)
    return data
