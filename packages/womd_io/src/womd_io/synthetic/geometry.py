"""Polyline helpers shared by the synthetic generator (plain numpy, no shapely on hot paths)."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

F64 = npt.NDArray[np.float64]


def arc_length(xy: F64) -> F64:
    """Cumulative arc length ``[P]`` of a ``[P, 2]`` polyline (starts at 0)."""
    seg = np.hypot(np.diff(xy[:, 0]), np.diff(xy[:, 1]))
    return np.concatenate([[0.0], np.cumsum(seg)])


def resample(xy: F64, spacing: float, extra: F64 | None = None) -> tuple[F64, F64 | None]:
    """Resample a ``[P, 2]`` polyline uniformly by arc length.

    The result has ``n = max(2, round(L / spacing) + 1)`` points, so consecutive points are
    ``L / (n - 1)`` apart (within 25 % of ``spacing`` for ``L >= spacing``); the first and last
    points are kept exactly. ``extra`` (``[P]`` or ``[P, C]``) is interpolated alongside and
    returned as the second element (``None`` when not given).
    """
    cum = arc_length(xy)
    length = float(cum[-1])
    n = max(2, int(round(length / spacing)) + 1)
    q = np.linspace(0.0, length, n)
    out = np.empty((n, 2))
    out[:, 0] = np.interp(q, cum, xy[:, 0])
    out[:, 1] = np.interp(q, cum, xy[:, 1])
    out[0], out[-1] = xy[0], xy[-1]
    ex: F64 | None = None
    if extra is not None:
        ex = (
            np.interp(q, cum, extra)
            if extra.ndim == 1
            else np.stack([np.interp(q, cum, extra[:, c]) for c in range(extra.shape[1])], axis=1)
        )
    return out, ex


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


def segment_headings(xy: F64) -> F64:
    """``[P]`` heading of the segment leaving each point (the last repeats the previous)."""
    d = np.diff(xy, axis=0)
    h = np.arctan2(d[:, 1], d[:, 0])
    return np.concatenate([h, h[-1:]])


def wrap_angle(a: F64) -> F64:
    """Angles wrapped to ``[-pi, pi)``."""
    return (a + np.pi) % (2.0 * np.pi) - np.pi


def polyline_crossing(xy: F64, cum: F64, a: F64, b: F64) -> float | None:
    """Arc-length position where polyline ``xy`` first crosses segment ``a``-``b``, or None."""
    d = b - a
    side = d[0] * (xy[:, 1] - a[1]) - d[1] * (xy[:, 0] - a[0])
    change = np.flatnonzero(np.sign(side[:-1]) * np.sign(side[1:]) < 0)
    for i in change:
        w = side[i] / (side[i] - side[i + 1])
        p = xy[i] + w * (xy[i + 1] - xy[i])
        along = np.dot(p - a, d) / np.dot(d, d)
        if 0.0 <= along <= 1.0:
            return float(cum[i] + w * (cum[i + 1] - cum[i]))
    return None
