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
from womd_io.wire import WT_LEN, WT_VARINT, Fallback, unaligned

__all__ = ["decode_features"]

_LANE = int(MapFeatureKind.LANE)
# MapFeature member field number (= kind code) -> field number of its points (0: no member)
_POINTS_FIELD = np.zeros(16, np.int64)
for _k, _f in POINTS_FIELD.items():
    _POINTS_FIELD[int(_k)] = _f
# LaneCenter fields left as tokens by the walker (map.proto): neighbours and boundaries;
# other field numbers are unknown fields, which upb keeps aside and the generic path ignores
_LINK_FIELDS = {11: "left_nb", 12: "right_nb", 13: "left_b", 14: "right_b"}
_NEIGHBOR_SPEC = ((1, "i64"), (2, "i32"), (3, "i32"), (4, "i32"), (5, "i32"))
_BOUNDARY_SPEC = ((1, "i32"), (2, "i32"), (3, "i64"), (4, 8))


def decode_features(buf: np.ndarray, span: np.ndarray) -> MapColumns:
    """Map features: ids, kinds, points, scalars and lane lists by the compiled walker
    (:func:`womd_io.wire_jit.map_features`); neighbours and boundary segments from the
    tokens it leaves, tokenized in turn, with a few numpy steps over all features (never one
    Python object per feature). ``span``: ``[F, 2]`` byte spans of the ``MapFeature``s."""
    nf = span.shape[0]
    d8 = unaligned(buf, "<f8")

    def walk(cap: int) -> tuple[int, tuple[_FeatureArrays, int, int]]:
        out = _FeatureArrays(nf, cap)
        status, n_pts, n_tok = wire_jit.map_features(
            buf, d8, span[:, 0], span[:, 1], _POINTS_FIELD, *out.arrays()
        )
        return status, (out, n_pts, n_tok)

    # a point, a token or a list value takes a byte or more; WOMD writes 29 per point
    nbytes = buf.shape[0]
    out, n_pts, n_tok = wire_jit.run_sized(
        walk, nbytes + 1, nbytes // 16 + 256, "map feature layout outside the compiled walker"
    )
    tok = wire.Tokens(*(c[:n_tok] for c in out.tokens))
    lane_tok = out.kinds[tok.msg] == _LANE
    fields = {name: np.flatnonzero(lane_tok & (tok.fnum == f)) for f, name in _LINK_FIELDS.items()}
    left_nb, right_nb, left_b, right_b = _lane_links(buf, tok, fields, nf)
    lists = [
        (offsets_of(out.list_counts[r]), out.lists[r, : out.n_list[r]].copy()) for r in range(3)
    ]
    return MapColumns.assemble(
        (
            out.ids,
            out.kinds.astype(np.int8),
            offsets_of(out.counts),
            out.pts[:, :n_pts].T,  # column-major [P, 3]: x, y, z contiguous
        ),
        (
            out.codes[0].astype(np.int8),
            out.speed,
            out.codes[1].astype(bool),
            out.codes[2].astype(np.int8),
        ),
        lists,
        (left_nb, right_nb),
        (left_b, right_b),
    )


class _FeatureArrays:
    """The output arrays of :func:`womd_io.wire_jit.map_features` for ``nf`` features and up
    to ``cap`` points, tokens and list values (fresh for every try)."""

    def __init__(self, nf: int, cap: int) -> None:
        self.ids = np.zeros(nf, np.int64)
        self.kinds = np.zeros(nf, np.int64)
        self.counts = np.zeros(nf, np.int64)
        self.pts = np.empty((3, cap), np.float64)
        self.speed = np.zeros(nf, np.float64)
        self.codes = np.zeros((3, nf), np.int64)  # lane type, interpolating, line type
        self.list_counts = np.zeros((3, nf), np.int64)  # entry, exit, stop-sign lanes
        self.lists = np.empty((3, cap), np.int64)
        self.n_list = np.zeros(3, np.int64)
        self.tokens = wire_jit.token_columns(cap)

    def arrays(self) -> tuple[np.ndarray, ...]:
        return (
            self.ids, self.kinds, self.counts, self.pts, self.speed, self.codes,
            self.list_counts, self.lists, self.n_list, *self.tokens,
        )  # fmt: skip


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
