"""``tools/interaction_study.py``'s message removal (``_without``): the graph keeps every node and
every other relation, the removed relation has no edge, and the model accepts the result (a
stage with no incoming edge passes its input on). Guards the tool against changes of the
:class:`scenegraph.graph.Relation` constructor (it broke once when the edge fields became
keyword arrays)."""

from __future__ import annotations

import contextlib
import importlib.util
import json
import sys
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest
import torch
from scenegraph import GraphConfig, build_scene_graph
from sparmodel import ModelConfig, SparSceneModel
from sparmodel.batch import GraphBatch
from womd_io import ProbeConfig, generate_probe

TOOLS = Path(__file__).resolve().parents[2] / "tools"


def _study_tool() -> ModuleType:
    if str(TOOLS) not in sys.path:
        sys.path.insert(0, str(TOOLS))
    spec = importlib.util.spec_from_file_location(
        "interaction_study", TOOLS / "interaction_study.py"
    )
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_without_removes_exactly_one_relation_and_the_model_runs() -> None:
    tool = _study_tool()
    probe = generate_probe(0, ProbeConfig.preset("queue"), 0)
    g = build_scene_graph(probe.scenario, GraphConfig.preset("paper"))
    assert g.relations["A2A"].num_edges > 0
    (cut,) = tool._without([g], "A2A")
    a2a = cut.relations["A2A"]
    assert a2a.num_edges == 0 and a2a.num_dst == g.relations["A2A"].num_dst
    assert a2a.spec == g.relations["A2A"].spec
    assert {k: v.shape[1:] for k, v in a2a.arrays.items()} == {
        k: v.shape[1:] for k, v in g.relations["A2A"].arrays.items()
    }
    for name, rel in g.relations.items():
        if name != "A2A":
            assert cut.relations[name] is rel
    torch.manual_seed(0)
    model = SparSceneModel(ModelConfig.preset("tiny", variant="full")).eval()
    with torch.no_grad():
        full = model(GraphBatch.from_graph(g)).trajectories
        no_a2a = model(GraphBatch.from_graph(cut)).trajectories
        # with A2A removed the third feature block equals the second (the stage passes on)
        h = model.encode(GraphBatch.from_graph(cut))
    hid = model.config.hidden
    np.testing.assert_array_equal(h[:, hid : 2 * hid].numpy(), h[:, 2 * hid :].numpy())
    assert not torch.equal(full, no_a2a)


def test_probe_overrides_change_the_preset_and_reject_unknown_fields() -> None:
    tool = _study_tool()
    cfg = tool.probe_config("queue", ["distractors=0,0", "interact_probability=1"])
    assert cfg.distractors == (0, 0) and cfg.interact_probability == 1.0
    assert cfg.ego_speed == ProbeConfig.preset("queue").ego_speed
    assert tool.probe_config("yield", []) == ProbeConfig.preset("yield")
    probe = generate_probe(0, cfg, 3)
    # ego, key agent and SDC only
    assert probe.scenario.tracks.object_id.shape[0] == 3
    with pytest.raises(SystemExit, match="ProbeConfig field"):
        tool.probe_config("queue", ["family=yield"])


def test_paired_gaps_pair_runs_by_seed() -> None:
    tool = _study_tool()

    def run(name: str, seed: int, fde: float) -> dict:
        return {"run": name, "seed": seed, "metrics": {"overall": {"min_fde": fde}}}

    runs = [run("full", 0, 2.0), run("full", 1, 3.0), run("full", 2, 9.0),
            run("AL+G2", 0, 2.5), run("AL+G2", 1, 3.5)]  # fmt: skip
    lines = tool.paired_gaps(runs, ("overall",))
    rows = [line for line in lines if line.startswith("| full - AL+G2")]
    # seed 2 has no AL+G2 run: the pair uses seeds 0 and 1 only; -0.5 m against a 3.0 m mean
    assert rows == ["| full - AL+G2 | 0,1 | -0.500 (-16.7 %) [-0.50 -0.50] |"]
    assert [line for line in lines if "AL+G12" in line] == []  # no AL+G12 runs, no such pair
    assert tool.paired_gaps([run("full", 0, 2.0)], ("overall",)) == []
    # an optioned run is paired with each plain variant that shares its seeds
    lines = tool.paired_gaps([*runs, run("full:a2a_near8", 1, 2.0)], ("overall",))
    rows = [line for line in lines if line.startswith("| full:a2a_near8 - ")]
    assert rows == ["| full:a2a_near8 - full | 1 | -1.000 (-33.3 %) [-1.00] |",
                    "| full:a2a_near8 - AL+G2 | 1 | -1.500 (-42.9 %) [-1.50] |"]  # fmt: skip


