"""Random but valid :class:`scenegraph.graph.SceneGraph` objects for model tests.

Independent of the scenegraph builder: agents move at constant velocity along random headings,
lanes are straight, relations are random CSR sets with the builder's invariants (targets grouped,
sources sorted and unique within a row, ``L2A``/``A2A`` only for visible agents, no A2A self loops)
and edge geometry computed from the poses exactly as docs/design.md ("Edge geometry") defines it.
"""

from __future__ import annotations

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


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


def edge_attr(src_pose: np.ndarray, dst_pose: np.ndarray, src: np.ndarray, dst: np.ndarray):
    """``[E, 4]`` float32 ``R(-theta_i)(p_j - p_i), cos, sin(wrap(theta_j - theta_i))``."""
    d = src_pose[src, :2] - dst_pose[dst, :2]
    th = dst_pose[dst, 2]
    c, s = np.cos(th), np.sin(th)
    dx = c * d[:, 0] + s * d[:, 1]
    dy = -s * d[:, 0] + c * d[:, 1]
    dth = _wrap(src_pose[src, 2] - th)
    return np.stack([dx, dy, np.cos(dth), np.sin(dth)], axis=1).astype(np.float32)


def make_relation(
    src_name: str,
    dst_name: str,
    src: np.ndarray,
    dst: np.ndarray,
    num_dst: int,
    src_pose: np.ndarray,
    dst_pose: np.ndarray,
    kind: np.ndarray | None = None,
) -> Relation:
    """CSR grouped by target from edge lists (duplicates dropped, sources sorted per row)."""
    src = np.asarray(src, dtype=np.int64)
    dst = np.asarray(dst, dtype=np.int64)
    kind = np.zeros(src.shape[0], np.int8) if kind is None else np.asarray(kind, np.int8)
    key = dst * (10**9) + src
    key, first = np.unique(key, return_index=True)
    src, dst, kind = src[first], dst[first], kind[first]
    indptr = np.zeros(num_dst + 1, np.int64)
    np.add.at(indptr, dst + 1, 1)
    indptr = np.cumsum(indptr)
    return Relation(
        src=src_name,
        dst=dst_name,
        indptr=indptr,
        indices=src,
        kind=kind,
        attr=edge_attr(src_pose, dst_pose, src, dst).reshape(-1, 4),
    )


def random_graph(
    seed: int,
    num_agents: int = 12,
    num_lanes: int = 20,
    lanes_per_agent: int = 2,
    l2a_per_agent: int = 5,
    a2a_per_agent: int = 4,
    scenario_id: str | None = None,
    offset: tuple[float, float] = (3000.0, -1500.0),
) -> SceneGraph:
    """One random scene. Agent types cycle through WOMD codes 1..4 and 0; ~80 % are visible."""
    rng = np.random.default_rng(seed)
    na, nl = num_agents, num_lanes
    h, f = HISTORY_STEPS, FUTURE_STEPS
    dt = 0.1
    # agents: constant velocity in their own frame (heading = x axis)
    speed = rng.uniform(0.0, 12.0, na).astype(np.float32)
    hist = np.zeros((na, h, 7), np.float32)
    valid = rng.random((na, h)) > 0.1
    valid[:, -1] = rng.random(na) > 0.2  # visible ~80 %
    valid[:, -2] |= ~valid[:, -1]  # every agent keeps at least one valid history step
    both = valid[:, 1:] & valid[:, :-1]
    hist[:, 1:, 0] = np.where(both, speed[:, None] * dt, 0.0)
    hist[:, :, 2] = np.where(valid, speed[:, None], 0.0)
    hist[:, :, 4] = np.where(valid, 1.0, 0.0)
    hist[:, :, 6] = valid
    visible = valid[:, -1].copy()
    t = np.arange(1, f + 1, dtype=np.float32) * dt
    curv = rng.uniform(-0.05, 0.05, na).astype(np.float32)
    xs = speed[:, None] * t
    future = np.stack([xs, curv[:, None] * xs**2], axis=-1).astype(np.float32)
    future_valid = rng.random((na, f)) > 0.05
    future_valid &= visible[:, None]
    types = np.array([1, 2, 3, 4, 0], np.int8)[np.arange(na) % 5]
    apose = np.column_stack(
        [rng.uniform(-60, 60, (na, 2)) + offset, rng.uniform(-np.pi, np.pi, na)]
    ).astype(np.float64)
    agents = NodeSet.of(
        SCHEMA.agents,
        history=hist,
        static=np.column_stack(
            [rng.uniform(0.5, 5, na), rng.uniform(0.5, 2.5, na), rng.uniform(1, 2, na)]
        ).astype(np.float32),
        object_type=types,
        pose=apose,
        future=future,
        future_valid=future_valid,
        visible=visible,
        to_predict=visible & (rng.random(na) > 0.5),
        is_sdc=np.arange(na) == 0,
        object_id=np.arange(100, 100 + na, dtype=np.int64),
        track_index=np.arange(na, dtype=np.int32),
    )
    length = rng.uniform(10, 80, nl).astype(np.float32)
    pts = np.zeros((nl, h, 2), np.float32)
    pts[:, :, 0] = np.linspace(0, 1, h, dtype=np.float32)[None] * length[:, None]
    lpose = np.column_stack(
        [rng.uniform(-80, 80, (nl, 2)) + offset, rng.uniform(-np.pi, np.pi, nl)]
    ).astype(np.float64)
    lanes = NodeSet.of(
        SCHEMA.lanes,
        points=pts,
        pose=lpose,
        lane_type=rng.integers(0, 4, nl).astype(np.int8),
        speed_limit_mph=rng.uniform(15, 65, nl).astype(np.float32),
        interpolating=rng.random(nl) > 0.7,
        signal_state=rng.integers(0, 9, nl).astype(np.int8),
        stop_sign=rng.random(nl) > 0.8,
        feature_id=np.arange(1000, 1000 + nl, dtype=np.int64),
        piece=np.zeros(nl, np.int32),
        length=length,
    )
    lf_src = rng.integers(0, nl, nl)
    lf_dst = rng.integers(0, nl, nl)
    ok = lf_src != lf_dst
    lo_kind = rng.integers(1, 5, nl * 2).astype(np.int8)
    lo_src = rng.integers(0, nl, nl * 2)
    lo_dst = rng.integers(0, nl, nl * 2)
    ok2 = lo_src != lo_dst
    a2l_src = np.repeat(np.arange(na), lanes_per_agent)
    a2l_dst = rng.integers(0, nl, a2l_src.shape[0])
    vis = np.flatnonzero(visible)
    l2a_dst = np.repeat(vis, l2a_per_agent)
    l2a_src = rng.integers(0, nl, l2a_dst.shape[0])
    a2a_dst = np.repeat(vis, a2a_per_agent)
    a2a_src = vis[rng.integers(0, max(len(vis), 1), a2a_dst.shape[0])] if len(vis) else a2a_dst
    ok3 = a2a_src != a2a_dst
    relations = {
        "L2L_F": make_relation(
            "lane",
            "lane",
            lf_src[ok],
            lf_dst[ok],
            nl,
            lpose,
            lpose,
            np.full(int(ok.sum()), EdgeKind.SUCCESSOR, np.int8),
        ),
        "L2L_O": make_relation(
            "lane", "lane", lo_src[ok2], lo_dst[ok2], nl, lpose, lpose, lo_kind[ok2]
        ),
        "A2L": make_relation("agent", "lane", a2l_src, a2l_dst, nl, apose, lpose),
        "L2A": make_relation("lane", "agent", l2a_src, l2a_dst, na, lpose, apose),
        "A2A": make_relation("agent", "agent", a2a_src[ok3], a2a_dst[ok3], na, apose, apose),
    }
    return SceneGraph(
        scenario_ids=(scenario_id or f"rand{seed:06d}",),
        agents=agents,
        lanes=lanes,
        relations=relations,
        agent_scene=np.zeros(na, np.int32),
        lane_scene=np.zeros(nl, np.int32),
    )


