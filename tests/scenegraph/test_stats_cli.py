"""`scenegraph stats` and `scenegraph draw` through typer's CliRunner on small inputs."""

from __future__ import annotations

import json
import math
import struct

import numpy as np
import pytest
import typer
from scenegraph.build import build_scene_graph
from scenegraph.config import GraphConfig
from scenegraph.inspect_commands import (
    find_scenario,
    iter_source,
    parse_distance,
    parse_strategies,
    register,
)
from sg_scenes import Agent, Lane, make_scenario, straight
from typer.testing import CliRunner
from womd_io.codec import encode_scenario
from womd_io.tfrecord import write_records

runner = CliRunner()


def make_app() -> typer.Typer:
    app = typer.Typer()
    register(app)
    return app


def scenes():
    chain = [
        Lane(1, straight(0.0, 0.0, 20.0, 0.0), exits=[2]),
        Lane(2, straight(20.0, 0.0, 40.0, 0.0), entries=[1], exits=[3]),
        Lane(3, straight(40.0, 0.0, 60.0, 0.0), entries=[2]),
        Lane(4, straight(60.0, 8.0, 0.0, 8.0)),
    ]
    a = make_scenario(
        chain,
        [Agent(5.0, 0.0, speed=3.0), Agent(45.0, 0.0, speed=3.0), Agent(20.0, 8.0, math.pi)],
        scenario_id="chain-a",
    )
    b = make_scenario(chain[:2], [Agent(5.0, 0.0), Agent(25.0, 0.0)], scenario_id="chain-b")
    return [a, b]


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    """Two scenes in a TFRecord file, and a directory holding it as a shard."""
    d = tmp_path_factory.mktemp("shards")
    path = d / "synthetic.tfrecord-00000-of-00001"
    write_records(path, [encode_scenario(s) for s in scenes()])
    return path


def test_iter_source_file_and_dir(shards, tmp_path) -> None:
    assert [s.scenario_id for s in iter_source(shards)] == ["chain-a", "chain-b"]
    assert [s.scenario_id for s in iter_source(shards.parent)] == ["chain-a", "chain-b"]
    assert find_scenario(shards, "chain-b").scenario_id == "chain-b"
    with pytest.raises(KeyError, match="no scenario 'nope'; it holds chain-a, chain-b"):
        find_scenario(shards, "nope")
    with pytest.raises(FileNotFoundError, match="no such file"):
        next(iter_source(tmp_path / "missing"))
    with pytest.raises(ValueError, match="holds neither a Parquet dataset"):
        next(iter_source(tmp_path))


def test_option_parsers() -> None:
    assert parse_strategies("f, OFF,-,none") == ["F", "OFF", "", ""]
    with pytest.raises(typer.BadParameter, match="may only contain O and F"):
        parse_strategies("OXF")
    assert parse_distance("30:50, 6:100") == [(30.0, 50.0), (6.0, 100.0)]
    with pytest.raises(typer.BadParameter, match="L2A:A2A radius pairs"):
        parse_distance("30")


