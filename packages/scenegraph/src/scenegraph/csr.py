"""Target-grouped CSR from edge lists, and boolean sparse products in numpy (row = receiver).

All helpers return rows sorted, column indices sorted within each row and no duplicates, the
invariants :class:`scenegraph.graph.Relation` promises.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

I64 = npt.NDArray[np.int64]
I8 = npt.NDArray[np.int8]
#: ``(indptr [R + 1], indices [E])`` of a 0/1 matrix: rows sorted, columns sorted within a row,
#: no duplicates
CSR = tuple[I64, I64]
#: above this many cells a pair set is deduplicated by sorting instead of a dense bitmap
_BITMAP_CELLS = 8_000_000


def csr_from_pairs(
    rows: npt.ArrayLike,
    cols: npt.ArrayLike,
    num_rows: int,
    num_cols: int,
    kind: npt.ArrayLike | None = None,
    drop_self_loops: bool = False,
) -> tuple[I64, I64, I8]:
    """Edges ``cols[e] -> rows[e]`` as ``(indptr [num_rows + 1], indices [E], kind [E])``.

    Duplicated ``(row, col)`` pairs keep the smallest ``kind`` code. Raises ``ValueError`` on
    indices out of range (that would be a construction bug, never silently dropped).
    """
    r = np.asarray(rows, dtype=np.int64).reshape(-1)
    c = np.asarray(cols, dtype=np.int64).reshape(-1)
    k = (
        np.zeros(r.shape[0], dtype=np.int8)
        if kind is None
        else np.asarray(kind, dtype=np.int8).reshape(-1)
    )
    if not (r.shape == c.shape == k.shape):
        raise ValueError(f"rows, cols and kind differ in length: {r.shape}, {c.shape}, {k.shape}")
    if r.size:
        if r.min() < 0 or r.max() >= num_rows or c.min() < 0 or c.max() >= num_cols:
            raise ValueError(
                f"edge index out of range: rows in [{r.min()}, {r.max()}] for {num_rows}, "
                f"cols in [{c.min()}, {c.max()}] for {num_cols}"
            )
    if drop_self_loops:
        keep = r != c
        r, c, k = r[keep], c[keep], k[keep]
    order = np.lexsort((k, c, r))
    r, c, k = r[order], c[order], k[order]
    if r.size > 1:
        first = np.ones(r.size, dtype=bool)
        first[1:] = (r[1:] != r[:-1]) | (c[1:] != c[:-1])
        r, c, k = r[first], c[first], k[first]
    indptr = np.zeros(num_rows + 1, dtype=np.int64)
    np.cumsum(np.bincount(r, minlength=num_rows), out=indptr[1:])
    return indptr, c, k


def gather_ranges(starts: I64, counts: I64) -> I64:
    """``starts[i], ..., starts[i] + counts[i] - 1`` for every ``i``, concatenated."""
    ends = np.cumsum(counts)
    total = int(ends[-1]) if ends.size else 0
    out: I64 = np.repeat(starts - (ends - counts), counts) + np.arange(total, dtype=np.int64)
    return out


def csr_of_pairs(rows: I64, cols: I64, num_rows: int, num_cols: int) -> CSR:
    """The 0/1 matrix with a one at every ``(rows[e], cols[e])`` (duplicates allowed)."""
    key = rows * num_cols + cols
    if num_rows * num_cols <= _BITMAP_CELLS:  # O(E + cells) instead of a sort
        seen = np.zeros(num_rows * num_cols, dtype=bool)
        seen[key] = True
        key = np.flatnonzero(seen)
    else:
        key = np.unique(key)
    indptr = np.zeros(num_rows + 1, dtype=np.int64)
    np.cumsum(np.bincount(key // max(num_cols, 1), minlength=num_rows), out=indptr[1:])
    return indptr, key % max(num_cols, 1)


def _pairs(m: CSR) -> tuple[I64, I64]:
    indptr, indices = m
    rows = np.repeat(np.arange(indptr.shape[0] - 1, dtype=np.int64), np.diff(indptr))
    return rows, indices


def bool_product(a: CSR, b: CSR, num_cols: int) -> CSR:
    """Structure of the boolean product ``A B`` (``b`` has ``num_cols`` columns): row ``r``
    holds every column of every row ``m`` of ``b`` with ``A[r, m] = 1``."""
    rows, mid = _pairs(a)
    b_ptr, b_idx = b
    counts = b_ptr[mid + 1] - b_ptr[mid]
    cols = b_idx[gather_ranges(b_ptr[mid], counts)]
    return csr_of_pairs(np.repeat(rows, counts), cols, a[0].shape[0] - 1, num_cols)


def csr_union(parts: list[CSR], num_rows: int, num_cols: int) -> CSR:
    """Structure of the elementwise OR of matrices of one shape."""
    pairs = [_pairs(m) for m in parts]
    rows = np.concatenate([p[0] for p in pairs])
    cols = np.concatenate([p[1] for p in pairs])
    return csr_of_pairs(rows, cols, num_rows, num_cols)


def transpose(m: CSR, num_cols: int) -> CSR:
    """Structure of ``M^T`` (``M`` has ``num_cols`` columns)."""
    rows, cols = _pairs(m)
    return csr_of_pairs(cols, rows, num_cols, m[0].shape[0] - 1)


def nearest_per_row(indptr: I64, dist: npt.NDArray[np.floating], k: int) -> tuple[I64, I64]:
    """Keep each row's ``k`` entries of smallest ``dist`` (``[E]``; ties by position in the
    row): ``(new indptr [R + 1], kept entries [E'] ascending)``, so the kept entries of a
    sorted CSR stay sorted. One lexsort, no loop over rows."""
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    deg = np.diff(indptr)
    row = np.repeat(np.arange(deg.size, dtype=np.int64), deg)
    order = np.lexsort((dist, row))  # by row, then distance; lexsort is stable
    rank = np.arange(order.size, dtype=np.int64) - indptr[row[order]]
    kept_ptr = np.concatenate([[0], np.cumsum(np.minimum(deg, k))]).astype(np.int64)
    return kept_ptr, np.sort(order[rank < k])
