"""The scene graph's data layout, declared once: every field of every node set and relation.

Each :class:`Field` names an array, its numpy dtype, its trailing shape (the leading axis is the
node or edge count) and what it means. Everything that holds or moves graph arrays follows from
these declarations instead of listing fields itself: the containers of :mod:`scenegraph.graph`
(:class:`~scenegraph.graph.NodeSet`, :class:`~scenegraph.graph.Relation`), the Arrow columns of
the cache (:mod:`scenegraph.cache_schema`), :func:`scenegraph.collate.collate`, the exports and
the torch ``GraphBatch`` of ``sparmodel.batch`` (same names: ``batch.lanes.signal_state``).

Adding a lane attribute is one :class:`Field` in :data:`LANE_FIELDS`, the code that computes it
(``scenegraph.build``) and the code that uses it (``sparmodel.encoders``); bump
``scenegraph.cache_schema.SCHEMA_VERSION``. A layout with extra fields is a new
:class:`GraphSchema` value (:meth:`GraphSchema.with_fields`), passed where it is needed; no
global state changes. ``tests/scenegraph/test_schema.py`` shows it with a test-only field.

numpy only (no torch). Graph semantics (frames, edge directions): ``docs/design.md``.
"""

from __future__ import annotations

import enum
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any, NamedTuple, Protocol

import numpy as np

HISTORY_STEPS = 11
FUTURE_STEPS = 80
#: per history step: dx, dy, vx, vy, cos(dtheta), sin(dtheta), valid
AGENT_HISTORY_FEATURES = ("dx", "dy", "vx", "vy", "cos", "sin", "valid")
#: edge geometry in the receiver's frame
EDGE_FEATURES = ("dx", "dy", "cos", "sin")


class EdgeKind(enum.IntEnum):
    """Edge kinds. Lane-lane edges say how the sender relates to the receiver's lane."""

    NONE = 0  # A2L, L2A, A2A: a single kind
    SUCCESSOR = 1  # the sender is an exit lane of the receiver
    PREDECESSOR = 2  # the sender is an entry lane of the receiver
    LEFT = 3  # the sender is a left neighbour of the receiver
    RIGHT = 4  # the sender is a right neighbour of the receiver


class Dim(enum.Enum):
    """A trailing dimension set by the build config; the value names the ``GraphConfig`` field."""

    HISTORY = "history_steps"
    FUTURE = "future_steps"
    LANE_POINTS = "lane_points"


class Lead(enum.Enum):
    """What the leading axis of a field counts."""

    NODES = "nodes"  # one row per node of the set
    EDGES = "edges"  # one row per edge of the relation
    ROW_POINTERS = "row_pointers"  # CSR indptr: receivers + 1


class HasDims(Protocol):
    """Anything with the :class:`Dim` sizes as attributes (``GraphConfig``)."""

    @property
    def history_steps(self) -> int: ...
    @property
    def future_steps(self) -> int: ...
    @property
    def lane_points(self) -> int: ...


BOOL, I8, I32, I64 = np.dtype(np.bool_), np.dtype(np.int8), np.dtype(np.int32), np.dtype(np.int64)
F32, F64 = np.dtype(np.float32), np.dtype(np.float64)


