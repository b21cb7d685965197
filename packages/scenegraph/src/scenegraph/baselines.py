"""Baseline graphs with the :class:`~scenegraph.graph.SceneGraph` output type.

Two baselines for side-by-side statistics and benchmarks against the topology-guided graph
(``docs/design.md``, "Baselines"):

* :func:`build_distance_graph`: ``L2A`` and ``A2A`` by Euclidean radius, as distance-driven
  encoders build them. LaneGCN (Liang et al., ECCV 2020) connects lanes and actors by
  distance thresholds (its released config uses 6 m map->actor and 100 m actor->actor);
  HiVT (Zhou et al., CVPR 2022) attends over every agent and lane segment inside a 50 m local
  region. Our defaults (30 m lane->agent, 50 m agent->agent) match the paper preset's A2L
  radius and HiVT's local radius.
* :func:`build_dense_graph`: every lane to every visible agent and every ordered pair of
  distinct visible agents of the same scene, as full attention would see them.

Both keep the nodes, ``A2L``, ``L2L_F`` and ``L2L_O`` of the input graph and replace ``L2A``
and ``A2A``. Only visible agents (valid at the current step) send or receive in the replaced
relations, as in the sparse graph. Both work on graphs collated from several scenes: edges
never cross scenes (``agent_scene`` / ``lane_scene``).

:func:`equal_reach_radius` gives the radius at which a distance graph reaches as far as the
sparse graph: the radius that covers a quantile (95 %) of the sparse graph's edge lengths.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from scipy.spatial import cKDTree

from scenegraph.csr import csr_from_pairs
from scenegraph.geometry import edge_attr
from scenegraph.graph import EdgeKind, Relation, SceneGraph

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]

#: lane -> agent radius of :func:`build_distance_graph` (m): the paper preset's A2L radius
DEFAULT_L2A_RADIUS = 30.0
#: agent -> agent radius of :func:`build_distance_graph` (m): HiVT's local-region radius
DEFAULT_A2A_RADIUS = 50.0


def lane_points_global(g: SceneGraph) -> F64:
    """``[Nl, H, 2]`` float64 resampled lane points in the global frame.

    The lane frame has its origin at ``lanes.pose[:, :2]`` and its x axis along
    ``lanes.pose[:, 2]``: ``p_global = R(theta) p_lane + origin``.
    """
    pts = g.lanes.points.astype(np.float64)
    pose = g.lanes.pose
    c = np.cos(pose[:, 2])[:, None]
    s = np.sin(pose[:, 2])[:, None]
    x = c * pts[..., 0] - s * pts[..., 1] + pose[:, 0:1]
    y = s * pts[..., 0] + c * pts[..., 1] + pose[:, 1:2]
    return np.stack([x, y], axis=-1)


def _relation(
    src_name: str,
    dst_name: str,
    src: I64,
    dst: I64,
    num_dst: int,
    src_pose: F64,
    dst_pose: F64,
) -> Relation:
    """Target-grouped CSR from edge lists ``src -> dst`` (sorted, deduplicated), with the
    sparse graph's edge geometry (:func:`scenegraph.geometry.edge_attr`)."""
    indptr, indices, kind = csr_from_pairs(dst, src, num_dst, int(src_pose.shape[0]))
    rows = np.repeat(np.arange(num_dst, dtype=np.int64), np.diff(indptr))
    return Relation(
        src_name,
        dst_name,
        indptr,
        indices,
        kind=np.full(indices.shape[0], int(EdgeKind.NONE), dtype=np.int8),
        attr=edge_attr(src_pose, dst_pose, indices, rows),
    )


def _replace(g: SceneGraph, new: dict[str, Relation]) -> SceneGraph:
    relations = {**g.relations, **new}
    return SceneGraph(
        scenario_ids=g.scenario_ids,
        agents=g.agents,
        lanes=g.lanes,
        relations=relations,
        agent_scene=g.agent_scene,
        lane_scene=g.lane_scene,
    )


def _check_radius(name: str, value: float) -> float:
    r = float(value)
    if not np.isfinite(r) or r <= 0.0:
        raise ValueError(f"{name} must be a positive finite number of metres, got {value!r}")
    return r


def polyline_distance(p: F64, lines: F64) -> F64:
    """``[C]`` distance from each point ``p`` ``[C, 2]`` to its polyline ``lines`` ``[C, H, 2]``
    (the nearest point on any of the ``H - 1`` segments; zero-length segments are points)."""
    if lines.shape[1] == 1:
        return np.asarray(np.hypot(*(lines[:, 0] - p).T), dtype=np.float64)
    a = lines[:, :-1]
    ab = lines[:, 1:] - a
    ap = p[:, None, :] - a
    den = (ab * ab).sum(axis=-1)
    t = np.zeros_like(den)
    np.divide((ap * ab).sum(axis=-1), den, out=t, where=den > 0)
    q = ap - np.clip(t, 0.0, 1.0)[..., None] * ab
    return np.asarray(np.nanmin(np.hypot(q[..., 0], q[..., 1]), axis=1), dtype=np.float64)


