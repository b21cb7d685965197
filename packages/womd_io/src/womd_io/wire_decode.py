"""The fast path from serialized bytes to :class:`womd_io.scenario.Scenario`.

It walks the wire format itself: the top-level fields in Python, the ~7,500 ``ObjectState``
records of a scene as rows of structured arrays (:mod:`womd_io.wire_records`), the lane states
of all steps at once, and the map features with :mod:`womd_io.wire_map`: no upb call and no
Python object per record. Anything outside its layout assumptions (multi-byte tags or
lengths in those sub-messages, unexpected field numbers or wire types, duplicated one-of
members, ...) raises :class:`womd_io.wire.Fallback`; :func:`womd_io.codec.decode_scenario`
then takes the reference path, so both give identical results (tests check this field by
field on the real WOMD scene).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from womd_io import wire
from womd_io.columns import MapColumns
from womd_io.proto_fields import (
    DROPPED_TOP_FIELDS,
    F32_STATE,
    F64_STATE,
    KNOWN_TOP_FIELDS,
    STATE_FIELDS,
    extra_top_fields,
)
from womd_io.scenario import Scenario, SignalStates, Tracks
from womd_io.wire import (
    WT_I32,
    WT_I64,
    WT_LEN,
    WT_VARINT,
    Fallback,
    closed_enum,
    message_fields,
    packed_varint_list,
    read_varint,
    signed,
)
from womd_io.wire_map import decode_features
from womd_io.wire_records import (
    decode_fixed_records,
    fixed_table,
    gather,
    layout_rows,
    record_layout,
    scan_runs,
    unaligned,
)

__all__ = ["fast_decode"]


_STATE_TABLE = fixed_table(
    {2: WT_I64, 3: WT_I64, 4: WT_I64, **{f: WT_I32 for f in range(5, 11)}, 11: WT_VARINT}
)

_STATE_WT = {
    2: WT_I64,
    3: WT_I64,
    4: WT_I64,
    **{f: WT_I32 for f in range(5, 11)},
    11: WT_VARINT,
}
_STATE_KIND = {**{f: "<f8" for f in (2, 3, 4)}, **{f: "<f4" for f in range(5, 11)}, 11: "u1"}
# the two layouts WOMD writes: a full state, and an invalid one as (center_z, valid)
_STATE_LAYOUTS = (
    record_layout(tuple(range(2, 12)), _STATE_WT, _STATE_KIND),
    record_layout((4, 11), _STATE_WT, _STATE_KIND),
)


def _decode_states(
    buf: np.ndarray, st: np.ndarray, en: np.ndarray
) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """ObjectState records (value starts ``st``, ends ``en``, ``[R]``): the nine value columns
    and ``valid`` (``[R]`` each, absent fields 0) and the ``[R]`` uint16 presence bitmask.
    Records in one of :data:`_STATE_LAYOUTS` are copied out as rows of a structured array,
    the others go through :func:`decode_fixed_records`."""
    r = st.shape[0]
    cols: dict[str, np.ndarray] = {n: np.zeros(r, np.float64) for n in F64_STATE}
    cols.update({n: np.zeros(r, np.float32) for n in F32_STATE})
    valid = np.zeros(r, bool)
    pres = np.zeros(r, np.uint16)
    done = np.zeros(r, bool)
    for lay in _STATE_LAYOUTS:
        rows, rec = layout_rows(buf, st, lay)
        for name, f in STATE_FIELDS.items():
            if f not in lay.fields:
                continue
            if name == "valid":
                valid[rows] = rec[f"f{f}"] != 0
            else:
                cols[name][rows] = rec[f"f{f}"]
        pres[rows] = lay.present
        done[rows] = True
    rest = np.flatnonzero(~done)
    if rest.size:
        off, p = decode_fixed_records(buf, st[rest], en[rest], _STATE_TABLE, 12)
        k = rest.shape[0]
        for name in F64_STATE:
            cols[name][rest] = gather(buf, off[STATE_FIELDS[name]], "<f8", (k,))
        for name in F32_STATE:
            cols[name][rest] = gather(buf, off[STATE_FIELDS[name]], "<f4", (k,))
        voff = off[11]
        m = voff >= 0
        valid[rest[m]] = buf[voff[m]] != 0
        pres[rest] = p
    cols["valid"] = valid
    return cols, pres


def fast_decode(b: bytes) -> tuple[Scenario, MapColumns]:
    """Decode a serialized ``Scenario`` with the vectorized readers; the map features come as
    :class:`MapColumns` (the scenario's ``map_features`` is empty). Raises
    :class:`womd_io.wire.Fallback` (or an ``IndexError``/``ValueError`` on truncated bytes)
    where the layout is outside the fast path's assumptions."""
    buf = np.frombuffer(b, np.uint8)
    top = _top_level(b, buf)
    tracks = _decode_tracks(b, buf, top.tracks, top.timestamps.shape[0])
    # dynamic map states: each step's lane states, as one fragment per step
    signals = _decode_signals(buf, top.dynamic_map_states)
    features = decode_features(b, buf, top.map_features)
    k_idx, k_diff = _tracks_to_predict(b, top.tracks_to_predict)
    scn = Scenario(
        scenario_id=top.scenario_id,
        timestamps_seconds=top.timestamps,
        current_time_index=top.current_time_index,
        sdc_track_index=top.sdc_track_index,
        tracks=tracks,
        map_features=(),
        signal_states=signals,
        num_dynamic_map_states=len(top.dynamic_map_states),
        tracks_to_predict=np.array(k_idx, np.int32),
        tracks_to_predict_difficulty=np.array(k_diff, np.int8),
        objects_of_interest=np.array(top.objects_of_interest, np.int32),
        extra_fields=extra_top_fields(b) if top.has_extra else b"",
    )
    return scn, features


_Span = tuple[int, int]


@dataclass
class _TopLevel:
    """The top-level fields of one serialized scene: scalars decoded, repeated sub-messages
    as (value start, end) byte spans for the vectorized readers."""

    timestamps: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float64))
    tracks: list[_Span] = field(default_factory=list)
    dynamic_map_states: list[_Span] = field(default_factory=list)
    map_features: list[_Span] = field(default_factory=list)
    tracks_to_predict: list[_Span] = field(default_factory=list)
    objects_of_interest: list[int] = field(default_factory=list)
    scenario_id: str = ""
    sdc_track_index: int = 0
    current_time_index: int = 0
    has_extra: bool = False


