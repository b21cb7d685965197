"""Fixed-layout records of the wire format, decoded many at once with numpy gathers.

WOMD writes its ~7,500 ``ObjectState`` and ~20,000 ``MapPoint`` sub-messages per scene in a
few byte layouts (one-byte tags, every field once, fixed64/fixed32 values). The records of
one layout are copied out as rows of a structured array (:func:`layout_rows`); the others
are read in lockstep, one field per numpy step (:func:`decode_fixed_records`). Runs of equal
records inside many messages are found by :func:`scan_runs`. Anything outside these
assumptions raises :class:`womd_io.wire.Fallback`.

Wire format: https://protobuf.dev/programming-guides/encoding/
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from womd_io.wire import WT_I32, WT_I64, WT_VARINT, Fallback

__all__ = [
    "scan_runs",
    "fixed_table",
    "decode_fixed_records",
    "RecordLayout",
    "record_layout",
    "layout_rows",
    "unaligned",
    "gather",
    "decode_points",
]


def scan_runs(
    buf: np.ndarray,
    p: np.ndarray,
    z: np.ndarray,
    tag: int | np.ndarray,
    other: Callable[[int, int], int] | None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Find the value starts of every ``tag`` record (a length-delimited field with a 1-byte
    tag and 1-byte length) in many messages ``buf[p[g]:z[g]]`` at once (``tag``: one for
    all messages or one per message).

    Consecutive records of equal length are found in one vectorized step per run: from a
    record of size ``S`` at ``q``, the candidates ``q + S*i`` are checked for the same tag and
    length byte until the first mismatch (exact, since each checked position is the start of a
    record when all before it matched). Another field is handed to ``other(g, pos) -> next
    pos`` (Python), or with ``other=None`` ends the scan of its message. Returns (group, value
    start) arrays sorted by group, then position, and ``[G]`` the offsets where each message's
    scan ended.
    """
    p = p.astype(np.int64).copy()
    z = z.astype(np.int64).copy()
    tags = np.broadcast_to(np.asarray(tag, np.int64), p.shape)
    stop = z.copy()
    last = buf.shape[0] - 1
    out_g: list[np.ndarray] = []
    out_s: list[np.ndarray] = []
    for _ in range(100_000):
        live = p < z
        need = np.flatnonzero(live & (buf[np.minimum(p, last)] != tags))
        while need.size:
            if other is None:
                stop[need] = p[need]
                z[need] = p[need]
            else:
                for g in need.tolist():
                    p[g] = other(g, int(p[g]))
            live = p < z
            need = np.flatnonzero(live & (buf[np.minimum(p, last)] != tags))
        act = np.flatnonzero(live)
        if act.size == 0:
            break
        q = p[act]
        ln = buf[q + 1].astype(np.int64)
        if (ln & 0x80).any():
            raise Fallback("sub-message longer than 127 bytes")
        size = ln + 2
        c = (z[act] - q) // size
        if (c < 1).any():
            raise Fallback("record overruns its message")
        tot = int(c.sum())
        first = np.cumsum(c) - c
        rep = np.repeat(np.arange(act.size), c)
        li = np.arange(tot) - first[rep]
        cand = q[rep] + size[rep] * li
        ok = (buf[cand] == tags[act][rep]) & (buf[cand + 1] == ln[rep])
        k = np.minimum.reduceat(np.where(ok, c[rep], li), first)
        keep = li < k[rep]
        out_g.append(act[rep[keep]])
        out_s.append(cand[keep] + 2)
        p[act] = q + size * k
    else:
        raise Fallback("too many runs")
    if not out_g:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), stop
    g_all = np.concatenate(out_g)
    s_all = np.concatenate(out_s)
    if len(out_g) > 1 and (g_all[1:] < g_all[:-1]).any():
        order = np.argsort(g_all, kind="stable")
        g_all, s_all = g_all[order], s_all[order]
    return g_all, s_all, stop


