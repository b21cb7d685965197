"""The same batch as five graphs: ours (sparse, topology-guided) and four baselines.

* ``sparse``: the batch as built by :func:`scenegraph.build.build_scene_graph` (cache) and
  :func:`scenegraph.collate.collate`.
* ``distance``: :func:`scenegraph.baselines.build_distance_graph` with ``L2A`` within 30 m and
  ``A2A`` within 50 m (the radii of LaneGCN/HiVT-style encoders, issue 6).
* ``equal_reach``: the distance graph at the radii covering 95 % of the sparse graph's edge
  lengths (:func:`scenegraph.baselines.equal_reach_radius`), ``A2A`` and ``L2A`` each at the
  radius of its own relation, computed once on the largest batch and used for every size.
* ``dense``: :func:`scenegraph.baselines.build_dense_graph` (every lane to every visible agent
  and every ordered visible pair of the same scene, full attention); ``A2L`` is ours.
* ``dense_all``: the dense graph with ``A2L`` all-pairs as well (every visible agent to every
  lane of its scene): every relation the message passing reads connects all agents and lanes
  of a scene.

All keep the nodes and the ``L2L_F``, ``L2L_O`` relations, and all but ``dense_all`` keep
``A2L``, so the same model runs on each with the same operator.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from scenegraph.baselines import (
    DEFAULT_A2A_RADIUS,
    DEFAULT_L2A_RADIUS,
    build_dense_graph,
    build_distance_graph,
    equal_reach_radius,
)
from scenegraph.graph import RELATIONS, SceneGraph

#: graph variants in table order
VARIANTS = ("sparse", "distance", "equal_reach", "dense", "dense_all")
#: the relations the model's message passing reads (TiL, L2A, A2A)
MODEL_RELATIONS = ("A2L", "L2A", "A2A")
EQUAL_REACH_QUANTILE = 0.95


@dataclass(frozen=True)
class Radii:
    """Radii (m) of the two distance graphs: ``distance_*`` fixed, ``equal_*`` measured."""

    distance_l2a: float = DEFAULT_L2A_RADIUS
    distance_a2a: float = DEFAULT_A2A_RADIUS
    equal_l2a: float = DEFAULT_L2A_RADIUS
    equal_a2a: float = DEFAULT_A2A_RADIUS
    quantile: float = EQUAL_REACH_QUANTILE

    def to_dict(self) -> dict[str, float]:
        return {
            "distance_l2a_m": self.distance_l2a,
            "distance_a2a_m": self.distance_a2a,
            "equal_reach_l2a_m": self.equal_l2a,
            "equal_reach_a2a_m": self.equal_a2a,
            "equal_reach_quantile": self.quantile,
        }


def equal_reach_radii(g: SceneGraph, quantile: float = EQUAL_REACH_QUANTILE) -> Radii:
    """:class:`Radii` whose equal-reach radii cover ``quantile`` of ``g``'s ``A2A`` and ``L2A``
    edge lengths (each relation its own radius)."""
    return Radii(
        equal_a2a=equal_reach_radius(g, quantile, relation="A2A"),
        equal_l2a=equal_reach_radius(g, quantile, relation="L2A"),
        quantile=quantile,
    )


def build_variant(g: SceneGraph, variant: str, radii: Radii) -> SceneGraph:
    """``g`` as the graph ``variant`` (one of :data:`VARIANTS`)."""
    if variant == "sparse":
        return g
    if variant == "distance":
        return build_distance_graph(g, l2a_radius=radii.distance_l2a, a2a_radius=radii.distance_a2a)
    if variant == "equal_reach":
        return build_distance_graph(g, l2a_radius=radii.equal_l2a, a2a_radius=radii.equal_a2a)
    if variant == "dense":
        return build_dense_graph(g)
    if variant == "dense_all":
        return build_dense_graph(g, relations=("A2L", "L2A", "A2A"))
    raise ValueError(f"unknown graph variant {variant!r}; choose from {VARIANTS}")


def build_variants(
    g: SceneGraph, radii: Radii, variants: tuple[str, ...] = VARIANTS
) -> tuple[dict[str, SceneGraph], dict[str, float]]:
    """Every variant of ``g`` and the seconds each took to build (``sparse``: 0, it is ``g``)."""
    out: dict[str, SceneGraph] = {}
    secs: dict[str, float] = {}
    for v in variants:
        t0 = time.perf_counter()
        out[v] = build_variant(g, v, radii)
        secs[v] = time.perf_counter() - t0
    return out, secs


def edge_counts(g: SceneGraph) -> dict[str, int]:
    """Edges of every relation of ``g`` and ``model_total`` (``A2L + L2A + A2A``)."""
    counts = {name: int(g.relations[name].num_edges) for name in RELATIONS if name in g.relations}
    counts["model_total"] = int(sum(counts.get(r, 0) for r in MODEL_RELATIONS))
    return counts


def graph_summary(g: SceneGraph) -> dict[str, Any]:
    """Node and edge counts of one (collated) graph, with edges per agent.

    ``edges_per_agent[rel]`` divides by all agents for ``A2L`` (every agent sends) and by the
    visible agents for ``L2A`` and ``A2A`` (only visible agents receive).
    """
    na = g.agents.num_nodes
    nvis = int(np.count_nonzero(g.agents.visible))
    counts = edge_counts(g)
    per_agent = {
        "A2L": counts.get("A2L", 0) / max(na, 1),
        "L2A": counts.get("L2A", 0) / max(nvis, 1),
        "A2A": counts.get("A2A", 0) / max(nvis, 1),
    }
    return {
        "scenes": g.num_scenes,
        "agents": na,
        "visible_agents": nvis,
        "lanes": g.lanes.num_nodes,
        "edges": counts,
        "edges_per_agent": per_agent,
    }