def test_stats_command_outputs(shards, tmp_path) -> None:
    out_csv, out_json, plot = tmp_path / "s.csv", tmp_path / "s.json", tmp_path / "p.png"
    res = runner.invoke(
        make_app(),
        ["stats", str(shards), "--radius", "2,10", "--strategy", "F,OFF", "--csv", str(out_csv),
         "--json", str(out_json), "--plot", str(plot), "--plot-radius", str(tmp_path / "r.png"),
         "--plot-strategy", str(tmp_path / "st.png"), "--plot-at-radius", "2"],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    assert "sparse r=2 OFF" in res.output and "dense" in res.output
    j = json.loads(out_json.read_text())
    assert j["scenario_ids"] == ["chain-a", "chain-b"]
    labels = [r["setting"] for r in j["summary"]]
    assert labels[:4] == ["sparse r=2 F", "sparse r=2 OFF", "sparse r=10 F", "sparse r=10 OFF"]
    # the numbers are those of the builder, scene by scene
    for k, scn in enumerate(scenes()):
        g = build_scene_graph(scn, GraphConfig(radius=2.0, strategy="OFF"))
        counts = j["per_scene"][1]["counts"][k]
        for name in ("A2L", "L2A", "A2A", "L2L_O"):
            assert counts[j["columns"].index(name)] == g.relations[name].num_edges
    dense = j["summary"][labels.index("dense")]
    assert dense["L2A_mean"] == pytest.approx((4 * 3 + 2 * 2) / 2) and dense["A2L_mean"] is None
    assert out_csv.read_text().splitlines()[0].startswith("setting,kind,radius,strategy")
    for p in (plot, tmp_path / "r.png", tmp_path / "st.png"):
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_stats_command_scenes_and_errors(shards, tmp_path) -> None:
    res = runner.invoke(
        make_app(),
        ["stats", str(shards), "--radius", "2", "--strategy", "-", "--scenes", "1",
         "--no-equal-reach", "--no-dense", "--json", str(tmp_path / "one.json")],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    j = json.loads((tmp_path / "one.json").read_text())
    assert j["scenes"] == 1 and [r["setting"] for r in j["summary"]] == [
        "sparse r=2 -",
        "distance L2A 30 A2A 50",
    ]
    bad = runner.invoke(make_app(), ["stats", str(shards), "--strategy", "OXF"])
    assert bad.exit_code != 0 and "may only contain O and F" in bad.output
    missing = runner.invoke(make_app(), ["stats", str(tmp_path / "nothing")])
    assert missing.exit_code == 1 and "no such file or directory" in missing.output


def test_help_has_examples() -> None:
    for cmd in ("stats", "draw"):
        res = runner.invoke(make_app(), [cmd, "--help"])
        assert res.exit_code == 0 and "Example" in res.output and f"scenegraph {cmd}" in res.output


def test_draw_command(shards, tmp_path) -> None:
    out = tmp_path / "d.png"
    res = runner.invoke(
        make_app(),
        ["draw", str(shards), "--scene", "chain-a", "--agent", "0", "--radius", "2", "--out",
         str(out), "--width", "800", "--height", "400"],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    assert struct.unpack(">II", out.read_bytes()[16:24]) == (800, 400)
    for extra in (["--baseline", "equal-reach"], ["--baseline", "dense"], ["--object-id", "101"]):
        res = runner.invoke(
            make_app(), ["draw", str(shards), "--scene", "chain-a", "--out", str(out), *extra]
        )
        assert res.exit_code == 0, res.output
    res = runner.invoke(make_app(), ["draw", str(shards), "--scene", "zzz", "--out", str(out)])
    assert res.exit_code == 1 and "no scenario 'zzz'" in res.output
    res = runner.invoke(
        make_app(), ["draw", str(shards), "--scene", "chain-a", "--agent", "9", "--out", str(out)]
    )
    assert res.exit_code == 1 and "agent 9 out of range" in res.output


def test_stats_on_real_womd_sample(womd_sample_path, tmp_path) -> None:
    res = runner.invoke(
        make_app(),
        ["stats", str(womd_sample_path), "--radius", "10,30", "--strategy", "OFF", "--json",
         str(tmp_path / "real.json")],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    j = json.loads((tmp_path / "real.json").read_text())
    assert j["scenario_ids"] == ["637f20cafde22ff8"]
    rows = {r["setting"]: r for r in j["summary"]}
    paper = rows["sparse r=30 OFF"]
    # the sample's node counts (data/womd/README.md: 199 lanes; 83 tracks)
    assert paper["lanes_mean"] == 199 and 0 < paper["visible_mean"] <= paper["agents_mean"] <= 83
    nv = paper["visible_mean"]
    assert rows["dense"]["A2A_mean"] == nv * (nv - 1) and rows["dense"]["L2A_mean"] == 199 * nv
    # the sparse graph grows with the radius and stays below the dense graph
    assert rows["sparse r=10 OFF"]["A2A_mean"] < paper["A2A_mean"] < rows["dense"]["A2A_mean"]
    eq = rows["distance = reach of r=30 OFF"]
    assert eq["a2a_radius"] > 30 and np.isfinite(eq["A2A_mean"])


def test_stats_same_from_parquet_and_tfrecord(shards, tmp_path) -> None:
    from womd_io import convert

    convert([shards], tmp_path / "pq", progress=False)
    assert [s.scenario_id for s in iter_source(tmp_path / "pq")] == ["chain-a", "chain-b"]
    outs = []
    for src in (shards, tmp_path / "pq"):
        out = tmp_path / f"{src.name}.json"
        args = ["stats", str(src), "--radius", "2", "--strategy", "OFF", "--no-table"]
        res = runner.invoke(make_app(), [*args, "--json", str(out)])
        assert res.exit_code == 0, res.output
        outs.append(json.loads(out.read_text()))
    assert outs[0] == outs[1]
