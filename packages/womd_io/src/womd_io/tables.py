"""Arrow/Parquet schemas of the converted dataset and the scenario <-> table mapping.

Four tables (documented with their enum codes in ``docs/formats.md``):

* ``scenarios``      one row per scenario,
* ``tracks``         one row per (scenario, track, step): every ObjectState field and the
  per-track attributes,
* ``map_features``   one row per map feature: kind-specific fields, points as list columns,
  entry/exit lanes, neighbours (with index ranges and boundaries) as list<struct> columns,
* ``signal_states``  one row per (scenario, step, lane) traffic-signal state.

Rows keep the proto order, so :func:`scenarios_from_tables` rebuilds each
:class:`~womd_io.scenario.Scenario` exactly (see the round-trip tests).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from womd_io.codec import tracks_presence
from womd_io.columns import MapColumns, NeighborColumns, offsets_of
from womd_io.scenario import (
    BoundarySegment,
    LaneNeighbor,
    MapFeature,
    MapFeatureKind,
    Scenario,
    SignalStates,
    Tracks,
)
from womd_io.shards import SCHEMA_VERSION, TABLE_NAMES

__all__ = [
    "TABLE_NAMES",
    "SCHEMA_VERSION",
    "SCENARIOS_SCHEMA",
    "TRACKS_SCHEMA",
    "MAP_FEATURES_SCHEMA",
    "SIGNAL_STATES_SCHEMA",
    "SCHEMAS",
    "required",
    "nullable",
    "TableBuilder",
    "scenarios_to_tables",
    "scenarios_from_tables",
]


def _nullability(typ: pa.DataType, nullable: bool) -> pa.DataType:
    """``typ`` with every list item and struct field nullable or not."""
    if pa.types.is_list(typ):
        item = typ.value_field
        return pa.list_(pa.field(item.name, _nullability(item.type, nullable), nullable))
    if pa.types.is_struct(typ):
        return pa.struct([pa.field(f.name, _nullability(f.type, nullable), nullable) for f in typ])
    return typ


def required(schema: pa.Schema) -> pa.Schema:
    """``schema`` with every column, list item and struct field non-nullable: no value of a
    converted scene is ever null, and required columns spare Parquet's definition levels
    (a fifth of the write time; docs/benchmarks.md, "Conversion with compiled walkers")."""
    return pa.schema([pa.field(f.name, _nullability(f.type, False), False) for f in schema])


def nullable(schema: pa.Schema) -> pa.Schema:
    """``schema`` with everything nullable: the types Arrow's builders give, and the
    declaration of files of schema version 2 written before the tables became required
    (read alike: the values are the same)."""
    return pa.schema([pa.field(f.name, _nullability(f.type, True)) for f in schema])


BOUNDARY_TYPE = pa.struct(
    [
        ("lane_start_index", pa.int32()),
        ("lane_end_index", pa.int32()),
        ("boundary_feature_id", pa.int64()),
        ("boundary_type", pa.int8()),
    ]
)
NEIGHBOR_TYPE = pa.struct(
    [
        ("feature_id", pa.int64()),
        ("self_start_index", pa.int32()),
        ("self_end_index", pa.int32()),
        ("neighbor_start_index", pa.int32()),
        ("neighbor_end_index", pa.int32()),
        ("boundaries", pa.list_(BOUNDARY_TYPE)),
    ]
)

SCENARIOS_SCHEMA = required(
    pa.schema(
        [
            ("scenario_id", pa.string()),
            ("num_steps", pa.int32()),
            ("current_time_index", pa.int32()),
            ("sdc_track_index", pa.int32()),
            ("num_tracks", pa.int32()),
            ("num_map_features", pa.int32()),
            ("num_dynamic_map_states", pa.int32()),
            ("num_signal_states", pa.int32()),
            ("timestamps_seconds", pa.list_(pa.float64())),
            ("tracks_to_predict", pa.list_(pa.int32())),
            ("tracks_to_predict_difficulty", pa.list_(pa.int8())),
            ("objects_of_interest", pa.list_(pa.int32())),
            ("source_file", pa.string()),
            ("record_index", pa.int64()),
            ("record_offset", pa.int64()),
            ("extra_fields", pa.binary()),
        ]
    )
)

TRACKS_SCHEMA = required(
    pa.schema(
        [
            ("scenario_id", pa.string()),
            ("track_index", pa.int32()),
            ("step", pa.int16()),
            ("object_id", pa.int64()),
            ("object_type", pa.int8()),
            ("is_sdc", pa.bool_()),
            ("to_predict", pa.bool_()),
            ("difficulty", pa.int8()),
            ("object_of_interest", pa.bool_()),
            ("center_x", pa.float64()),
            ("center_y", pa.float64()),
            ("center_z", pa.float64()),
            ("length", pa.float32()),
            ("width", pa.float32()),
            ("height", pa.float32()),
            ("heading", pa.float32()),
            ("velocity_x", pa.float32()),
            ("velocity_y", pa.float32()),
            ("valid", pa.bool_()),
            ("present", pa.uint16()),
        ]
    )
)

MAP_FEATURES_SCHEMA = required(
    pa.schema(
        [
            ("scenario_id", pa.string()),
            ("feature_index", pa.int32()),
            ("feature_id", pa.int64()),
            ("kind", pa.int8()),
            ("num_points", pa.int32()),
            ("x", pa.list_(pa.float64())),
            ("y", pa.list_(pa.float64())),
            ("z", pa.list_(pa.float64())),
            ("lane_type", pa.int8()),
            ("speed_limit_mph", pa.float64()),
            ("interpolating", pa.bool_()),
            ("entry_lanes", pa.list_(pa.int64())),
            ("exit_lanes", pa.list_(pa.int64())),
            ("left_neighbors", pa.list_(NEIGHBOR_TYPE)),
            ("right_neighbors", pa.list_(NEIGHBOR_TYPE)),
            ("left_boundaries", pa.list_(BOUNDARY_TYPE)),
            ("right_boundaries", pa.list_(BOUNDARY_TYPE)),
            ("line_type", pa.int8()),
            ("controlled_lanes", pa.list_(pa.int64())),
        ]
    )
)

SIGNAL_STATES_SCHEMA = required(
    pa.schema(
        [
            ("scenario_id", pa.string()),
            ("step", pa.int16()),
            ("lane_id", pa.int64()),
            ("state", pa.int8()),
            ("stop_x", pa.float64()),
            ("stop_y", pa.float64()),
            ("stop_z", pa.float64()),
        ]
    )
)

SCHEMAS: dict[str, pa.Schema] = {
    "scenarios": SCENARIOS_SCHEMA,
    "tracks": TRACKS_SCHEMA,
    "map_features": MAP_FEATURES_SCHEMA,
    "signal_states": SIGNAL_STATES_SCHEMA,
}

_STATE_COLS = (
    "center_x", "center_y", "center_z", "length", "width", "height",
    "heading", "velocity_x", "velocity_y", "valid",
)  # fmt: skip


def _ids_column(ids: list[str], counts: Sequence[int] | np.ndarray) -> pa.Array:
    """``ids[i]`` repeated ``counts[i]`` times, as a plain string column (built via a
    dictionary array, which avoids creating one Python string per row)."""
    idx = np.repeat(np.arange(len(ids), dtype=np.int32), np.asarray(counts, np.int64))
    return pa.DictionaryArray.from_arrays(idx, pa.array(ids, pa.string())).cast(pa.string())


def _list(offsets: np.ndarray, values: pa.Array, typ: pa.DataType) -> pa.Array:
    return pa.ListArray.from_arrays(pa.array(offsets, pa.int32()), values, type=typ)


class TableBuilder:
    """Accumulates scenarios and emits the four tables for them (one ``flush`` per batch)."""

    def __init__(self) -> None:
        self._reset()

    def _reset(self) -> None:
        self.scenarios: list[Scenario] = []
        self.sources: list[tuple[str, int, int]] = []
        self.columns: list[MapColumns | None] = []

    def __len__(self) -> int:
        return len(self.scenarios)

    def add(
        self,
        scn: Scenario,
        source_file: str = "",
        record_index: int = -1,
        record_offset: int = -1,
        map_columns: MapColumns | None = None,
    ) -> None:
        """Queue ``scn``; ``map_columns``, when given, stands for its map features."""
        self.scenarios.append(scn)
        self.sources.append((source_file, record_index, record_offset))
        self.columns.append(map_columns)

    def flush(self) -> dict[str, pa.Table]:
        """Tables of the scenarios added since the last flush."""
        out = scenarios_to_tables(self.scenarios, self.sources, self.columns)
        self._reset()
        return out


def scenarios_to_tables(
    scenarios: Sequence[Scenario],
    sources: Sequence[tuple[str, int, int]] | None = None,
    map_columns: Sequence[MapColumns | None] | None = None,
) -> dict[str, pa.Table]:
    """The four tables (``TABLE_NAMES``) of ``scenarios``, rows in scenario then proto order.

    ``sources`` gives (source file, record index, record byte offset) per scenario;
    ``map_columns[i]``, when given, replaces ``scenarios[i].map_features`` (see
    :func:`womd_io.codec.decode_scenario_columns`).
    """
    if sources is None:
        sources = [("", -1, -1)] * len(scenarios)
    if map_columns is None:
        map_columns = [None] * len(scenarios)
    cols = [
        c if c is not None else MapColumns.from_features(s.map_features)
        for s, c in zip(scenarios, map_columns, strict=True)
    ]
    ids = [s.scenario_id for s in scenarios]
    return {
        "scenarios": _scenarios_table(scenarios, sources, [len(c) for c in cols]),
        "tracks": _tracks_table(scenarios, ids),
        "map_features": _map_table(cols, ids),
        "signal_states": _signals_table(scenarios, ids),
    }


def _scenarios_table(
    scenarios: Sequence[Scenario], sources: Sequence[tuple[str, int, int]], nfeat: list[int]
) -> pa.Table:
    def lists(name: str, typ: pa.DataType, dtype: type) -> pa.Array:
        arrs: list[np.ndarray] = [np.asarray(getattr(s, name), dtype) for s in scenarios]
        vals = np.concatenate(arrs) if arrs else np.zeros(0, dtype)
        return _list(offsets_of([a.shape[0] for a in arrs]), pa.array(vals, typ), pa.list_(typ))

    cols = {
        "scenario_id": pa.array([s.scenario_id for s in scenarios], pa.string()),
        "num_steps": pa.array([s.num_steps for s in scenarios], pa.int32()),
        "current_time_index": pa.array([s.current_time_index for s in scenarios], pa.int32()),
        "sdc_track_index": pa.array([s.sdc_track_index for s in scenarios], pa.int32()),
        "num_tracks": pa.array([s.tracks.num_tracks for s in scenarios], pa.int32()),
        "num_map_features": pa.array(nfeat, pa.int32()),
        "num_dynamic_map_states": pa.array(
            [s.num_dynamic_map_states for s in scenarios], pa.int32()
        ),
        "num_signal_states": pa.array([len(s.signal_states) for s in scenarios], pa.int32()),
        "timestamps_seconds": lists("timestamps_seconds", pa.float64(), np.float64),
        "tracks_to_predict": lists("tracks_to_predict", pa.int32(), np.int32),
        "tracks_to_predict_difficulty": lists("tracks_to_predict_difficulty", pa.int8(), np.int8),
        "objects_of_interest": lists("objects_of_interest", pa.int32(), np.int32),
        "source_file": pa.array([src[0] for src in sources], pa.string()),
        "record_index": pa.array([src[1] for src in sources], pa.int64()),
        "record_offset": pa.array([src[2] for src in sources], pa.int64()),
        "extra_fields": pa.array([s.extra_fields for s in scenarios], pa.binary()),
    }
    return pa.Table.from_pydict(cols, schema=nullable(SCENARIOS_SCHEMA)).cast(SCENARIOS_SCHEMA)


def _tracks_table(scenarios: Sequence[Scenario], ids: list[str]) -> pa.Table:
    counts = [s.tracks.num_tracks * s.tracks.num_steps for s in scenarios]
    cols: dict[str, object] = {"scenario_id": _ids_column(ids, counts)}
    tidx, step, oid, otype, sdc, pred, diff, ooi = [], [], [], [], [], [], [], []
    for s in scenarios:
        tr = s.tracks
        n, t = tr.num_tracks, tr.num_steps
        tidx.append(np.repeat(np.arange(n, dtype=np.int32), t))
        step.append(np.tile(np.arange(t, dtype=np.int16), n))
        oid.append(np.repeat(tr.object_id.astype(np.int64), t))
        otype.append(np.repeat(tr.object_type.astype(np.int8), t))
        is_sdc = np.zeros(n, bool)
        if 0 <= s.sdc_track_index < n:
            is_sdc[s.sdc_track_index] = True
        sdc.append(np.repeat(is_sdc, t))
        tp = np.zeros(n, bool)
        df = np.zeros(n, np.int8)
        k = s.tracks_to_predict
        ok = (k >= 0) & (k < n)
        tp[k[ok]] = True
        df[k[ok]] = s.tracks_to_predict_difficulty[ok]
        pred.append(np.repeat(tp, t))
        diff.append(np.repeat(df, t))
        ooi.append(np.repeat(np.isin(tr.object_id, s.objects_of_interest), t))
    cat = np.concatenate
    cols.update(
        track_index=cat(tidx) if tidx else np.zeros(0, np.int32),
        step=cat(step) if step else np.zeros(0, np.int16),
        object_id=cat(oid) if oid else np.zeros(0, np.int64),
        object_type=cat(otype) if otype else np.zeros(0, np.int8),
        is_sdc=cat(sdc) if sdc else np.zeros(0, bool),
        to_predict=cat(pred) if pred else np.zeros(0, bool),
        difficulty=cat(diff) if diff else np.zeros(0, np.int8),
        object_of_interest=cat(ooi) if ooi else np.zeros(0, bool),
    )
    for name in _STATE_COLS:
        typ = TRACKS_SCHEMA.field(name).type
        dt = typ.to_pandas_dtype()
        parts = [getattr(s.tracks, name).reshape(-1) for s in scenarios]
        cols[name] = cat(parts, dtype=dt) if parts else np.zeros(0, dt)
    parts = [tracks_presence(s.tracks).reshape(-1) for s in scenarios]
    cols["present"] = cat(parts, dtype=np.uint16) if parts else np.zeros(0, np.uint16)
    arrays = [
        c if isinstance(c, pa.Array) else pa.array(c, TRACKS_SCHEMA.field(k).type)
        for k, c in cols.items()
    ]
    return pa.Table.from_arrays(arrays, schema=nullable(TRACKS_SCHEMA)).cast(TRACKS_SCHEMA)


def _cat_lists(
    parts: list[tuple[np.ndarray, np.ndarray]],
    empty: tuple[int, ...] = (0,),
    dtype: type = np.int64,
) -> tuple[np.ndarray, np.ndarray]:
    """Concatenate (offsets, values) pairs of several owners' lists into one pair
    (``empty``/``dtype``: the values when there are no parts)."""
    if not parts:
        return np.zeros(1, np.int64), np.zeros(empty, dtype)
    offs, vals = [], []
    base = 0
    for off, val in parts:
        offs.append(off[:-1] + base)
        vals.append(val)
        base += int(off[-1])
    offs.append(np.array([base], np.int64))
    return np.concatenate(offs), np.concatenate(vals)


def _cat_offsets(offsets: list[np.ndarray]) -> np.ndarray:
    """Offsets of several owners' lists, concatenated (``[sum of owners + 1]``)."""
    if not offsets:
        return np.zeros(1, np.int64)
    ends = np.cumsum([int(o[-1]) for o in offsets])
    parts = [o[:-1] + (int(ends[i - 1]) if i else 0) for i, o in enumerate(offsets)]
    return np.concatenate([*parts, ends[-1:]])


