"""The heterogeneous scene graph: node sets ``agent`` and ``lane``, relations as target-grouped CSR.

The containers hold arrays by the field names that :mod:`scenegraph.schema` declares (the one
place that lists them): ``g.agents.history``, ``g.lanes.signal_state``, ``g.relations["A2L"].attr``.

Shapes use ``Na`` agents, ``Nl`` lanes, ``E`` edges of a relation, ``H = 11`` history steps
(T_h + 1), ``F = 80`` future steps. numpy only: no torch import here.

Relations (``SceneGraph.relations[name]``; names, senders, receivers and meanings in
:data:`scenegraph.schema.RELATION_SPECS`): for an edge ``j -> i``, row ``i`` is the receiver.

The lane-lane rows are the lanes whose reach is being expanded, so that ``reach = I + A_1 +
A_1 A_2 + ...`` (``A_k`` the relation of hop ``k``) can be read row by row: row ``l`` of ``L2L_F``
lists the lanes one forward hop from ``l``. As messages, they flow from an exit lane back to
the lane it continues (the paper leaves the direction open; ``docs/design.md`` fixes it: this is the one we store).
"""

from __future__ import annotations

import enum
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any

import numpy as np
import numpy.typing as npt

from scenegraph.schema import (
    AGENT_HISTORY_FEATURES,
    CSR_FIELDS,
    EDGE_FEATURES,
    FUTURE_STEPS,
    HISTORY_STEPS,
    RELATIONS,
    SCHEMA,
    EdgeKind,
    FieldSet,
    GraphSchema,
    HasDims,
    Lead,
    RelationSpec,
)

Array = npt.NDArray[Any]


class Check(enum.IntEnum):
    """How much :meth:`SceneGraph.validate` checks; each level includes the ones below it."""

    CSR = 1  # the schema's relations with their endpoints, CSR row pointers, senders in range
    LAYOUT = 2  # + every field's dtype and shape as the schema declares them
    FULL = 3  # + finite floats, sorted unique rows, no self loops, visibility, scene indices


class GraphInvariantError(ValueError):
    """A scene graph breaks one of the invariants of :meth:`SceneGraph.validate`.

    ``invariant``: its short name (``"CSR"``, ``"sorted rows"``, ...); ``detail``: what is wrong,
    naming the field (``"A2L.indices outside [0, 12) (min -7, max 11)"``).
    """

    def __init__(self, where: str, invariant: str, detail: str) -> None:
        super().__init__(f"{where}: {invariant}: {detail}")
        self.invariant = invariant
        self.detail = detail


class _Arrays:
    """Arrays by the field names of a :class:`~scenegraph.schema.FieldSet` (``x.history``).

    Immutable; the field names are checked against ``spec`` on construction (cheap), dtypes and
    shapes by :meth:`SceneGraph.validate`.
    """

    __slots__ = ("_data", "spec")
    spec: FieldSet
    _data: Mapping[str, Array]

    def __init__(self, spec: FieldSet, arrays: Mapping[str, Array]) -> None:
        if tuple(arrays) != spec.names:
            missing = [n for n in spec.names if n not in arrays]
            extra = [n for n in arrays if n not in spec]
            if missing or extra:
                raise ValueError(
                    f"{spec.name} fields: missing {missing}, not in the schema {extra}"
                )
            arrays = {n: arrays[n] for n in spec.names}
        object.__setattr__(self, "spec", spec)
        object.__setattr__(self, "_data", MappingProxyType(dict(arrays)))

    def __getattr__(self, name: str) -> Array:
        if name.startswith("_") or name == "spec":
            raise AttributeError(name)
        try:
            return self._data[name]
        except KeyError:
            raise AttributeError(
                f"{type(self).__name__} {self.spec.name!r} has no field {name!r} "
                f"(fields: {', '.join(self.spec.names)})"
            ) from None

    def __setattr__(self, name: str, value: object) -> None:
        raise AttributeError(f"{type(self).__name__} is immutable; use .replace({name}=...)")

    @property
    def arrays(self) -> Mapping[str, Array]:
        """Read-only ``{field name: array}`` in schema order."""
        return self._data

    def __getstate__(self) -> dict[str, Any]:
        return {"spec": self.spec, "data": dict(self._data)}

    def __setstate__(self, state: dict[str, Any]) -> None:
        object.__setattr__(self, "spec", state["spec"])
        object.__setattr__(self, "_data", MappingProxyType(state["data"]))


