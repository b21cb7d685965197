"""Symmetry: translating (up to 10 km) and rotating a scene leaves every node feature and
edge feature unchanged (to 1e-4), and the edge sets identical."""

from __future__ import annotations

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scenegraph.build import build_scene_graph
from scenegraph.config import GraphConfig
from scenegraph.geometry import wrap_angle
from scenegraph.graph import SceneGraph
from sg_scenes import load_real, random_scenario, synthetic, transform_scenario

CFG = GraphConfig(radius=30.0, strategy="OFF")
CUT = GraphConfig(radius=10.0, strategy="OF", max_lane_length=15.0)
transforms = st.tuples(
    st.floats(-np.pi, np.pi), st.floats(-10_000, 10_000), st.floats(-10_000, 10_000)
)


def assert_same(a: SceneGraph, b: SceneGraph, angle: float, tx: float, ty: float) -> None:
    for na, nb in ((a.agents, b.agents), (a.lanes, b.lanes)):
        for f in na.spec.fields:
            va, vb = getattr(na, f.name), getattr(nb, f.name)
            if f.name == "pose":
                c, s = np.cos(angle), np.sin(angle)
                want = np.stack([c * va[:, 0] - s * va[:, 1] + tx,
                                 s * va[:, 0] + c * va[:, 1] + ty], 1)  # fmt: skip
                np.testing.assert_allclose(vb[:, :2], want, atol=1e-6)
                dth = wrap_angle(vb[:, 2] - va[:, 2] - angle)
                np.testing.assert_allclose(dth, 0.0, atol=1e-4)
            else:
                np.testing.assert_allclose(vb, va, atol=1e-4, err_msg=f"{na.spec.name}.{f.name}")
    for name, ra in a.relations.items():
        rb = b.relations[name]
        np.testing.assert_array_equal(ra.indptr, rb.indptr, err_msg=name)
        np.testing.assert_array_equal(ra.indices, rb.indices, err_msg=name)
        np.testing.assert_array_equal(ra.kind, rb.kind, err_msg=name)
        np.testing.assert_allclose(rb.attr, ra.attr, atol=1e-4, err_msg=name)


@settings(
    max_examples=6, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(t=transforms)
def test_symmetry_real_scene(womd_sample_path, t) -> None:  # type: ignore[no-untyped-def]
    scn = load_real(womd_sample_path)
    base = build_scene_graph(scn, CFG)
    assert_same(base, build_scene_graph(transform_scenario(scn, *t), CFG), *t)


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 10_000), t=transforms, cut=st.booleans())
def test_symmetry_random_scenes(seed: int, t, cut: bool) -> None:  # type: ignore[no-untyped-def]
    scn = random_scenario(seed, num_lanes=20, num_agents=12, min_points=2)
    cfg = CUT if cut else CFG
    base = build_scene_graph(scn, cfg)
    assert_same(base, build_scene_graph(transform_scenario(scn, *t), cfg), *t)


@settings(max_examples=5, deadline=None)
@given(seed=st.sampled_from(range(10)), t=transforms)
def test_symmetry_synthetic(seed: int, t) -> None:  # type: ignore[no-untyped-def]
    scn = synthetic(seed)  # the oracle test's scenes (generated once per session)
    base = build_scene_graph(scn, CFG)
    assert_same(base, build_scene_graph(transform_scenario(scn, *t), CFG), *t)