def _boundary_array(rows: np.ndarray) -> pa.StructArray:
    return pa.StructArray.from_arrays(
        [
            pa.array(rows[:, 0].astype(np.int32)),
            pa.array(rows[:, 1].astype(np.int32)),
            pa.array(np.ascontiguousarray(rows[:, 2])),
            pa.array(rows[:, 3].astype(np.int8)),
        ],
        fields=list(BOUNDARY_TYPE),
    )


def _neighbor_array(cols: list[NeighborColumns]) -> pa.Array:
    off, rows = _cat_lists([(c.offsets, c.rows) for c in cols])
    boff, brows = _cat_lists([(c.boundary_offsets, c.boundary_rows) for c in cols])
    rows = rows.reshape(-1, 5)
    brows = brows.reshape(-1, 4)
    bl = _list(boff, _boundary_array(brows), pa.list_(BOUNDARY_TYPE))
    st = pa.StructArray.from_arrays(
        [pa.array(np.ascontiguousarray(rows[:, 0]))]
        + [pa.array(rows[:, k].astype(np.int32)) for k in range(1, 5)]
        + [bl],
        fields=list(NEIGHBOR_TYPE),
    )
    return _list(off, st, pa.list_(NEIGHBOR_TYPE))


def _map_table(cols: list[MapColumns], ids: list[str]) -> pa.Table:
    counts = [len(c) for c in cols]

    def cat(name: str, dtype: type) -> np.ndarray:
        return (
            np.concatenate([getattr(c, name) for c in cols]).astype(dtype, copy=False)
            if cols
            else np.zeros(0, dtype)
        )

    def ints(off_name: str, val_name: str) -> pa.Array:
        off, val = _cat_lists([(getattr(c, off_name), getattr(c, val_name)) for c in cols])
        return _list(
            off, pa.array(val.astype(np.int64, copy=False), pa.int64()), pa.list_(pa.int64())
        )

    def bounds(off_name: str, val_name: str) -> pa.Array:
        off, val = _cat_lists([(getattr(c, off_name), getattr(c, val_name)) for c in cols])
        return _list(off, _boundary_array(val.reshape(-1, 4)), pa.list_(BOUNDARY_TYPE))

    poff = _cat_offsets([c.point_offsets for c in cols])
    xyz = [
        np.concatenate([c.points[:, k] for c in cols]) if cols else np.zeros(0) for k in range(3)
    ]
    f64l = pa.list_(pa.float64())
    fidx = (
        np.concatenate([np.arange(c, dtype=np.int32) for c in counts])
        if counts
        else np.zeros(0, np.int32)
    )
    arrays = [
        _ids_column(ids, counts),
        pa.array(fidx, pa.int32()),
        pa.array(cat("ids", np.int64), pa.int64()),
        pa.array(cat("kinds", np.int8), pa.int8()),
        pa.array(np.diff(poff).astype(np.int32), pa.int32()),
        *(_list(poff, pa.array(v, pa.float64()), f64l) for v in xyz),
        pa.array(cat("lane_type", np.int8), pa.int8()),
        pa.array(cat("speed_limit_mph", np.float64), pa.float64()),
        pa.array(cat("interpolating", np.bool_), pa.bool_()),
        ints("entry_offsets", "entry_lanes"),
        ints("exit_offsets", "exit_lanes"),
        _neighbor_array([c.left_neighbors for c in cols]),
        _neighbor_array([c.right_neighbors for c in cols]),
        bounds("left_boundary_offsets", "left_boundaries"),
        bounds("right_boundary_offsets", "right_boundaries"),
        pa.array(cat("line_type", np.int8), pa.int8()),
        ints("controlled_offsets", "controlled_lanes"),
    ]
    return pa.Table.from_arrays(arrays, schema=nullable(MAP_FEATURES_SCHEMA)).cast(
        MAP_FEATURES_SCHEMA
    )