@dataclass(frozen=True)
class Field:
    """One array of a node set or relation.

    ``dtype``: the numpy dtype in memory; ``tail``: the trailing shape, ints or :class:`Dim`;
    ``stored``: the dtype of the cache column when it differs (bools are stored as uint8, CSR
    indices as int32 and widened on read); ``channels``: names along the last axis, if any.
    """

    name: str
    dtype: np.dtype[Any]
    tail: tuple[int | Dim, ...]
    meaning: str
    lead: Lead = Lead.NODES
    stored: np.dtype[Any] | None = None
    channels: tuple[str, ...] = ()
    #: the trailing shape with ``None`` for every Dim (what can be checked without a config)
    fixed_tail: tuple[int | None, ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not self.name.isidentifier() or self.name.startswith("_"):
            raise ValueError(f"Field name {self.name!r} must be a public Python identifier")
        object.__setattr__(self, "dtype", np.dtype(self.dtype))
        stored = self.stored
        if stored is None and self.dtype == np.bool_:
            stored = np.dtype(np.uint8)
        object.__setattr__(self, "stored", np.dtype(stored) if stored is not None else self.dtype)
        for d in self.tail:
            if not isinstance(d, Dim) and (not isinstance(d, int) or d < 1):
                raise ValueError(f"Field {self.name}: tail entries are Dim or ints >= 1, got {d!r}")
        if self.channels and (not self.tail or len(self.channels) != self.tail[-1]):
            raise ValueError(
                f"Field {self.name}: {len(self.channels)} channels for tail {self.tail}"
            )
        fixed = tuple(None if isinstance(d, Dim) else d for d in self.tail)
        object.__setattr__(self, "fixed_tail", fixed)

    @property
    def storage_dtype(self) -> np.dtype[Any]:
        """The dtype of the cache column (``stored``, always set after construction)."""
        assert self.stored is not None
        return self.stored

    def tail_shape(self, dims: HasDims) -> tuple[int, ...]:
        """The trailing shape with every :class:`Dim` resolved from ``dims`` (a GraphConfig)."""
        return tuple(int(getattr(dims, d.value)) if isinstance(d, Dim) else d for d in self.tail)


@dataclass(frozen=True)
class FieldSet:
    """The fields of one node set (``agent``, ``lane``) or of every relation's edges, in order."""

    name: str
    fields: tuple[Field, ...]
    meaning: str = ""
    _by_name: Mapping[str, Field] = field(init=False, repr=False, compare=False)
    _names: tuple[str, ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        by_name = {f.name: f for f in self.fields}
        if len(by_name) != len(self.fields):
            dup = sorted(
                {f.name for f in self.fields if [g.name for g in self.fields].count(f.name) > 1}
            )
            raise ValueError(f"FieldSet {self.name}: duplicate field(s) {dup}")
        object.__setattr__(self, "_by_name", by_name)
        object.__setattr__(self, "_names", tuple(by_name))

    @property
    def names(self) -> tuple[str, ...]:
        return self._names

    def __getitem__(self, name: str) -> Field:
        return self._by_name[name]

    def __contains__(self, name: object) -> bool:
        return name in self._by_name

    def with_fields(self, *extra: Field) -> FieldSet:
        """A new set with ``extra`` appended (a duplicate name raises ``ValueError``)."""
        return replace(self, fields=self.fields + tuple(extra))


@dataclass(frozen=True)
class RelationSpec:
    """One relation: its name, sender and receiver node sets, kinds and meaning.

    Storage is a CSR grouped by receiver (:data:`CSR_FIELDS`) plus the per-edge fields of
    :attr:`GraphSchema.edges`; an edge ``j -> i`` carries a message from sender ``j`` to ``i``.
    """

    name: str
    src: str
    dst: str
    kinds: tuple[EdgeKind, ...]
    meaning: str


#: the CSR structure every relation shares (fixed: the model's softmax needs receiver-grouped rows)
CSR_FIELDS = FieldSet(
    "csr",
    (
        Field("indptr", I64, (), "row pointer over receivers; row i = edges into node i",
              lead=Lead.ROW_POINTERS, stored=I32),
        Field("indices", I64, (), "sender of every edge, sorted within a row, no duplicates",
              lead=Lead.EDGES, stored=I32),
    ),
)  # fmt: skip

#: the per-edge fields of every relation
EDGE_FIELDS = FieldSet(
    "edge",
    (
        Field("kind", I8, (), "EdgeKind code: how the sender relates to the receiver",
              lead=Lead.EDGES),
        Field("attr", F32, (4,), "sender pose in the receiver's frame: "
              "R(-theta_i)(p_j - p_i), cos and sin of wrap(theta_j - theta_i)",
              lead=Lead.EDGES, channels=EDGE_FEATURES),
    ),
)  # fmt: skip

AGENT_FIELDS = FieldSet(
    "agent",
    (
        Field("history", F32, (Dim.HISTORY, 7), "per history step, in the agent frame "
              "(origin and heading at the last valid history state)",
              channels=AGENT_HISTORY_FEATURES),
        Field("static", F32, (3,), "length, width, height (m) at the frame's step",
              channels=("length", "width", "height")),
        Field("object_type", I8, (), "WOMD ObjectType code"),
        Field("pose", F64, (3,), "global x, y, heading of the agent frame",
              channels=("x", "y", "heading")),
        Field("future", F32, (Dim.FUTURE, 2), "future positions in the agent frame "
              "(0 where not valid)", channels=("x", "y")),
        Field("future_valid", BOOL, (Dim.FUTURE,), "future step valid and finite "
              "(all False on the test split)"),
        Field("visible", BOOL, (), "valid at the current step"),
        Field("to_predict", BOOL, (), "listed in WOMD tracks_to_predict"),
        Field("is_sdc", BOOL, (), "the self-driving car"),
        Field("object_id", I64, (), "WOMD track id"),
        Field("track_index", I32, (), "index of the track in the scenario"),
    ),
    "every track with at least one valid history step",
)  # fmt: skip

LANE_FIELDS = FieldSet(
    "lane",
    (
        Field("points", F32, (Dim.LANE_POINTS, 2), "centre line resampled by arc "
              "length, in the lane frame", channels=("x", "y")),
        Field("pose", F64, (3,), "global x, y, heading of the lane frame (first point, "
              "first resampled segment)", channels=("x", "y", "heading")),
        Field("lane_type", I8, (), "WOMD LaneCenter.LaneType code"),
        Field("speed_limit_mph", F32, (), "speed limit (mph)"),
        Field("interpolating", BOOL, (), "WOMD interpolating flag"),
        Field("signal_state", I8, (), "WOMD TrafficSignalLaneState.State at the current "
              "step (0 when none)"),
        Field("stop_sign", BOOL, (), "a stop sign controls the lane"),
        Field("feature_id", I64, (), "WOMD lane id"),
        Field("piece", I32, (), "index of the piece within its lane (0 when not cut)"),
        Field("length", F32, (), "arc length of the node (m)"),
    ),
    "one node per WOMD lane centre (or per piece when max_lane_length cuts)",
)  # fmt: skip

_OFF = (EdgeKind.SUCCESSOR, EdgeKind.PREDECESSOR, EdgeKind.LEFT, EdgeKind.RIGHT)
RELATION_SPECS: tuple[RelationSpec, ...] = (
    RelationSpec("L2L_F", "lane", "lane", (EdgeKind.SUCCESSOR,),
                 "row l receives from each exit lane of l"),
    RelationSpec("L2L_O", "lane", "lane", _OFF,
                 "row l receives from its exit, entry, left and right lanes, by kind"),
    RelationSpec("A2L", "agent", "lane", (EdgeKind.NONE,),
                 "agent within radius of any original point of the lane"),
    RelationSpec("L2A", "lane", "agent", (EdgeKind.NONE,),
                 "lane in reach of one of the agent's aligned lanes (visible agents)"),
    RelationSpec("A2A", "agent", "agent", (EdgeKind.NONE,),
                 "j's aligned lane in reach of one of i's (visible, no self loops)"),
)  # fmt: skip


class Column(NamedTuple):
    """One array column of a graph: ``name`` (``agent.history``, ``A2L.indptr``), ``owner``
    (the node set or relation), ``field``, and ``sized_by``: the node set whose size leads it
    (``Lead.NODES``: the owner; ``Lead.ROW_POINTERS``: the receivers, plus one) or, for
    ``Lead.EDGES``, the relation."""

    name: str
    owner: str
    field: Field
    sized_by: str


@dataclass(frozen=True)
class GraphSchema:
    """The layout of a scene graph: its two node sets, the per-edge fields and the relations."""

    agents: FieldSet = AGENT_FIELDS
    lanes: FieldSet = LANE_FIELDS
    edges: FieldSet = EDGE_FIELDS
    relations: tuple[RelationSpec, ...] = RELATION_SPECS
    _columns: tuple[Column, ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        cols = [Column(f"{fs.name}.{f.name}", fs.name, f, fs.name)
                for fs in (self.agents, self.lanes) for f in fs.fields]  # fmt: skip
        for rel in self.relations:
            for f in CSR_FIELDS.fields + self.edges.fields:
                count = rel.dst if f.lead is Lead.ROW_POINTERS else rel.name
                cols.append(Column(f"{rel.name}.{f.name}", rel.name, f, count))
        object.__setattr__(self, "_columns", tuple(cols))

    def node_sets(self) -> dict[str, FieldSet]:
        """``{"agent": ..., "lane": ...}``: the node sets by the name relations use."""
        return {self.agents.name: self.agents, self.lanes.name: self.lanes}

    def relation(self, name: str) -> RelationSpec:
        for r in self.relations:
            if r.name == name:
                return r
        raise KeyError(f"no relation {name!r} in the schema ({[r.name for r in self.relations]})")

    def columns(self) -> tuple[Column, ...]:
        """Every array as a :class:`Column`, in the cache's column order: the agent and lane
        fields (``agent.history``), then per relation the CSR and the edge fields
        (``A2L.indptr``, ``A2L.indices``, ``A2L.kind``, ``A2L.attr``)."""
        return self._columns

    def with_fields(self, node_set: str, *extra: Field) -> GraphSchema:
        """A new schema whose ``node_set`` (``agent``, ``lane`` or ``edge``) has ``extra`` added."""
        if node_set == self.agents.name:
            return replace(self, agents=self.agents.with_fields(*extra))
        if node_set == self.lanes.name:
            return replace(self, lanes=self.lanes.with_fields(*extra))
        if node_set == self.edges.name:
            return replace(self, edges=self.edges.with_fields(*extra))
        raise KeyError(f"no field set {node_set!r} (agent, lane or edge)")


#: the layout every graph of this version has
SCHEMA = GraphSchema()

#: relation -> (sender node set, receiver node set)
RELATIONS: dict[str, tuple[str, str]] = {r.name: (r.src, r.dst) for r in RELATION_SPECS}

__all__ = [
    "AGENT_FIELDS",
    "AGENT_HISTORY_FEATURES",
    "CSR_FIELDS",
    "Column",
    "EDGE_FEATURES",
    "EDGE_FIELDS",
    "FUTURE_STEPS",
    "HISTORY_STEPS",
    "LANE_FIELDS",
    "RELATIONS",
    "RELATION_SPECS",
    "SCHEMA",
    "Dim",
    "EdgeKind",
    "Field",
    "FieldSet",
    "GraphSchema",
    "Lead",
    "RelationSpec",
]
