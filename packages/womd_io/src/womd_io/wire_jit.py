"""Compiled walkers of the protobuf wire format of a WOMD scene (track states, lane states,
map features, and any messages as tokens).

About 7,500 ``ObjectState`` and 20,000 ``MapPoint`` sub-messages make up nine tenths of a
serialized WOMD scene. Vectorized numpy readers of them spend their time in array passes
and per-call overhead (docs/benchmarks.md, "Conversion with compiled walkers"); a loop that
visits each byte once does the same work several times faster. The loops are compiled by
numba (``cache=True``: compiled once per installation, then loaded from numba's cache).

Every kernel returns a status: :data:`OK`; :data:`FULL` when an output array the caller sized
by a guess is too short (the caller retries at the bound, :func:`run_sized`); or
:data:`FALLBACK` for anything outside the layouts it reads exactly as upb does (an unexpected
field or wire type, a malformed or overlong varint, a field running past its message, a state
count other than the number of timestamps, several ``feature_data`` members, several
stop-sign positions, a closed enum value outside its range). The caller then raises
:class:`womd_io.wire.Fallback` and the reference decoder reads the scene, so results are
identical whichever path runs (tests compare them field by field). The buffer is always the
read-only ``np.frombuffer`` of the serialized bytes.

Wire format: https://protobuf.dev/programming-guides/encoding/ ; field numbers:
``womd_io/proto/scenario.proto`` and ``map.proto`` (see :mod:`womd_io.proto_fields`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, TypeVar

import numpy as np
from numba import njit, types

from womd_io.wire import Fallback, Tokens

_R = TypeVar("_R")

__all__ = [
    "OK",
    "FALLBACK",
    "FULL",
    "capacities",
    "run_sized",
    "track_states",
    "lane_states",
    "map_features",
    "walk_messages",
    "token_columns",
    "message_tokens",
]

OK, FALLBACK, FULL = 0, 1, 2  # FULL: an output array is too short (retry with the bound)
# argument types, declared so that the kernels are compiled (or loaded from numba's cache)
# when this module is imported, not inside the first decode
_BUF = types.Array(types.uint8, 1, "C", readonly=True)  # the serialized scene
_F8V = types.Array(types.float64, 1, "A", readonly=True)  # float64 at every byte offset
_F4V = types.Array(types.float32, 1, "A", readonly=True)
_IDX = types.int64[:]  # message starts / ends
_I64, _U64, _I32, _I8 = types.int64[::1], types.uint64[::1], types.int32[::1], types.int8[::1]
_TOKENS = (_I64, _I64, _I64, _I64, _I64, _U64)  # wire.Tokens columns


def _kernel(signature: Any) -> Callable[[Callable[..., Any]], Any]:
    """``njit(signature, cache=True)``: compiled when this module is imported, loaded from
    numba's cache after the first time (next to this file, else in ``NUMBA_CACHE_DIR`` or the
    user's cache folder); compiled anew in each process where no cache folder is writable."""

    def compile_kernel(fn: Callable[..., Any]) -> Any:
        try:
            return njit(signature, cache=True)(fn)
        except RuntimeError:  # numba: "cannot cache function ...: no locator available"
            return njit(signature)(fn)

    return compile_kernel


_WT_VARINT, _WT_I64, _WT_LEN, _WT_I32 = 0, 1, 2, 5
_M32 = np.uint64(0xFFFFFFFF)


@njit(inline="always")  # type: ignore[misc]
def _varint(buf: Any, p: Any, end: Any) -> tuple[Any, Any]:
    """(value, next offset) of the varint at ``p``; next is -1 when it is longer than 10
    bytes, carries bits beyond 64 or runs past ``end``."""
    v = np.uint64(0)
    for j in range(10):
        if p >= end:
            return np.uint64(0), -1
        c = buf[p]
        p += 1
        if j == 9 and c > 1:
            return np.uint64(0), -1
        v |= np.uint64(c & 0x7F) << np.uint64(7 * j)
        if c < 0x80:
            return v, p
    return np.uint64(0), -1


