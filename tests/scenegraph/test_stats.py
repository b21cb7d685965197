"""Edge statistics on hand-built scenes with counts worked out by hand."""

from __future__ import annotations

import csv
import json
import math
import os

import numpy as np
import pytest
from rich.console import Console
from scenegraph.stats import (
    EDGE_COUNT_COLUMNS,
    EdgeStats,
    Setting,
    compute_stats,
    edge_counts,
    sweep_settings,
)
from sg_scenes import Agent, Lane, make_scenario, straight
from test_baselines_helpers import make_graph


def chain_scene(scenario_id: str = "chain"):
    """Lanes 1 -> 2 -> 3, 20 m each along y = 0 (points every 2 m); agent 0 at x = 5 on lane 1,
    agent 1 at x = 45 on lane 3 (40 m ahead)."""
    lanes = [
        Lane(1, straight(0.0, 0.0, 20.0, 0.0), exits=[2]),
        Lane(2, straight(20.0, 0.0, 40.0, 0.0), entries=[1], exits=[3]),
        Lane(3, straight(40.0, 0.0, 60.0, 0.0), entries=[2]),
    ]
    return make_scenario(lanes, [Agent(5.0, 0.0), Agent(45.0, 0.0)], scenario_id=scenario_id)


def col(name: str) -> int:
    return EDGE_COUNT_COLUMNS.index(name)


@pytest.fixture(scope="module")
def chain_stats() -> EdgeStats:
    # radius 2 m: each agent aligns to the lane it is on only
    return compute_stats([chain_scene()], radii=[2.0], strategies=["F", "FF"])


def test_sweep_settings_order_and_dedup() -> None:
    s = sweep_settings([10, 30], ["off", "F", "OFF"], distance=[(6.0, 100.0)])
    labels = [x.label for x in s]
    assert labels[:4] == ["sparse r=10 OFF", "sparse r=10 F", "sparse r=30 OFF", "sparse r=30 F"]
    assert labels[4:8] == [f"distance = reach of {x[7:]}" for x in labels[:4]]
    assert labels[8:] == ["distance L2A 6 A2A 100", "dense"]
    with pytest.raises(ValueError, match="at least one radius"):
        sweep_settings([], ["F"])
    with pytest.raises(ValueError, match="kind must be one of"):
        Setting("knn")


def test_sparse_counts_on_the_chain(chain_stats: EdgeStats) -> None:
    ff = chain_stats.find("sparse", 2.0, "FF")
    f = chain_stats.find("sparse", 2.0, "F")
    v = chain_stats.value
    for s in (f, ff):
        assert v(s, "agents") == 2 and v(s, "visible") == 2 and v(s, "lanes") == 3
        assert v(s, "L2L_F") == 2  # 1 -> 2 -> 3
        assert v(s, "L2L_O") == 4  # each link both ways
        assert v(s, "A2L") == 2 and v(s, "A2L_per_agent") == 1 and v(s, "A2L_agent_max") == 1
    # F: agent 0 hears lanes 1, 2; agent 1 lane 3; lane 3 is out of agent 0's reach
    assert v(f, "L2A") == 3 and v(f, "A2A") == 0
    # FF: agent 0 hears lanes 1, 2, 3 and the agent ahead; agent 1 only its lane
    assert v(ff, "L2A") == 4 and v(ff, "L2A_per_agent") == 2 and v(ff, "L2A_agent_max") == 3
    assert v(ff, "A2A") == 1 and v(ff, "A2A_per_agent") == 0.5 and v(ff, "A2A_agent_max") == 1


def test_baseline_counts_on_the_chain(chain_stats: EdgeStats) -> None:
    v = chain_stats.value
    # distance 30/50: agent 0 is within 30 m of lanes 1, 2 (0, 15 m), not 3 (35 m);
    # agent 1 of all three (25, 5, 0 m); the agents are 40 m apart
    d = chain_stats.find("distance")
    assert (d.l2a_radius, d.a2a_radius) == (30.0, 50.0)
    assert v(d, "L2A") == 5 and v(d, "A2A") == 2
    # its A2L is the sparse A2L at its lane radius (30 m): agent 0 -> lanes 1, 2 (0, 15 m);
    # agent 1 -> lanes 1, 2, 3 (25, 5, 0 m)
    assert v(d, "A2L") == 5
    dense = chain_stats.find("dense")
    assert v(dense, "L2A") == 3 * 2 and v(dense, "A2A") == 2 * 1
    assert math.isnan(v(dense, "A2L"))  # no A2L of its own: shown as "-"
    # equal reach of FF: A2A lengths [40] -> 40 m; L2A lengths [0, 15, 35, 0] -> 35 m (the
    # 4th of 4, as 0.95 * 4 = 3.8)
    eq = chain_stats.find("equal_reach", 2.0, "FF")
    assert eq.a2a_radius == pytest.approx(40.0) and eq.l2a_radius == pytest.approx(35.0)
    assert v(eq, "L2A") == 6 and v(eq, "A2A") == 2 and v(eq, "A2L") == 2
    # F has no A2A edges: its equal-reach distance graph reaches (almost) nowhere
    eq_f = chain_stats.find("equal_reach", 2.0, "F")
    assert eq_f.a2a_radius is not None and eq_f.a2a_radius < 1e-3
    assert v(eq_f, "A2A") == 0


