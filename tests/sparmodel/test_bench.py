"""``sparmodel bench`` on a few tiny scenes through the real pipeline (no timing assertions).

One module-scoped run: 3 synthetic scenes (``small`` preset) -> Parquet -> graph cache ->
batches of 1 and 2 scenes, the ``tiny`` model, all four graph variants, FLOPs counted, memory
not probed (the probe subprocess is tested on its own below).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from sparmodel.bench.graphs import VARIANTS, edge_counts, graph_summary
from sparmodel.bench.models import ModelSpec
from sparmodel.bench.report import markdown_table, write_all
from sparmodel.bench.runner import BenchOptions, run_bench
from sparmodel.bench.scenes import SceneSource
from typer.testing import CliRunner

TOP_KEYS = {
    "schema", "created_utc", "command", "options", "machine", "model", "scenes", "radii",
    "rows", "scaling", "flops", "bf16", "targets", "wall_s",
}  # fmt: skip


@pytest.fixture(scope="module")
def bench_result(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict, Path]:
    out = tmp_path_factory.mktemp("bench")
    opts = BenchOptions(
        out_dir=str(out),
        source=SceneSource(
            kind="synthetic",
            work_dir=str(out / "data"),
            num_scenes=3,
            num_shards=2,
            seed=7,
            synth_preset="small",
        ),  # fmt: skip
        model=ModelSpec(preset="tiny"),
        sizes=(1, 2),
        runs=2,
        warmup=1,
        min_runs=1,
        memory=False,
        flops=True,
        threads=1,
    )
    result = run_bench(opts, log=lambda s: None)
    return result, out


def test_result_keys_and_rows(bench_result: tuple[dict, Path]) -> None:
    result, _ = bench_result
    assert set(result) == TOP_KEYS
    assert result["schema"] == "sparmodel.bench/1"
    # the CPU default: cache blocking with the CSR attention kernels
    assert result["machine"]["blocking"] == {"edges": 4096, "rows": 512, "csr": True}
    assert [r["scenes"] for r in result["rows"]] == [1, 2]
    assert result["scenes"]["num_scenes"] == 3
    assert result["scenes"]["parquet_dir"] is not None  # went through womd_io.convert
    for row in result["rows"]:
        assert set(row["variants"]) == set(VARIANTS)
        for v, cell in row["variants"].items():
            assert cell["output_shape"] == [row["agents"], 6, 80, 2], v
            lat = cell["latency"]
            assert lat["runs"] == len(lat["times_ms"]) >= 1
            assert lat["median_ms"] > 0 and lat["p90_ms"] >= lat["min_ms"]
            assert cell["memory"] is None
            # nodes and the lane-lane relations are shared by all variants, A2L by all but
            # dense_all (which connects every visible agent to every lane of its scene)
            for rel in ("L2L_F", "L2L_O") if v == "dense_all" else ("A2L", "L2L_F", "L2L_O"):
                assert cell["edges"][rel] == row["variants"]["sparse"]["edges"][rel]
            if v == "dense_all":
                assert cell["edges"]["L2A"] == cell["edges"]["A2L"]  # the same pairs, reversed
            e = cell["edges"]
            assert e["model_total"] == e["A2L"] + e["L2A"] + e["A2A"]
            assert cell["edges_per_agent"]["L2A"] == pytest.approx(e["L2A"] / row["visible_agents"])


def test_ratios_are_consistent(bench_result: tuple[dict, Path]) -> None:
    result, _ = bench_result
    for row in result["rows"]:
        ours = row["variants"]["sparse"]
        assert set(row["ratios"]) == set(VARIANTS) - {"sparse"}
        for v, r in row["ratios"].items():
            cell = row["variants"][v]
            assert r["edges"] == pytest.approx(
                cell["edges"]["model_total"] / ours["edges"]["model_total"]
            )
            assert r["latency"] == pytest.approx(
                cell["latency"]["median_ms"] / ours["latency"]["median_ms"]
            )
            assert r["latency_over_edges"] == pytest.approx(r["latency"] / r["edges"])
            assert r["memory"] is None
        # the dense graph holds every edge a radius graph could have
        d = row["variants"]["dense"]["edges"]
        for v in ("sparse", "distance", "equal_reach"):
            assert row["variants"][v]["edges"]["L2A"] <= d["L2A"]
            assert row["variants"][v]["edges"]["A2A"] <= d["A2A"]


def test_batches_grow_and_scaling(bench_result: tuple[dict, Path]) -> None:
    result, _ = bench_result
    r1, r2 = result["rows"]
    assert r2["agents"] > r1["agents"] and r2["lanes"] > r1["lanes"]
    sc = result["scaling"]
    e1 = r1["variants"]["sparse"]["edges"]["model_total"]
    e2 = r2["variants"]["sparse"]["edges"]["model_total"]
    assert sc["edge_ratio"] == pytest.approx(e2 / e1)
    assert sc["exponent"] == pytest.approx(np.log(sc["latency_ratio"]) / np.log(sc["edge_ratio"]))
    assert "one_scene_ms" in result["targets"]
    assert result["radii"]["equal_reach_a2a_m"] > 0


def test_flops_counted(bench_result: tuple[dict, Path]) -> None:
    fl = bench_result[0]["flops"]
    assert fl["scenes"] == 2
    assert fl["forward_flops"] > 0 and fl["matmul_flops_per_s"] > 0
    assert fl["achieved_flops_per_s"] == pytest.approx(
        fl["forward_flops"] / (fl["forward_ms"] / 1e3)
    )
    assert fl["fraction"] == pytest.approx(fl["achieved_flops_per_s"] / fl["matmul_flops_per_s"])
    assert {"agent_encoder", "lane_encoder", "edge_encoder"} <= set(fl["by_module"])


def test_report_files(bench_result: tuple[dict, Path], tmp_path: Path) -> None:
    result, _ = bench_result
    paths = write_all(result, tmp_path)
    back = json.loads(paths["json"].read_text())
    assert back["rows"][0]["variants"]["sparse"]["output_shape"][1:] == [6, 80, 2]
    md = paths["md"].read_text()
    assert "| # Agents |" in md and "Latency median (ms)" in md and "Edges vs ours (x)" in md
    assert paths["png"].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    table = markdown_table(result)
    assert table.count("| # Scenes | 1 | 2 |") >= 5  # scale + 4 variants (+ building)


def test_second_run_reuses_the_pipeline(bench_result: tuple[dict, Path]) -> None:
    from sparmodel.bench.scenes import open_pool

    _, out = bench_result
    src = SceneSource(kind="synthetic", work_dir=str(out / "data"), num_scenes=3,
                      num_shards=2, seed=7, synth_preset="small")  # fmt: skip
    pool = open_pool(src)
    assert "synth" not in pool.timings_s and "convert" not in pool.timings_s
    assert len(pool.graphs) == 3
    # an existing cache works as --source PATH
    cached = open_pool(SceneSource(kind="cache", path=str(pool.cache_dir), num_scenes=2))
    assert [g.scenario_ids for g in cached.graphs] == [g.scenario_ids for g in pool.graphs[:2]]


def test_edge_counts_of_summary() -> None:
    from graph_factory import random_graph

    g = random_graph(3, num_agents=10, num_lanes=15)
    s = graph_summary(g)
    assert s["edges"] == edge_counts(g)
    assert s["agents"] == 10 and s["lanes"] == 15


def test_cli_help_and_bad_sizes() -> None:
    import typer
    from sparmodel.bench.cli import register

    app = typer.Typer()
    register(app)

    @app.command("other")
    def other() -> None:  # a second command so that "bench" stays a subcommand
        pass

    runner = CliRunner()
    res = runner.invoke(app, ["bench", "--help"], env={"COLUMNS": "200"})
    assert res.exit_code == 0
    assert "sparmodel bench --device cpu --scenes 1,2,4,32,80" in res.output
    for opt in ("--device", "--scenes", "--ckpt", "--preset", "--source", "--out", "--runs",
                "--warmup", "--dtype"):  # fmt: skip
        assert opt in res.output
    bad = runner.invoke(app, ["bench", "--scenes", "1,x"])
    assert bad.exit_code != 0
    assert "--scenes must be comma-separated integers" in bad.output


def test_options_validation(tmp_path: Path) -> None:
    src = SceneSource(kind="synthetic", work_dir=str(tmp_path))
    with pytest.raises(ValueError, match="variants must include 'sparse'"):
        BenchOptions(out_dir=str(tmp_path), source=src, variants=("dense",))
    with pytest.raises(ValueError, match="dtype must be"):
        BenchOptions(out_dir=str(tmp_path), source=src, dtype="fp16")
    with pytest.raises(ValueError, match="blocking must be 'auto' or one of"):
        BenchOptions(out_dir=str(tmp_path), source=src, blocking="l2")
    with pytest.raises(ValueError, match="needs path="):
        SceneSource(kind="cache")
    with pytest.raises(FileNotFoundError, match="no such graph cache"):
        SceneSource.parse(str(tmp_path / "nope"), tmp_path, 3)
    assert torch.get_num_threads() >= 1
