"""The sparse-product L2A / A2A equal an independent networkx BFS oracle (``sg_oracle``)."""

from __future__ import annotations

import pytest
from scenegraph.build import build_scene_graph
from scenegraph.config import GraphConfig
from sg_oracle import alignment, graph_edges, lane_graphs, oracle_edges
from sg_scenes import load_real, random_scenario, synthetic

STRATEGIES = ["", "F", "FF", "FFF", "O", "OF", "FO", "OFF", "OOO"]


def check(scn, radius: float) -> None:  # type: ignore[no-untyped-def]
    graphs, al = lane_graphs(scn), alignment(scn, radius)
    for strategy in STRATEGIES:
        g = build_scene_graph(scn, GraphConfig(radius=radius, strategy=strategy))
        l2a, a2a = graph_edges(g)
        want_l2a, want_a2a = oracle_edges(scn, radius, strategy, graphs, al)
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


# 50 synthetic scenes: 10 WOMD-sized (``womd`` preset, ~0.4 s each to generate) and 40 of the
# ``small`` preset, to keep this folder's tests fast
SYNTH_CASES = [(s, "womd") for s in range(10)] + [(s, "small") for s in range(10, 50)]


@pytest.mark.parametrize(("seed", "preset"), SYNTH_CASES)
def test_oracle_synthetic(seed: int, preset: str) -> None:
    scn = synthetic(seed, preset)
    g = build_scene_graph(scn, GraphConfig(radius=30.0, strategy="OFF"))
    assert g.agents.visible.sum() >= 2 and g.lanes.num_nodes > 10
    check(scn, radius=30.0)
