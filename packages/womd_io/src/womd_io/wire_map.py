"""The map features of a serialized scene, decoded at once into :class:`MapColumns`.

Part of the fast wire decoder (:mod:`womd_io.wire_decode`): the compiled walker
:func:`womd_io.wire_jit.map_features` reads every ``MapFeature`` (id, one-of member, points)
and emits the member's other fields as tokens; the columns (speed limits, types, lane lists,
neighbours and boundary segments) are gathered from the tokens with a few numpy steps over
all features, never one Python object per feature. A layout outside these assumptions
raises :class:`womd_io.wire.Fallback`.

Field numbers: ``womd_io/proto/map.proto`` (``waymo_open_dataset/protos/map.proto``).
"""

from __future__ import annotations

import numpy as np

from womd_io import wire, wire_jit
from womd_io.columns import MapColumns, NeighborColumns, offsets_of
from womd_io.proto_fields import POINTS_FIELD
from womd_io.scenario import MapFeatureKind
from womd_io.wire import WT_I64, WT_LEN, WT_VARINT, Fallback, unaligned

__all__ = ["decode_features"]

_KIND_BY_FIELD = {int(k): k for k in MapFeatureKind}
_LANE, _STOP = int(MapFeatureKind.LANE), int(MapFeatureKind.STOP_SIGN)
# MapFeature member field number (= kind code) -> field number of its points (0: no member)
_POINTS_FIELD = np.zeros(16, np.int64)
for _k, _f in POINTS_FIELD.items():
    _POINTS_FIELD[int(_k)] = _f
# LaneCenter field number -> what it holds (map.proto); other field numbers are unknown
# fields, which upb keeps aside and the generic path ignores, so the fast path ignores them
_LANE_FIELDS = {1: "speed", 2: "lane_type", 3: "interpolating", 9: "entry", 10: "exit",
                11: "left_nb", 12: "right_nb", 13: "left_b", 14: "right_b"}  # fmt: skip
_ENUM_MAX = {  # closed proto2 enums: a value outside them is an unknown field in upb
    "lane_type": 3,
    (int(MapFeatureKind.ROAD_LINE), 1): 8,
    (int(MapFeatureKind.ROAD_EDGE), 1): 2,
}
_NEIGHBOR_SPEC = ((1, "i64"), (2, "i32"), (3, "i32"), (4, "i32"), (5, "i32"))
_BOUNDARY_SPEC = ((1, "i32"), (2, "i32"), (3, "i64"), (4, 8))


