"""The input builders and reports of the issue-11 benchmark tools (``tools/bench_preprocess.py``,
``tools/bench_loader.py``): what they feed every tool must be what their docs say."""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "tools"))

import _study  # noqa: E402
import _timing  # noqa: E402
import bench_loader  # noqa: E402
import bench_preprocess as bp  # noqa: E402
from womd_io.proto import scenario_pb2  # noqa: E402
from womd_io.tfrecord import iter_records  # noqa: E402


def test_real_copies_differ_only_in_scenario_id(womd_sample_path: Path) -> None:
    original = next(iter(iter_records(womd_sample_path))).payload
    copies = bp.real_payloads(womd_sample_path, 3)
    base = scenario_pb2.Scenario.FromString(original).scenario_id
    ids = []
    for k, payload in enumerate(copies):
        msg = scenario_pb2.Scenario.FromString(payload)
        ids.append(msg.scenario_id)
        msg.scenario_id = base
        assert msg.SerializeToString() == original, k
    assert ids == [f"{base}-0000", f"{base}-0001", f"{base}-0002"]


def test_shard_round_trips(tmp_path: Path) -> None:
    payloads = [b"\x0a\x01a", b"\x0a\x01b"]
    shard = bp.write_shard(tmp_path / "x", payloads)
    assert [r.payload for r in iter_records(shard)] == payloads
    assert "tfrecord" in shard.name


def test_loader_batches_are_passes_over_permutations() -> None:
    plan = bench_loader.batches(10, 4, 6, seed=3)
    assert [len(b) for b in plan] == [4] * 6
    flat = np.array([i for b in plan for i in b])
    assert sorted(flat[:10].tolist()) == list(range(10))  # first pass: every scene once
    assert sorted(flat[10:20].tolist()) == list(range(10))  # second pass too
    assert bench_loader.PAPER_RATE == pytest.approx(487_000 * 64 / (21 * 3600))


def test_report_ratios_and_startup() -> None:
    ours = bp.Row("womd-io convert", "real", bp.Run(10, 3.0, 9.0, 1000), bp.Run(10, 2.0, 5.0))
    mtr = bp.Row("MTR data_preprocess.py", "real", bp.Run(10, 30.0, 90.0), bp.Run(10, 16.0, 40.0))
    floor = bp.Row("upb parse floor", "real", bp.Run(10, 0.02, 0.03))
    for r in (ours, mtr, floor):
        r.extra["tfrecord_bytes_per_scene"] = 953e3
    assert ours.cpu_ms_after == pytest.approx(200.0)
    assert ours.cpu_ms_incl == pytest.approx(300.0)
    assert mtr.startup_cpu_s == pytest.approx(14.0)
    meta = {"cpu": "c", "cores": "2", "load_start": "1", "load_end": "1", "python": "3",
            "protobuf": "p", "backend": "upb", "mtr": "skipped: no --mtr-dir"}  # fmt: skip
    lines = bp.markdown([floor, ours, mtr], meta).splitlines()
    assert lines[-1] == "MTR row skipped: no --mtr-dir."
    mtr_line = next(x for x in lines if "| MTR" in x)
    assert mtr_line.endswith("| 8.00x |")  # 1600 ms / 200 ms per scene after start-up
    floor_line = next(x for x in lines if "upb parse floor" in x)
    assert "| 2.00 | - | - |" in floor_line  # no start-up in this process


def test_timing_helpers_measure_each_call_and_keep_the_lowest(tmp_path: Path) -> None:
    calls: list[float] = []

    def spin() -> None:  # CPU work that grows with each call
        calls.append(time.perf_counter())
        end = time.process_time() + 0.01 * len(calls)
        while time.process_time() < end:
            pass

    walls, cpus = _timing.timed_runs(spin, 3)
    assert len(calls) == 3 and len(walls) == len(cpus) == 3
    assert all(c >= 0.01 * (k + 1) - 1e-3 for k, c in enumerate(cpus))
    assert all(w >= c * 0.5 for w, c in zip(walls, cpus, strict=True))
    calls.clear()
    wall, cpu = _timing.best_of(spin, 2)
    assert 0.01 - 1e-3 <= cpu < 0.02 and wall > 0 and len(calls) == 2


def test_report_meta_and_files(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    meta = _timing.machine_meta(1.5, before="main")
    assert list(meta) == ["cpu", "cores", "before", "load_start", "load_end"]
    assert meta["cores"] == os.cpu_count() and meta["load_start"] == 1.5 and meta["cpu"]
    table = "| a |\n| --- |\n| 1 |\n"
    _timing.write_report(meta, [{"a": 1}], table, tmp_path / "t.md", tmp_path / "t.json")
    assert (tmp_path / "t.md").read_text() == table
    assert json.loads((tmp_path / "t.json").read_text()) == {"meta": meta, "results": [{"a": 1}]}
    assert capsys.readouterr().out == f"{meta}\n\n{table}\n"


def test_study_cells_and_results_json(tmp_path: Path) -> None:
    assert _study.mean_std([]) == "-" and _study.mean_std([None, float("nan")]) == "-"
    assert _study.mean_std([1.23456, None]) == "1.235"
    assert _study.mean_std([1.0, 2.0, 3.0, float("inf")]) == "2.000 ± 1.000"
    path = tmp_path / "sub" / "study.json"
    _study.save_json(path, {"b": np.float32(0.5), "a": [np.int64(3)]})
    assert path.read_text() == '{\n "a": [\n  3\n ],\n "b": 0.5\n}\n'
    assert sorted(p.name for p in path.parent.iterdir()) == ["study.json"]  # no temp left
    with pytest.raises(TypeError, match="not JSON serialisable"):
        _study.save_json(path, {"x": object()})
    assert json.loads(path.read_text()) == {"a": [3], "b": 0.5}  # the old file stays whole
    assert _study.setup_lines({"setup": {"steps": 500, "lr": 0.001}}) == [
        "Setup: steps 500, lr 0.001"
    ]
    assert _study.setup_lines({"setup": {}}) == _study.setup_lines({}) == []
