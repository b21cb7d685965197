"""The sparse-product L2A / A2A equal an independent networkx BFS oracle (``sg_oracle``)."""

from __future__ import annotations

import pytest
from scenegraph.build import build_scene_graph
from scenegraph.config import GraphConfig
from sg_oracle import graph_edges, oracle_edges
from sg_scenes import load_real, random_scenario

STRATEGIES = ["", "F", "FF", "FFF", "O", "OF", "FO", "OFF", "OOO"]


def check(scn, radius: float) -> None:  # type: ignore[no-untyped-def]
    for strategy in STRATEGIES:
        g = build_scene_graph(scn, GraphConfig(radius=radius, strategy=strategy))
        l2a, a2a = graph_edges(g)
        want_l2a, want_a2a = oracle_edges(scn, radius, strategy)
        assert l2a == want_l2a, (scn.scenario_id, strategy)
        assert a2a == want_a2a, (scn.scenario_id, strategy)


def test_oracle_real_scene(womd_sample_path) -> None:  # type: ignore[no-untyped-def]
    scn = load_real(womd_sample_path)
    check(scn, radius=30.0)
    g = build_scene_graph(scn, GraphConfig(radius=30.0, strategy="OFF"))
    assert g.relations["A2A"].num_edges > 0  # a non-trivial comparison


@pytest.mark.parametrize("seed", range(50))
def test_oracle_random_maps(seed: int) -> None:
    check(random_scenario(seed), radius=5.0 if seed % 2 else 12.0)


def _synthetic():  # type: ignore[no-untyped-def]
    try:
        from womd_io.synthetic import generate_scenario
    except ImportError:
        pytest.skip("womd_io.synthetic.generate_scenario is not available yet")
    return generate_scenario


@pytest.mark.parametrize("seed", range(50))
def test_oracle_synthetic(seed: int) -> None:
    generate_scenario = _synthetic()
    check(generate_scenario(seed), radius=30.0)