def _signals_table(scenarios: Sequence[Scenario], ids: list[str]) -> pa.Table:
    ss = [s.signal_states for s in scenarios]
    counts = [len(x) for x in ss]

    def cat(name: str, dtype: type) -> np.ndarray:
        return (
            np.concatenate([getattr(x, name) for x in ss], dtype=dtype)
            if ss
            else np.zeros(0, dtype)
        )

    stop = np.concatenate([x.stop_point for x in ss]) if ss else np.zeros((0, 3))
    arrays = [
        _ids_column(ids, counts),
        pa.array(cat("step", np.int16), pa.int16()),
        pa.array(cat("lane_id", np.int64), pa.int64()),
        pa.array(cat("state", np.int8), pa.int8()),
        pa.array(np.ascontiguousarray(stop[:, 0]), pa.float64()),
        pa.array(np.ascontiguousarray(stop[:, 1]), pa.float64()),
        pa.array(np.ascontiguousarray(stop[:, 2]), pa.float64()),
    ]
    return pa.Table.from_arrays(arrays, schema=nullable(SIGNAL_STATES_SCHEMA)).cast(
        SIGNAL_STATES_SCHEMA
    )


# --------------------------------------------------------------------------------------
# tables -> scenarios
# --------------------------------------------------------------------------------------


