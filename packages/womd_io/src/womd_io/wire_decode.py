"""The fast path from serialized bytes to :class:`womd_io.scenario.Scenario`.

It walks the wire format itself with compiled loops (:mod:`womd_io.wire_jit`): the
top-level fields as tokens, the ~7,500 ``ObjectState`` records of a scene straight into its
track grids, the lane states of all steps, and the map features with :mod:`womd_io.wire_map`:
no upb call and no Python object per record. Anything outside its layout assumptions
(unexpected field numbers or wire types, a state count other than the number of
timestamps, duplicated one-of members, ...) raises :class:`womd_io.wire.Fallback`;
:func:`womd_io.codec.decode_scenario` then takes the reference path, so both give identical
results (tests check this field by field on the real WOMD scene).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from womd_io import wire, wire_jit
from womd_io.columns import MapColumns
from womd_io.proto_fields import (
    DROPPED_TOP_FIELDS,
    F32_STATE,
    F64_STATE,
    KNOWN_TOP_FIELDS,
    extra_top_fields,
)
from womd_io.scenario import Scenario, SignalStates, Tracks
from womd_io.wire import (
    WT_I64,
    WT_LEN,
    WT_VARINT,
    Fallback,
    closed_enum,
    gather,
    message_fields,
    packed_varint_list,
    signed,
    unaligned,
)
from womd_io.wire_map import decode_features

__all__ = ["fast_decode"]


def fast_decode(b: bytes) -> tuple[Scenario, MapColumns]:
    """Decode a serialized ``Scenario`` with the vectorized readers; the map features come as
    :class:`MapColumns` (the scenario's ``map_features`` is empty). Raises
    :class:`womd_io.wire.Fallback` (or an ``IndexError``/``ValueError`` on truncated bytes)
    where the layout is outside the fast path's assumptions."""
    buf = np.frombuffer(b, np.uint8)
    top = _top_level(b, buf)
    tracks = _decode_tracks(buf, top.tracks, top.timestamps.shape[0])
    # dynamic map states: each step's lane states, as one fragment per step
    signals = _decode_signals(buf, top.dynamic_map_states)
    features = decode_features(buf, top.map_features)
    k_idx, k_diff = _tracks_to_predict(b, top.tracks_to_predict)
    scn = Scenario(
        scenario_id=top.scenario_id,
        timestamps_seconds=top.timestamps,
        current_time_index=top.current_time_index,
        sdc_track_index=top.sdc_track_index,
        tracks=tracks,
        map_features=(),
        signal_states=signals,
        num_dynamic_map_states=top.dynamic_map_states.shape[0],
        tracks_to_predict=np.array(k_idx, np.int32),
        tracks_to_predict_difficulty=np.array(k_diff, np.int8),
        objects_of_interest=np.array(top.objects_of_interest, np.int32),
        extra_fields=extra_top_fields(b) if top.has_extra else b"",
    )
    return scn, features


_Spans = np.ndarray  # [K, 2] int64 (value start, value end) of K length-delimited fields


def _no_spans() -> _Spans:
    return np.zeros((0, 2), np.int64)


@dataclass
class _TopLevel:
    """The top-level fields of one serialized scene: scalars decoded, repeated sub-messages
    as byte spans for the compiled walkers."""

    timestamps: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float64))
    tracks: _Spans = field(default_factory=_no_spans)
    dynamic_map_states: _Spans = field(default_factory=_no_spans)
    map_features: _Spans = field(default_factory=_no_spans)
    tracks_to_predict: _Spans = field(default_factory=_no_spans)
    objects_of_interest: list[int] = field(default_factory=list)
    scenario_id: str = ""
    sdc_track_index: int = 0
    current_time_index: int = 0
    has_extra: bool = False


# top-level LEN fields collected as spans: field number -> attribute of _TopLevel
_SPAN_FIELDS = {2: "tracks", 7: "dynamic_map_states", 8: "map_features", 11: "tracks_to_predict"}
_INT32_FIELDS = {6: "sdc_track_index", 10: "current_time_index"}
# (field number, wire type) pairs of the known top-level fields that are read
_READ = {(1, WT_I64), (1, WT_LEN), (4, WT_VARINT), (4, WT_LEN), (5, WT_LEN)}
_READ |= {(f, WT_LEN) for f in _SPAN_FIELDS} | {(f, WT_VARINT) for f in _INT32_FIELDS}
_READ_KEYS = np.array(sorted(f * 8 + w for f, w in _READ), np.int64)
_KNOWN = np.array(sorted(KNOWN_TOP_FIELDS), np.int64)
_DROPPED = np.array(sorted(DROPPED_TOP_FIELDS), np.int64)


