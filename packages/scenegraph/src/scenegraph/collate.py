"""Several scene graphs -> one block-diagonal :class:`~scenegraph.graph.SceneGraph`.

Node arrays are concatenated in scene order; every relation's CSR is stacked (rows of scene
``b`` follow those of scene ``b - 1``, source indices shifted by the node offsets), so the result
is again target-grouped, sorted and duplicate-free. ``agent_scene`` / ``lane_scene`` give each
node's scene index; ``scenario_ids`` lists the scenes. Collating collated graphs works too.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import fields

import numpy as np

from scenegraph.graph import RELATIONS, AgentNodes, LaneNodes, Relation, SceneGraph


def node_offsets(graphs: Sequence[SceneGraph], node_set: str) -> np.ndarray:
    """``[B + 1]`` int64 start of every graph's ``node_set`` (``"agent"``/``"lane"``) nodes."""
    counts = [g.agents.num_nodes if node_set == "agent" else g.lanes.num_nodes for g in graphs]
    out = np.zeros(len(graphs) + 1, dtype=np.int64)
    np.cumsum(counts, out=out[1:])
    return out


def collate(graphs: Sequence[SceneGraph]) -> SceneGraph:
    """Block-diagonal union of ``graphs`` (at least one)."""
    if not graphs:
        raise ValueError("collate needs at least one graph")
    if len(graphs) == 1:
        return graphs[0]
    agents = AgentNodes(
        **{
            f.name: np.concatenate([getattr(g.agents, f.name) for g in graphs])
            for f in fields(AgentNodes)
        }
    )
    lanes = LaneNodes(
        **{
            f.name: np.concatenate([getattr(g.lanes, f.name) for g in graphs])
            for f in fields(LaneNodes)
        }
    )
    off = {"agent": node_offsets(graphs, "agent"), "lane": node_offsets(graphs, "lane")}
    relations: dict[str, Relation] = {}
    names = [n for n in RELATIONS if all(n in g.relations for g in graphs)]
    for name in names:
        src, dst = RELATIONS[name]
        rels = [g.relations[name] for g in graphs]
        edge_off = np.zeros(len(rels) + 1, dtype=np.int64)
        np.cumsum([r.num_edges for r in rels], out=edge_off[1:])
        indptr = np.concatenate(
            [np.zeros(1, np.int64)] + [r.indptr[1:] + edge_off[b] for b, r in enumerate(rels)]
        )
        indices = np.concatenate([r.indices + off[src][b] for b, r in enumerate(rels)])
        relations[name] = Relation(
            src=src,
            dst=dst,
            indptr=indptr,
            indices=indices,
            kind=np.concatenate([r.kind for r in rels]),
            attr=np.concatenate([r.attr for r in rels]),
        )
    scene_off = np.cumsum([0] + [g.num_scenes for g in graphs])
    return SceneGraph(
        scenario_ids=tuple(s for g in graphs for s in g.scenario_ids),
        agents=agents,
        lanes=lanes,
        relations=relations,
        agent_scene=np.concatenate(
            [g.agent_scene + scene_off[b] for b, g in enumerate(graphs)]
        ).astype(np.int32),
        lane_scene=np.concatenate(
            [g.lane_scene + scene_off[b] for b, g in enumerate(graphs)]
        ).astype(np.int32),
    )
