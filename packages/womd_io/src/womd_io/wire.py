"""Vectorized reading of the protobuf wire format: many small messages at once.

The fast decoder (:mod:`womd_io.wire_decode`, :mod:`womd_io.wire_map`) hands these functions the byte ranges of thousands of
sub-messages of one serialized scene (lanes, neighbours, boundary segments) and gets back
numpy arrays, one entry per field, instead of walking the bytes in Python. Every message is
read field by field in lockstep: iteration ``k`` decodes the ``k``-th field of every message
that still has one, so the number of numpy steps is the largest field count of a message, not
the number of fields.

Anything these readers do not handle exactly as upb does (field number 0, group or reserved
wire types, a varint longer than 10 bytes or one whose 10th byte carries bits beyond 64, a
length running past its message) raises :class:`Fallback`; the decoder then takes the
generic upb path for the whole scene, so results stay identical.

The scalar readers at the end (:func:`read_varint`, :func:`message_fields`,
:func:`field_spans`, ...) walk one message in Python: for the top-level fields of a scene and
the rare layouts the vectorized readers leave aside.

Wire format: https://protobuf.dev/programming-guides/encoding/
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "Fallback",
    "WT_VARINT",
    "WT_I64",
    "WT_LEN",
    "WT_I32",
    "Tokens",
    "varints_at",
    "tokenize",
    "packed_varints",
    "as_int32",
    "ByteRegions",
    "read_varint",
    "message_fields",
    "field_spans",
    "packed_varint_list",
    "signed",
    "closed_enum",
]

WT_VARINT, WT_I64, WT_LEN, WT_I32 = 0, 1, 2, 5
_U64_7F = np.uint64(0x7F)


class Fallback(Exception):
    """The fast path met something outside its assumptions; use the generic path."""


def varints_at(buf: np.ndarray, pos: np.ndarray, end: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Decode the varints starting at byte offsets ``pos`` (``[K]`` int64), each of which must
    end by ``end`` (``[K]``). Returns (values ``[K]`` uint64, next offsets ``[K]`` int64)."""
    last = buf.shape[0] - 1
    first = buf[np.minimum(pos, last)]
    if not (first & 0x80).any():  # the usual case: one byte each
        nxt = pos + 1
        if (nxt > end).any():
            raise Fallback("varint runs past its message")
        return first.astype(np.uint64), nxt
    val = (first & 0x7F).astype(np.uint64)
    size = np.ones(pos.shape[0], np.int64)
    cont = first >= 0x80
    for j in range(1, 10):
        idx = np.flatnonzero(cont)
        if not idx.size:
            break
        byte = buf[np.minimum(pos[idx] + j, last)]
        if j == 9 and (byte > 1).any():
            raise Fallback("varint with bits beyond 64")
        val[idx] |= (byte.astype(np.uint64) & _U64_7F) << np.uint64(7 * j)
        size[idx] += 1
        cont[idx] = byte >= 0x80
    if cont.any():
        raise Fallback("varint longer than 10 bytes")
    nxt = pos + size
    if (nxt > end).any():
        raise Fallback("varint runs past its message")
    return val, nxt


def as_int32(v: np.ndarray) -> np.ndarray:
    """Varint values read as ``int32`` (protobuf keeps the low 32 bits), as int64."""
    return (v & np.uint64(0xFFFFFFFF)).astype(np.uint32).view(np.int32).astype(np.int64)


@dataclass(frozen=True)
class Tokens:
    """The fields of many messages, ``K`` entries sorted by message, then position.

    ``msg`` index of the message; ``fnum`` field number; ``wt`` wire type; ``start``/``end``
    the value's bytes (for a varint: its encoded bytes; for a LEN field: the payload);
    ``value`` the decoded varint (uint64, 0 for other wire types).
    """

    msg: np.ndarray
    fnum: np.ndarray
    wt: np.ndarray
    start: np.ndarray
    end: np.ndarray
    value: np.ndarray

    def select(self, mask: np.ndarray) -> Tokens:
        return Tokens(
            self.msg[mask],
            self.fnum[mask],
            self.wt[mask],
            self.start[mask],
            self.end[mask],
            self.value[mask],
        )


def _empty_tokens() -> Tokens:
    z = np.zeros(0, np.int64)
    return Tokens(z, z, z, z, z, np.zeros(0, np.uint64))