def _with_scene_axis(xy: F64, scene: npt.NDArray[np.integer], spacing: float) -> F64:
    """Append ``scene * spacing`` as a third coordinate so scenes never fall within radius."""
    return np.column_stack([xy, scene.astype(np.float64) * spacing])


def build_distance_graph(
    g: SceneGraph,
    l2a_radius: float = DEFAULT_L2A_RADIUS,
    a2a_radius: float = DEFAULT_A2A_RADIUS,
) -> SceneGraph:
    """Distance baseline of ``g``: same nodes, ``L2A`` and ``A2A`` by radius.

    * ``L2A``: lane ``l`` -> visible agent ``a`` when ``a``'s position (``agents.pose``) lies
      within ``l2a_radius`` m (inclusive) of ``l``'s resampled polyline
      (:func:`lane_points_global`: its ``H`` points and the segments between them; points
      alone would leave gaps of up to ``length / (H - 1)`` on long lanes).
    * ``A2A``: visible agent ``j`` -> visible agent ``i != j`` when they are within
      ``a2a_radius`` m (inclusive).

    Both are found with one KD-tree query each over the whole (possibly collated) graph; a
    third coordinate ``scene * (2 r + 1)`` keeps scenes apart. ``A2L``, ``L2L_F`` and
    ``L2L_O`` are kept from ``g``. Edge geometry as in the sparse graph
    (:func:`scenegraph.geometry.edge_attr`).
    """
    l2a_r = _check_radius("l2a_radius", l2a_radius)
    a2a_r = _check_radius("a2a_radius", a2a_radius)
    na = g.agents.num_nodes
    nl = g.lanes.num_nodes
    vis = np.flatnonzero(g.agents.visible).astype(np.int64)
    agent_xy = g.agents.pose[vis, :2]
    agent_scene = g.agent_scene[vis]

    # L2A: candidates from a KD-tree over the resampled points with the radius widened by
    # half the longest segment (a point within r of a segment is within r + len/2 of one of
    # its ends), then the exact point-to-polyline distance.
    h = g.lanes.points.shape[1] if nl else 0
    if vis.size and nl and h:
        lines = lane_points_global(g)  # [Nl, H, 2]
        seg = np.hypot(*np.diff(lines, axis=1).transpose(2, 0, 1)) if h > 1 else np.zeros(1)
        reach = l2a_r + 0.5 * float(np.nanmax(seg, initial=0.0))
        spacing = 2.0 * reach + 1.0
        pts = lines.reshape(-1, 2)
        pt_lane = np.repeat(np.arange(nl, dtype=np.int64), h)
        pt_scene = np.repeat(g.lane_scene, h)
        finite = np.isfinite(pts).all(axis=1)
        tree_pts = cKDTree(_with_scene_axis(pts[finite], pt_scene[finite], spacing))
        tree_agents = cKDTree(_with_scene_axis(agent_xy, agent_scene, spacing))
        pairs = tree_agents.sparse_distance_matrix(tree_pts, reach, output_type="ndarray")
        cand = np.unique(pairs["i"].astype(np.int64) * nl + pt_lane[finite][pairs["j"]])
        ci, cl = cand // nl, cand % nl
        keep = polyline_distance(agent_xy[ci], lines[cl]) <= l2a_r
        l2a_dst = vis[ci[keep]]
        l2a_src = cl[keep]
    else:
        l2a_dst = l2a_src = np.zeros(0, np.int64)
    l2a = _relation("lane", "agent", l2a_src, l2a_dst, na, g.lanes.pose, g.agents.pose)

    # A2A: visible agent pairs, both directions, no self loops.
    if vis.size > 1:
        spacing = 2.0 * a2a_r + 1.0
        tree = cKDTree(_with_scene_axis(agent_xy, agent_scene, spacing))
        ij = tree.query_pairs(a2a_r, output_type="ndarray").astype(np.int64)
        a, b = vis[ij[:, 0]], vis[ij[:, 1]]
        a2a_src = np.concatenate([a, b])
        a2a_dst = np.concatenate([b, a])
    else:
        a2a_src = a2a_dst = np.zeros(0, np.int64)
    a2a = _relation("agent", "agent", a2a_src, a2a_dst, na, g.agents.pose, g.agents.pose)
    return _replace(g, {"L2A": l2a, "A2A": a2a})


def _scene_blocks(scene: npt.NDArray[np.integer], members: I64, num_scenes: int) -> tuple[I64, I64]:
    """Sort ``members`` by (scene, index); return them and the start of each scene's block."""
    order = members[np.lexsort((members, scene[members]))]
    counts = np.bincount(scene[order], minlength=num_scenes)
    starts = np.zeros(num_scenes, dtype=np.int64)
    np.cumsum(counts[:-1], out=starts[1:])
    return order, starts


def _cross(
    receivers: I64,
    receiver_scene: npt.NDArray[np.integer],
    senders_sorted: I64,
    sender_starts: I64,
    sender_counts: I64,
) -> tuple[I64, I64]:
    """For each receiver every sender of its scene: ``(src, dst)`` grouped by receiver."""
    per = sender_counts[receiver_scene]
    dst = np.repeat(receivers, per)
    row_start = np.repeat(np.cumsum(per) - per, per)
    pos = np.arange(dst.shape[0], dtype=np.int64) - row_start
    src = senders_sorted[np.repeat(sender_starts[receiver_scene], per) + pos]
    return src, dst


