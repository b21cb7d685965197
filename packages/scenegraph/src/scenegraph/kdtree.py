"""Agent-to-lane alignment (``A2L``) by a KD-tree radius query over the original lane points.

An agent is aligned to a lane node when its position is within ``radius`` (inclusive) of any
original polyline point of that node. The position is the agent's last valid history position
(its frame origin), so agents not valid at the current step keep the lanes they were last seen
on. One ``scipy.spatial.cKDTree`` is built over all original points of the scene and queried for
all agents at once
(``sparse_distance_matrix`` of an agent tree against it, which returns flat pair arrays).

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


def align_agents(
    agent_xy: F64, points: F64, point_node: I64, num_nodes: int, radius: float
) -> tuple[I64, I64]:
    """``(agent [E], lane node [E])`` unique pairs with the agent within ``radius`` of a point.

    ``agent_xy`` ``[Na, 2]``, ``points`` ``[P, 2]``, ``point_node`` ``[P]``.
    """
    na = agent_xy.shape[0]
    if na == 0 or points.shape[0] == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    lane_tree = cKDTree(points, balanced_tree=False, compact_nodes=False)
    agent_tree = cKDTree(agent_xy, balanced_tree=False, compact_nodes=False)
    # all (agent, point) pairs with distance <= radius, as flat arrays (no per-agent lists)
    hits = agent_tree.sparse_distance_matrix(lane_tree, radius, output_type="ndarray")
    agent = hits["i"].astype(np.int64)
    node = point_node[hits["j"]]
    if na * num_nodes <= 8_000_000:  # dense bitmap dedupe: O(hits + Na * Nl)
        seen = np.zeros(na * num_nodes, dtype=bool)
        seen[agent * num_nodes + node] = True
        key = np.flatnonzero(seen)
    else:
        key = np.unique(agent * num_nodes + node)
    return key // num_nodes, key % num_nodes