@njit(inline="always")  # type: ignore[misc]
def _skip(buf: Any, wt: Any, p: Any, end: Any) -> tuple[Any, Any, Any]:
    """(varint value, value start, value end) of a field of wire type ``wt`` whose value
    starts at ``p``; value end -1 for a malformed field or a group / reserved wire type."""
    if wt == _WT_VARINT:
        v, q = _varint(buf, p, end)
        return v, p, q
    if wt == _WT_I64:
        return np.uint64(0), p, p + 8 if p + 8 <= end else -1
    if wt == _WT_I32:
        return np.uint64(0), p, p + 4 if p + 4 <= end else -1
    if wt == _WT_LEN:
        n, q = _varint(buf, p, end)
        if q < 0 or n >= np.uint64(1 << 31) or q + np.int64(n) > end:
            return np.uint64(0), p, -1
        return np.uint64(0), q, q + np.int64(n)
    return np.uint64(0), p, -1


@njit(inline="always")  # type: ignore[misc]
def _field(buf: Any, p: Any, end: Any) -> tuple[Any, Any, Any, Any, Any]:
    """(field number, wire type, varint value, value start, value end) of the field whose key
    is at ``p``; value end -1 for a malformed field or field number 0."""
    key, p = _varint(buf, p, end)
    if p < 0 or key >> np.uint64(3) == 0:
        return np.int64(0), np.int64(0), np.uint64(0), np.int64(0), np.int64(-1)
    f, wt = np.int64(key >> np.uint64(3)), np.int64(key & np.uint64(7))
    v, a, q = _skip(buf, wt, p, end)
    return f, wt, v, np.int64(a), np.int64(q)


@_kernel(
    types.int64(
        _BUF, _F8V, _F4V, _IDX, _IDX, types.int64, _I64, _I8,
        types.float64[:, ::1], types.float32[:, ::1], types.boolean[::1], types.uint16[::1],
    ),
)  # fmt: skip
def track_states(
    buf: Any, d8: Any, d4: Any, ta: Any, tz: Any, t: int,
    ids: Any, otypes: Any, f64: Any, f32: Any, valid: Any, present: Any,
) -> int:  # fmt: skip
    """Decode the ``Track`` messages ``buf[ta[g]:tz[g]]`` (``[N]``), each with exactly ``t``
    states, into ``ids`` ``[N]`` (int32 ``id``, field 1), ``otypes`` ``[N]`` (closed enum
    ``object_type``, field 2, 0-4) and the states (field 3) as rows ``g * t + k``: ``f64``
    ``[3, N*T]`` center_x/y/z (fields 2-4), ``f32`` ``[6, N*T]`` length ... velocity_y (fields
    5-10), ``valid`` (field 11) and ``present`` (bit ``f`` set when field ``f`` was written).
    Absent fields keep the zeros the arrays come with; a repeated scalar's last value wins.
    ``d8`` / ``d4``: float64 / float32 views of ``buf`` starting at every byte."""
    for g in range(ta.shape[0]):
        p, z, k = ta[g], tz[g], 0
        while p < z:
            key = buf[p]
            p += 1
            if key == 0x08 or key == 0x10:
                v, p = _varint(buf, p, z)
                if p < 0:
                    return FALLBACK
                if key == 0x08:
                    ids[g] = np.int64(np.int32(np.uint32(v & _M32)))
                elif v > 4:  # a closed enum value outside it is an unknown field in upb
                    return FALLBACK
                else:
                    otypes[g] = np.int8(v)
            elif key == 0x1A:
                n, p = _varint(buf, p, z)
                if p < 0 or k >= t or p + np.int64(n) > z:
                    return FALLBACK
                e = p + np.int64(n)
                r = g * t + k
                k += 1
                bits = 0
                while p < e:
                    tag = buf[p]
                    p += 1
                    f = tag >> 3
                    if tag & 7 == _WT_I64 and 2 <= f <= 4 and p + 8 <= e:
                        f64[f - 2, r] = d8[p]
                        p += 8
                    elif tag & 7 == _WT_I32 and 5 <= f <= 10 and p + 4 <= e:
                        f32[f - 5, r] = d4[p]
                        p += 4
                    elif tag == 0x58:  # valid (11), a bool varint
                        v, p = _varint(buf, p, e)
                        if p < 0:
                            return FALLBACK
                        valid[r] = v != 0
                    else:
                        return FALLBACK
                    bits |= 1 << f
                present[r] = bits
            else:
                return FALLBACK
        if k != t or p != z:
            return FALLBACK
    return OK