def test_against_pairs_each_run_with_the_same_run_and_seed_of_another_study(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    tool = _study_tool()

    def study(*runs: tuple[str, int, float]) -> dict:
        return {"runs": {tool.run_key(r, s): {"run": r, "seed": s,
                "metrics": {"overall": {"min_fde": f}}} for r, s, f in runs}}  # fmt: skip

    mine = study(("full", 0, 1.5), ("full", 1, 2.0), ("AL+G2", 0, 2.0))
    other = study(("full", 0, 2.0), ("full", 1, 2.0), ("full", 2, 9.0), ("AL+G12", 0, 1.0))
    lines = tool.against_lines(mine, other, "old.json")
    # full: seeds 0 and 1 only (seed 2 is not in mine); AL+G2 and AL+G12 have no partner
    assert [line for line in lines if line.startswith("| ")][1:] == [
        "| full | 0,1 | -0.250 (-12.5 %) [-0.50 +0.00] |"
    ]
    assert tool.against_lines(mine, study(("AL+G12", 0, 1.0)), "x") == []
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    a.write_text(json.dumps(mine))
    b.write_text(json.dumps(other))
    monkeypatch.setattr(tool, "markdown", lambda data: "")  # the records here are partial
    assert tool.main(["--out", str(a), "--only-markdown", "--against", str(b)]) == 0
    assert "| full | 0,1 | -0.250 (-12.5 %)" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="--against: no study JSON at"):
        tool.main(["--out", str(a), "--only-markdown", "--against", str(tmp_path / "no")])
    bad = tmp_path / "bad.json"
    bad.write_text("{bad")
    with pytest.raises(SystemExit, match=r"--against: cannot read .*bad.json as a study JSON"):
        tool.main(["--out", str(a), "--only-markdown", "--against", str(bad)])
    with pytest.raises(SystemExit, match=r"--out: cannot read .*bad.json as a study JSON"):
        tool.main(["--out", str(bad), "--only-markdown"])
    bad.write_text("[1, 2]")
    with pytest.raises(SystemExit, match=r"--out: .*bad.json is not a study JSON"):
        tool.main(["--out", str(bad), "--only-markdown"])


def test_a2a_half_removes_a2a_from_every_other_training_scene_only() -> None:
    tool = _study_tool()
    cfg = GraphConfig.preset("paper")
    graphs = [build_scene_graph(generate_probe(0, ProbeConfig.preset("queue"), i).scenario, cfg)
              for i in range(4)]  # fmt: skip
    assert tool.training_graphs("full", graphs) is graphs
    assert tool.training_graphs("full:bezier", graphs) is graphs
    half = tool.training_graphs("full:bezier+a2a_half", graphs)
    assert [h is g for h, g in zip(half, graphs, strict=True)] == [True, False, True, False]
    for h, g in zip(half[1::2], graphs[1::2], strict=True):
        assert g.relations["A2A"].num_edges > 0 and h.relations["A2A"].num_edges == 0
        assert h.relations["A2L"] is g.relations["A2L"]
    # the option changes the data, not the model
    assert tool._model_fields("full:a2a_half", {}) == ("full", {})
    none = tool.training_graphs("full:a2a_none", graphs)
    assert [h.relations["A2A"].num_edges for h in none] == [0, 0, 0, 0]
    assert all(h.relations["L2A"] is g.relations["L2A"] for h, g in zip(none, graphs, strict=True))
    assert tool._model_fields("full:a2a_none", {}) == ("full", {})