def _permute_relation(
    rel: Relation, src_map: np.ndarray | None, dst_perm: np.ndarray | None, num_dst: int
) -> Relation:
    """Relabel nodes: ``src_map[old] = new`` for sources; ``dst_perm[new] = old`` for targets."""
    src = rel.indices
    dst = rel.targets()
    if src_map is not None:
        src = src_map[src]
    if dst_perm is not None:
        inv = np.empty_like(dst_perm)
        inv[dst_perm] = np.arange(dst_perm.shape[0])
        dst = inv[dst]
    order = np.lexsort((src, dst))
    indptr = np.zeros(num_dst + 1, np.int64)
    np.add.at(indptr, dst + 1, 1)
    return Relation(
        src=rel.src,
        dst=rel.dst,
        indptr=np.cumsum(indptr),
        indices=src[order],
        kind=rel.kind[order],
        attr=rel.attr[order],
    )


def permute_agents(g: SceneGraph, perm: np.ndarray) -> SceneGraph:
    """The same scene with agents reordered: new agent ``k`` is old agent ``perm[k]``."""
    a = g.agents
    na = a.num_nodes
    inv = np.empty_like(perm)
    inv[perm] = np.arange(na)
    agents = NodeSet(a.spec, {k: v[perm] for k, v in a.arrays.items()})
    rels = dict(g.relations)
    rels["A2L"] = _permute_relation(g.relations["A2L"], inv, None, g.lanes.num_nodes)
    rels["L2A"] = _permute_relation(g.relations["L2A"], None, perm, na)
    rels["A2A"] = _permute_relation(g.relations["A2A"], inv, perm, na)
    return SceneGraph(
        scenario_ids=g.scenario_ids,
        agents=agents,
        lanes=g.lanes,
        relations=rels,
        agent_scene=g.agent_scene[perm],
        lane_scene=g.lane_scene,
    )


def transform_poses(g: SceneGraph, angle: float, shift: tuple[float, float]) -> SceneGraph:
    """Rotate the whole scene by ``angle`` about the origin and translate by ``shift``; local
    features stay (they are frame-relative), edge geometry is recomputed from the new poses."""
    c, s = np.cos(angle), np.sin(angle)

    def tf(pose: np.ndarray) -> np.ndarray:
        out = pose.copy()
        out[:, 0] = c * pose[:, 0] - s * pose[:, 1] + shift[0]
        out[:, 1] = s * pose[:, 0] + c * pose[:, 1] + shift[1]
        out[:, 2] = _wrap(pose[:, 2] + angle)
        return out

    ap, lp = tf(g.agents.pose), tf(g.lanes.pose)
    poses = {"agent": ap, "lane": lp}
    rels = {}
    for name, rel in g.relations.items():
        attr = edge_attr(poses[rel.src], poses[rel.dst], rel.indices, rel.targets())
        rels[name] = rel.replace(attr=attr.reshape(-1, 4))
    return SceneGraph(
        scenario_ids=g.scenario_ids,
        agents=g.agents.replace(pose=ap),
        lanes=g.lanes.replace(pose=lp),
        relations=rels,
        agent_scene=g.agent_scene,
        lane_scene=g.lane_scene,
    )