@njit(inline="always")  # type: ignore[misc]
def _map_point(buf: Any, d8: Any, q: Any, e: Any, pts: Any, n: Any) -> bool:
    """Decode the MapPoint ``buf[q:e]`` (x, y, z doubles with one-byte tags, fields 1-3,
    absent 0, the last value wins) into ``pts[:, n]``; False for any other field."""
    x, y, w = 0.0, 0.0, 0.0
    while q < e:
        tag = buf[q]
        if q + 9 > e or not (tag == 0x09 or tag == 0x11 or tag == 0x19):
            return False
        if tag == 0x09:
            x = d8[q + 1]
        elif tag == 0x11:
            y = d8[q + 1]
        else:
            w = d8[q + 1]
        q += 9
    pts[0, n], pts[1, n], pts[2, n] = x, y, w
    return True


@_kernel(
    types.UniTuple(types.int64, 2)(_BUF, _F8V, _IDX, _IDX, _I32, _I64, _I8, types.float64[:, ::1]),
)
def lane_states(
    buf: Any, d8: Any, da: Any, dz: Any, step: Any, lane: Any, state: Any, stop: Any
) -> tuple[int, int]:
    """The ``TrafficSignalLaneState`` messages (field 1) of the ``DynamicMapState`` messages
    ``buf[da[s]:dz[s]]``, in order: ``step`` (index ``s``), ``lane`` (int64, field 1),
    ``state`` (closed enum 0-8, field 2) and ``stop`` ``[3, R]`` (the MapPoint of field 3,
    absent 0). Returns (status, lane states)."""
    r = 0
    for s in range(da.shape[0]):
        p, z = da[s], dz[s]
        while p < z:
            if buf[p] != 0x0A:
                return FALLBACK, 0
            n, p = _varint(buf, p + 1, z)
            if p < 0 or p + np.int64(n) > z:
                return FALLBACK, 0
            e = p + np.int64(n)
            if r >= lane.shape[0]:
                return FULL, 0
            seen = False
            lane[r], state[r], step[r] = 0, 0, s
            stop[0, r], stop[1, r], stop[2, r] = 0.0, 0.0, 0.0
            while p < e:
                key = buf[p]
                if key == 0x08 or key == 0x10:
                    v, p = _varint(buf, p + 1, e)
                    if p < 0 or (key == 0x10 and v > 8):
                        return FALLBACK, 0
                    if key == 0x08:
                        lane[r] = np.int64(v)
                    else:
                        state[r] = np.int8(v)
                elif key == 0x1A:  # stop_point: a second one would be merged by upb
                    n, q = _varint(buf, p + 1, e)
                    if q < 0 or q + np.int64(n) > e or seen:
                        return FALLBACK, 0
                    p, seen = q + np.int64(n), True
                    if not _map_point(buf, d8, q, p, stop, r):
                        return FALLBACK, 0
                else:
                    return FALLBACK, 0
            r += 1
    return OK, r


# (kind, field number) -> what the feature walker does with it: a scalar into ``codes`` row
# 0-2 (lane type, interpolating, line type), the speed limit, or a list into ``lists`` row 0-2
# (entry lanes, exit lanes, controlled lanes); map.proto field numbers
_LANE, _ROAD_LINE, _ROAD_EDGE, _STOP_SIGN = 3, 4, 5, 7
_LANE_TYPE_MAX, _ROAD_LINE_MAX, _ROAD_EDGE_MAX = 3, 8, 2  # closed enums (map.proto)


@njit(inline="always")  # type: ignore[misc]
def _list_row(kind: Any, f: Any) -> Any:
    """Row of ``lists`` for a repeated int64 member field, -1 for other fields."""
    if kind == _LANE and (f == 9 or f == 10):
        return f - 9
    if kind == _STOP_SIGN and f == 1:
        return 2
    return -1


@njit(inline="always")  # type: ignore[misc]
def _scalar_field(
    d8: Any, kind: Any, f: Any, wt: Any, v: Any, a: Any, i: Any, speed: Any, codes: Any
) -> Any:
    """Store a scalar member field (the last one wins); 1 done, 0 not a scalar, -1 fallback
    (a wrong wire type or a closed enum value outside it, an unknown field in upb)."""
    if kind == _LANE and f == 1:
        if wt != _WT_I64:
            return -1
        speed[i] = d8[a]
        return 1
    if kind == _LANE and (f == 2 or f == 3):
        if wt != _WT_VARINT or (f == 2 and v > _LANE_TYPE_MAX):
            return -1
        codes[f - 2, i] = np.int64(v) if f == 2 else np.int64(v != 0)
        return 1
    if (kind == _ROAD_LINE or kind == _ROAD_EDGE) and f == 1:
        hi = _ROAD_LINE_MAX if kind == _ROAD_LINE else _ROAD_EDGE_MAX
        if wt != _WT_VARINT or v > hi:
            return -1
        codes[2, i] = np.int64(v)
        return 1
    return 0