def test_a2a_closed_option_sets_the_model_field_only() -> None:
    tool = _study_tool()
    assert tool._model_fields("full:a2a_closed", {"mode_scores": True}) == (
        "full",
        {"mode_scores": True, "a2a_closed_init": True},
    )
    cfg = tool._model_config("full:bezier+a2a_closed", "cpu-small", {})
    assert cfg.a2a_closed_init and cfg.trajectory_param == "bezier" and cfg.variant == "full"
    assert tool._model_config("full", "cpu-small", {}).a2a_closed_init is False


def test_a2a_near_keeps_each_agents_k_nearest_senders_in_csr_order() -> None:
    from womd_io import SynthConfig, generate_scenario

    tool = _study_tool()
    g = build_scene_graph(generate_scenario(3, SynthConfig.preset("small"), index=0),
                          GraphConfig.preset("paper"))  # fmt: skip
    assert tool.run_graphs("full", [g])[0] is g
    (near,) = tool.run_graphs("full:bezier+a2a_near8", [g])
    r, n = g.relations["A2A"], near.relations["A2A"]
    assert max(np.diff(r.indptr)) > 8  # the cap bites
    for i in range(r.num_dst):
        src = r.indices[r.indptr[i] : r.indptr[i + 1]]
        d = np.hypot(*r.arrays["attr"][r.indptr[i] : r.indptr[i + 1], :2].T)
        want = src[np.sort(np.argsort(d, kind="stable")[:8])]
        got = n.indices[n.indptr[i] : n.indptr[i + 1]]
        assert got.tolist() == want.tolist(), i
    e = n.indptr[-1]
    assert n.arrays["attr"].shape == (e, 4) and n.arrays["kind"].shape == (e,)
    assert near.relations["L2A"] is g.relations["L2A"]
    assert tool._model_fields("full:a2a_near8", {}) == ("full", {})
    model = SparSceneModel(ModelConfig.preset("tiny")).eval()
    with torch.no_grad():
        assert torch.isfinite(model(GraphBatch.from_graph(near)).trajectories).all()


def test_two_studies_saving_into_one_json_keep_each_others_runs(tmp_path: Path) -> None:
    _study_tool()  # puts tools/ on sys.path
    from _study import save_json

    out = tmp_path / "study.json"
    setup = {"steps": 10}
    save_json(out, {"runs": {}, "setup": setup, "wall_s": {}}, merge=("runs", "wall_s"))
    # both studies read the file before either finished a run
    a, b = (json.loads(out.read_text()) for _ in range(2))
    a["runs"]["full|seed=0"] = {"x": 1}
    save_json(out, a, merge=("runs", "wall_s"))
    b["runs"]["AL+G2|seed=0"] = {"x": 2}
    b["wall_s"]["t"] = 5.0
    save_json(out, b, merge=("runs", "wall_s"))
    disk = json.loads(out.read_text())
    assert disk["runs"] == {"full|seed=0": {"x": 1}, "AL+G2|seed=0": {"x": 2}}
    assert b["runs"] == disk["runs"] and disk["wall_s"] == {"t": 5.0}
    # another setup is not merged, and without merge the file is replaced whole
    save_json(out, {"runs": {"y": 3}, "setup": {"steps": 20}}, merge=("runs",))
    assert json.loads(out.read_text())["runs"] == {"y": 3}
    save_json(out, {"runs": {}, "setup": {"steps": 20}})
    assert json.loads(out.read_text())["runs"] == {}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["study.json"]  # no lock or temp file


