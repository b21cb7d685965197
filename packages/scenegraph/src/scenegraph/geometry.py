"""Edge geometry: the sender's pose in the receiver's frame.

For an edge ``j -> i`` (paper, Sec. "Edge Encoding"): ``[dx, dy] = R(-theta_i)(p_j - p_i)`` and
``cos``, ``sin`` of ``wrap(theta_j - theta_i)`` (the wrap does not change cos/sin). Computed in
float64 from the global poses (WOMD coordinates are offset by kilometres), stored as float32.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

F64 = npt.NDArray[np.float64]


def wrap_angle(a: npt.ArrayLike) -> F64:
    """Angles mapped to ``(-pi, pi]``."""
    a = np.asarray(a, dtype=np.float64)
    out: F64 = np.pi - np.mod(np.pi - a, 2.0 * np.pi)
    return out


def edge_attr(
    src_pose: F64, dst_pose: F64, src: npt.NDArray[np.int64], dst: npt.NDArray[np.int64]
) -> npt.NDArray[np.float32]:
    """``[E, 4]`` float32 ``[dx, dy, cos, sin]`` for edges ``src[e] -> dst[e]``.

    ``src_pose`` / ``dst_pose`` ``[N, 3]`` float64 (x, y, heading) of the two node sets.
    """
    # trigonometry per node, not per edge: cos/sin of (theta_j - theta_i) by the angle-difference
    # identities
    cs, ss = np.cos(src_pose[:, 2]), np.sin(src_pose[:, 2])
    cd, sd = np.cos(dst_pose[:, 2]), np.sin(dst_pose[:, 2])
    c, s = cd[dst], sd[dst]
    dx = src_pose[src, 0] - dst_pose[dst, 0]
    dy = src_pose[src, 1] - dst_pose[dst, 1]
    out = np.empty((src.shape[0], 4), dtype=np.float32)
    out[:, 0] = c * dx + s * dy
    out[:, 1] = -s * dx + c * dy
    cj, sj = cs[src], ss[src]
    out[:, 2] = cj * c + sj * s
    out[:, 3] = sj * c - cj * s
    return out