def fixed_table(spec: dict[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Lookup tables tag byte -> (field number or -1, byte width incl. tag) for
    single-byte-tag fields: ``spec`` maps field number -> wire type (I64, I32 or VARINT)."""
    fnum = np.full(256, -1, np.int64)
    width = np.zeros(256, np.int64)
    for f, wt in spec.items():
        tag = (f << 3) | wt
        assert tag < 0x80
        fnum[tag] = f
        width[tag] = {WT_I64: 9, WT_I32: 5, WT_VARINT: 2}[wt]
    return fnum, width


_POINT_TABLE = fixed_table({1: WT_I64, 2: WT_I64, 3: WT_I64})


def decode_fixed_records(
    buf: np.ndarray,
    starts: np.ndarray,
    ends: np.ndarray,
    table: tuple[np.ndarray, np.ndarray],
    nf: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Vectorized decode of many small messages whose fields are fixed64/fixed32/1-byte
    varints with 1-byte tags. Walks all records in lockstep, one field per iteration.

    Returns ``offsets`` ``[nf, R]`` (value start of the last occurrence of each field number,
    -1 when absent) and ``present`` ``[R]`` uint16 bitmask of the field numbers seen.
    """
    fnum_t, width_t = table
    r = starts.shape[0]
    offsets = np.full((nf, r), -1, np.int64)
    present = np.zeros(r, np.uint16)
    pos = starts.copy()
    # Canonical records (every field once, in field-number order, as protobuf serializers
    # write them) are decoded at fixed relative offsets in one step; the rest in lockstep.
    layout = [(int(t), int(fnum_t[t]), int(width_t[t])) for t in np.flatnonzero(fnum_t >= 0)]
    layout.sort(key=lambda x: x[1])
    widths = np.array([w for _, _, w in layout], np.int64)
    rel = np.cumsum(widths) - widths  # tag offsets inside a canonical record
    rows = np.flatnonzero((ends - starts) == int(widths.sum()))
    s = starts[rows]
    ok = (buf[s[:, None] + rel] == np.array([t for t, _, _ in layout], np.uint8)).all(axis=1)
    for k in np.flatnonzero(widths == 2).tolist():  # one-byte varints
        ok &= buf[s + int(rel[k]) + 1] < 0x80
    rows, s = rows[ok], s[ok]
    fields = np.array([f for _, f, _ in layout], np.int64)
    offsets[fields[:, None], rows] = s + (rel + 1)[:, None]
    present[rows] = sum(1 << f for _, f, _ in layout)
    pos[rows] = ends[rows]
    act = np.flatnonzero(pos < ends)
    for _ in range(64):
        if act.size == 0:
            break
        p = pos[act]
        tag = buf[p]
        f = fnum_t[tag]
        if (f < 0).any():
            raise Fallback("unexpected field in fixed-layout record")
        w = width_t[tag]
        vint = w == 2
        if vint.any() and (buf[p[vint] + 1] & 0x80).any():
            raise Fallback("multi-byte varint in fixed-layout record")
        offsets[f, act] = p + 1
        present[act] |= (np.uint16(1) << f.astype(np.uint16)).astype(np.uint16)
        pos[act] = p + w
        act = act[pos[act] < ends[act]]
    else:
        raise Fallback("too many fields in a record")
    if not np.array_equal(pos, ends):
        raise Fallback("record fields overrun the record")
    return offsets, present


@dataclass(frozen=True)
class RecordLayout:
    """One byte layout of a fixed-layout record (every field once, one-byte tags, in the
    given order): its length, tag positions and bytes, and a structured dtype of its values."""

    fields: tuple[int, ...]
    length: int
    tag_at: np.ndarray
    tags: np.ndarray
    varint_at: np.ndarray
    dtype: np.dtype
    present: int


def record_layout(
    fields: tuple[int, ...], wire_types: dict[int, int], kinds: dict[int, str]
) -> RecordLayout:
    """``kinds[f]``: numpy type of field ``f``'s value (``<f8``, ``<f4`` or ``u1`` for a
    one-byte varint)."""
    at, tags, vat, names, formats, offsets = [], [], [], [], [], []
    rel = 0
    for f in fields:
        wt = wire_types[f]
        at.append(rel)
        tags.append((f << 3) | wt)
        names.append(f"f{f}")
        formats.append(kinds[f])
        offsets.append(rel + 1)
        if wt == WT_VARINT:
            vat.append(rel + 1)
        rel += 1 + {WT_I64: 8, WT_I32: 4, WT_VARINT: 1}[wt]
    dt = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": rel})
    return RecordLayout(
        fields,
        rel,
        np.array(at),
        np.array(tags, np.uint8),
        np.array(vat, np.int64),
        dt,
        sum(1 << f for f in fields),
    )


_POINT_LAYOUT = record_layout(
    (1, 2, 3), dict.fromkeys((1, 2, 3), WT_I64), dict.fromkeys((1, 2, 3), "<f8")
)


def layout_rows(
    buf: np.ndarray, st: np.ndarray, lay: RecordLayout
) -> tuple[np.ndarray, np.ndarray]:
    """(indices into ``st``, ``[K]`` structured values) of the records that have layout ``lay``
    (``st``: value starts; a record's length byte precedes it)."""
    rows = np.flatnonzero(buf[st - 1] == lay.length)
    if not rows.size:
        return rows, np.zeros(0, lay.dtype)
    # one item of ``length`` raw bytes starting at every byte: a gather copies whole items
    items = np.ndarray(
        (max(buf.shape[0] - lay.length + 1, 0),), np.dtype((np.void, lay.length)), buf, 0, (1,)
    )
    raw = items[st[rows]].view(np.uint8).reshape(rows.shape[0], lay.length)
    ok = (raw[:, lay.tag_at] == lay.tags).all(axis=1)
    if lay.varint_at.size:
        ok &= (raw[:, lay.varint_at] < 0x80).all(axis=1)
    if not ok.all():
        rows, raw = rows[ok], raw[ok]
    return rows, raw.view(lay.dtype)[:, 0]


def unaligned(buf: np.ndarray, dtype: str) -> np.ndarray:
    """A view of ``buf`` as ``dtype`` values starting at every byte (stride 1, unaligned), so
    that ``view[offsets]`` gathers fixed-width values at arbitrary byte offsets."""
    dt = np.dtype(dtype)
    n = max(buf.shape[0] - dt.itemsize + 1, 0)
    return np.ndarray(shape=(n,), dtype=dt, buffer=buf, offset=0, strides=(1,))


def gather(buf: np.ndarray, off: np.ndarray, dtype: str, shape: tuple[int, ...]) -> np.ndarray:
    """Values of a fixed-width little-endian field at byte offsets ``off`` (-1: absent -> 0)."""
    view = unaligned(buf, dtype)
    native = np.dtype(dtype).newbyteorder("=")
    m = off >= 0
    if m.all():
        out = view[off].astype(native, copy=False)
    else:
        out = np.zeros(off.shape[0], native)
        out[m] = view[off[m]]
    return out.reshape(shape)


def decode_points(buf: np.ndarray, st: np.ndarray) -> np.ndarray:
    """``[P, 3]`` float64 MapPoints whose value starts are ``st`` (lengths precede them)."""
    if not st.size:
        return np.zeros((0, 3), np.float64)
    # canonical ``09 x 11 y 19 z`` records (27 bytes), as WOMD writes every point
    rows, rec = layout_rows(buf, st, _POINT_LAYOUT)
    if rows.shape[0] == st.shape[0]:
        out = np.empty((3, st.shape[0]), np.float64).T  # column-major: x, y, z contiguous
        for k in range(3):
            out[:, k] = rec[f"f{k + 1}"]
        return out
    en = st + buf[st - 1].astype(np.int64)
    off, _ = decode_fixed_records(buf, st, en, _POINT_TABLE, 4)
    return np.stack([gather(buf, off[k], "<f8", (st.shape[0],)) for k in (1, 2, 3)], axis=1)
