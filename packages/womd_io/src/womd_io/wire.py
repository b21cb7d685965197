"""The protobuf wire format: what the fast decoder shares besides its compiled walkers.

:class:`Tokens` (the fields of many messages as columns, what the walkers of
:mod:`womd_io.wire_jit` emit), :func:`unaligned` / :func:`gather` (fixed-width values at any
byte offset), :func:`packed_varints` (packed lists of many fields at once, in numpy), and
the scalar readers (:func:`read_varint`, :func:`message_fields`, :func:`field_spans`, ...),
which walk one message in Python: for the few fields of a scene read one by one and for
the checks made on the top-level bytes alone.

Anything the fast decoder does not read exactly as upb does raises :class:`Fallback`; the
decoder then takes the generic upb path for the whole scene, so results stay identical.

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
    "unaligned",
    "gather",
    "packed_varints",
    "as_int32",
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
