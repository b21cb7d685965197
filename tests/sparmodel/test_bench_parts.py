"""Parts of ``sparmodel bench``: batch files, the memory probe subprocess, scene selection,
round-robin timing, baseline variants and the bf16 path (no timing assertions)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from graph_factory import random_graph
from scenegraph.collate import collate
from sparmodel.batch import GraphBatch
from sparmodel.bench.graphio import load_graph, save_graph
from sparmodel.bench.graphs import Radii, build_variants, equal_reach_radii
from sparmodel.bench.memory import cpu_peak_memory
from sparmodel.bench.models import (
    ModelSpec,
    build_model,
    load_model_file,
    make_forward,
    save_model_file,
)
from sparmodel.bench.runner import _bf16_check
from sparmodel.bench.scenes import make_batches, order_typical, scene_counts, select_scenes
from sparmodel.bench.timing import LatencyStats, time_interleaved


def _graph_equal(a, b) -> None:
    assert a.scenario_ids == b.scenario_ids
    for name in a.agents.spec.names:
        np.testing.assert_array_equal(getattr(a.agents, name), getattr(b.agents, name))
    for name in a.lanes.spec.names:
        np.testing.assert_array_equal(getattr(a.lanes, name), getattr(b.lanes, name))
    assert set(a.relations) == set(b.relations)
    for k, r in a.relations.items():
        s = b.relations[k]
        assert (r.src, r.dst) == (s.src, s.dst)
        for f in ("indptr", "indices", "kind", "attr"):
            np.testing.assert_array_equal(getattr(r, f), getattr(s, f))
    np.testing.assert_array_equal(a.agent_scene, b.agent_scene)


def test_graph_file_round_trip(tmp_path: Path) -> None:
    g = collate([random_graph(1), random_graph(2, scenario_id="b")])
    path = save_graph(g, tmp_path / "g.npz")
    _graph_equal(g, load_graph(path))
    assert not list(tmp_path.glob("*.tmp*"))


def test_graph_file_missing_field(tmp_path: Path) -> None:
    np.savez(tmp_path / "bad.npz", scenario_ids=np.asarray(["x"]))
    with pytest.raises(ValueError, match=r"bad.npz: graph file has no field 'agents/history'"):
        load_graph(tmp_path / "bad.npz")


def test_model_file_round_trip(tmp_path: Path) -> None:
    model, cfg = build_model(ModelSpec(preset="tiny", seed=3))
    path = save_model_file(model, cfg, tmp_path / "m.pt")
    back = load_model_file(path)
    batch = GraphBatch.from_graph(random_graph(4))
    with torch.inference_mode():
        a, b = model(batch).trajectories, back(batch).trajectories
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    # the same seed gives the same weights, another seed others
    again, _ = build_model(ModelSpec(preset="tiny", seed=3))
    other, _ = build_model(ModelSpec(preset="tiny", seed=4))
    p0 = next(model.parameters())
    assert torch.equal(p0, next(again.parameters()))
    assert not torch.equal(p0, next(other.parameters()))


def test_memory_probe_subprocess(tmp_path: Path) -> None:
    import psutil

    model, cfg = build_model(ModelSpec(preset="tiny"))
    mfile = save_model_file(model, cfg, tmp_path / "m.pt")
    ballast = np.ones(160 * 2**20 // 8 * 8, dtype=np.float64)  # make this process 1.25 GiB larger
    parent_mb = psutil.Process().memory_info().rss / 2**20
    stats = cpu_peak_memory(random_graph(5, num_agents=20, num_lanes=30), mfile, runs=1, threads=1)
    del ballast
    # the probe's own peak, not the parent's RSS inherited through fork (ru_maxrss would be)
    assert stats.peak_mb < parent_mb - 300
    assert stats.kind == "cpu_peak_rss" and stats.device == "cpu"
    assert stats.peak_mb >= stats.baseline_mb > 10.0  # an interpreter with torch loaded
    assert stats.forward_mb == pytest.approx(stats.peak_mb - stats.baseline_mb)
    with pytest.raises(FileNotFoundError, match="batch file .*missing.npz does not exist"):
        cpu_peak_memory(tmp_path / "missing.npz", mfile, runs=1, threads=1)
    unblocked = cpu_peak_memory(
        random_graph(5, num_agents=20, num_lanes=30), mfile, runs=1, threads=1, blocking="none"
    )
    assert unblocked.peak_mb >= unblocked.baseline_mb > 10.0


def test_select_scenes_matches_targets() -> None:
    graphs = [random_graph(i, num_agents=5 + 3 * (i % 7), num_lanes=10 + 5 * (i % 5))
              for i in range(30)]  # fmt: skip
    agents, lanes = scene_counts(graphs)
    ta, tl = int(agents[:10].sum() * 1.3), int(lanes[:10].sum() * 1.2)
    pick = select_scenes(graphs, 10, ta, tl)
    assert pick == sorted(pick) and len(set(pick)) == 10
    assert select_scenes(graphs, 10, ta, tl) == pick  # deterministic

    def misfit(idx: list[int]) -> float:
        return max(abs(agents[idx].sum() / ta - 1), abs(lanes[idx].sum() / tl - 1))

    assert misfit(pick) < misfit(list(range(10)))
    assert misfit(pick) <= 0.05
    assert select_scenes(graphs[:4], 10) == [0, 1, 2, 3]


def test_order_typical_puts_average_scenes_first() -> None:
    sizes = [(5, 80), (40, 100), (20, 90), (41, 101)]
    graphs = [random_graph(i, num_agents=a, num_lanes=ln) for i, (a, ln) in enumerate(sizes)]
    order = order_typical(graphs, [0, 1, 2, 3], agents_per_scene=40, lanes_per_scene=100)
    assert order == [1, 3, 2, 0]
    assert sorted(order_typical(graphs, [2, 0])) == [0, 2]


def test_make_batches_are_prefixes() -> None:
    graphs = [random_graph(i, scenario_id=f"s{i}") for i in range(4)]
    batches, secs = make_batches(graphs, [1, 3])
    assert batches[1] is graphs[0]
    assert batches[3].scenario_ids == ("s0", "s1", "s2")
    assert batches[3].agents.num_nodes == sum(g.agents.num_nodes for g in graphs[:3])
    assert set(secs) == {1, 3}
    with pytest.raises(ValueError, match="batch size 5 needs 1..4 scenes"):
        make_batches(graphs, [5])


def test_time_interleaved_run_counts() -> None:
    calls = {"a": 0, "b": 0}

    def fa() -> None:
        calls["a"] += 1

    def fb() -> None:
        calls["b"] += 1

    stats = time_interleaved({"a": fa, "b": fb}, "cpu", runs=4, warmup=2)
    assert calls == {"a": 6, "b": 6}
    assert stats["a"].runs == 4 and stats["a"].warmup == 2
    # a zero budget stops each callable after min_runs
    stats = time_interleaved({"a": fa, "b": fb}, "cpu", runs=50, warmup=0, budget_s=0.0, min_runs=2)
    assert stats["a"].runs == 2 and stats["b"].runs == 2
    with pytest.raises(ValueError, match="runs >= 1"):
        time_interleaved({"a": fa}, "cpu", runs=0)


def test_latency_stats_values() -> None:
    s = LatencyStats.from_times([4.0, 1.0, 3.0, 2.0, 10.0], warmup=1, device="cpu")
    assert s.median_ms == 3.0 and s.min_ms == 1.0 and s.max_ms == 10.0
    assert s.p90_ms == pytest.approx(np.percentile([1, 2, 3, 4, 10], 90))
    assert "times_ms" not in s.to_dict() and len(s.to_dict(with_times=True)["times_ms"]) == 5
    with pytest.raises(ValueError, match="no measured runs"):
        LatencyStats.from_times([], warmup=0, device="cpu")


def test_variants_keep_nodes_and_lane_relations() -> None:
    g = collate([random_graph(i, scenario_id=f"s{i}") for i in range(2)])
    radii = equal_reach_radii(g)
    assert radii.equal_a2a > 0 and radii.equal_l2a > 0
    variants, secs = build_variants(g, radii)
    assert set(variants) == set(secs) == {"sparse", "distance", "equal_reach", "dense", "dense_all"}
    assert variants["sparse"] is g
    for name, v in variants.items():
        assert v.agents is g.agents and v.lanes is g.lanes
        assert (v.relations["A2L"] is g.relations["A2L"]) == (name != "dense_all")
    # dense_all: A2L connects every visible agent to every lane of its scene
    nvis = np.bincount(g.agent_scene[g.agents.visible], minlength=2)
    nlanes = np.bincount(g.lane_scene, minlength=2)
    assert variants["dense_all"].relations["A2L"].num_edges == int((nvis * nlanes).sum())
    for rel in ("L2A", "A2A"):
        np.testing.assert_array_equal(
            variants["dense_all"].relations[rel].indices, variants["dense"].relations[rel].indices
        )
    # a radius graph with huge radii is the dense graph
    big = build_variants(g, Radii(distance_l2a=1e6, distance_a2a=1e6), ("sparse", "distance"))[0]
    dense = variants["dense"]
    for rel in ("L2A", "A2A"):
        np.testing.assert_array_equal(
            big["distance"].relations[rel].indices, dense.relations[rel].indices
        )


def test_bf16_keeps_decoder_output_fp32() -> None:
    model, _ = build_model(ModelSpec(preset="tiny"))
    batch = GraphBatch.from_graph(random_graph(6))
    with torch.inference_mode():
        out = make_forward(model, batch, "bf16")()
    assert out.trajectories.dtype == torch.float32
    chk = _bf16_check(model, batch)
    assert chk["output_dtype"] == "float32"
    assert chk["max_displacement_m"] >= chk["mean_displacement_m"] >= 0.0
    assert "min_ade_shift_m" in chk
    with pytest.raises(ValueError, match="dtype must be one of"):
        make_forward(model, batch, "fp16")