# top-level LEN fields collected as spans: field number -> list of _TopLevel
_SPAN_FIELDS = {2: "tracks", 7: "dynamic_map_states", 8: "map_features", 11: "tracks_to_predict"}
_INT32_FIELDS = {6: "sdc_track_index", 10: "current_time_index"}


def _top_level(b: bytes, buf: np.ndarray) -> _TopLevel:
    """Walk the top-level fields of ``b`` (scenario.proto field numbers)."""
    top = _TopLevel()
    ts_off: list[int] = []
    ts_packed: list[np.ndarray] = []
    for fnum, wt, a, z in message_fields(b, 0, len(b)):
        if fnum == 1:
            if wt == WT_I64:
                ts_off.append(a)
            elif wt == WT_LEN:
                if ts_off or (z - a) % 8:
                    raise Fallback("mixed packed timestamps")
                ts_packed.append(np.frombuffer(b, "<f8", (z - a) // 8, a))
            else:
                raise Fallback("timestamps wire type")
        elif fnum in _SPAN_FIELDS and wt == WT_LEN:
            getattr(top, _SPAN_FIELDS[fnum]).append((a, z))
        elif fnum == 4 and wt == WT_VARINT:
            top.objects_of_interest.append(signed(z, 32))
        elif fnum == 4 and wt == WT_LEN:
            top.objects_of_interest.extend(signed(v, 32) for v in packed_varint_list(b, a, z))
        elif fnum == 5 and wt == WT_LEN:
            top.scenario_id = b[a:z].decode("utf-8")
        elif fnum in _INT32_FIELDS and wt == WT_VARINT:
            setattr(top, _INT32_FIELDS[fnum], signed(z, 32))
        elif fnum in KNOWN_TOP_FIELDS:
            raise Fallback(f"field {fnum} with wire type {wt}")
        elif fnum not in DROPPED_TOP_FIELDS:
            top.has_extra = True  # kept as raw bytes (lidar 12 / camera 13 are dropped)
    if ts_packed:
        top.timestamps = np.concatenate(ts_packed).astype(np.float64)
    else:
        top.timestamps = gather(buf, np.asarray(ts_off, np.int64), "<f8", (len(ts_off),))
    return top


def _decode_tracks(b: bytes, buf: np.ndarray, tracks: list[_Span], t: int) -> Tracks:
    """All tracks: leading id / type fields (vectorized, else in Python), then the ``t``
    state records of all tracks in lockstep (one numpy step per time step), then any
    trailing fields in Python."""
    n = len(tracks)
    ids = np.zeros(n, np.int64)
    types = np.zeros(n, np.int8)

    def track_field(g: int, q: int) -> int:
        c = b[q]
        if c == 0x08:
            v, q = read_varint(b, q + 1)
            ids[g] = signed(v, 32)
        elif c == 0x10:
            v, q = read_varint(b, q + 1)
            types[g] = closed_enum(v, 4)
        else:
            raise Fallback("unexpected field in Track")
        return q

    ta = np.array([a for a, _ in tracks], np.int64).reshape(n)
    tz = np.array([z for _, z in tracks], np.int64).reshape(n)
    pos = _track_headers(buf, ta, tz, ids, types)
    for g in np.flatnonzero(pos < 0).tolist():
        q, z = int(ta[g]), int(tz[g])
        while q < z and b[q] != 0x1A:
            q = track_field(g, q)
        pos[g] = q
    starts, pos = _state_starts(buf, pos, tz, t)
    for g in np.flatnonzero(pos != tz).tolist():
        q, z = int(pos[g]), int(tz[g])
        while q < z:
            if b[q] == 0x1A:
                raise Fallback("track has more states than timestamps")
            q = track_field(g, q)
        if q != z:
            raise Fallback("track overrun")
    st = (starts.T + 2).reshape(-1)
    en = st + buf[st - 1].astype(np.int64)
    cols, pres = _decode_states(buf, st, en)
    shape = (n, t)
    return Tracks(
        object_id=ids,
        object_type=types,
        **{k: v.reshape(shape) for k, v in cols.items()},
        present=pres.reshape(shape),
    )


def _state_starts(
    buf: np.ndarray, pos: np.ndarray, tz: np.ndarray, t: int
) -> tuple[np.ndarray, np.ndarray]:
    """Tag offsets ``[t, N]`` of the ``t`` consecutive state records of every track whose
    first one is at ``pos`` ``[N]``, and ``[N]`` the offsets just past the last ones.

    ``pos_{k+1} = pos_k + 2 + length byte``, checked afterwards in one go: every start must be
    a 0x1a tag with a 1-byte length inside its track (then, by induction, the chain is right).
    """
    n = pos.shape[0]
    starts = np.zeros((t, n), np.int64)
    for k in range(t):
        starts[k] = pos
        pos = pos + 2 + buf.take(pos + 1, mode="clip")
    if n and t:
        lens = buf.take(starts + 1, mode="clip")
        if not (
            (starts + 2 <= tz).all()
            and (buf.take(starts, mode="clip") == 0x1A).all()
            and (lens < 0x80).all()
            and (pos <= tz).all()
        ):
            raise Fallback("state records not contiguous, short or longer than 127 bytes")
    return starts, pos


def _tracks_to_predict(b: bytes, ttp: list[_Span]) -> tuple[list[int], list[int]]:
    """(track index, difficulty) of every ``RequiredPrediction``."""
    k_idx, k_diff = [], []
    for a, z in ttp:
        ti, di = 0, 0
        for f, wt, _a, v in message_fields(b, a, z):
            if wt != WT_VARINT:
                raise Fallback("RequiredPrediction wire type")
            if f == 1:
                ti = signed(v, 32)
            elif f == 2:
                di = closed_enum(v, 2)
        k_idx.append(ti)
        k_diff.append(di)
    return k_idx, k_diff


def _track_headers(
    buf: np.ndarray, ta: np.ndarray, tz: np.ndarray, ids: np.ndarray, types: np.ndarray
) -> np.ndarray:
    """Tracks that start ``08 <varint id> 10 <type> 1a`` (id, object_type, first state):
    fills ``ids``/``types`` and returns the first state's offset, -1 for other tracks."""
    pos = np.full(ta.shape[0], -1, np.int64)
    c = np.flatnonzero((ta + 5 <= tz) & (buf[np.minimum(ta, buf.shape[0] - 1)] == 0x08))
    if not c.size:
        return pos
    v, q = wire.varints_at(buf, ta[c] + 1, tz[c])
    q3 = np.minimum(q + 2, tz[c] - 1)
    ok = (q + 3 <= tz[c]) & (buf[q3 - 2] == 0x10) & (buf[q3 - 1] <= 4) & (buf[q3] == 0x1A)
    c, v, q = c[ok], v[ok], q[ok]
    ids[c] = wire.as_int32(v)
    types[c] = buf[q + 1]
    pos[c] = q + 2
    return pos


def _decode_signals(buf: np.ndarray, dms: list[_Span]) -> SignalStates:
    """Lane states of all steps, vectorized: each ``TrafficSignalLaneState`` is expected in
    the canonical layout ``08 <varint lane> 10 <state> 1a 1b <x y z point>``; anything else
    sends the scene to the fallback."""
    nd = len(dms)

    def other(g: int, q: int) -> int:
        raise Fallback("unexpected field in DynamicMapState")

    da = np.array([a for a, _ in dms], np.int64)
    dz = np.array([z for _, z in dms], np.int64)
    grp, st, _ = scan_runs(buf, da, dz, 0x0A, other) if nd else (np.zeros(0, np.int64),) * 3
    r = st.shape[0]
    if r == 0:
        return SignalStates.empty()
    en = st + buf[st - 1].astype(np.int64)
    last = buf.shape[0] - 1
    ok = buf[st] == 0x08
    val = np.zeros(r, np.uint64)
    vlen = np.zeros(r, np.int64)
    cont = np.ones(r, bool)
    for j in range(10):
        byte = buf[np.minimum(st + 1 + j, last)]
        val[cont] |= (byte[cont] & 0x7F).astype(np.uint64) << np.uint64(7 * j)
        vlen += cont
        cont &= byte >= 0x80
    if cont.any():
        raise Fallback("lane id varint too long")
    q = st + 1 + vlen
    ok &= en - st == vlen + 32
    qc = np.minimum(q, last - 30)
    ok &= (buf[qc] == 0x10) & (buf[qc + 1] <= 8) & (buf[qc + 2] == 0x1A) & (buf[qc + 3] == 27)
    ok &= (buf[qc + 4] == 0x09) & (buf[qc + 13] == 0x11) & (buf[qc + 22] == 0x19)
    if not ok.all():
        raise Fallback("non-canonical lane state")
    view = unaligned(buf, "<f8")
    o = q + 5
    stop = np.stack([view[o], view[o + 9], view[o + 18]], axis=1).astype(np.float64, copy=False)
    return SignalStates(
        step=grp.astype(np.int32),
        lane_id=val.view(np.int64),
        state=buf[q + 1].astype(np.int8),
        stop_point=stop,
    )