@njit(inline="always")  # type: ignore[misc]
def _list_values(
    buf: Any, wt: Any, v: Any, a: Any, e: Any, row: Any, lists: Any, n_list: Any
) -> Any:
    """Append a repeated int64 field (one varint, or a packed run ``buf[a:e]``) to
    ``lists[row]``; 1 done, 0 the row is full, -1 fallback."""
    if wt == _WT_VARINT:
        if n_list[row] >= lists.shape[1]:
            return 0
        lists[row, n_list[row]] = np.int64(v)
        n_list[row] += 1
        return 1
    if wt != _WT_LEN:
        return -1
    q = a
    while q < e:
        x, q = _varint(buf, q, e)
        if q < 0:
            return -1  # a packed run ending inside a varint
        if n_list[row] >= lists.shape[1]:
            return 0
        lists[row, n_list[row]] = np.int64(x)
        n_list[row] += 1
    return 1


@_kernel(
    types.UniTuple(types.int64, 3)(
        _BUF, _F8V, _IDX, _IDX, _IDX, _I64, _I64, _I64, types.float64[:, ::1],
        types.float64[::1], types.int64[:, ::1], types.int64[:, ::1], types.int64[:, ::1],
        _I64, *_TOKENS,
    ),
)  # fmt: skip
def map_features(
    buf: Any, d8: Any, fa: Any, fz: Any, points_field: Any,
    ids: Any, kinds: Any, counts: Any, pts: Any,
    speed: Any, codes: Any, list_counts: Any, lists: Any, n_list: Any,
    t_msg: Any, t_fnum: Any, t_wt: Any, t_start: Any, t_end: Any, t_val: Any,
) -> tuple[int, int, int]:  # fmt: skip
    """Decode the ``MapFeature`` messages ``buf[fa[i]:fz[i]]`` (``[F]``): ``ids`` (field 1),
    ``kinds`` (the field number of the one ``feature_data`` member present: those with
    ``points_field[kind] > 0``), ``counts`` (points per feature) and the points themselves,
    ``pts`` ``[3, P]`` (MapPoint x, y, z: fields 1-3, absent 0), in wire order.

    The member's scalars go to ``speed`` ``[F]`` (lane speed limit) and ``codes`` ``[3, F]``
    (lane type, interpolating, road line / edge type; zeros where absent), its int64 lists to
    ``lists`` ``[3, cap]`` (entry lanes, exit lanes, stop-sign lanes; ``n_list`` ``[3]``
    values each, ``list_counts`` ``[3, F]`` per feature). Every other member field is
    emitted as a token (feature, field number, wire type, value start, value end, varint
    value) in wire order, for the neighbour and boundary readers of :mod:`womd_io.wire_map`.
    Returns (status, points, tokens). Fields of a ``MapFeature`` other than its id and
    members are unknown fields, which upb keeps aside and the reference decoder ignores."""
    np_, nt = 0, 0
    for i in range(fa.shape[0]):
        p, z = fa[i], fz[i]
        kind: Any = 0
        sa: Any = 0
        sz: Any = 0
        while p < z:
            f, wt, v, a, p = _field(buf, p, z)
            if p < 0:
                return FALLBACK, 0, 0
            is_member = f < points_field.shape[0] and points_field[f] > 0
            if f == 1 and wt == _WT_VARINT:
                ids[i] = np.int64(v)
            elif is_member and wt == _WT_LEN and kind == 0:
                kind, sa, sz = f, a, p
            elif f == 1 or is_member:
                return FALLBACK, 0, 0  # a wrong wire type, or several members (upb merges)
        if kind == 0:
            return FALLBACK, 0, 0
        kinds[i] = kind
        pf = points_field[kind]
        single = kind == _STOP_SIGN  # a stop sign's position is one MapPoint, not a list
        p, c = sa, 0
        while p < sz:
            f, wt, v, a, p = _field(buf, p, sz)
            if p < 0:
                return FALLBACK, 0, 0
            row = _list_row(kind, f)
            if f == pf:
                if wt != _WT_LEN or (single and c > 0):
                    return FALLBACK, 0, 0
                if np_ >= pts.shape[1]:
                    return FULL, 0, 0
                if not _map_point(buf, d8, a, p, pts, np_):
                    return FALLBACK, 0, 0
                np_ += 1
                c += 1
            elif row >= 0:
                before = n_list[row]
                done = _list_values(buf, wt, v, a, p, row, lists, n_list)
                if done <= 0:
                    return (FULL if done == 0 else FALLBACK), 0, 0
                list_counts[row, i] += n_list[row] - before
            else:
                done = _scalar_field(d8, kind, f, wt, v, a, i, speed, codes)
                if done < 0:
                    return FALLBACK, 0, 0
                if done == 0:
                    if nt >= t_msg.shape[0]:
                        return FULL, 0, 0
                    t_msg[nt], t_fnum[nt], t_wt[nt] = i, f, wt
                    t_start[nt], t_end[nt], t_val[nt] = a, p, v
                    nt += 1
        counts[i] = c
    return OK, np_, nt


