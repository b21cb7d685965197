"""Lane-topology reach and the expanded ``L2A`` / ``A2A`` relations, by sparse boolean products.

Semantics (``DESIGN.md``, Stage 2; the paper's Eqs. ``M_L2A^K`` and ``M_A2A^K`` with the hop
order made explicit): a strategy string such as ``"OFF"`` is read left to right, its first letter
being the first hop from an agent's own lanes. ``reach(l)`` is every lane at the end of a walk
``l = l_0, l_1, ..., l_m`` with ``0 <= m <= len(strategy)`` where hop ``k`` follows ``L2L_O``
for ``O`` and ``L2L_F`` for ``F``.

With ``A_c`` the lane-lane matrix of letter ``c`` (row ``l`` = the lanes one hop from ``l``,
:mod:`scenegraph.topology`) the reach matrix is

    Reach = I + A_{c1} + A_{c1} A_{c2} + ... + A_{c1} ... A_{cK}      (boolean),

row ``l`` = ``reach(l)``. With ``Al`` the ``[Na, Nl]`` alignment (``Al[a, l] = 1`` when the
agent ``a`` is aligned to lane ``l``, the transpose of the ``A2L`` relation):

    L2A = V Al Reach            (row = receiving agent, column = sending lane)
    A2A = V Al Reach Al^T V - diag   (row = receiving agent i, column = sending agent j)

``V`` keeps the visible agents only. So with ``F`` hops agent ``i`` hears the agents on lanes
ahead of its own.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
import scipy.sparse as sp

from scenegraph.csr import bool_matrix, csr_from_scipy

I64 = npt.NDArray[np.int64]


def _binarize(m: sp.csr_array) -> sp.csr_array:
    m = sp.csr_array(m)
    m.eliminate_zeros()  # explicit zeros must not become ones
    m.data = np.ones_like(m.data, dtype=np.int32)
    return m


def reach_matrix(f_adj: sp.csr_array, o_adj: sp.csr_array, strategy: str) -> sp.csr_array:
    """``[Nl, Nl]`` 0/1 ``int32`` matrix, row ``l`` = ``reach(l)`` for ``strategy``."""
    n = f_adj.shape[0]
    eye = sp.eye_array(n, dtype=np.int32, format="csr")
    total = eye
    walk = eye
    for c in strategy:
        if c == "F":
            hop = f_adj
        elif c == "O":
            hop = o_adj
        else:
            raise ValueError(f"strategy {strategy!r}: letter {c!r} is not O or F")
        walk = _binarize(walk @ hop)
        if walk.nnz == 0:
            break
        total = total + walk
    return _binarize(total)


def expand(
    align: sp.csr_array, reach: sp.csr_array, visible: npt.NDArray[np.bool_]
) -> tuple[tuple[I64, I64], tuple[I64, I64]]:
    """``((L2A indptr, indices), (A2A indptr, indices))`` from the ``[Na, Nl]`` alignment.

    ``visible`` ``[Na]``: only visible agents receive (L2A, A2A) and send (A2A); no self loops.
    """
    na = align.shape[0]
    v = sp.diags_array(visible.astype(np.int32), format="csr", shape=(na, na), dtype=np.int32)
    al_vis = _binarize(v @ align)
    l2a = _binarize(al_vis @ reach)
    a2a_indptr, a2a_indices = csr_from_scipy(l2a @ al_vis.T)
    rows = np.repeat(np.arange(na, dtype=np.int64), np.diff(a2a_indptr))
    off_diag = rows != a2a_indices
    indptr = np.zeros(na + 1, dtype=np.int64)
    np.cumsum(np.bincount(rows[off_diag], minlength=na), out=indptr[1:])
    return csr_from_scipy(l2a), (indptr, a2a_indices[off_diag])


def lane_adjacency(indptr: I64, indices: I64, n: int) -> sp.csr_array:
    """0/1 ``[n, n]`` matrix with the CSR structure of a lane-lane relation."""
    return bool_matrix(indptr, indices, (n, n))
