"""The real WOMD scene builds; the per-relation edge counts in docs/real_scene_edges.md are
those of a fresh build."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scenegraph.build import build_scene_graph
from scenegraph.config import GraphConfig
from sg_checks import check_invariants
from sg_scenes import load_real

DOC = Path(__file__).resolve().parents[2] / "docs" / "real_scene_edges.md"


def test_real_scene_builds(womd_sample_path) -> None:  # type: ignore[no-untyped-def]
    scn = load_real(womd_sample_path)
    g = build_scene_graph(scn, GraphConfig.preset("paper"))
    check_invariants(g)
    assert g.scenario_ids == ("637f20cafde22ff8",)
    assert g.lanes.num_nodes == 199
    # 83 tracks; agents have a valid step in 0..10, visible ones at step 10
    hv = scn.tracks.valid[:, :11]
    assert g.agents.num_nodes == int(hv.any(axis=1).sum())
    assert int(g.agents.visible.sum()) == int(scn.tracks.valid[:, 10].sum())
    assert g.agents.is_sdc.sum() == 1
    assert g.agents.track_index[g.agents.is_sdc][0] == 82
    assert int(g.agents.to_predict.sum()) == 3
    assert (g.lanes.signal_state > 0).any() and g.lanes.stop_sign.any()
    # the SDC's own history ends at the origin of its frame, heading along +x
    sdc = int(np.flatnonzero(g.agents.is_sdc)[0])
    np.testing.assert_allclose(g.agents.history[sdc, -1, 4:7], [1, 0, 1], atol=1e-6)
    for r in g.relations.values():
        assert r.num_edges > 0


def test_doc_table_matches_a_fresh_build(womd_sample_path) -> None:  # type: ignore[no-untyped-def]
    if not DOC.exists():
        pytest.fail(f"{DOC} is missing (tools/bench_build.py --real-edges writes it)")
    scn = load_real(womd_sample_path)
    rows = [ln for ln in DOC.read_text().splitlines() if ln.startswith("| ") and "`" in ln]
    assert len(rows) >= 10
    for row in rows:
        cells = [c.strip() for c in row.strip("|").split("|")]
        radius, strategy = float(cells[1]), cells[2].strip("`").replace('""', "")
        g = build_scene_graph(scn, GraphConfig(radius=radius, strategy=strategy))
        got = [g.relations[k].num_edges for k in ("L2L_F", "L2L_O", "A2L", "L2A", "A2A")]
        assert got == [int(c) for c in cells[3:8]], row