@pytest.mark.parametrize(
    ("run", "message"),
    [
        ("full:bogus", "unknown option 'bogus'"),
        ("G3", "unknown variant 'G3'"),
        ("full:a2a_nearX", "'a2a_nearX' needs a positive k"),
        ("full:a2a_near0", "'a2a_near0' needs a positive k"),
    ],
)
def test_bad_run_names_are_refused_in_one_line_before_any_work(run: str, message: str) -> None:
    tool = _study_tool()
    with pytest.raises(SystemExit, match=message):
        tool.main(["--runs", run, "--out", "/nonexistent/never-written.json"])
    tool.check_run("full:bezier+a2a_near8")  # a good name passes


def test_probes_are_scored_per_outcome_and_the_family_is_their_object_weighted_mean() -> None:
    tool = _study_tool()
    from sparmodel import constant_velocity_predictions
    from womd_io import SynthConfig, generate_scenario

    cfg = ProbeConfig.preset("queue")
    probes = [generate_probe(0, cfg, i, interacts=i % 3 == 0) for i in range(6)]
    normal = generate_scenario(0, SynthConfig.preset("small"), index=0)
    scenarios = [normal, *(p.scenario for p in probes)]
    part = {"scenarios": scenarios, "groups": ["normal", *("queue" for _ in probes)],
            "probes": [None, *probes]}  # fmt: skip
    out = tool.score(constant_velocity_predictions(scenarios), part)
    reacts, free, fam = out["queue/reacts"], out["queue/free"], out["queue"]
    assert (reacts["objects"], free["objects"], fam["objects"]) == (2, 4, 6)
    assert fam["min_fde"] == pytest.approx((2 * reacts["min_fde"] + 4 * free["min_fde"]) / 6)
    # constant velocity runs into the stopped or slow leader, and is right behind a fast one
    assert reacts["min_fde"] > 10.0 * free["min_fde"] and free["min_fde"] < 2.0
    assert not any(k.startswith("normal/") for k in out) and "yield/reacts" not in out
    # a part without probes (the oracle's) is scored per group only
    plain = tool.score(constant_velocity_predictions(scenarios[:1]),
                       {"scenarios": scenarios[:1], "groups": ["normal"]})  # fmt: skip
    assert set(plain) == {"normal", "overall"}


def test_outcome_table_lists_runs_scored_per_outcome_and_skips_older_runs() -> None:
    tool = _study_tool()

    def rec(seed: int, reacts: float) -> dict:
        m = {"overall": {"min_fde": 1.0}, "queue/reacts": {"min_fde": reacts},
             "queue/free": {"min_fde": 0.5}}  # fmt: skip
        return {"run": "AL+G2", "seed": seed, "metrics": m, "ablate": {}}

    old = {"run": "AL+G2", "seed": 9, "metrics": {"overall": {"min_fde": 1.0}}, "ablate": {}}
    lines = tool.outcome_lines([rec(3, 2.0), rec(4, 3.0), old], ["AL+G2"], {}, ("queue",))
    assert lines[2:] == ["| predictor | seeds | queue |", "|---|---|---|",
                         "| AL+G2 | 3,4 | 2.50 / 0.50 |", ""]  # fmt: skip
    assert tool.outcome_lines([old], ["AL+G2"], {}, ("queue",)) == []


@contextlib.contextmanager
def _queue_training_split(tool: ModuleType) -> Iterator[None]:
    """The study tool's training split set to two queue probes while the block runs."""
    tool._DATA["train"] = {"graphs": [
        build_scene_graph(generate_probe(0, ProbeConfig.preset("queue"), i).scenario,
                          GraphConfig.preset("paper")) for i in range(2)]}  # fmt: skip
    try:
        yield
    finally:
        tool._DATA.clear()