class NodeSet(_Arrays):
    """One node set (agents or lanes): ``[N, *tail]`` arrays by the schema's field names.

    ``NodeSet(SCHEMA.agents, {"history": ..., ...})``; fields and their meaning:
    :data:`scenegraph.schema.AGENT_FIELDS`, :data:`scenegraph.schema.LANE_FIELDS`.
    """

    __slots__ = ()

    @classmethod
    def of(cls, spec: FieldSet, **arrays: Array) -> NodeSet:
        """``NodeSet(spec, arrays)`` with the arrays as keywords: ``NodeSet.of(SCHEMA.lanes, points=...)``."""
        return cls(spec, arrays)

    @property
    def num_nodes(self) -> int:
        return int(next(iter(self._data.values())).shape[0]) if self._data else 0

    def replace(self, **changes: Array) -> NodeSet:
        """A copy with some arrays replaced (names must be schema fields)."""
        unknown = [n for n in changes if n not in self.spec]
        if unknown:
            raise ValueError(f"{self.spec.name} fields: not in the schema {unknown}")
        return NodeSet(self.spec, {**self._data, **changes})

    def __repr__(self) -> str:
        return (
            f"NodeSet({self.spec.name!r}, {self.num_nodes} nodes, fields={list(self.spec.names)})"
        )


class Relation(_Arrays):
    """One relation as CSR grouped by receiver, plus the per-edge fields of ``spec``.

    ``indptr`` ``[N_dst + 1]`` int64, ``indices`` ``[E]`` int64 senders (sorted within each row,
    no duplicates); per edge (:data:`scenegraph.schema.EDGE_FIELDS`): ``kind`` ``[E]`` int8
    :class:`EdgeKind` codes, ``attr`` ``[E, 4]`` float32 ``[dx, dy, cos, sin]`` in the
    receiver's frame.
    """

    __slots__ = ("dst", "indices", "indptr", "src")
    src: str
    dst: str
    indptr: npt.NDArray[np.int64]
    indices: npt.NDArray[np.int64]

    def __init__(
        self,
        src: str,
        dst: str,
        indptr: npt.NDArray[np.int64],
        indices: npt.NDArray[np.int64],
        *,
        spec: FieldSet = SCHEMA.edges,
        **edge_arrays: Array,
    ) -> None:
        super().__init__(spec, edge_arrays)
        for k, v in (("src", src), ("dst", dst), ("indptr", indptr), ("indices", indices)):
            object.__setattr__(self, k, v)

    @property
    def num_edges(self) -> int:
        return int(self.indices.shape[0])

    @property
    def num_dst(self) -> int:
        return int(self.indptr.shape[0] - 1)

    def targets(self) -> npt.NDArray[np.int64]:
        """``[E]`` target index of every edge (the CSR row expanded)."""
        return np.repeat(np.arange(self.num_dst, dtype=np.int64), np.diff(self.indptr))

    def edge_index(self) -> npt.NDArray[np.int64]:
        """``[2, E]`` (source, target), PyG's convention."""
        return np.stack([self.indices, self.targets()])

    def replace(self, **changes: Array) -> Relation:
        """A copy with some arrays replaced: ``indptr``, ``indices`` or per-edge fields."""
        indptr = changes.pop("indptr", self.indptr)
        indices = changes.pop("indices", self.indices)
        unknown = [n for n in changes if n not in self.spec]
        if unknown:
            raise ValueError(f"{self.spec.name} fields: not in the schema {unknown}")
        return Relation(
            self.src, self.dst, indptr, indices, spec=self.spec, **{**self._data, **changes}
        )

    def __getstate__(self) -> dict[str, Any]:
        return {**super().__getstate__(), "src": self.src, "dst": self.dst,
                "indptr": self.indptr, "indices": self.indices}  # fmt: skip

    def __setstate__(self, state: dict[str, Any]) -> None:
        super().__setstate__(state)
        for k in ("src", "dst", "indptr", "indices"):
            object.__setattr__(self, k, state[k])

    def __repr__(self) -> str:
        return f"Relation({self.src!r} -> {self.dst!r}, {self.num_edges} edges)"


