"""Hand-built SceneGraph factory shared by the baseline, stats and draw tests.

Lanes are straight: ``H = 11`` points evenly spaced over ``length`` metres along the lane's
x axis (lane frame), with the pose giving the first point and the heading.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scenegraph.graph import (
    FUTURE_STEPS,
    HISTORY_STEPS,
    EdgeKind,
    NodeSet,
    Relation,
    SceneGraph,
)
from scenegraph.schema import SCHEMA


def empty_relation(src: str, dst: str, num_dst: int) -> Relation:
    return Relation(
        src=src,
        dst=dst,
        indptr=np.zeros(num_dst + 1, np.int64),
        indices=np.zeros(0, np.int64),
        kind=np.zeros(0, np.int8),
        attr=np.zeros((0, 4), np.float32),
    )


def relation_from_edges(
    src: str, dst: str, edges: Sequence[tuple[int, int]], num_dst: int
) -> Relation:
    """CSR from ``(source, target)`` pairs (geometry left as zeros: tests count edges only)."""
    e = sorted(set(edges), key=lambda st: (st[1], st[0]))
    srcs = np.array([s for s, _ in e], np.int64)
    dsts = np.array([t for _, t in e], np.int64)
    indptr = np.zeros(num_dst + 1, np.int64)
    np.cumsum(np.bincount(dsts, minlength=num_dst), out=indptr[1:])
    return Relation(
        src=src,
        dst=dst,
        indptr=indptr,
        indices=srcs,
        kind=np.full(len(e), int(EdgeKind.NONE), np.int8),
        attr=np.zeros((len(e), 4), np.float32),
    )


def make_graph(
    agent_pose: Sequence[Sequence[float]],
    lane_pose: Sequence[Sequence[float]],
    lane_length: float | Sequence[float] = 20.0,
    visible: Sequence[bool] | None = None,
    agent_scene: Sequence[int] | None = None,
    lane_scene: Sequence[int] | None = None,
    edges: dict[str, Sequence[tuple[int, int]]] | None = None,
    scenario_ids: tuple[str, ...] | None = None,
) -> SceneGraph:
    """A SceneGraph with the given agent poses ``[Na, 3]`` and straight lanes ``[Nl, 3]``."""
    ap = np.asarray(agent_pose, np.float64).reshape(-1, 3)
    lp = np.asarray(lane_pose, np.float64).reshape(-1, 3)
    na, nl = ap.shape[0], lp.shape[0]
    lengths = np.broadcast_to(np.asarray(lane_length, np.float64), (nl,))
    t = np.linspace(0.0, 1.0, HISTORY_STEPS)
    points = np.zeros((nl, HISTORY_STEPS, 2), np.float32)
    points[..., 0] = (lengths[:, None] * t[None, :]).astype(np.float32)
    vis = np.ones(na, bool) if visible is None else np.asarray(visible, bool)
    a_scene = np.zeros(na, np.int32) if agent_scene is None else np.asarray(agent_scene, np.int32)
    l_scene = np.zeros(nl, np.int32) if lane_scene is None else np.asarray(lane_scene, np.int32)
    ns = int(max(a_scene.max(initial=0), l_scene.max(initial=0))) + 1
    agents = NodeSet.of(
        SCHEMA.agents,
        history=np.zeros((na, HISTORY_STEPS, 7), np.float32),
        static=np.tile(np.array([[4.5, 2.0, 1.6]], np.float32), (na, 1)),
        object_type=np.ones(na, np.int8),
        pose=ap,
        future=np.zeros((na, FUTURE_STEPS, 2), np.float32),
        future_valid=np.zeros((na, FUTURE_STEPS), bool),
        visible=vis,
        to_predict=np.zeros(na, bool),
        is_sdc=np.zeros(na, bool),
        object_id=np.arange(na, dtype=np.int64) + 100,
        track_index=np.arange(na, dtype=np.int32),
    )
    lanes = NodeSet.of(
        SCHEMA.lanes,
        points=points,
        pose=lp,
        lane_type=np.full(nl, 2, np.int8),
        speed_limit_mph=np.full(nl, 25.0, np.float32),
        interpolating=np.zeros(nl, bool),
        signal_state=np.zeros(nl, np.int8),
        stop_sign=np.zeros(nl, bool),
        feature_id=np.arange(nl, dtype=np.int64) + 1000,
        piece=np.zeros(nl, np.int32),
        length=lengths.astype(np.float32),
    )
    sizes = {"agent": na, "lane": nl}
    ends = {
        "L2L_F": ("lane", "lane"),
        "L2L_O": ("lane", "lane"),
        "A2L": ("agent", "lane"),
        "L2A": ("lane", "agent"),
        "A2A": ("agent", "agent"),
    }
    edges = edges or {}
    relations = {
        name: relation_from_edges(s, d, edges.get(name, ()), sizes[d])
        for name, (s, d) in ends.items()
    }
    return SceneGraph(
        scenario_ids=scenario_ids or tuple(f"scene{i}" for i in range(ns)),
        agents=agents,
        lanes=lanes,
        relations=relations,
        agent_scene=a_scene,
        lane_scene=l_scene,
    )


def edge_set(rel: Relation) -> set[tuple[int, int]]:
    """``{(source, target)}`` of a relation."""
    src, dst = rel.edge_index()
    return set(zip(src.tolist(), dst.tolist(), strict=True))


def assert_csr_valid(rel: Relation, num_src: int) -> None:
    """Target-grouped CSR invariants: shapes, ranges, sorted rows, no duplicates."""
    assert rel.indptr[0] == 0 and rel.indptr[-1] == rel.num_edges
    assert np.all(np.diff(rel.indptr) >= 0)
    assert rel.attr.shape == (rel.num_edges, 4) and rel.attr.dtype == np.float32
    assert rel.kind.shape == (rel.num_edges,) and rel.kind.dtype == np.int8
    assert rel.indices.dtype == np.int64
    if rel.num_edges:
        assert rel.indices.min() >= 0 and rel.indices.max() < num_src
    key = rel.targets() * max(num_src, 1) + rel.indices
    assert np.all(np.diff(key) > 0), "rows must be sorted and duplicate-free"