def _top_level(b: bytes, buf: np.ndarray) -> _TopLevel:
    """The top-level fields of ``b`` (scenario.proto field numbers), tokenized by the compiled
    walker; a scalar's last occurrence wins, as in upb."""
    tok = wire_jit.message_tokens(buf, np.zeros(1, np.int64), np.array([len(b)], np.int64))
    key = tok.fnum * 8 + tok.wt
    known = np.isin(tok.fnum, _KNOWN)
    if (known & ~np.isin(key, _READ_KEYS)).any():
        raise Fallback("a known top-level field with another wire type")
    top = _TopLevel()
    top.has_extra = bool((~known & ~np.isin(tok.fnum, _DROPPED)).any())
    for f, name in _SPAN_FIELDS.items():
        sel = key == f * 8 + WT_LEN
        setattr(top, name, np.stack((tok.start[sel], tok.end[sel]), axis=1))
    for f, name in _INT32_FIELDS.items():
        (hit,) = np.nonzero(key == f * 8 + WT_VARINT)
        if hit.size:
            setattr(top, name, signed(int(tok.value[hit[-1]]), 32))
    (hit,) = np.nonzero(key == 5 * 8 + WT_LEN)
    if hit.size:
        top.scenario_id = b[tok.start[hit[-1]] : tok.end[hit[-1]]].decode("utf-8")
    for i in np.flatnonzero(tok.fnum == 4).tolist():  # objects of interest: few, any layout
        if tok.wt[i] == WT_VARINT:
            top.objects_of_interest.append(signed(int(tok.value[i]), 32))
        else:
            vals = packed_varint_list(b, int(tok.start[i]), int(tok.end[i]))
            top.objects_of_interest.extend(signed(v, 32) for v in vals)
    top.timestamps = _timestamps(buf, tok, key)
    return top


def _timestamps(buf: np.ndarray, tok: wire.Tokens, key: np.ndarray) -> np.ndarray:
    """``timestamps_seconds`` (field 1): one double each or packed runs, not both."""
    single = np.flatnonzero(key == 1 * 8 + WT_I64)
    packed = np.flatnonzero(key == 1 * 8 + WT_LEN)
    if not packed.size:
        return gather(buf, tok.start[single], "<f8", (single.shape[0],))
    lens = tok.end[packed] - tok.start[packed]
    if single.size or (lens % 8).any():
        raise Fallback("mixed or ragged packed timestamps")
    idx = np.repeat(tok.start[packed], lens // 8) + 8 * (
        np.arange(int(lens.sum()) // 8) - np.repeat(np.cumsum(lens // 8) - lens // 8, lens // 8)
    )
    return gather(buf, idx, "<f8", (idx.shape[0],))


def _decode_tracks(buf: np.ndarray, span: _Spans, t: int) -> Tracks:
    """All tracks, each with exactly ``t`` states, by the compiled walker
    (:func:`womd_io.wire_jit.track_states`)."""
    n = span.shape[0]
    ids = np.zeros(n, np.int64)
    types = np.zeros(n, np.int8)
    f64 = np.zeros((len(F64_STATE), n * t), np.float64)
    f32 = np.zeros((len(F32_STATE), n * t), np.float32)
    valid = np.zeros(n * t, bool)
    present = np.zeros(n * t, np.uint16)
    status = wire_jit.track_states(
        buf, unaligned(buf, "<f8"), unaligned(buf, "<f4"), span[:, 0], span[:, 1], t,
        ids, types, f64, f32, valid, present,
    )  # fmt: skip
    if status != wire_jit.OK:
        raise Fallback("track layout outside the compiled walker")
    shape = (n, t)
    cols = {name: f64[k].reshape(shape) for k, name in enumerate(F64_STATE)}
    cols.update({name: f32[k].reshape(shape) for k, name in enumerate(F32_STATE)})
    return Tracks(
        object_id=ids,
        object_type=types,
        **cols,
        valid=valid.reshape(shape),
        present=present.reshape(shape),
    )


def _tracks_to_predict(b: bytes, ttp: _Spans) -> tuple[list[int], list[int]]:
    """(track index, difficulty) of every ``RequiredPrediction``."""
    k_idx, k_diff = [], []
    for a, z in ttp.tolist():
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


def _decode_signals(buf: np.ndarray, span: _Spans) -> SignalStates:
    """Lane states of all steps by the compiled walker (:func:`womd_io.wire_jit.lane_states`)."""
    d8 = unaligned(buf, "<f8")

    def walk(cap: int) -> tuple[int, tuple[np.ndarray, ...]]:
        step, lane = np.empty(cap, np.int32), np.empty(cap, np.int64)
        state, stop = np.empty(cap, np.int8), np.empty((3, cap), np.float64)
        status, r = wire_jit.lane_states(buf, d8, span[:, 0], span[:, 1], step, lane, state, stop)
        return status, (step[:r], lane[:r], state[:r], stop[:, :r])

    total = int((span[:, 1] - span[:, 0]).sum())  # a lane state takes two bytes; WOMD ~40
    step, lane, state, stop = wire_jit.run_sized(
        walk, total // 2 + 1, total // 16 + 64, "lane state layout outside the compiled walker"
    )
    r = step.shape[0]
    if r == 0:
        return SignalStates.empty()
    return SignalStates(
        step=step.copy(),
        lane_id=lane.copy(),
        state=state.copy(),
        stop_point=np.ascontiguousarray(stop.T),
    )