@dataclass(frozen=True)
class SceneGraph:
    """One scene (or several collated block-diagonally) as a heterogeneous graph.

    ``agent_scene`` ``[Na]`` / ``lane_scene`` ``[Nl]`` int32 give the scene of every node
    (all zeros for a single scene); ``scenario_ids`` has one entry per scene.
    """

    scenario_ids: tuple[str, ...]
    agents: NodeSet
    lanes: NodeSet
    relations: dict[str, Relation]
    agent_scene: npt.NDArray[np.int32]
    lane_scene: npt.NDArray[np.int32]

    @property
    def num_scenes(self) -> int:
        return len(self.scenario_ids)

    @property
    def schema(self) -> GraphSchema:
        """The layout of this graph: its node sets' and edges' fields, the schema's relations."""
        edges = next(iter(self.relations.values())).spec if self.relations else SCHEMA.edges
        if (
            self.agents.spec is SCHEMA.agents
            and self.lanes.spec is SCHEMA.lanes
            and edges is SCHEMA.edges
        ):
            return SCHEMA
        return GraphSchema(agents=self.agents.spec, lanes=self.lanes.spec, edges=edges,
                           relations=SCHEMA.relations)  # fmt: skip

    def validate(
        self,
        dims: HasDims | None = None,
        schema: GraphSchema | None = None,
        *,
        level: Check = Check.FULL,
    ) -> None:
        """Raise :class:`GraphInvariantError` naming the broken invariant, else return.

        ``schema``: the layout to check against (default: :attr:`schema`); ``dims`` (a
        ``GraphConfig``): also check the trailing :class:`~scenegraph.schema.Dim` sizes;
        ``level``: how much (:class:`Check`; the cache's read check uses ``Check.CSR``, as its
        reader makes every array with the schema's dtype and shape). Cost: O(nodes + edges),
        vectorised.
        """
        sch = schema if schema is not None else self.schema
        n = {sch.agents.name: self.agents.num_nodes, sch.lanes.name: self.lanes.num_nodes}
        where = f"scene graph {list(self.scenario_ids[:3])}"
        if level >= Check.LAYOUT:
            _check_nodes(self, sch, n, dims, where, level)
        if set(self.relations) != {r.name for r in sch.relations}:
            have, want = sorted(self.relations), [r.name for r in sch.relations]
            raise _fail(where, "relations", f"{have}, the schema has {want}")
        for spec in sch.relations:
            _check_relation(self.relations[spec.name], spec, sch, n, dims, where, level)
        if level >= Check.FULL:
            _check_visibility(self, where)


def _fail(where: str, invariant: str, detail: str) -> GraphInvariantError:
    return GraphInvariantError(where, invariant, detail)


def _check_fields(
    arrays: _Arrays,
    label: str,
    lead: dict[Lead, int],
    dims: HasDims | None,
    where: str,
    finite: bool,
) -> None:
    """dtype, leading size and trailing shape of every field, and (``finite``) finite floats.
    (Names and their order are the spec's: the containers ensure it on construction.)"""
    data = arrays.arrays
    for f in arrays.spec.fields:
        a = data[f.name]
        if a.dtype != f.dtype:
            raise _fail(where, "dtype", f"{label}.{f.name} is {a.dtype}, the schema says {f.dtype}")
        want = (lead[f.lead], *(f.fixed_tail if dims is None else f.tail_shape(dims)))
        shape = a.shape
        if len(shape) != len(want) or any(
            w is not None and w != s for w, s in zip(want, shape, strict=True)
        ):
            shown = tuple("*" if w is None else w for w in want)
            raise _fail(where, "shape", f"{label}.{f.name} has shape {shape}, expected {shown}")
        if finite and a.dtype.kind == "f" and not np.isfinite(a).all():
            raise _fail(where, "finite", f"{label}.{f.name} holds non-finite values")


