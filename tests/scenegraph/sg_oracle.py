"""An independent reachability oracle: plain breadth-first walks over a networkx lane graph.

Shares no code with ``scenegraph`` (no KD-tree, no sparse products): lane topology straight
from the scenario's map features, alignment by brute-force distances, and the expansion as a
layered BFS following the strategy letters. Edges are returned by WOMD ids:
L2A ``{(lane id, agent object id)}``, A2A ``{(sender object id, receiver object id)}``.
"""

from __future__ import annotations

import networkx as nx
import numpy as np
from womd_io.scenario import Scenario


def lane_graphs(scn: Scenario) -> dict[str, nx.DiGraph]:
    """``{"F": ..., "O": ...}``: an edge ``l -> m`` when one hop from ``l`` lands on ``m``."""
    ids = {f.id for f in scn.lanes}
    f_graph, o_graph = nx.DiGraph(), nx.DiGraph()
    f_graph.add_nodes_from(ids)
    o_graph.add_nodes_from(ids)
    for lane in scn.lanes:
        for m in lane.exit_lanes:
            if m in ids and m != lane.id:
                f_graph.add_edge(lane.id, m)
                o_graph.add_edge(lane.id, m)
        others = list(lane.entry_lanes) + [
            nb.feature_id for nb in lane.left_neighbors + lane.right_neighbors
        ]
        for m in others:
            if m in ids and m != lane.id:
                o_graph.add_edge(lane.id, m)
    return {"F": f_graph, "O": o_graph}


def reach(graphs: dict[str, nx.DiGraph], start: int, strategy: str) -> set[int]:
    """Lanes at the end of walks of length ``0..len(strategy)``; hop ``k`` uses letter ``k``."""
    seen = {start}
    frontier = {start}
    for c in strategy:
        frontier = {m for lane in frontier for m in graphs[c].successors(lane)}
        seen |= frontier
    return seen


def agents_of(scn: Scenario) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(object_id, last valid history xy [N, 2], visible)`` of tracks valid in steps 0..cur."""
    tr = scn.tracks
    cur = scn.current_time_index
    hv = tr.valid[:, : cur + 1]
    keep = hv.any(axis=1)
    last = cur - np.argmax(hv[:, ::-1], axis=1)
    rows = np.arange(tr.num_tracks)
    xy = np.stack([tr.center_x[rows, last], tr.center_y[rows, last]], axis=1)
    return tr.object_id[keep], xy[keep], tr.valid[keep, cur]


def alignment(scn: Scenario, radius: float) -> dict[int, set[int]]:
    """``{agent object id: lane ids}`` by brute force over every original lane point."""
    oid, xy, _ = agents_of(scn)
    out: dict[int, set[int]] = {int(o): set() for o in oid}
    for lane in scn.lanes:
        pts = lane.points[:, :2]
        d2 = ((xy[:, None, :] - pts[None, :, :]) ** 2).sum(-1).min(axis=1)
        for o in oid[d2 <= radius * radius]:
            out[int(o)].add(lane.id)
    return out


def oracle_edges(
    scn: Scenario,
    radius: float,
    strategy: str,
    graphs: dict[str, nx.DiGraph] | None = None,
    al: dict[int, set[int]] | None = None,
) -> tuple[set[tuple[int, int]], set[tuple[int, int]]]:
    """``(L2A, A2A)`` edge sets by id (``graphs``/``al``: precomputed ``lane_graphs`` and
    ``alignment``, to share between strategies)."""
    graphs = lane_graphs(scn) if graphs is None else graphs
    al = alignment(scn, radius) if al is None else al
    oid, _, visible = agents_of(scn)
    vis = [int(o) for o, v in zip(oid, visible, strict=True) if v]
    reach_cache: dict[int, set[int]] = {}
    heard: dict[int, set[int]] = {}
    for a in vis:
        h: set[int] = set()
        for lane in al[a]:
            if lane not in reach_cache:
                reach_cache[lane] = reach(graphs, lane, strategy)
            h |= reach_cache[lane]
        heard[a] = h
    l2a = {(lane, a) for a in vis for lane in heard[a]}
    a2a = {(j, i) for i in vis for j in vis if i != j and al[j] & heard[i]}
    return l2a, a2a


def graph_edges(g) -> tuple[set[tuple[int, int]], set[tuple[int, int]]]:  # type: ignore[no-untyped-def]
    """``(L2A, A2A)`` of a built graph, by id (lanes must not be cut)."""
    fid, oid = g.lanes.feature_id, g.agents.object_id
    s, d = g.relations["L2A"].edge_index()
    l2a = set(zip(fid[s].tolist(), oid[d].tolist(), strict=True))
    s, d = g.relations["A2A"].edge_index()
    a2a = set(zip(oid[s].tolist(), oid[d].tolist(), strict=True))
    return l2a, a2a