def decode_features(buf: np.ndarray, span: np.ndarray) -> MapColumns:
    """Map features: ids, kinds, points and the tokens of every other member field by the
    compiled walker (:func:`womd_io.wire_jit.map_features`), then each column gathered from
    the tokens with a few numpy steps over all features (never one Python object per
    feature); neighbours and boundary segments are tokenized the same way."""
    nf = span.shape[0]
    ids = np.zeros(nf, np.int64)
    kinds = np.zeros(nf, np.int64)
    counts = np.zeros(nf, np.int64)
    nbytes = buf.shape[0]
    # a point or a token takes two bytes or more; WOMD writes 29 per point
    for cap in wire_jit.capacities(nbytes // 2 + 1, nbytes // 16 + 256):
        pts = np.empty((3, cap), np.float64)
        cols = wire_jit.token_columns(cap)
        status, n_pts, n_tok = wire_jit.map_features(
            buf, unaligned(buf, "<f8"), span[:, 0], span[:, 1], _POINTS_FIELD,
            ids, kinds, counts, pts, *cols,
        )  # fmt: skip
        if status != wire_jit.FULL:
            break
    if status != wire_jit.OK:
        raise Fallback("map feature layout outside the compiled walker")
    tok = wire.Tokens(*(c[:n_tok] for c in cols))
    pts = pts[:, :n_pts].T  # column-major [P, 3]: x, y, z contiguous
    kt = kinds[tok.msg]

    lane_tok = kt == _LANE
    fields = {name: np.flatnonzero(lane_tok & (tok.fnum == f)) for f, name in _LANE_FIELDS.items()}
    speed, lane_type, interp, line_type = _scalar_columns(buf, tok, fields, kt, nf)
    entry = _int64_lists(buf, tok, fields["entry"], nf)
    exit_ = _int64_lists(buf, tok, fields["exit"], nf)
    controlled = _int64_lists(buf, tok, np.flatnonzero((kt == _STOP) & (tok.fnum == 1)), nf)

    left_nb, right_nb, left_b, right_b = _lane_links(buf, tok, fields, nf)
    return MapColumns(
        ids=ids,
        kinds=kinds.astype(np.int8),
        point_offsets=offsets_of(counts),
        points=pts,
        lane_type=lane_type,
        speed_limit_mph=speed,
        interpolating=interp,
        line_type=line_type,
        entry_offsets=entry[0],
        entry_lanes=entry[1],
        exit_offsets=exit_[0],
        exit_lanes=exit_[1],
        controlled_offsets=controlled[0],
        controlled_lanes=controlled[1],
        left_neighbors=left_nb,
        right_neighbors=right_nb,
        left_boundary_offsets=left_b[0],
        left_boundaries=left_b[1],
        right_boundary_offsets=right_b[0],
        right_boundaries=right_b[1],
    )


def _scalar_columns(
    buf: np.ndarray, tok: wire.Tokens, fields: dict[str, np.ndarray], kt: np.ndarray, nf: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``[F]`` speed limit, lane type, interpolating and line type of every feature (0 where
    the feature has none; the last occurrence wins, as in upb). ``kt``: each token's kind."""
    speed = np.zeros(nf, np.float64)
    m, i = _last_per_message(tok, fields["speed"], WT_I64)
    speed[m] = unaligned(buf, "<f8")[tok.start[i]]
    lane_type = np.zeros(nf, np.int8)
    m, i = _last_per_message(tok, fields["lane_type"], WT_VARINT)
    lane_type[m] = _checked_enum(tok.value[i], _ENUM_MAX["lane_type"])
    interp = np.zeros(nf, bool)
    m, i = _last_per_message(tok, fields["interpolating"], WT_VARINT)
    interp[m] = tok.value[i] != 0
    line_type = np.zeros(nf, np.int8)
    for kind in (MapFeatureKind.ROAD_LINE, MapFeatureKind.ROAD_EDGE):
        sel = np.flatnonzero((kt == int(kind)) & (tok.fnum == 1))
        m, i = _last_per_message(tok, sel, WT_VARINT)
        line_type[m] = _checked_enum(tok.value[i], _ENUM_MAX[(int(kind), 1)])
    return speed, lane_type, interp, line_type


def _lane_links(
    buf: np.ndarray, tok: wire.Tokens, fields: dict[str, np.ndarray], nf: int
) -> tuple[NeighborColumns, NeighborColumns, tuple[np.ndarray, ...], tuple[np.ndarray, ...]]:
    """Left and right neighbours, left and right boundary segments (offsets, ``[M, 4]`` rows)
    of all lanes. Neighbours of both sides share one index space (left first); boundary
    segments another (lane left, lane right, then the neighbours' in neighbour order)."""
    nb_sel = [_sub_messages(tok, fields[s]) for s in ("left_nb", "right_nb")]
    nb_all = np.concatenate(nb_sel)
    ntok = wire_jit.message_tokens(buf, tok.start[nb_all], tok.end[nb_all])
    k = nb_all.shape[0]
    nb_rows = _scalar_rows(ntok, k, _NEIGHBOR_SPEC)
    nbb = _sub_messages(ntok, np.flatnonzero(ntok.fnum == 6))
    lb_sel = [_sub_messages(tok, fields[s]) for s in ("left_b", "right_b")]
    lb = np.concatenate(lb_sel)
    btok = wire_jit.message_tokens(
        buf,
        np.concatenate((tok.start[lb], ntok.start[nbb])),
        np.concatenate((tok.end[lb], ntok.end[nbb])),
    )
    b_rows = _scalar_rows(btok, lb.shape[0] + nbb.shape[0], _BOUNDARY_SPEC)
    n_left = lb_sel[0].shape[0]
    n_lane_b = lb.shape[0]
    nb_bcount = np.bincount(ntok.msg[nbb], minlength=k).astype(np.int64)
    k_left = nb_sel[0].shape[0]
    b_left = n_lane_b + int(nb_bcount[:k_left].sum())

    def side(s: int, lo: int, hi: int, blo: int, bhi: int) -> NeighborColumns:
        return NeighborColumns(
            offsets=offsets_of(np.bincount(tok.msg[nb_sel[s]], minlength=nf)),
            rows=nb_rows[lo:hi],
            boundary_offsets=offsets_of(nb_bcount[lo:hi]),
            boundary_rows=b_rows[blo:bhi],
        )

    def segments(s: int, lo: int, hi: int) -> tuple[np.ndarray, ...]:
        return offsets_of(np.bincount(tok.msg[lb_sel[s]], minlength=nf)), b_rows[lo:hi]

    return (
        side(0, 0, k_left, n_lane_b, b_left),
        side(1, k_left, k, b_left, b_rows.shape[0]),
        segments(0, 0, n_left),
        segments(1, n_left, n_lane_b),
    )


def _last_per_message(tok: wire.Tokens, sel: np.ndarray, wt: int) -> tuple[np.ndarray, np.ndarray]:
    """(message, token) of the last token of each message among ``sel`` (a scalar field:
    the last occurrence wins, as in upb); a wire type other than ``wt`` falls back."""
    if (tok.wt[sel] != wt).any():
        raise Fallback("unexpected wire type")
    m = tok.msg[sel]
    keep = np.ones(sel.shape[0], bool)
    keep[:-1] = m[:-1] != m[1:]
    return m[keep], sel[keep]


def _checked_enum(v: np.ndarray, hi: int) -> np.ndarray:
    if (v > np.uint64(hi)).any():
        raise Fallback("enum value out of range")
    return v.astype(np.int8)


def _sub_messages(tok: wire.Tokens, sel: np.ndarray) -> np.ndarray:
    """``sel`` (tokens of a repeated message field), checked to be length-delimited."""
    if (tok.wt[sel] != WT_LEN).any():
        raise Fallback("sub-message wire type")
    return sel


def _int64_lists(
    buf: np.ndarray, tok: wire.Tokens, sel: np.ndarray, n: int
) -> tuple[np.ndarray, np.ndarray]:
    """(offsets ``[n + 1]``, values int64) of a repeated int64 field whose tokens are ``sel``:
    unpacked (one varint each) and packed (LEN) occurrences, in order, as upb accepts both."""
    wt = tok.wt[sel]
    if not ((wt == WT_VARINT) | (wt == WT_LEN)).all():
        raise Fallback("repeated int64 wire type")
    packed = np.flatnonzero(wt == WT_LEN)
    pv, pc = wire.packed_varints(buf, tok.start[sel[packed]], tok.end[sel[packed]])
    cnt = np.ones(sel.shape[0], np.int64)
    cnt[packed] = pc
    first = np.cumsum(cnt) - cnt
    vals = np.zeros(int(cnt.sum()), np.uint64)
    single = np.flatnonzero(wt == WT_VARINT)
    vals[first[single]] = tok.value[sel[single]]
    if pv.size:
        inner = np.arange(pv.shape[0]) - np.repeat(np.cumsum(pc) - pc, pc)
        vals[np.repeat(first[packed], pc) + inner] = pv
    per = np.bincount(tok.msg[sel], weights=cnt, minlength=n).astype(np.int64)
    return offsets_of(per), vals.view(np.int64)


def _scalar_rows(tok: wire.Tokens, n: int, spec: tuple[tuple[int, object], ...]) -> np.ndarray:
    """``[n, len(spec)]`` int64 rows of varint scalar fields (absent: 0, last one wins);
    ``spec`` gives per column the field number and ``"i64"``, ``"i32"`` or an enum's maximum."""
    out = np.zeros((n, len(spec)), np.int64)
    for col, (f, conv) in enumerate(spec):
        m, i = _last_per_message(tok, np.flatnonzero(tok.fnum == f), WT_VARINT)
        v = tok.value[i]
        if conv == "i64":
            out[m, col] = v.view(np.int64)
        elif conv == "i32":
            out[m, col] = wire.as_int32(v)
        else:
            out[m, col] = _checked_enum(v, int(conv))  # type: ignore[call-overload]
    return out