#: the relations :func:`build_dense_graph` can make all-pairs
DENSE_RELATIONS = ("A2L", "L2A", "A2A")


def build_dense_graph(g: SceneGraph, relations: tuple[str, ...] = ("L2A", "A2A")) -> SceneGraph:
    """Dense baseline of ``g``: full attention within each scene for ``relations``.

    ``L2A``: every lane -> every visible agent of the same scene
    (``sum_s Nl_s * Na_vis_s`` edges); ``A2A``: every ordered pair of distinct visible agents of
    the same scene (``sum_s Na_vis_s * (Na_vis_s - 1)`` edges); ``A2L`` (only when asked for):
    every visible agent -> every lane of the same scene (``sum_s Na_vis_s * Nl_s``). Built
    block by block with index arithmetic (no per-edge Python loop); every other relation
    (``L2L_F``, ``L2L_O``, and ``A2L`` by default) is kept from ``g``.
    """
    bad = [r for r in relations if r not in DENSE_RELATIONS]
    if bad or not relations:
        raise ValueError(
            f"build_dense_graph: relations must be a non-empty subset of {DENSE_RELATIONS}, "
            f"got {relations!r}"
        )
    na = g.agents.num_nodes
    nl = g.lanes.num_nodes
    ns = max(
        g.num_scenes, int(g.agent_scene.max(initial=-1)) + 1, int(g.lane_scene.max(initial=-1)) + 1
    )
    vis = np.flatnonzero(g.agents.visible).astype(np.int64)
    vis_scene = g.agent_scene[vis].astype(np.int64)
    vis_sorted, vis_starts = _scene_blocks(g.agent_scene, vis, ns)
    vis_counts = np.bincount(vis_scene, minlength=ns).astype(np.int64)
    dense: dict[str, Relation] = {}
    if "L2A" in relations:
        lanes_sorted, lane_starts = _scene_blocks(g.lane_scene, np.arange(nl, dtype=np.int64), ns)
        lane_counts = np.bincount(g.lane_scene, minlength=ns).astype(np.int64)
        src, dst = _cross(vis, vis_scene, lanes_sorted, lane_starts, lane_counts)
        dense["L2A"] = _relation("lane", "agent", src, dst, na, g.lanes.pose, g.agents.pose)
    if "A2A" in relations:
        src, dst = _cross(vis, vis_scene, vis_sorted, vis_starts, vis_counts)
        keep = src != dst
        dense["A2A"] = _relation(
            "agent", "agent", src[keep], dst[keep], na, g.agents.pose, g.agents.pose
        )
    if "A2L" in relations:
        lanes = np.arange(nl, dtype=np.int64)
        src, dst = _cross(lanes, g.lane_scene.astype(np.int64), vis_sorted, vis_starts, vis_counts)
        dense["A2L"] = _relation("agent", "lane", src, dst, nl, g.agents.pose, g.lanes.pose)
    return _replace(g, dense)


def edge_lengths(g: SceneGraph, relation: str = "A2A") -> F64:
    """``[E]`` float64 lengths of the edges of ``relation`` (``"A2A"`` or ``"L2A"``).

    ``A2A``: distance between the two agents' positions. ``L2A``: distance from the receiving
    agent to the sending lane's resampled polyline (:func:`polyline_distance`, the quantity
    the distance graph thresholds).
    """
    rel = g.relations[relation]
    dst = rel.targets()
    src = rel.indices
    if relation == "A2A":
        d = g.agents.pose[src, :2] - g.agents.pose[dst, :2]
        return np.hypot(d[:, 0], d[:, 1])
    if relation == "L2A":
        return polyline_distance(g.agents.pose[dst, :2], lane_points_global(g)[src])
    raise ValueError(f"edge_lengths: relation must be 'A2A' or 'L2A', got {relation!r}")


def equal_reach_radius(g: SceneGraph, quantile: float = 0.95, relation: str = "A2A") -> float:
    """The radius covering ``quantile`` of the sparse graph's ``relation`` edge lengths.

    The smallest length ``r`` among the edges such that at least ``quantile`` of all edge
    lengths are ``<= r`` (the inverted-CDF quantile), so a distance graph with radius ``r``
    contains at least that share of the sparse graph's edges. ``g`` may be collated from many
    scenes (the lengths are pooled). Raises ``ValueError`` when the relation has no edges.
    """
    q = float(quantile)
    if not 0.0 < q <= 1.0:
        raise ValueError(f"quantile must be in (0, 1], got {quantile!r}")
    lengths = edge_lengths(g, relation)
    if lengths.size == 0:
        raise ValueError(
            f"equal_reach_radius: the graph of scenes {list(g.scenario_ids)[:3]} has no "
            f"{relation} edges"
        )
    return float(np.quantile(lengths, q, method="inverted_cdf"))
