"""A :class:`scenegraph.graph.SceneGraph` (one scene or several collated) as torch tensors.

The layout is the graph's (:mod:`scenegraph.schema`), with the same names: ``batch.agents.history``,
``batch.lanes.signal_state``, ``batch.edges["A2L"].attr``; every schema field is carried, so a
new field reaches the model without an edit here. Integer fields become int64 (embedding and
index inputs), floats and bools keep their dtype. Edges keep the graph's CSR order (grouped by
target, sources sorted within a target), so the segment softmax of :mod:`sparmodel.attention`
can use the ``ptr`` of every relation directly; ``edge_index`` ``[2, E]`` is (source, target),
PyG's convention. :meth:`GraphBatch.to` and :meth:`GraphBatch.pin_memory` are one tree map
(:func:`map_tensors`) over the whole batch.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, fields, is_dataclass
from typing import Any, TypeVar

import numpy as np
import torch
from scenegraph.graph import RELATIONS, SceneGraph
from scenegraph.schema import FieldSet

#: relation -> integer id used by the edge-type embedding
RELATION_IDS: dict[str, int] = {name: i for i, name in enumerate(RELATIONS)}
DECODER_NAMES = ("vehicle", "pedestrian", "cyclist")
#: WOMD ObjectType code (0..4) -> index into DECODER_NAMES (unset and other: vehicle)
DECODER_OF_TYPE = (0, 0, 1, 2, 0)

T = TypeVar("T")


def map_tensors(fn: Callable[[torch.Tensor], torch.Tensor], tree: T) -> T:
    """``tree`` with ``fn`` applied to every tensor in it: through dicts, lists, tuples and
    (non-frozen) dataclasses, rebuilt with the same fields; anything else is kept as it is,
    frozen dataclasses included (schema specs and configs, which hold no tensors)."""
    if isinstance(tree, torch.Tensor):
        return fn(tree)  # type: ignore[return-value]
    if isinstance(tree, dict):
        return {k: map_tensors(fn, v) for k, v in tree.items()}  # type: ignore[return-value]
    if isinstance(tree, list | tuple):
        return type(tree)(map_tensors(fn, v) for v in tree)  # type: ignore[return-value]
    if is_dataclass(tree) and not isinstance(tree, type) and not _frozen(tree):
        values = {f.name: map_tensors(fn, getattr(tree, f.name)) for f in fields(tree) if f.init}
        return type(tree)(**values)
    return tree


def _frozen(obj: object) -> bool:
    params = getattr(type(obj), "__dataclass_params__", None)
    return bool(getattr(params, "frozen", False))


def decoder_plan(object_type: np.ndarray) -> tuple[np.ndarray, tuple[int, ...]]:
    """``(order [Na] int64, counts per decoder)``: agents grouped by their type's decoder.

    Computed on the host when a batch is made, so the model's decoder routing needs no
    ``nonzero`` (a host sync on CUDA) in the forward pass.
    """
    route = np.asarray(DECODER_OF_TYPE, dtype=np.int64)[np.clip(object_type, 0, 4)]
    order = np.argsort(route, kind="stable").astype(np.int64)
    counts = np.bincount(route, minlength=len(DECODER_NAMES))
    return order, tuple(int(c) for c in counts)


@dataclass
class TensorSet:
    """The tensors of one node set (or of a relation's edges) by the schema's field names:
    ``nodes.history``, ``nodes["history"]``; ``spec`` is the :class:`FieldSet` they follow."""

    spec: FieldSet
    tensors: dict[str, torch.Tensor]

    def __getattr__(self, name: str) -> torch.Tensor:
        if name.startswith("_") or name in ("spec", "tensors"):
            raise AttributeError(name)
        try:
            return self.tensors[name]
        except KeyError:
            raise AttributeError(
                f"{type(self).__name__} {self.spec.name!r} has no field {name!r} "
                f"(fields: {', '.join(self.tensors)})"
            ) from None

    def __getitem__(self, name: str) -> torch.Tensor:
        return self.tensors[name]

    def replace(self, **changes: torch.Tensor) -> TensorSet:
        """A copy with some tensors replaced (names must be fields of ``spec``)."""
        unknown = [n for n in changes if n not in self.tensors]
        if unknown:
            raise ValueError(f"{self.spec.name} fields: not in the batch {unknown}")
        return TensorSet(self.spec, {**self.tensors, **changes})

    @property
    def num_rows(self) -> int:
        return int(next(iter(self.tensors.values())).shape[0]) if self.tensors else 0


@dataclass
class EdgeSet(TensorSet):
    """One relation: ``edge_index`` ``[2, E]`` int64 (source, target) in CSR order, ``ptr``
    ``[N_dst + 1]`` int64 (the CSR ``indptr``), and the per-edge fields of ``spec``
    (:data:`scenegraph.schema.EDGE_FIELDS`: ``kind`` ``[E]`` int64 :class:`EdgeKind`,
    ``attr`` ``[E, 4]`` float32 ``[dx, dy, cos, sin]`` in the target's frame)."""

    edge_index: torch.Tensor
    ptr: torch.Tensor

    @property
    def num_edges(self) -> int:
        return int(self.edge_index.shape[1])


@dataclass
class GraphBatch:
    """Tensors of a (collated) scene graph, laid out as :class:`SceneGraph`.

    ``agents`` (``Na`` rows) and ``lanes`` (``Nl``): every field of the graph's schema
    (``agents.history`` ``[Na, 11, 7]`` float32, ``agents.object_type`` ``[Na]`` int64,
    ``agents.pose`` ``[Na, 3]`` float64, ``agents.future_valid`` ``[Na, 80]`` bool,
    ``lanes.points`` ``[Nl, 11, 2]``, ``lanes.signal_state`` ``[Nl]`` int64, ...; the list is
    :data:`scenegraph.schema.AGENT_FIELDS` / ``LANE_FIELDS``). ``agent_scene`` ``[Na]`` /
    ``lane_scene`` ``[Nl]`` int64; ``edges`` maps relation name to :class:`EdgeSet`.
    ``decoder_order`` ``[Na]`` int64 and ``decoder_counts`` (host ints): the agents grouped by
    type decoder (:func:`decoder_plan`; ``None`` when the batch was assembled by hand).
    """

    agents: TensorSet
    lanes: TensorSet
    edges: dict[str, EdgeSet]
    agent_scene: torch.Tensor
    lane_scene: torch.Tensor
    scenario_ids: tuple[str, ...]
    decoder_order: torch.Tensor | None = None
    decoder_counts: tuple[int, ...] | None = None

    @property
    def num_agents(self) -> int:
        return int(self.agent_scene.shape[0])

    @property
    def num_lanes(self) -> int:
        return int(self.lane_scene.shape[0])

    @property
    def num_scenes(self) -> int:
        return len(self.scenario_ids)

    @property
    def device(self) -> torch.device:
        return self.agent_scene.device

    def to(self, device: torch.device | str | None, non_blocking: bool = False) -> GraphBatch:
        """A copy on ``device`` (``None`` keeps the current one)."""
        if device is None:
            return self
        return map_tensors(lambda t: t.to(device, non_blocking=non_blocking), self)

    def pin_memory(self) -> GraphBatch:
        """Pinned copy (DataLoader ``pin_memory=True`` calls this)."""
        return map_tensors(torch.Tensor.pin_memory, self)

    @classmethod
    def from_graph(cls, g: SceneGraph, device: torch.device | str | None = None) -> GraphBatch:
        """Convert a :class:`SceneGraph` (zero-copy where dtypes already match).

        Raises ``ValueError`` naming the field when shapes disagree or a relation is missing.
        """
        na, nl = g.agents.num_nodes, g.lanes.num_nodes
        where = f"SceneGraph {g.scenario_ids[:3]}"
        for nodes, n in ((g.agents, na), (g.lanes, nl)):
            for name, a in nodes.arrays.items():
                if a.shape[:1] != (n,):
                    raise ValueError(f"{where}: field {nodes.spec.name}s.{name} has a bad shape")
        edges: dict[str, EdgeSet] = {}
        sizes = {"agent": na, "lane": nl}
        for name, (src, dst) in RELATIONS.items():
            if name not in g.relations:
                raise ValueError(f"{where}: relation {name!r} missing")
            rel = g.relations[name]
            if rel.num_dst != sizes[dst]:
                raise ValueError(
                    f"{where}: relation {name} has {rel.num_dst} "
                    f"targets, expected {sizes[dst]} {dst} nodes"
                )
            if rel.num_edges and int(rel.indices.max()) >= sizes[src]:
                raise ValueError(
                    f"{where}: relation {name} source index "
                    f"{int(rel.indices.max())} out of range for {sizes[src]} {src} nodes"
                )
            edges[name] = EdgeSet(
                spec=rel.spec,
                tensors=_tensors(rel.arrays),
                edge_index=_tensor(rel.edge_index()),
                ptr=_tensor(rel.indptr),
            )
        order, counts = decoder_plan(np.asarray(g.agents.object_type))
        batch = cls(
            agents=TensorSet(g.agents.spec, _tensors(g.agents.arrays)),
            lanes=TensorSet(g.lanes.spec, _tensors(g.lanes.arrays)),
            edges=edges,
            agent_scene=_tensor(g.agent_scene),
            lane_scene=_tensor(g.lane_scene),
            scenario_ids=tuple(g.scenario_ids),
            decoder_order=torch.from_numpy(order),
            decoder_counts=counts,
        )
        return batch.to(device)


def _tensor(x: np.ndarray) -> torch.Tensor:
    """``x`` as a tensor: integers as int64, floats and bools as they are."""
    x = np.ascontiguousarray(x)
    if not x.flags.writeable:
        # Cache arrays are read-only memory maps: a tensor must not alias them, since an
        # in-place op on it would write to (or fault on) the mapped file.
        x = x.copy()
    t = torch.from_numpy(x)
    return t.to(torch.int64) if x.dtype.kind in "iu" else t


def _tensors(arrays: Mapping[str, Any]) -> dict[str, torch.Tensor]:
    return {name: _tensor(a) for name, a in arrays.items()}