def test_mean_and_max_over_scenes() -> None:
    # a second, emptier scene: the chain without agent 1
    lanes = [Lane(1, straight(0.0, 0.0, 20.0, 0.0))]
    lone = make_scenario(lanes, [Agent(5.0, 0.0)], scenario_id="lone")
    st = compute_stats([chain_scene(), lone, chain_scene("again")], [2.0], ["FF"], max_scenes=2)
    assert st.scenario_ids == ("chain", "lone")
    ff = st.find("sparse", 2.0, "FF")
    assert st.value(ff, "L2A") == pytest.approx((4 + 1) / 2)
    assert st.value(ff, "L2A", "max") == 4
    assert st.value(ff, "A2A") == pytest.approx(0.5) and st.value(ff, "A2A", "max") == 1
    assert st.value(st.find("dense"), "L2A") == pytest.approx((6 + 1) / 2)


def test_edge_counts_on_a_collated_graph() -> None:
    # scene 0: 2 visible agents, 1 lane; scene 1: 1 visible + 1 hidden agent, 2 lanes
    g = make_graph(
        agent_pose=np.zeros((4, 3)),
        lane_pose=np.zeros((3, 3)),
        visible=[True, True, True, False],
        agent_scene=[0, 0, 1, 1],
        lane_scene=[0, 1, 1],
        edges={
            "A2L": [(0, 0), (1, 0), (2, 1), (2, 2), (3, 2)],
            "L2A": [(0, 0), (0, 1), (1, 2), (2, 2)],
            "A2A": [(0, 1), (1, 0)],
            "L2L_F": [(1, 2)],
        },
    )
    c = edge_counts(g)
    assert c.shape == (2, len(EDGE_COUNT_COLUMNS))
    np.testing.assert_array_equal(c[:, col("agents")], [2, 2])
    np.testing.assert_array_equal(c[:, col("visible")], [2, 1])
    np.testing.assert_array_equal(c[:, col("lanes")], [1, 2])
    np.testing.assert_array_equal(c[:, col("A2L")], [2, 3])
    np.testing.assert_array_equal(c[:, col("L2A")], [2, 2])
    np.testing.assert_array_equal(c[:, col("A2A")], [2, 0])
    np.testing.assert_array_equal(c[:, col("L2L_F")], [0, 1])
    np.testing.assert_array_equal(c[:, col("A2L_per_agent")], [1.0, 1.5])
    np.testing.assert_array_equal(c[:, col("A2L_agent_max")], [1, 2])
    np.testing.assert_array_equal(c[:, col("L2A_per_agent")], [1.0, 2.0])
    np.testing.assert_array_equal(c[:, col("L2A_agent_max")], [1, 2])
    np.testing.assert_array_equal(c[:, col("A2A_agent_max")], [1, 0])


def test_outputs_csv_json_table(chain_stats: EdgeStats, tmp_path) -> None:
    rows = chain_stats.rows()
    assert [r["setting"] for r in rows][:2] == ["sparse r=2 F", "sparse r=2 FF"]
    p = chain_stats.to_csv(tmp_path / "s.csv")
    with p.open() as f:
        got = list(csv.DictReader(f))
    assert len(got) == len(chain_stats.settings)
    assert got[1]["setting"] == "sparse r=2 FF" and float(got[1]["L2A_mean"]) == 4
    assert got[1]["l2a_radius"] == "" and float(got[1]["radius"]) == 2.0
    j = json.loads(chain_stats.to_json(tmp_path / "s.json").read_text())
    assert (
        j["scenes"] == 1
        and j["scenario_ids"] == ["chain"]
        and j["columns"] == list(EDGE_COUNT_COLUMNS)
    )
    assert j["summary"][1]["A2A_max"] == 1
    assert j["per_scene"][1]["counts"][0][col("L2A")] == 4
    assert not list(tmp_path.glob(".*"))  # no temp files left behind
    mask = os.umask(0)
    os.umask(mask)
    assert p.stat().st_mode & 0o777 == 0o666 & ~mask  # not mkstemp's 0600
    console = Console(record=True, width=250)
    console.print(chain_stats.table())
    text = console.export_text()
    assert "sparse r=2 FF" in text and "dense" in text and "4.0 / 4" in text
    assert "distance = reach of r=2 FF (35.0/40.0 m)" in text


def test_plots_write_pngs(chain_stats: EdgeStats, tmp_path) -> None:
    import matplotlib.image as mpimg

    for path, fn in (
        (tmp_path / "r.png", lambda p: chain_stats.plot_edges_vs_radius(p, "FF", dpi=40)),
        (tmp_path / "s.png", lambda p: chain_stats.plot_edges_vs_strategy(p, 2.0, dpi=40)),
        (tmp_path / "b.png", lambda p: chain_stats.plot(p, strategy="FF", radius=2.0, dpi=40)),
        (tmp_path / "none.png", lambda p: chain_stats.plot(p, strategy="OOO", radius=99, dpi=40)),
    ):
        assert fn(path) == path
        img = mpimg.imread(path)
        assert img.ndim == 3 and img.shape[0] > 100 and img.shape[1] > 100
        assert img.std() > 0.01  # something was drawn
    # the side-by-side figure is twice as wide as a single panel at the same dpi
    w1 = mpimg.imread(tmp_path / "r.png").shape[1]
    assert mpimg.imread(tmp_path / "b.png").shape[1] == 2 * w1


def test_stats_shape_validation() -> None:
    with pytest.raises(ValueError, match="EdgeStats.counts must have shape"):
        EdgeStats((Setting("dense"),), ("a",), np.zeros((1, 2, len(EDGE_COUNT_COLUMNS))))
    empty = EdgeStats((Setting("dense"),), (), np.zeros((1, 0, len(EDGE_COUNT_COLUMNS))))
    assert math.isnan(empty.mean()[0, 0]) and empty.rows()[0]["L2A_mean"] is None
