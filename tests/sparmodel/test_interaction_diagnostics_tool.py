"""``tools/interaction_diagnostics.py reaction``: the share of the ego's reaction to the key
agent that a model predicts, from probe pairs that differ only in the key agent's state."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest
import torch
from sparmodel import ModelConfig, SparSceneModel

TOOLS = Path(__file__).resolve().parents[2] / "tools"


def _tool() -> ModuleType:
    if str(TOOLS) not in sys.path:  # the tool imports tools/_study.py and interaction_study.py
        sys.path.insert(0, str(TOOLS))
    spec = importlib.util.spec_from_file_location(
        "interaction_diagnostics", TOOLS / "interaction_diagnostics.py"
    )
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("interaction_diagnostics", mod)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def queue_pairs() -> dict:
    return _tool().reaction_pairs("queue", 1000, 3)


def test_probe_pairs_differ_in_the_key_agent_only(queue_pairs: dict) -> None:
    for (a, _), (b, _) in zip(queue_pairs[True], queue_pairs[False], strict=True):
        ta, tb = a.scenario.tracks, b.scenario.tracks
        cur = a.scenario.current_time_index
        others = [k for k in range(ta.num_tracks) if k != a.key_agent]
        np.testing.assert_array_equal(ta.xy()[others, : cur + 1], tb.xy()[others, : cur + 1])
        assert not np.array_equal(ta.xy()[a.key_agent], tb.xy()[b.key_agent])
        assert a.interacts and not b.interacts


def test_a_model_without_a_path_from_agents_shows_no_reaction_and_full_shows_some(
    queue_pairs: dict,
) -> None:
    tool = _tool()
    torch.manual_seed(0)
    blind = SparSceneModel(ModelConfig.preset("tiny", variant="AL+G2", mode_scores=True)).eval()
    r = tool.reaction(blind, queue_pairs)
    assert r["truth"] > 10.0  # the ego stops behind the stopped or slow leader
    assert r["mean"] == 0.0 and r["top1"] == 0.0 and r["mean_ratio"] == 0.0
    assert r["truth_reacts"] < r["truth_free"] and r["mean_reacts"] == r["mean_free"]
    torch.manual_seed(0)
    full = SparSceneModel(ModelConfig.preset("tiny", variant="full", mode_scores=True)).eval()
    r = tool.reaction(full, queue_pairs)
    assert r["mean"] != 0.0
    # pairs out of step (probe i with the reaction against probe j without) are refused
    shifted = {True: queue_pairs[True], False: queue_pairs[False][1:] + queue_pairs[False][:1]}
    with pytest.raises(ValueError, match="are not one probe with and without the reaction"):
        tool.reaction(full, shifted)


def test_reaction_refuses_runs_on_capped_graphs_and_duplicate_labels(tmp_path: Path) -> None:
    tool = _tool()
    with pytest.raises(SystemExit, match="a2a_near<k> runs saw others"):
        tool.main(["reaction", "--models", str(tmp_path / "full_a2a_near8_seed0" / "last.pt")])
    junk = tmp_path / "run" / "last.pt"
    junk.parent.mkdir()
    junk.write_text("not a checkpoint")
    with pytest.raises(SystemExit, match=r"reaction: checkpoint .*run/last.pt: not a torch"):
        tool.main(["reaction", "--models", str(junk)])
    with pytest.raises(SystemExit, match=r"reaction: checkpoint .*missing/last.pt does not exist"):
        tool.main(["reaction", "--models", str(tmp_path / "missing" / "last.pt")])
    with pytest.raises(SystemExit, match="share a folder name"):
        tool.main(["reaction", "--models", str(tmp_path / "a" / "last.pt"),
                   str(tmp_path / "a" / "best.pt")])  # fmt: skip
