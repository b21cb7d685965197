"""Per-scene numpy views of a converted dataset, without building ``MapFeature`` objects.

:func:`read_scenarios` rebuilds a :class:`~womd_io.scenario.Scenario` per scene: one
``MapFeature`` (and one ``LaneNeighbor`` / ``BoundarySegment`` per neighbour and boundary) per
map feature, which costs several times what pyarrow needs to read the tables. Consumers that work
on arrays anyway (``scenegraph build``) read :class:`SceneColumns` instead: the same content,
with the map as one :class:`~womd_io.columns.MapColumns` (flat arrays with offsets) and the
tracks, signal states and per-scene lists as views into the columns of the row group (flattened
once per row group, then sliced per scene).

``SceneColumns.to_scenario()`` gives the ``Scenario`` that :func:`read_scenarios` gives for the
same scene (checked field by field in the tests); the shards read are the verified ones
(:func:`womd_io.reader.usable_shards`, page checksums on), and inconsistent tables raise
:class:`~womd_io.integrity.IntegrityError` naming the file, as in :mod:`womd_io.reader`.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import pyarrow as pa

from womd_io.columns import MapColumns, NeighborColumns
from womd_io.integrity import IntegrityError
from womd_io.reader import _DAMAGE, DatasetShard, _open_checked, _read, _short, usable_shards
from womd_io.scenario import Scenario, SignalStates, Tracks
from womd_io.shards import TABLE_NAMES, Check
from womd_io.tables import MAP_FEATURES_SCHEMA, SCHEMAS

__all__ = ["OPTIONAL_COLUMNS", "SceneColumns", "iter_scene_columns", "read_scene_columns"]

#: columns that ``scenarios_from_tables`` does not read either (derived per-row copies)
_DERIVED = {
    "tracks": ("track_index", "step", "is_sdc", "to_predict", "difficulty", "object_of_interest"),
    "map_features": ("feature_index", "num_points"),
}
#: what ``read_scene_columns(..., complete=False)`` leaves unread: heights, wire presence bits,
#: stop points, road-line types and lane boundaries (arrays of zeros / empty lists instead)
OPTIONAL_COLUMNS = {
    "tracks": ("center_z", "present"),
    "map_features": ("z", "line_type", "left_boundaries", "right_boundaries"),
    "signal_states": ("stop_x", "stop_y", "stop_z"),
}
_MAP_OPTIONAL_TYPES = {
    f.name: f.type for f in MAP_FEATURES_SCHEMA if f.name in OPTIONAL_COLUMNS["map_features"]
}

_STATE_COLS = (
    "center_x", "center_y", "center_z", "length", "width", "height",
    "heading", "velocity_x", "velocity_y", "valid", "present",
)  # fmt: skip


@dataclass(frozen=True)
class SceneColumns:
    """One scene as arrays. Fields as in :class:`~womd_io.scenario.Scenario`, except ``map``
    (all map features, in proto order, as :class:`~womd_io.columns.MapColumns`). The arrays
    may be views into the row group's columns: treat them as read-only. ``complete`` is False
    when the :data:`OPTIONAL_COLUMNS` were not read (they hold zeros / empty lists then)."""

    scenario_id: str
    timestamps_seconds: np.ndarray  # [T] float64
    current_time_index: int
    sdc_track_index: int
    tracks: Tracks
    map: MapColumns
    signal_states: SignalStates
    num_dynamic_map_states: int
    tracks_to_predict: np.ndarray  # [K] int32
    tracks_to_predict_difficulty: np.ndarray  # [K] int8
    objects_of_interest: np.ndarray  # [M] int32
    extra_fields: bytes
    complete: bool = True

    def to_scenario(self) -> Scenario:
        """The :class:`Scenario` of this scene (builds the ``MapFeature`` objects)."""
        if not self.complete:
            raise ValueError(
                f"scenario {self.scenario_id}: read without its optional columns "
                "(complete=False); read it with complete=True to rebuild the Scenario"
            )
        return Scenario(
            scenario_id=self.scenario_id,
            timestamps_seconds=self.timestamps_seconds.copy(),
            current_time_index=self.current_time_index,
            sdc_track_index=self.sdc_track_index,
            tracks=self.tracks,
            map_features=self.map.to_features(),
            signal_states=self.signal_states,
            num_dynamic_map_states=self.num_dynamic_map_states,
            tracks_to_predict=self.tracks_to_predict.copy(),
            tracks_to_predict_difficulty=self.tracks_to_predict_difficulty.copy(),
            objects_of_interest=self.objects_of_interest.copy(),
            extra_fields=self.extra_fields,
        )


def _np(arr: pa.Array | pa.ChunkedArray) -> np.ndarray:
    if isinstance(arr, pa.ChunkedArray):
        arr = arr.combine_chunks()
    return arr.to_numpy(zero_copy_only=False)


def _lists(arr: pa.Array) -> tuple[np.ndarray, pa.Array]:
    """``(offsets [R + 1] int64 starting at 0, flat values)`` of a list column."""
    off = arr.offsets.to_numpy().astype(np.int64)
    return off - off[0], arr.flatten()


def _fields(struct: pa.Array, names: tuple[int, ...]) -> np.ndarray:
    """``[R, len(names)]`` int64 of the integer fields ``names`` of a struct array."""
    cols = [_np(struct.field(k)).astype(np.int64) for k in names]
    return np.stack(cols, axis=1) if cols else np.zeros((len(struct), 0), np.int64)


@dataclass(frozen=True)
class _Ragged:
    """A list column flattened: rows ``off[i]:off[i+1]`` of ``values`` belong to row ``i``."""

    off: np.ndarray
    values: np.ndarray

    @staticmethod
    def ints(arr: pa.Array) -> _Ragged:
        off, flat = _lists(arr)
        return _Ragged(off, _np(flat).astype(np.int64))

    @staticmethod
    def bounds(arr: pa.Array) -> _Ragged:
        off, flat = _lists(arr)
        return _Ragged(off, _fields(flat, (0, 1, 2, 3)))

    def part(self, a: int, z: int) -> tuple[np.ndarray, np.ndarray]:
        """``(offsets [z - a + 1] from 0, values)`` of rows ``a:z``."""
        off = self.off[a : z + 1]
        return off - off[0], self.values[off[0] : off[-1]]


@dataclass(frozen=True)
class _Neighbors:
    rows: _Ragged  # per feature -> [K, 5]
    bounds: _Ragged  # per neighbour -> [M, 4]

    @staticmethod
    def of(arr: pa.Array) -> _Neighbors:
        off, flat = _lists(arr)
        return _Neighbors(
            _Ragged(off, _fields(flat, (0, 1, 2, 3, 4))), _Ragged.bounds(flat.field(5))
        )

    def part(self, a: int, z: int) -> NeighborColumns:
        off, rows = self.rows.part(a, z)
        k0 = int(self.rows.off[a])
        boff, brows = self.bounds.part(k0, k0 + rows.shape[0])
        return NeighborColumns(off, rows, boff, brows)


class _MapGroup:
    """The ``map_features`` columns of one row group, flattened once."""

    def __init__(self, mf: pa.Table) -> None:
        col = {n: mf.column(n).combine_chunks() for n in mf.column_names if n != "scenario_id"}
        for name, typ in _MAP_OPTIONAL_TYPES.items():
            if name not in col:  # an optional column left unread: zeros, empty lists
                col[name] = _zeros(typ, mf.num_rows)
            elif isinstance(col[name], pa.ChunkedArray):  # no chunks at all (empty table)
                col[name] = pa.array([], col[name].type)
        self.simple = {
            n: _np(col[n])
            for n in (
                "feature_id",
                "kind",
                "lane_type",
                "speed_limit_mph",
                "interpolating",
                "line_type",
            )  # fmt: skip
        }
        self.point_off, xs = _lists(col["x"])
        x, y = _np(xs), _np(_lists(col["y"])[1])
        z = _np(_lists(col["z"])[1]) if "z" in mf.column_names else np.zeros_like(x)
        # interleaved per scene in scene(): one [P, 3] array for the whole row group is
        # megabytes of fresh (huge) pages to fault in and zero, a scene's is a few hundred kB
        self.xyz = (x, y, z)
        self.entry = _Ragged.ints(col["entry_lanes"])
        self.exit = _Ragged.ints(col["exit_lanes"])
        self.controlled = _Ragged.ints(col["controlled_lanes"])
        self.left = _Neighbors.of(col["left_neighbors"])
        self.right = _Neighbors.of(col["right_neighbors"])
        self.left_b = _Ragged.bounds(col["left_boundaries"])
        self.right_b = _Ragged.bounds(col["right_boundaries"])

    def scene(self, a: int, z: int) -> MapColumns:
        s = self.simple
        po = self.point_off[a : z + 1]
        eo, ev = self.entry.part(a, z)
        xo, xv = self.exit.part(a, z)
        co, cv = self.controlled.part(a, z)
        lbo, lbv = self.left_b.part(a, z)
        rbo, rbv = self.right_b.part(a, z)
        return MapColumns(
            ids=s["feature_id"][a:z].astype(np.int64, copy=False),
            kinds=s["kind"][a:z],
            point_offsets=po - po[0],
            points=np.stack([c[po[0] : po[-1]] for c in self.xyz], axis=1),
            lane_type=s["lane_type"][a:z],
            speed_limit_mph=s["speed_limit_mph"][a:z],
            interpolating=s["interpolating"][a:z],
            line_type=s["line_type"][a:z],
            entry_offsets=eo,
            entry_lanes=ev,
            exit_offsets=xo,
            exit_lanes=xv,
            controlled_offsets=co,
            controlled_lanes=cv,
            left_neighbors=self.left.part(a, z),
            right_neighbors=self.right.part(a, z),
            left_boundary_offsets=lbo,
            left_boundaries=lbv,
            right_boundary_offsets=rbo,
            right_boundaries=rbv,
        )


def _zeros(typ: pa.DataType, rows: int) -> pa.Array:
    """``rows`` zeros of ``typ`` (``rows`` empty lists for a list type)."""
    if pa.types.is_list(typ):
        return pa.ListArray.from_arrays(
            pa.array(np.zeros(rows + 1, np.int32)), pa.array([], typ.value_type)
        )
    return pa.array(np.zeros(rows, typ.to_pandas_dtype()), typ)


def _check_owner(table: pa.Table, name: str, order: list[str], counts: np.ndarray) -> None:
    """Every row of ``table`` belongs to the scenario its position says (scenario order,
    ``counts`` rows each), and no row is left over; ``ValueError`` naming both otherwise."""
    total = int(counts.sum())
    if table.num_rows != total:
        raise ValueError(f"{name}: {table.num_rows} rows, the scenarios table accounts for {total}")
    enc = table.column("scenario_id").combine_chunks()
    if not pa.types.is_dictionary(enc.type):
        enc = enc.dictionary_encode()
    index = {sid: k for k, sid in enumerate(order)}
    pos = np.array([index.get(s, -1) for s in enc.dictionary.to_pylist()], np.int64)
    got = pos[_np(enc.indices).astype(np.int64)] if total else np.zeros(0, np.int64)
    want = np.repeat(np.arange(len(order), dtype=np.int64), counts)
    bad = np.flatnonzero(got != want)
    if bad.size:
        k = int(want[bad[0]])
        raise ValueError(f"{name}: row {int(bad[0])} does not belong to scenario {order[k]}")


def iter_scene_columns(tables: dict[str, pa.Table]) -> Iterator[SceneColumns]:
    """The scenes of one set of tables (a row group of a shard), in the order of the
    ``scenarios`` table. ``ValueError`` naming the table when the tables are inconsistent."""
    sc = tables["scenarios"].to_pydict()
    order: list[str] = sc["scenario_id"]
    steps = np.asarray(sc["num_steps"], np.int64)
    ntr = np.asarray(sc["num_tracks"], np.int64)
    nmf = np.asarray(sc["num_map_features"], np.int64)
    nsg = np.asarray(sc["num_signal_states"], np.int64)
    tr, mf, sg = tables["tracks"], tables["map_features"], tables["signal_states"]
    for name, tab, counts in (("tracks", tr, steps * ntr), ("map_features", mf, nmf),
                              ("signal_states", sg, nsg)):  # fmt: skip
        _check_owner(tab, name, order, counts)
    complete = all(c in tab.column_names for t, cs in OPTIONAL_COLUMNS.items()
                   for tab in (tables[t],) for c in cs)  # fmt: skip
    trc = {n: _np(tr.column(n)) for n in ("object_id", "object_type", *_STATE_COLS)
           if n in tr.column_names}  # fmt: skip
    if "center_z" not in trc:
        trc["center_z"] = np.zeros(tr.num_rows, np.float64)
    sgc = {n: _np(sg.column(n)) for n in ("step", "lane_id", "state")}
    if "stop_x" in sg.column_names:
        stop = np.stack([_np(sg.column(f"stop_{c}")) for c in "xyz"], axis=1)
    else:
        stop = np.zeros((sg.num_rows, 3), np.float64)
    maps = _MapGroup(mf)
    ta = fa = ga = 0
    for i, sid in enumerate(order):
        n, t = int(ntr[i]), int(steps[i])
        tz, fz, gz = ta + n * t, fa + int(nmf[i]), ga + int(nsg[i])

        def grid(name: str, a: int = ta, z: int = tz, n: int = n, t: int = t) -> np.ndarray:
            return trc[name][a:z].reshape(n, t)

        tracks = Tracks(
            object_id=grid("object_id")[:, 0] if t else np.zeros(n, np.int64),
            object_type=grid("object_type")[:, 0] if t else np.zeros(n, np.int8),
            **{name: grid(name) for name in _STATE_COLS if name in trc},
        )
        yield SceneColumns(
            scenario_id=sid,
            timestamps_seconds=np.asarray(sc["timestamps_seconds"][i], np.float64),
            current_time_index=sc["current_time_index"][i],
            sdc_track_index=sc["sdc_track_index"][i],
            tracks=tracks,
            map=maps.scene(fa, fz),
            signal_states=SignalStates(
                step=sgc["step"][ga:gz].astype(np.int32),
                lane_id=sgc["lane_id"][ga:gz],
                state=sgc["state"][ga:gz],
                stop_point=stop[ga:gz],
            ),
            num_dynamic_map_states=sc["num_dynamic_map_states"][i],
            tracks_to_predict=np.asarray(sc["tracks_to_predict"][i], np.int32),
            tracks_to_predict_difficulty=np.asarray(sc["tracks_to_predict_difficulty"][i], np.int8),
            objects_of_interest=np.asarray(sc["objects_of_interest"][i], np.int32),
            extra_fields=sc["extra_fields"][i],
            complete=complete,
        )
        ta, fa, ga = tz, fz, gz


def _columns(table: str, complete: bool) -> list[str]:
    skip = set(_DERIVED.get(table, ())) | (
        set() if complete else set(OPTIONAL_COLUMNS.get(table, ()))
    )
    return [n for n in SCHEMAS[table].names if n not in skip]


def _shard_scene_columns(shard: DatasetShard, complete: bool) -> Iterator[SceneColumns]:
    # the per-row scenario ids only serve the ownership check: read as dictionary indices
    pfs = {
        t: _open_checked(shard, t, () if t == "scenarios" else ("scenario_id",))
        for t in TABLE_NAMES
    }
    groups = {pf.metadata.num_row_groups for pf in pfs.values()}
    # files written by convert: row group i of every table holds the same batch
    batches: list[int | None] = list(range(groups.pop())) if len(groups) == 1 else [None]
    for i in batches:
        tables = {t: _read(pf, shard.files[t], i, _columns(t, complete)) for t, pf in pfs.items()}
        try:
            scenes = list(iter_scene_columns(tables))
        except _DAMAGE as exc:
            raise IntegrityError(
                f"{shard.files['scenarios']}: the tables of shard {shard.name} disagree "
                f"({_short(exc)}); reconvert it"
            ) from None
        yield from scenes


def read_scene_columns(
    path: str | os.PathLike[str],
    *,
    complete: bool = True,
    allow_partial: bool = False,
    check: Check = "size",
) -> Iterator[SceneColumns]:
    """Yield every scene of a converted Parquet dataset (folder or one file) as
    :class:`SceneColumns`, in the order and under the checks of
    :func:`womd_io.reader.read_scenarios`. ``complete=False`` leaves the
    :data:`OPTIONAL_COLUMNS` unread (a quarter less to decode for consumers of positions and
    lane topology only)."""
    for shard in usable_shards(path, allow_partial=allow_partial, check=check):
        yield from _shard_scene_columns(shard, complete)