def test_keep_runs_keeps_a_run_folder_whose_last_checkpoint_is_the_trained_model(
    tmp_path: Path,
) -> None:
    tool = _study_tool()
    from sparmodel import load_model

    with _queue_training_split(tool):
        model, hist, _ = tool._train("full:a2a_near8", 0, 1, 2, 1e-3, "tiny", {}, keep=tmp_path)
        # a second study (e.g. after a kill) resumes the kept run instead of refusing its folder
        again, rest, result = tool._train("full:a2a_near8", 0, 1, 2, 1e-3, "tiny", {},
                                          keep=tmp_path)  # fmt: skip
    assert len(rest.step) == 0 and result.global_step == 1  # the record counts the run's steps
    for name, value in model.state_dict().items():
        assert torch.equal(again.state_dict()[name], value), name
    folder = tool.run_folder(tmp_path, "full:a2a_near8", 0)
    assert folder.name == "full_a2a_near8_seed0" and len(hist.step) == 1
    kept, cfg = load_model(folder / "last.pt")
    assert cfg == model.config
    for name, value in model.state_dict().items():
        assert torch.equal(kept.state_dict()[name], value), name


def test_a_kept_run_folder_of_another_setup_is_refused_not_resumed(tmp_path: Path) -> None:
    tool = _study_tool()
    setup = {"steps": 4000, "run": "full", "seed": 3}
    folder = tool.claim_run_folder(tmp_path, "full", 3, setup)
    assert folder == tool.run_folder(tmp_path, "full", 3) and folder.is_dir()
    assert tool.claim_run_folder(tmp_path, "full", 3, dict(setup)) == folder  # same setup: reused
    with pytest.raises(SystemExit, match=r"full_seed3 holds a run of another setup"):
        tool.claim_run_folder(tmp_path, "full", 3, {**setup, "steps": 400})
    assert sorted(p.name for p in folder.iterdir()) == [tool.RUN_MARKER]


def test_target_weight_reaches_the_training_config_and_a_bad_one_is_refused(
    tmp_path: Path,
) -> None:
    tool = _study_tool()
    from sparmodel.checkpoint import load_checkpoint

    with _queue_training_split(tool):
        tool._train("AL+G2", 0, 1, 2, 1e-3, "tiny", {}, keep=tmp_path, target_weight=5.0)
    ckpt = load_checkpoint(tool.run_folder(tmp_path, "AL+G2", 0) / "last.pt")
    assert json.loads(ckpt["train_config"])["target_weight"] == 5.0
    with pytest.raises(SystemExit, match="--target-weight must be > 0, got -1.0"):
        tool.main(["--target-weight", "-1", "--out", "/nonexistent/never-written.json"])


def test_a_killed_study_leaves_no_worker_training_on(tmp_path: Path) -> None:
    """kill -9 of the study's process ends its pool workers too (womd_io.workers), so no
    orphan trains on into the --keep-runs folder that a rerun resumes from."""
    import os
    import signal
    import subprocess
    import time

    cmd = [sys.executable, str(TOOLS / "interaction_study.py"), "--steps", "100000",
           "--train-normal", "0", "--train-probes", "1", "--heldout-normal", "0",
           "--heldout-probes", "1", "--families", "queue", "--jobs", "1", "--runs", "AL+G2",
           "--seeds", "0", "--preset", "tiny", "--out", str(tmp_path / "s.json"),
           "--keep-runs", str(tmp_path / "kept")]  # fmt: skip
    study = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

    def children() -> list[int]:
        path = Path(f"/proc/{study.pid}/task/{study.pid}/children")
        return [int(x) for x in path.read_text().split()] if path.exists() else []

    started = tmp_path / "kept" / "AL_G2_seed0" / "run.toml"  # written by the worker's train
    try:
        deadline = time.monotonic() + 120
        while not (started.exists() and children()) and time.monotonic() < deadline:
            time.sleep(0.2)
        workers = children()
        assert started.exists() and workers, "the study started no training worker"
    finally:
        study.send_signal(signal.SIGKILL)
        study.wait()

    def alive() -> list[int]:
        return [w for w in workers if Path(f"/proc/{w}").exists()
                and Path(f"/proc/{w}/stat").read_text().split()[2] != "Z"]  # fmt: skip

    deadline = time.monotonic() + 10
    while alive() and time.monotonic() < deadline:
        time.sleep(0.1)
    left = alive()
    for w in left:  # do not leave an orphan behind when the test fails
        os.kill(w, signal.SIGKILL)
    assert left == []
