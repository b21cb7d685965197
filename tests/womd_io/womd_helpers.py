"""Comparison helpers and protobuf wire builders of the womd_io tests (imported as ``womd_helpers``)."""

from __future__ import annotations

import struct
from dataclasses import fields

import numpy as np
from womd_io.scenario import MapFeature, Scenario, SignalStates, Tracks


def assert_scenarios_equal(a: Scenario, b: Scenario, check_present: bool = True) -> None:
    """Field-by-field equality, dtypes included."""
    for f in fields(Scenario):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, Tracks):
            for g in fields(Tracks):
                u, v = getattr(x, g.name), getattr(y, g.name)
                if g.name == "present" and not check_present:
                    continue
                assert (u is None) == (v is None), g.name
                if u is not None:
                    assert u.dtype == v.dtype, g.name
                    np.testing.assert_array_equal(u, v, err_msg=f"tracks.{g.name}")
        elif isinstance(x, SignalStates):
            for g in fields(SignalStates):
                u, v = getattr(x, g.name), getattr(y, g.name)
                assert u.dtype == v.dtype, g.name
                np.testing.assert_array_equal(u, v, err_msg=f"signal_states.{g.name}")
        elif f.name == "map_features":
            assert len(x) == len(y)
            for fa, fb in zip(x, y, strict=True):
                assert_features_equal(fa, fb)
        elif isinstance(x, np.ndarray):
            assert x.dtype == y.dtype, f.name
            np.testing.assert_array_equal(x, y, err_msg=f.name)
        else:
            assert x == y, f.name


def assert_features_equal(a: MapFeature, b: MapFeature) -> None:
    for g in fields(MapFeature):
        u, v = getattr(a, g.name), getattr(b, g.name)
        if g.name == "points":
            assert u.dtype == v.dtype == np.float64
            np.testing.assert_array_equal(u, v, err_msg=f"feature {a.id} points")
        else:
            assert u == v, f"feature {a.id} {g.name}: {u!r} != {v!r}"


# ---------------------------------------------------------------------------- hand-made wire
# protobuf wire format builders (https://protobuf.dev/programming-guides/encoding/)


def varint(n: int) -> bytes:
    n &= (1 << 64) - 1
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        if n:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def key(f: int, wt: int) -> bytes:
    return varint((f << 3) | wt)


def f64(f: int, v: float) -> bytes:
    return key(f, 1) + struct.pack("<d", v)


def f32(f: int, v: float) -> bytes:
    return key(f, 5) + struct.pack("<f", v)


def vint(f: int, v: int) -> bytes:
    return key(f, 0) + varint(v)


def ld(f: int, body: bytes) -> bytes:
    return key(f, 2) + varint(len(body)) + body


def point(x: float, y: float, z: float | None = None) -> bytes:
    return f64(1, x) + f64(2, y) + (b"" if z is None else f64(3, z))