def _check_ids(col: pa.ChunkedArray, a: int, z: int, sid: str, table: str) -> None:
    """Rows ``a:z`` of ``table`` must all belong to scenario ``sid``."""
    if z > len(col):
        raise ValueError(f"{table}: too few rows for scenario {sid} (need {z}, have {len(col)})")
    if z > a and not pc.all(pc.equal(col.slice(a, z - a), sid)).as_py():
        raise ValueError(f"{table}: rows {a}..{z - 1} do not all belong to scenario {sid}")


def _boundaries_from(arr: pa.ListArray) -> list[tuple[BoundarySegment, ...]]:
    """Per row of a list<BOUNDARY_TYPE> column, the tuple of BoundarySegment."""
    flat = arr.flatten()
    cols = [flat.field(k).to_numpy(zero_copy_only=False).tolist() for k in range(4)]
    segs = [BoundarySegment(a, b, c, d) for a, b, c, d in zip(*cols, strict=True)]
    off = arr.offsets.to_numpy()
    base = off[0]
    return [
        tuple(segs[a - base : z - base])
        for a, z in zip(off[:-1].tolist(), off[1:].tolist(), strict=True)
    ]


def _neighbors_from(arr: pa.ListArray) -> list[tuple[LaneNeighbor, ...]]:
    flat = arr.flatten()
    cols = [flat.field(k).to_numpy(zero_copy_only=False).tolist() for k in range(5)]
    bnds = _boundaries_from(flat.field(5))
    nbs = [LaneNeighbor(a, b, c, d, e, bd) for a, b, c, d, e, bd in zip(*cols, bnds, strict=True)]
    off = arr.offsets.to_numpy()
    base = off[0]
    return [
        tuple(nbs[a - base : z - base])
        for a, z in zip(off[:-1].tolist(), off[1:].tolist(), strict=True)
    ]


