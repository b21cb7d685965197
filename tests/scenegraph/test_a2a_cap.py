"""GraphConfig.a2a_max_senders: each agent keeps its k nearest A2A senders, nothing else moves."""

from __future__ import annotations

import numpy as np
import pytest
from scenegraph.build import build_scene_graph
from scenegraph.config import GraphConfig
from scenegraph.csr import nearest_per_row
from sg_checks import check_invariants
from sg_scenes import random_scenario


def _senders(g, i: int) -> np.ndarray:
    r = g.relations["A2A"]
    return r.indices[r.indptr[i] : r.indptr[i + 1]]


def _k_nearest_brute_force(g, i: int, k: int) -> list[int]:
    """Per receiver: sort its (uncapped) senders by distance, ties to the lower index."""
    xy = g.agents.pose[:, :2].astype(np.float64)
    cand = sorted(_senders(g, i).tolist(), key=lambda j: (float(np.hypot(*(xy[j] - xy[i]))), j))
    return sorted(cand[:k])


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("k", [1, 3, 8])
def test_each_agent_keeps_its_k_nearest_senders_and_nothing_else_changes(seed: int, k: int) -> None:
    scn = random_scenario(seed, num_agents=30)
    full = build_scene_graph(scn, GraphConfig(radius=20.0))
    capped = build_scene_graph(scn, GraphConfig(radius=20.0, a2a_max_senders=k))
    check_invariants(capped)
    deg = np.diff(full.relations["A2A"].indptr)
    assert deg.max() > k, "the scene must have agents with more than k senders"
    for i in range(full.agents.num_nodes):
        assert _senders(capped, i).tolist() == _k_nearest_brute_force(full, i, k), i
    # a kept edge has the attributes it had; every other relation and the nodes are the same
    rf, rc = full.relations["A2A"], capped.relations["A2A"]
    na = full.agents.num_nodes
    key_full = np.repeat(np.arange(na), deg) * na + rf.indices  # ascending: CSR order
    key_capped = np.repeat(np.arange(na), np.diff(rc.indptr)) * na + rc.indices
    kept = np.searchsorted(key_full, key_capped)
    np.testing.assert_array_equal(key_full[kept], key_capped)
    np.testing.assert_array_equal(rc.attr, rf.attr[kept])
    for name in ("L2L_F", "L2L_O", "A2L", "L2A"):
        np.testing.assert_array_equal(capped.relations[name].indices, full.relations[name].indices)
        np.testing.assert_array_equal(capped.relations[name].attr, full.relations[name].attr)
    np.testing.assert_array_equal(capped.agents.pose, full.agents.pose)


def test_a_cap_above_every_degree_gives_the_uncapped_graph() -> None:
    scn = random_scenario(1, num_agents=30)
    full = build_scene_graph(scn, GraphConfig(radius=20.0)).relations["A2A"]
    big = build_scene_graph(scn, GraphConfig(radius=20.0, a2a_max_senders=1000)).relations["A2A"]
    np.testing.assert_array_equal(big.indptr, full.indptr)
    np.testing.assert_array_equal(big.indices, full.indices)
    np.testing.assert_array_equal(big.attr, full.attr)


def test_nearest_per_row_ties_go_to_the_earlier_entry_and_order_is_kept() -> None:
    indptr = np.array([0, 4, 4, 6], dtype=np.int64)
    dist = np.array([2.0, 1.0, 1.0, 0.5, 3.0, 3.0])
    ptr, kept = nearest_per_row(indptr, dist, 2)
    assert ptr.tolist() == [0, 2, 2, 4]
    assert kept.tolist() == [1, 3, 4, 5]  # row 0: 0.5 then the first 1.0; row 2: a tie, both
    ptr, kept = nearest_per_row(indptr, dist, 3)
    assert kept.tolist() == [1, 2, 3, 4, 5]
    with pytest.raises(ValueError, match="k must be >= 1, got 0"):
        nearest_per_row(indptr, dist, 0)


@pytest.mark.parametrize("bad", [0, -2, 2.5, True, "8"])
def test_config_refuses_a_bad_cap(bad: object) -> None:
    with pytest.raises(ValueError, match=r"a2a_max_senders must be an integer >= 1 or None, got"):
        GraphConfig(a2a_max_senders=bad)  # type: ignore[arg-type]


def test_config_hash_describe_and_old_dicts() -> None:
    paper = GraphConfig.preset("paper")
    capped = GraphConfig.preset("paper", a2a_max_senders=8)
    # None stays out of the canonical JSON: caches built before the field keep their names
    assert "a2a_max_senders" not in paper.canonical_json()
    assert '"a2a_max_senders":8' in capped.canonical_json()
    assert capped.config_hash() != paper.config_hash()
    assert capped.describe() == "radius 30 m, strategy 'OFF', no cut, A2A 8 nearest"
    assert "a2a_max_senders" not in paper.to_dict()
    assert GraphConfig.from_dict(paper.to_dict()) == paper
    assert GraphConfig.from_dict(capped.to_dict()) == capped


def test_build_cli_takes_the_cap_and_refuses_a_bad_one(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from scenegraph import cli
    from scenegraph.cache import open_cache
    from typer.testing import CliRunner
    from womd_io.codec import encode_scenario
    from womd_io.tfrecord import write_records

    src = tmp_path / "a.tfrecord"
    write_records(src, [encode_scenario(random_scenario(s, num_agents=12)) for s in range(2)])

    def build(cap: str):  # type: ignore[no-untyped-def]
        args = ["build", str(src), "--out", str(tmp_path / "c"), "--a2a-max-senders", cap]
        return CliRunner().invoke(cli.app, [*args, "--no-progress"])

    res = build("2")
    assert res.exit_code == 0, res.output
    assert "A2A 2 nearest" in res.output
    cache = open_cache(tmp_path / "c", GraphConfig(a2a_max_senders=2))
    assert len(cache) == 2
    assert all(int(np.diff(g.relations["A2A"].indptr).max(initial=0)) <= 2 for g in cache)
    bad = build("0")
    assert bad.exit_code == 2 and "a2a_max_senders must be an integer >= 1" in bad.output


def test_the_rebuild_command_of_a_capped_cache_keeps_the_cap() -> None:
    from scenegraph.cache import rebuild_command

    capped = GraphConfig.preset("paper", a2a_max_senders=8)
    command = rebuild_command(
        "/data/graphs/abc", {"source_root": "/data/pq", "config": capped.to_dict()}
    )
    assert command == (
        "scenegraph build /data/pq --out /data/graphs --radius 30 --strategy OFF --a2a-max-senders 8"
    )
