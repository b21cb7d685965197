"""One scenario -> one :class:`~scenegraph.graph.SceneGraph` (semantics: ``docs/design.md``, "The scene graph").

Steps, all vectorised over the scene: agents (:mod:`scenegraph.agents`), lane nodes
(:mod:`scenegraph.lanes`), lane topology (:mod:`scenegraph.topology`), KD-tree alignment
(:mod:`scenegraph.kdtree`), reach products (:mod:`scenegraph.reach`) and edge geometry
(:mod:`scenegraph.geometry`).

Lane attributes: ``lane_type``, ``speed_limit_mph``, ``interpolating`` from the lane;
``signal_state`` is the WOMD ``TrafficSignalLaneState.State`` code of the lane at the current
step (0 = UNKNOWN when the lane has no signal entry then; the last entry wins if listed twice);
``stop_sign`` is True when a stop sign lists the lane in ``controlled_lanes``. Pieces of a cut
lane inherit all attributes of their lane.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from womd_io.scenario import Scenario

from scenegraph.agents import build_agents
from scenegraph.config import GraphConfig
from scenegraph.csr import csr_from_pairs
from scenegraph.geometry import edge_attr
from scenegraph.graph import EdgeKind, NodeSet, Relation, SceneGraph
from scenegraph.kdtree import align_agents, lane_query_points
from scenegraph.lanes import build_pieces, concat_polylines, fill_degenerate_headings
from scenegraph.prune import nearest_senders
from scenegraph.reach import expand, reach_matrix
from scenegraph.scene_input import SceneInput
from scenegraph.schema import SCHEMA
from scenegraph.topology import build_topology

I64 = npt.NDArray[np.int64]
F64 = npt.NDArray[np.float64]


def _relation(
    src: str,
    dst: str,
    indptr: I64,
    indices: I64,
    kind: npt.NDArray[np.int8] | None,
    src_pose: F64,
    dst_pose: F64,
) -> Relation:
    rows = np.repeat(np.arange(indptr.shape[0] - 1, dtype=np.int64), np.diff(indptr))
    k = np.zeros(indices.shape[0], np.int8) if kind is None else kind.astype(np.int8)
    return Relation(
        src,
        dst,
        indptr.astype(np.int64),
        indices.astype(np.int64),
        kind=k,
        attr=edge_attr(src_pose, dst_pose, indices, rows),
    )


def _lane_signals(scene: SceneInput, feature_id: I64) -> npt.NDArray[np.int8]:
    """State code at the current step for every lane id in ``feature_id`` (0 when none)."""
    out = np.zeros(feature_id.shape[0], np.int8)
    if scene.signal_step.size == 0 or feature_id.size == 0:
        return out
    now = np.flatnonzero(scene.signal_step == scene.current_time_index)
    if now.size == 0:
        return out
    order = np.argsort(feature_id, kind="stable")
    sid = feature_id[order]
    lid = scene.signal_lane[now]
    pos = np.clip(np.searchsorted(sid, lid), 0, sid.size - 1)
    hit = sid[pos] == lid
    # later rows overwrite earlier ones (fancy assignment keeps the last duplicate)
    out[order[pos[hit]]] = scene.signal_state[now][hit]
    return out


def build_scene_graph(
    scenario: Scenario | SceneInput, config: GraphConfig | None = None
) -> SceneGraph:
    """Build the sparse heterogeneous graph of one scenario.

    ``scenario`` is a :class:`~womd_io.scenario.Scenario`, or a
    :class:`~scenegraph.scene_input.SceneInput` (e.g. read straight from Parquet columns with
    ``SceneInput.from_columns``); both give the identical graph for the same scene.

    Raises ``ValueError`` naming the scenario and the offending lane/track for input that
    cannot give a meaningful graph (lanes without points, NaN coordinates, duplicate lane
    ids, a current index outside the tracks). Scenes without lanes or without agents give
    graphs with empty node sets and relations.
    """
    cfg = config if config is not None else GraphConfig.preset("paper")
    scene = scenario if isinstance(scenario, SceneInput) else SceneInput.from_scenario(scenario)
    where = f"scenario {scene.scenario_id}"
    agents = build_agents(scene, cfg.history_steps, cfg.future_steps)
    lane_cols = scene.lanes
    poly = concat_polylines(lane_cols, where)
    pieces = build_pieces(poly, cfg.lane_points, cfg.max_lane_length)
    fill_degenerate_headings(pieces, lane_cols, poly)
    topo = build_topology(lane_cols, poly, pieces)
    nl = pieces.num_nodes
    na = agents.num_nodes
    src_lane = pieces.lane

    fid = poly.feature_id
    lanes = NodeSet(
        SCHEMA.lanes,
        {
            "points": pieces.local.reshape(nl, cfg.lane_points, 2),
            "pose": pieces.pose.reshape(nl, 3),
            "lane_type": lane_cols.lane_type.astype(np.int8)[src_lane],
            "speed_limit_mph": lane_cols.speed_limit_mph.astype(np.float32)[src_lane],
            "interpolating": lane_cols.interpolating.astype(np.bool_)[src_lane],
            "signal_state": _lane_signals(scene, fid)[src_lane],
            "stop_sign": np.isin(fid, scene.stop_sign_lanes)[src_lane],
            "feature_id": fid[src_lane],
            "piece": pieces.piece.astype(np.int32),
            "length": pieces.length.astype(np.float32),
        },
    )

    pts, pt_node = lane_query_points(poly, pieces)
    a_idx, l_idx = align_agents(agents.pose[:, :2], pts, pt_node, nl, cfg.radius)
    a2l_indptr, a2l_indices, _ = csr_from_pairs(l_idx, a_idx, nl, na)

    reach = reach_matrix(
        (topo.f_indptr, topo.f_indices), (topo.o_indptr, topo.o_indices), cfg.strategy
    )
    align = csr_from_pairs(a_idx, l_idx, na, nl)[:2]
    (l2a_indptr, l2a_indices), (a2a_indptr, a2a_indices) = expand(align, reach, agents.visible)

    ap, lp = agents.pose, lanes.pose
    f_kind = np.full(topo.f_indices.shape[0], int(EdgeKind.SUCCESSOR), np.int8)
    relations = {
        "L2L_F": _relation("lane", "lane", topo.f_indptr, topo.f_indices, f_kind, lp, lp),
        "L2L_O": _relation("lane", "lane", topo.o_indptr, topo.o_indices, topo.o_kind, lp, lp),
        "A2L": _relation("agent", "lane", a2l_indptr, a2l_indices, None, ap, lp),
        "L2A": _relation("lane", "agent", l2a_indptr, l2a_indices, None, lp, ap),
        "A2A": _relation("agent", "agent", a2a_indptr, a2a_indices, None, ap, ap),
    }
    graph = SceneGraph(
        scenario_ids=(scene.scenario_id,),
        agents=agents,
        lanes=lanes,
        relations=relations,
        agent_scene=np.zeros(na, np.int32),
        lane_scene=np.zeros(nl, np.int32),
    )
    if cfg.a2a_max_senders is None:
        return graph
    return nearest_senders(graph, "A2A", cfg.a2a_max_senders)