def _int_lists(arr: pa.ListArray) -> list[tuple[int, ...]]:
    vals = arr.flatten().to_numpy(zero_copy_only=False).tolist()
    off = arr.offsets.to_numpy()
    base = off[0]
    return [
        tuple(vals[a - base : z - base])
        for a, z in zip(off[:-1].tolist(), off[1:].tolist(), strict=True)
    ]


def scenarios_from_tables(tables: dict[str, pa.Table]) -> Iterator[Scenario]:
    """Rebuild the scenarios of one set of tables (e.g. one converted shard), in the order
    of the ``scenarios`` table. Raises ``ValueError`` naming the table and scenario when the
    tables are inconsistent."""
    sc = tables["scenarios"]
    tr = tables["tracks"].combine_chunks()
    mf = tables["map_features"].combine_chunks()
    sg = tables["signal_states"].combine_chunks()
    order = sc.column("scenario_id").to_pylist()
    trc = {name: tr.column(name).to_numpy() for name in tr.column_names if name != "scenario_id"}
    sgc = {name: sg.column(name).to_numpy() for name in sg.column_names if name != "scenario_id"}
    scd = sc.to_pydict()
    ta = fa = ga = 0
    for i, sid in enumerate(order):
        t = scd["num_steps"][i]
        n = scd["num_tracks"][i]
        a, z = ta, ta + n * t
        _check_ids(tr.column("scenario_id"), a, z, sid, "tracks")
        ta = z

        def grid(name: str, a: int = a, z: int = z, n: int = n, t: int = t) -> np.ndarray:
            return trc[name][a:z].reshape(n, t)

        tracks = Tracks(
            object_id=grid("object_id")[:, 0].copy() if t else np.zeros(n, np.int64),
            object_type=grid("object_type")[:, 0].copy() if t else np.zeros(n, np.int8),
            **{name: grid(name).copy() for name in _STATE_COLS},
            present=grid("present").copy(),
        )
        fz = fa + scd["num_map_features"][i]
        _check_ids(mf.column("scenario_id"), fa, fz, sid, "map_features")
        features = _features_from_table(mf.slice(fa, fz - fa))
        gz = ga + scd["num_signal_states"][i]
        _check_ids(sg.column("scenario_id"), ga, gz, sid, "signal_states")
        signals = SignalStates(
            step=sgc["step"][ga:gz].astype(np.int32),
            lane_id=sgc["lane_id"][ga:gz].copy(),
            state=sgc["state"][ga:gz].copy(),
            stop_point=np.stack(
                [sgc["stop_x"][ga:gz], sgc["stop_y"][ga:gz], sgc["stop_z"][ga:gz]], 1
            ),
        )
        yield Scenario(
            scenario_id=sid,
            timestamps_seconds=np.array(scd["timestamps_seconds"][i], np.float64),
            current_time_index=scd["current_time_index"][i],
            sdc_track_index=scd["sdc_track_index"][i],
            tracks=tracks,
            map_features=features,
            signal_states=signals,
            num_dynamic_map_states=scd["num_dynamic_map_states"][i],
            tracks_to_predict=np.array(scd["tracks_to_predict"][i], np.int32),
            tracks_to_predict_difficulty=np.array(scd["tracks_to_predict_difficulty"][i], np.int8),
            objects_of_interest=np.array(scd["objects_of_interest"][i], np.int32),
            extra_fields=scd["extra_fields"][i] if "extra_fields" in scd else b"",
        )
        fa, ga = fz, gz
    for name, tab, used in (
        ("tracks", tr, ta),
        ("map_features", mf, fa),
        ("signal_states", sg, ga),
    ):
        if tab.num_rows != used:
            raise ValueError(f"{name}: {tab.num_rows - used} rows belong to no scenario")