def tokenize(
    buf: np.ndarray,
    starts: np.ndarray,
    ends: np.ndarray,
    stop_tag: np.ndarray | None = None,
) -> tuple[Tokens, np.ndarray]:
    """All fields of the messages ``buf[starts[m]:ends[m]]``, read in lockstep.

    With ``stop_tag`` (``[M]`` one-byte tags) message ``m`` stops before its first field whose
    first key byte is ``stop_tag[m]``. Returns the tokens and ``[M]`` stop offsets (``ends``
    without ``stop_tag``).
    """
    pos = starts.astype(np.int64).copy()
    ends = ends.astype(np.int64)
    act = np.flatnonzero(pos < ends)
    if stop_tag is not None:
        act = act[buf[pos[act]] != stop_tag[act]]
    parts: list[tuple[np.ndarray, ...]] = []
    for _ in range(1 << 20):
        if not act.size:
            break
        p, e = pos[act], ends[act]
        key, q = varints_at(buf, p, e)
        key = key.astype(np.int64)
        fnum, wt = key >> 3, key & 7
        if (fnum == 0).any():
            raise Fallback("field number 0")
        a = q
        z = q.copy()
        val = np.zeros(act.shape[0], np.uint64)
        for w, width in ((WT_I64, 8), (WT_I32, 4)):
            m = wt == w
            z[m] += width
        m = np.flatnonzero(wt == WT_VARINT)
        if m.size:
            val[m], z[m] = varints_at(buf, q[m], e[m])
        m = np.flatnonzero(wt == WT_LEN)
        if m.size:
            ln, a_len = varints_at(buf, q[m], e[m])
            if (ln >= np.uint64(1 << 31)).any():
                raise Fallback("length field too long")
            a = a.copy()
            a[m] = a_len
            z[m] = a_len + ln.astype(np.int64)
        if not np.isin(wt, (WT_VARINT, WT_I64, WT_LEN, WT_I32)).all():
            raise Fallback("group or reserved wire type")
        if (z > e).any():
            raise Fallback("field runs past its message")
        parts.append((act, fnum, wt, a, z, val))
        pos[act] = z
        act = act[z < e]
        if stop_tag is not None and act.size:
            act = act[buf[pos[act]] != stop_tag[act]]
    else:  # pragma: no cover - 2**20 fields in one message
        raise Fallback("too many fields")
    if not parts:
        return _empty_tokens(), pos
    cols = [np.concatenate(c) for c in zip(*parts, strict=True)]
    order = np.lexsort((cols[3], cols[0]))
    msg, fnum, wt, a, z, val = (c[order] for c in cols)
    return Tokens(msg, fnum, wt, a, z, val), pos


