"""Comparison helpers of the womd_io tests (imported as ``womd_helpers``)."""

from __future__ import annotations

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
