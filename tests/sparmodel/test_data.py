"""SceneBatchSampler and the collating DataLoader."""

from __future__ import annotations

import numpy as np
import pytest
from sparmodel.data import SceneBatchSampler, SceneDataset, make_loader


def test_sampler_reproducible_and_epoch_dependent():
    s1 = SceneBatchSampler(50, batch_scenes=8, seed=3)
    s2 = SceneBatchSampler(50, batch_scenes=8, seed=3)
    assert list(s1) == list(s2)
    first = list(s1)
    s1.set_epoch(1)
    assert list(s1) != first
    flat = sorted(i for b in first for i in b)
    assert flat == list(range(50)) and max(len(b) for b in first) == 8


def test_sampler_bounds_nodes_and_resumes_mid_epoch():
    sizes = np.random.default_rng(0).integers(50, 400, 100)
    s = SceneBatchSampler(sizes, batch_scenes=16, max_nodes=1000, seed=1)
    batches = list(s)
    assert all(sizes[b].sum() <= 1000 or len(b) == 1 for b in batches)
    assert sorted(i for b in batches for i in b) == list(range(100))
    state = {"epoch": 0, "start_batch": 3, "seed": 1}
    s.load_state_dict(state)
    assert list(s) == batches[3:] and len(s) == len(batches) - 3
    with pytest.raises(ValueError, match="seed"):
        SceneBatchSampler(sizes, 16, seed=2).load_state_dict(state)


def test_sampler_ranks_partition_equal_counts():
    parts = [SceneBatchSampler(45, batch_scenes=4, seed=0, num_replicas=2, rank=r) for r in (0, 1)]
    b0, b1 = list(parts[0]), list(parts[1])
    assert len(b0) == len(b1) == 6  # 12 global batches dealt round-robin
    glob = parts[0].global_batches()
    assert b0 == glob[0::2] and b1 == glob[1::2]
    with pytest.raises(ValueError, match="rank"):
        SceneBatchSampler(10, 2, num_replicas=2, rank=2)


def test_loader_collates_block_diagonal(small_graphs):
    ds = SceneDataset(small_graphs)
    loader = make_loader(ds, SceneBatchSampler(len(ds), batch_scenes=3, shuffle=False))
    batches = list(loader)
    assert [b.num_scenes for b in batches] == [3, 1]
    b = batches[0]
    assert b.scenario_ids == tuple(g.scenario_ids[0] for g in small_graphs[:3])
    assert b.num_agents == sum(g.agents.num_nodes for g in small_graphs[:3])
    assert b.agent_scene.unique().tolist() == [0, 1, 2]
    with pytest.raises(IndexError, match="out of range"):
        ds[10]


def test_sampler_uneven_ranks_cover_each_scene_once():
    parts = [
        SceneBatchSampler(41, batch_scenes=4, shuffle=False, num_replicas=2, rank=r, even=False)
        for r in (0, 1)
    ]
    b0, b1 = list(parts[0]), list(parts[1])
    assert (len(b0), len(b1)) == (6, 5)  # 11 batches, no padding
    assert sorted(i for b in b0 + b1 for i in b) == list(range(41))