def packed_varints(
    buf: np.ndarray, starts: np.ndarray, ends: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The varints packed in the byte ranges ``[starts[r], ends[r])``, in order.

    Returns (values ``[V]`` uint64, ``[R]`` int64 count per range). Each varint ends at a byte
    below 0x80, so all of them are found in one pass over the bytes.
    """
    r = starts.shape[0]
    lens = ends - starts
    total = int(lens.sum()) if r else 0
    if total == 0:
        return np.zeros(0, np.uint64), np.zeros(r, np.int64)
    rng = np.repeat(np.arange(r), lens)
    first = np.cumsum(lens) - lens
    idx = np.arange(total) - np.repeat(first, lens) + np.repeat(starts, lens)
    byte = buf[idx]
    term = byte < 0x80
    ends_at = np.flatnonzero(term)
    # the last byte of every non-empty range must end a varint
    nz = np.flatnonzero(lens > 0)
    if not term[first[nz] + lens[nz] - 1].all():
        raise Fallback("packed varints overrun their field")
    begins = np.concatenate(([0], ends_at[:-1] + 1))
    size = ends_at - begins + 1
    if (size > 10).any():
        raise Fallback("varint longer than 10 bytes")
    # position of each byte inside its varint
    vid = np.repeat(np.arange(ends_at.shape[0]), size)
    j = np.arange(total) - begins[vid]
    if ((size == 10) & (byte[ends_at] > 1)).any():
        raise Fallback("varint with bits beyond 64")
    parts = (byte.astype(np.uint64) & _U64_7F) << (7 * j).astype(np.uint64)
    vals = np.bitwise_or.reduceat(parts, begins)
    counts = np.bincount(rng[ends_at], minlength=r).astype(np.int64)
    return vals, counts


_BIG = np.int64(1 << 40)  # size of a field the byte tables cannot read: runs past any message
# per one-byte key: fixed size (I64 9, I32 5, else 0; _BIG for keys we do not read: field
# number 0, groups, reserved wire types, a first key byte >= 0x80), varint?, length-delimited?
_KEY_FIXED = np.full(256, _BIG, np.int64)
_KEY_VARINT = np.zeros(256, np.int64)
_KEY_LEN = np.zeros(256, np.int64)
for _key in range(8, 128):
    _wt = _key & 7
    if _wt in (WT_I64, WT_I32):
        _KEY_FIXED[_key] = 9 if _wt == WT_I64 else 5
    elif _wt in (WT_VARINT, WT_LEN):
        _KEY_FIXED[_key] = 0
        (_KEY_VARINT if _wt == WT_VARINT else _KEY_LEN)[_key] = 1


class ByteRegions:
    """Field sizes at every byte of some byte ranges of a buffer, so that the fields of many
    messages inside those ranges are found by following ``start + size`` chains (a few numpy
    steps per field of the longest message, whatever the number of messages).

    ``size[i]`` is the size of the field that would start at byte ``i``, read as a one-byte
    key and its value (a varint of any length, 8 or 4 bytes, or a length of up to 3 bytes and
    the payload); unreadable keys get a size that runs past every message (fallback). Ranges
    must be disjoint and in increasing order.
    """

    def __init__(self, buf: np.ndarray, starts: np.ndarray, ends: np.ndarray) -> None:
        lens = np.maximum(ends - starts, 0).astype(np.int64)
        base = np.cumsum(lens) - lens
        total = int(lens.sum())
        self.buf = buf
        self.shift = base - starts  # local index = global offset + shift[range]
        pos = np.arange(total, dtype=np.int64) - np.repeat(self.shift, lens)
        last = buf.shape[0] - 1
        if total and int(pos[-1]) + 3 <= last:  # ranges ascend: no byte read past the end
            b = [buf[pos + j].astype(np.int64) for j in range(4)]
        else:
            b = [buf[np.minimum(pos + j, last)].astype(np.int64) for j in range(4)]
        self.key = b[0]
        self.pos = pos
        # global offset just past the varint starting one byte after each position
        term = np.where(b[0] < 0x80, np.arange(total, dtype=np.int64), total)
        nxt = np.minimum.accumulate(term[::-1])[::-1]  # next terminator at or after i
        nxt1 = np.append(nxt[1:], total)[:total]
        glob = np.append(pos, _BIG)  # global offset of a local index (total: none)
        self.vend = glob[nxt1] + 1
        n = self.vend - pos - 1  # bytes of that varint
        length = (b[1] & 0x7F) + ((b[2] & 0x7F) << 7) * (n >= 2) + ((b[3] & 0x7F) << 14) * (n >= 3)
        length = np.where(n <= 3, length, _BIG)
        self.length = length
        k = self.key
        self.size = (
            _KEY_FIXED[k] + _KEY_VARINT[k] * (self.vend - pos) + _KEY_LEN[k] * (1 + n + length)
        )

    def fields(
        self,
        region: np.ndarray,
        starts: np.ndarray,
        ends: np.ndarray,
        stop_tag: np.ndarray | None = None,
        decode_ends: np.ndarray | None = None,
    ) -> tuple[Tokens, np.ndarray]:
        """Like :func:`tokenize` for messages ``[starts[m], ends[m])`` lying in range
        ``region[m]``. Returns the tokens and the ``[M]`` stop offsets.

        With ``stop_tag``, a field that runs past ``ends`` is not an error: its message's stop
        offset is then beyond ``ends`` (the caller decides), and varint values are read up
        to ``decode_ends`` (default ``ends``)."""
        pos = starts.astype(np.int64).copy()
        sh = self.shift[region]
        act = np.flatnonzero(pos < ends)
        if stop_tag is not None:
            act = act[self.key[pos[act] + sh[act]] != stop_tag[act]]
        msgs: list[np.ndarray] = []
        locs: list[np.ndarray] = []
        while act.size:
            loc = pos[act] + sh[act]
            msgs.append(act)
            locs.append(loc)
            z = pos[act] + self.size[loc]
            pos[act] = z
            act = act[z < ends[act]]
            if stop_tag is not None and act.size:
                act = act[self.key[pos[act] + sh[act]] != stop_tag[act]]
        if stop_tag is None and not np.array_equal(pos, np.maximum(ends, starts)):
            raise Fallback("field runs past its message")
        if not msgs:
            return _empty_tokens(), pos
        msg = np.concatenate(msgs)
        loc = np.concatenate(locs)
        if len(msgs) > 1:
            order = np.lexsort((loc, msg))
            msg, loc = msg[order], loc[order]
        return self._decode(msg, loc, (ends if decode_ends is None else decode_ends)[msg]), pos

    def _decode(self, msg: np.ndarray, loc: np.ndarray, end: np.ndarray) -> Tokens:
        key = self.key[loc]
        wt = key & 7
        start = self.pos[loc] + 1
        stop = start.copy()
        stop[wt == WT_I64] += 8
        stop[wt == WT_I32] += 4
        value = np.zeros(loc.shape[0], np.uint64)
        v = np.flatnonzero(wt == WT_VARINT)
        if v.size:
            value[v], stop[v] = varints_at(self.buf, start[v], end[v])
        m = np.flatnonzero(wt == WT_LEN)
        start[m] = self.vend[loc[m]]
        stop[m] = start[m] + self.length[loc[m]]
        return Tokens(msg, key >> 3, wt, start, stop, value)


# --------------------------------------------------------------------------------------
# scalar readers: one message at a time, in Python
# --------------------------------------------------------------------------------------


def read_varint(b: bytes, p: int) -> tuple[int, int]:
    """Decode a varint at ``p``; returns (value, next position)."""
    c = b[p]
    if c < 0x80:
        return c, p + 1
    result = c & 0x7F
    shift = 7
    p += 1
    while True:
        c = b[p]
        p += 1
        result |= (c & 0x7F) << shift
        if c < 0x80:
            return result, p
        shift += 7
        if shift > 63:
            raise Fallback("varint too long")


def message_fields(b: bytes, p: int, e: int) -> list[tuple[int, int, int, int]]:
    """All fields of the message ``b[p:e]`` as (number, wire type, value start, value end);
    for varints the 4th item is the decoded value instead of an end."""
    out = []
    while p < e:
        key = b[p]
        if key < 0x80:
            p += 1
        else:
            key, p = read_varint(b, p)
        fnum, wt = key >> 3, key & 7
        if wt == WT_LEN:
            n = b[p]
            if n < 0x80:
                p += 1
            else:
                n, p = read_varint(b, p)
            out.append((fnum, wt, p, p + n))
            p += n
        elif wt == WT_VARINT:
            v, p = read_varint(b, p)
            out.append((fnum, wt, p, v))
        elif wt == WT_I64:
            out.append((fnum, wt, p, p + 8))
            p += 8
        elif wt == WT_I32:
            out.append((fnum, wt, p, p + 4))
            p += 4
        else:
            raise Fallback(f"wire type {wt}")
    if p != e:
        raise Fallback("message overruns its length")
    return out


def field_spans(b: bytes) -> list[tuple[int, int, int]]:
    """Top-level fields of ``b`` as (field number, tag start, field end); raises on bad wire."""
    out = []
    p, e = 0, len(b)
    while p < e:
        start = p
        key, p = read_varint(b, p)
        wt = key & 7
        if wt == WT_VARINT:
            _v, p = read_varint(b, p)
        elif wt == WT_LEN:
            n, p = read_varint(b, p)
            p += n
        elif wt in (WT_I64, WT_I32):
            p += 8 if wt == WT_I64 else 4
        else:
            raise Fallback(f"wire type {wt}")
        if p > e:
            raise Fallback("field overruns the message")
        out.append((key >> 3, start, p))
    return out


def signed(v: int, bits: int = 64) -> int:
    """A varint read as int32 / int64 (protobuf keeps the low ``bits`` bits, two's complement)."""
    v &= (1 << bits) - 1
    return v - (1 << bits) if v >= 1 << (bits - 1) else v


def closed_enum(v: int, hi: int) -> int:
    """A closed proto2 enum value in ``0..hi`` (others become unknown fields in upb: fall back)."""
    if v > hi:
        raise Fallback("enum value out of range")
    return v


def packed_varint_list(b: bytes, a: int, z: int) -> list[int]:
    """The varints packed in ``b[a:z]`` (one message's field, read in Python)."""
    out = []
    p = a
    while p < z:
        v, p = read_varint(b, p)
        out.append(v)
    if p != z:
        raise Fallback("packed varints overrun")
    return out
