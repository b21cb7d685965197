"""Cutting a relation of a built graph: keep chosen edges, or each receiver's nearest senders.

Works on any :class:`~scenegraph.graph.SceneGraph`, freshly built or read from a cache, so a
cached graph can be cut at load time instead of rebuilt. The CSR invariants hold afterwards
(rows sorted, senders sorted within a row); the other relations and the nodes are shared, not
copied.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import numpy.typing as npt

from scenegraph.csr import nearest_per_row
from scenegraph.graph import SceneGraph


def keep_edges(graph: SceneGraph, relation: str, keep: npt.NDArray[np.int64]) -> SceneGraph:
    """``graph`` with ``relation`` cut to the edges at positions ``keep`` (ascending)."""
    r = graph.relations[relation]
    kept_rows = np.bincount(r.targets()[keep], minlength=r.num_dst)
    indptr = np.concatenate([[0], np.cumsum(kept_rows)]).astype(r.indptr.dtype)
    cut = r.replace(
        indptr=indptr, indices=r.indices[keep], **{name: a[keep] for name, a in r.arrays.items()}
    )
    return dataclasses.replace(graph, relations={**graph.relations, relation: cut})


def nearest_senders(graph: SceneGraph, relation: str, k: int) -> SceneGraph:
    """``graph`` with each receiver of ``relation`` keeping its ``k`` nearest senders: by the
    length of the edge's ``(dx, dy)`` (the sender in the receiver's frame), ties to the lower
    sender index. What :attr:`GraphConfig.a2a_max_senders <scenegraph.config.GraphConfig>`
    does to ``A2A``."""
    r = graph.relations[relation]
    attr = r.arrays["attr"]
    _, keep = nearest_per_row(r.indptr, np.hypot(attr[:, 0], attr[:, 1]), k)
    return keep_edges(graph, relation, keep)
