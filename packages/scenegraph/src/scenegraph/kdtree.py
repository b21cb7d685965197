"""Agent-to-lane alignment (``A2L``) by a KD-tree radius query over the original lane points.

An agent is aligned to a lane node when its position is within ``radius`` (inclusive) of any
original polyline point of that node. The position is the agent's last valid history position
(its frame origin), so agents not valid at the current step keep the lanes they were last seen
on. The original points of the scene are grouped into small chunks, and one
``scipy.spatial.cKDTree`` over the chunk centres is queried for all agents at once, so that the
query enumerates chunks rather than every (agent, point) pair; see :func:`align_agents`. The
result is exactly that of a plain radius query over all points.

When lanes are cut into pieces, each original point belongs to the piece whose arc range holds
it, and each piece also contributes its own resampled points (so a piece between two sparse raw
points is still found).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from scipy.spatial import cKDTree

from scenegraph.lanes import LanePieces, LanePolylines, point_piece

I64 = npt.NDArray[np.int64]
F64 = npt.NDArray[np.float64]


def lane_query_points(poly: LanePolylines, pieces: LanePieces) -> tuple[F64, I64]:
    """``(points [P', 2], node [P'])``: the points the radius query runs over."""
    node = point_piece(poly, pieces)
    if np.all(pieces.num_pieces <= 1):
        return poly.xy, node
    cut = np.flatnonzero(pieces.num_pieces[pieces.lane] > 1)
    k = pieces.points.shape[1]
    extra = pieces.points[cut].reshape(-1, 2)
    return np.concatenate([poly.xy, extra]), np.concatenate([node, np.repeat(cut, k)])


def _chunks(
    points: F64, node: I64, size: int = 8, cap: float = 4.0
) -> tuple[I64, I64, I64, F64, F64]:
    """Group consecutive points of one node into chunks of at most ``size`` points; chunks whose
    bounding radius exceeds ``cap`` m are split into single points.

    Returns ``(chunk of every point [P], chunk starts [C], counts [C], centres [C, 2],
    radii [C])``: every point of chunk ``c`` lies within ``radii[c]`` of ``centres[c]``.
    """
    p = points.shape[0]
    idx = np.arange(p, dtype=np.int64)
    new_run = np.ones(p, dtype=bool)
    new_run[1:] = node[1:] != node[:-1]
    run_start = np.maximum.accumulate(np.where(new_run, idx, 0))
    start = new_run | ((idx - run_start) % size == 0)
    x = np.ascontiguousarray(points[:, 0])
    y = np.ascontiguousarray(points[:, 1])
    for _ in range(2):
        starts = np.flatnonzero(start)
        cid = np.cumsum(start) - 1
        counts = np.diff(np.append(starts, p))
        cx = np.add.reduceat(x, starts) / counts
        cy = np.add.reduceat(y, starts) / counts
        dx = x - cx[cid]
        dy = y - cy[cid]
        radii = np.sqrt(np.maximum.reduceat(dx * dx + dy * dy, starts))
        centres = np.stack([cx, cy], axis=1)
        big = radii[cid] > cap
        if not big.any():
            break
        start = start | big  # every point of an over-wide chunk becomes its own chunk
    return cid, starts, counts, centres, radii


def align_agents(
    agent_xy: F64, points: F64, point_node: I64, num_nodes: int, radius: float
) -> tuple[I64, I64]:
    """``(agent [E], lane node [E])`` unique pairs with the agent within ``radius`` of a point.

    ``agent_xy`` ``[Na, 2]``, ``points`` ``[P, 2]``, ``point_node`` ``[P]`` (points of one node
    consecutive). Exact, and faster than enumerating every (agent, point) pair: points are
    grouped into small chunks (centre, radius ``R``); a KD-tree query over chunk centres with
    radius ``radius + max R`` gives candidate chunks at distance ``d``; a chunk with
    ``d + R <= radius`` aligns its node outright, one with ``d - R > radius`` cannot, and only
    the chunks in between are checked point by point.
    """
    na = agent_xy.shape[0]
    if na == 0 or points.shape[0] == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    _, starts, counts, centres, radii = _chunks(points, point_node)
    chunk_tree = cKDTree(centres, balanced_tree=False, compact_nodes=False)
    agent_tree = cKDTree(agent_xy, balanced_tree=False, compact_nodes=False)
    hits = agent_tree.sparse_distance_matrix(
        chunk_tree, radius + float(radii.max()), output_type="ndarray"
    )
    a = hits["i"].astype(np.int64)
    c = hits["j"].astype(np.int64)
    d = hits["v"]
    sure = d + radii[c] <= radius
    maybe = ~sure & (d - radii[c] <= radius)
    am, cm = a[maybe], c[maybe]
    cnt = counts[cm]
    ends = np.cumsum(cnt)
    pt = np.repeat(starts[cm] - (ends - cnt), cnt) + np.arange(int(ends[-1]) if ends.size else 0)
    pa = np.repeat(am, cnt)
    dx = points[pt, 0] - agent_xy[pa, 0]
    dy = points[pt, 1] - agent_xy[pa, 1]
    close = dx * dx + dy * dy <= radius * radius
    agent = np.concatenate([a[sure], pa[close]])
    node = np.concatenate([point_node[starts[c[sure]]], point_node[pt[close]]])
    if na * num_nodes <= 8_000_000:  # dense bitmap dedupe: O(hits + Na * Nl)
        seen = np.zeros(na * num_nodes, dtype=bool)
        seen[agent * num_nodes + node] = True
        key = np.flatnonzero(seen)
    else:
        key = np.unique(agent * num_nodes + node)
    return key // num_nodes, key % num_nodes