def _check_nodes(
    g: SceneGraph, sch: GraphSchema, n: dict[str, int], dims: HasDims | None, where: str,
    level: Check,
) -> None:  # fmt: skip
    full = level >= Check.FULL
    for nodes, spec, scene in (
        (g.agents, sch.agents, g.agent_scene),
        (g.lanes, sch.lanes, g.lane_scene),
    ):
        if nodes.spec is not spec and nodes.spec != spec:
            raise _fail(
                where,
                "schema",
                f"node set {nodes.spec.name!r} differs from the schema's {spec.name!r}",
            )
        _check_fields(nodes, spec.name, {Lead.NODES: n[spec.name]}, dims, where, full)
        if scene.shape != (n[spec.name],):
            raise _fail(
                where,
                "scene index",
                f"{spec.name}_scene has shape {scene.shape}, expected ({n[spec.name]},)",
            )
        if full and scene.size and not (0 <= scene.min() and scene.max() < g.num_scenes):
            raise _fail(where, "scene index", f"{spec.name}_scene outside [0, {g.num_scenes})")


def _check_relation(
    r: Relation, spec: RelationSpec, sch: GraphSchema, n: dict[str, int], dims: HasDims | None,
    where: str, level: Check,
) -> None:  # fmt: skip
    name = spec.name
    if (r.src, r.dst) != (spec.src, spec.dst):
        raise _fail(
            where,
            "endpoints",
            f"{name} is {r.src} -> {r.dst}, the schema says {spec.src} -> {spec.dst}",
        )
    for f, a in ((CSR_FIELDS["indptr"], r.indptr), (CSR_FIELDS["indices"], r.indices)):
        if a.dtype != f.dtype or a.ndim != 1:
            raise _fail(
                where, "dtype", f"{name}.{f.name} is {a.dtype} {a.shape}, expected 1-d {f.dtype}"
            )
    indptr, indices, e = r.indptr, r.indices, r.num_edges
    if (
        indptr.shape != (n[r.dst] + 1,)
        or indptr[0] != 0
        or indptr[-1] != e
        or np.any(np.diff(indptr) < 0)
    ):
        raise _fail(
            where,
            "CSR",
            f"{name}.indptr is not a row pointer over {n[r.dst]} receivers and {e} edges",
        )
    if e and (int(indices.min()) < 0 or int(indices.max()) >= n[r.src]):
        raise _fail(
            where,
            "sender range",
            f"{name}.indices outside [0, {n[r.src]}) "
            f"(min {int(indices.min())}, max {int(indices.max())})",
        )
    if level < Check.LAYOUT:
        return
    if r.spec is not sch.edges and r.spec != sch.edges:
        raise _fail(where, "schema", f"{name}: its edge fields differ from the schema's")
    lead = {Lead.EDGES: e, Lead.ROW_POINTERS: n[r.dst] + 1}
    _check_fields(r, name, lead, dims, where, level >= Check.FULL)
    if level < Check.FULL or not e:
        return
    rows = r.targets()
    if not np.all(np.diff(rows * max(n[r.src], 1) + indices) > 0):
        raise _fail(where, "sorted rows", f"{name}: senders not sorted within a row, or duplicated")
    if r.src == r.dst and np.any(rows == indices):
        raise _fail(where, "no self loops", f"{name}: a node sends to itself")


def _check_visibility(g: SceneGraph, where: str) -> None:
    vis = g.agents.visible
    for name in ("L2A", "A2A"):
        if not vis[g.relations[name].targets()].all():
            raise _fail(where, "visible receivers", f"{name}: an invisible agent receives")
    if not vis[g.relations["A2A"].indices].all():
        raise _fail(where, "visible senders", "A2A: an invisible agent sends")


__all__ = [
    "AGENT_HISTORY_FEATURES",
    "CSR_FIELDS",
    "EDGE_FEATURES",
    "FUTURE_STEPS",
    "HISTORY_STEPS",
    "RELATIONS",
    "Check",
    "EdgeKind",
    "GraphInvariantError",
    "NodeSet",
    "Relation",
    "SceneGraph",
]
