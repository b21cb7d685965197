"""Several scene graphs -> one block-diagonal :class:`~scenegraph.graph.SceneGraph`.

Node arrays are concatenated in scene order, field by field as the graphs' schema lists them;
every relation's CSR is stacked (rows of scene ``b`` follow those of scene ``b - 1``, source
indices shifted by the node offsets), so the result is again target-grouped, sorted and
duplicate-free. ``agent_scene`` / ``lane_scene`` give each node's scene index; ``scenario_ids``
lists the scenes. Collating collated graphs works too. All graphs must share one schema.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from scenegraph.graph import RELATIONS, NodeSet, Relation, SceneGraph


def node_offsets(graphs: Sequence[SceneGraph], node_set: str) -> np.ndarray:
    """``[B + 1]`` int64 start of every graph's ``node_set`` (``"agent"``/``"lane"``) nodes."""
    counts = [g.agents.num_nodes if node_set == "agent" else g.lanes.num_nodes for g in graphs]
    out = np.zeros(len(graphs) + 1, dtype=np.int64)
    np.cumsum(counts, out=out[1:])
    return out


def _concat_nodes(sets: Sequence[NodeSet]) -> NodeSet:
    spec = sets[0].spec
    if any(s.spec is not spec and s.spec != spec for s in sets):
        raise ValueError(f"collate: the graphs' {spec.name} node sets have different schemas")
    return NodeSet(spec, {n: np.concatenate([s.arrays[n] for s in sets]) for n in spec.names})


def _stack_relation(rels: Sequence[Relation], src_off: np.ndarray) -> Relation:
    spec = rels[0].spec
    if any(r.spec is not spec and r.spec != spec for r in rels):
        raise ValueError("collate: the graphs' relations have different edge schemas")
    edge_off = np.zeros(len(rels) + 1, dtype=np.int64)
    np.cumsum([r.num_edges for r in rels], out=edge_off[1:])
    indptr = np.concatenate(
        [np.zeros(1, np.int64)] + [r.indptr[1:] + edge_off[b] for b, r in enumerate(rels)]
    )
    indices = np.concatenate([r.indices + src_off[b] for b, r in enumerate(rels)])
    edge = {n: np.concatenate([r.arrays[n] for r in rels]) for n in spec.names}
    return Relation(rels[0].src, rels[0].dst, indptr, indices, spec=spec, **edge)


def collate(graphs: Sequence[SceneGraph]) -> SceneGraph:
    """Block-diagonal union of ``graphs`` (at least one)."""
    if not graphs:
        raise ValueError("collate needs at least one graph")
    if len(graphs) == 1:
        return graphs[0]
    off = {"agent": node_offsets(graphs, "agent"), "lane": node_offsets(graphs, "lane")}
    names = [n for n in RELATIONS if all(n in g.relations for g in graphs)]
    relations = {
        name: _stack_relation([g.relations[name] for g in graphs], off[RELATIONS[name][0]])
        for name in names
    }
    scene_off = np.cumsum([0] + [g.num_scenes for g in graphs])
    return SceneGraph(
        scenario_ids=tuple(s for g in graphs for s in g.scenario_ids),
        agents=_concat_nodes([g.agents for g in graphs]),
        lanes=_concat_nodes([g.lanes for g in graphs]),
        relations=relations,
        agent_scene=np.concatenate(
            [g.agent_scene + scene_off[b] for b, g in enumerate(graphs)]
        ).astype(np.int32),
        lane_scene=np.concatenate(
            [g.lane_scene + scene_off[b] for b, g in enumerate(graphs)]
        ).astype(np.int32),
    )
