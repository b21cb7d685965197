"""Polyline helpers shared by the synthetic generator (plain numpy, no shapely on hot paths)."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

F64 = npt.NDArray[np.float64]


def line(p0: F64, p1: F64, step: float = 4.0) -> F64:
    """``[P, 2]`` points from ``p0`` to ``p1`` about ``step`` apart (both ends included).

    The default 4 m is fine enough for the map warp (wavelength >= 250 m, amplitude <= 6 m):
    the warped curve leaves the chords by less than 2 cm before resampling.
    """
    n = max(2, int(np.ceil(np.hypot(p1[0] - p0[0], p1[1] - p0[1]) / step)) + 1)
    w = (np.arange(n) / (n - 1))[:, None]
    return p0[None, :] * (1.0 - w) + p1[None, :] * w


def cubic_bezier(p0: F64, c0: F64, c1: F64, p1: F64, step: float = 0.25) -> F64:
    """``[P, 2]`` points of a cubic Bezier curve, parameter steps about ``step`` metres."""
    approx = np.hypot(*(c0 - p0)) + np.hypot(*(c1 - c0)) + np.hypot(*(p1 - c1))
    n = max(3, int(np.ceil(approx / step)) + 1)
    u = np.linspace(0.0, 1.0, n)[:, None]
    v = 1.0 - u
    return v**3 * p0 + 3 * v**2 * u * c0 + 3 * v * u**2 * c1 + u**3 * p1


def turn_curve(p0: F64, u0: F64, p1: F64, u1: F64, step: float = 0.25) -> F64:
    """A smooth curve from ``p0`` (heading ``u0``) to ``p1`` (heading ``u1``).

    Straight when the headings agree; otherwise a cubic Bezier whose control points lie
    0.55 of the way to the corner where the two tangent lines meet (a near-circular arc for a
    right-angle turn).
    """
    cross = u0[0] * u1[1] - u0[1] * u1[0]
    if abs(cross) < 1e-6:
        return line(p0, p1, step)
    # p0 + a u0 = p1 - b u1  ->  [u0, u1] [a, b]^T = p1 - p0
    a, b = np.linalg.solve(np.stack([u0, u1], axis=1), p1 - p0)
    return cubic_bezier(p0, p0 + 0.55 * a * u0, p1 - 0.55 * b * u1, p1, step)


def arc(center: F64, radius: float, a0: float, a1: float, step: float = 0.5) -> F64:
    """``[P, 2]`` points of a circular arc from angle ``a0`` to ``a1`` (radians)."""
    n = max(2, int(np.ceil(abs(a1 - a0) * radius / step)) + 1)
    ang = np.linspace(a0, a1, n)
    return center[None, :] + radius * np.stack([np.cos(ang), np.sin(ang)], axis=1)
