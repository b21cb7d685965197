"""Target-grouped CSR from edge lists and from ``scipy.sparse`` matrices (row = receiver).

All helpers return rows sorted, column indices sorted within each row and no duplicates, the
invariants :class:`scenegraph.graph.Relation` promises.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
import scipy.sparse as sp

I64 = npt.NDArray[np.int64]
I8 = npt.NDArray[np.int8]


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


def csr_from_scipy(m: sp.spmatrix | sp.sparray) -> tuple[I64, I64]:
    """Structure of a ``scipy.sparse`` matrix as sorted, duplicate-free ``(indptr, indices)``
    (explicit zeros are dropped)."""
    a = sp.csr_array(m)
    a.eliminate_zeros()
    a.sum_duplicates()
    a.sort_indices()
    return a.indptr.astype(np.int64), a.indices.astype(np.int64)


def bool_matrix(indptr: I64, indices: I64, shape: tuple[int, int]) -> sp.csr_array:
    """A 0/1 ``int32`` ``csr_array`` with the given structure (for boolean products)."""
    data = np.ones(indices.shape[0], dtype=np.int32)
    return sp.csr_array((data, indices, indptr), shape=shape)