def _features_from_table(t: pa.Table) -> tuple[MapFeature, ...]:
    t = t.combine_chunks()
    if t.num_rows == 0:
        return ()
    col = {
        name: t.column(name).chunk(0) if t.column(name).num_chunks else t.column(name)
        for name in t.column_names
    }
    x = col["x"]
    off = x.offsets.to_numpy()
    base = off[0]
    pts = np.stack(
        [col[c].flatten().to_numpy(zero_copy_only=False) for c in ("x", "y", "z")], axis=1
    )
    simple = {
        k: col[k].to_numpy(zero_copy_only=False).tolist()
        for k in (
            "feature_id",
            "kind",
            "lane_type",
            "speed_limit_mph",
            "interpolating",
            "line_type",
        )
    }
    entry = _int_lists(col["entry_lanes"])
    exit_ = _int_lists(col["exit_lanes"])
    ctrl = _int_lists(col["controlled_lanes"])
    ln = _neighbors_from(col["left_neighbors"])
    rn = _neighbors_from(col["right_neighbors"])
    lb = _boundaries_from(col["left_boundaries"])
    rb = _boundaries_from(col["right_boundaries"])
    out = []
    for i in range(t.num_rows):
        out.append(
            MapFeature(
                id=simple["feature_id"][i],
                kind=MapFeatureKind(simple["kind"][i]),
                points=pts[off[i] - base : off[i + 1] - base],
                lane_type=simple["lane_type"][i],
                speed_limit_mph=simple["speed_limit_mph"][i],
                interpolating=simple["interpolating"][i],
                entry_lanes=entry[i],
                exit_lanes=exit_[i],
                left_neighbors=ln[i],
                right_neighbors=rn[i],
                left_boundaries=lb[i],
                right_boundaries=rb[i],
                line_type=simple["line_type"][i],
                controlled_lanes=ctrl[i],
            )
        )
    return tuple(out)