@_kernel(types.UniTuple(types.int64, 2)(_BUF, _IDX, _IDX, *_TOKENS))
def walk_messages(
    buf: Any, starts: Any, ends: Any,
    t_msg: Any, t_fnum: Any, t_wt: Any, t_start: Any, t_end: Any, t_val: Any,
) -> tuple[int, int]:  # fmt: skip
    """Every field of the messages ``buf[starts[m]:ends[m]]`` as tokens (message index,
    field number, wire type, value start, value end, varint value), in message then wire
    order (what :class:`womd_io.wire.Tokens` holds). Returns (status, tokens)."""
    nt = 0
    for m in range(starts.shape[0]):
        p, z = starts[m], ends[m]
        while p < z:
            f, wt, v, a, p = _field(buf, p, z)
            if p < 0:
                return FALLBACK, 0
            if nt >= t_msg.shape[0]:
                return FULL, 0
            t_msg[nt], t_fnum[nt], t_wt[nt] = m, f, wt
            t_start[nt], t_end[nt], t_val[nt] = a, p, v
            nt += 1
    return OK, nt


def capacities(bound: int, guess: int) -> tuple[int, ...]:
    """Output sizes to try: ``guess``, which fits WOMD scenes, then ``bound``, which fits any
    input. Small first because numpy backs arrays of 4 MiB and more with 2 MiB huge pages,
    and zeroing one per output column costs more than the walk itself."""
    return (guess, bound) if guess < bound else (bound,)


def run_sized(walk: Callable[[int], tuple[int, _R]], bound: int, guess: int, what: str) -> _R:
    """``walk(cap)`` (allocate outputs for ``cap`` entries, run a kernel, return its status
    and the outputs) at each of :func:`capacities`, until it is not :data:`FULL`; the outputs,
    or :class:`womd_io.wire.Fallback` (``what``) when the kernel gave up."""
    for cap in capacities(bound, guess):
        status, out = walk(cap)
        if status != FULL:
            break
    if status != OK:
        raise Fallback(what)
    return out


def token_columns(cap: int) -> tuple[np.ndarray, ...]:
    """Empty columns of :class:`womd_io.wire.Tokens` (message, field, wire type, start, end,
    value) for up to ``cap`` tokens, for the walkers to fill."""
    return tuple(np.empty(cap, np.int64) for _ in range(5)) + (np.empty(cap, np.uint64),)


def message_tokens(buf: np.ndarray, starts: np.ndarray, ends: np.ndarray) -> Tokens:
    """Every field of the messages ``buf[starts[m]:ends[m]]`` (``[M]``) as
    :class:`womd_io.wire.Tokens`, by :func:`walk_messages`; raises
    :class:`womd_io.wire.Fallback` on a malformed field."""

    def walk(cap: int) -> tuple[int, Tokens]:
        cols = token_columns(cap)
        status, n = walk_messages(buf, starts, ends, *cols)
        return status, Tokens(*(c[:n] for c in cols))

    total = int((ends - starts).sum())  # a field takes two bytes or more
    return run_sized(
        walk, total // 2 + 1, total // 64 + 256, "a field is malformed or runs past its message"
    )
