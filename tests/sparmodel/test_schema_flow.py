"""Adding a lane attribute is one schema line, the code computing it and the code using it.

A test-only field (``curvature``) is declared by extending the schema value, computed from the
built lanes, and then travels unchanged through the cache shard, ``collate``, ``GraphBatch``,
``to`` / ``pin_memory`` and into a lane encoder that reads it by name; nothing else is edited
and the shared :data:`scenegraph.schema.SCHEMA` is left as it was.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch
from scenegraph.build import build_scene_graph
from scenegraph.cache import cache_schema, open_shard_file, write_shard
from scenegraph.cache_checks import SceneCounts, check_graph, check_scene
from scenegraph.cache_schema import batch_to_graph, cache_shapes
from scenegraph.collate import collate
from scenegraph.config import GraphConfig
from scenegraph.graph import NodeSet, SceneGraph
from scenegraph.schema import F32, SCHEMA, Field
from sparmodel.batch import GraphBatch, TensorSet, map_tensors
from sparmodel.config import ModelConfig
from sparmodel.encoders import LaneEncoder
from sparmodel.model import SparSceneModel
from torch import nn
from womd_io.synthetic import SynthConfig, generate_scenario

CFG = GraphConfig.preset("paper")

# 1. the schema line
CURVATURE = Field("curvature", F32, (), "heading change over the lane per metre (rad/m)")
LAYOUT = SCHEMA.with_fields("lane", CURVATURE)


# 2. the code computing it
def with_curvature(g: SceneGraph) -> SceneGraph:
    p = g.lanes.points.astype(np.float64)
    first, last = p[:, 1] - p[:, 0], p[:, -1] - p[:, -2]
    turn = np.arctan2(last[:, 1], last[:, 0]) - np.arctan2(first[:, 1], first[:, 0])
    turn = (turn + np.pi) % (2 * np.pi) - np.pi
    curv = (turn / np.maximum(g.lanes.length, 1e-3)).astype(np.float32)
    return dataclasses.replace(
        g, lanes=NodeSet(LAYOUT.lanes, {**g.lanes.arrays, "curvature": curv})
    )


# 3. the code using it
class CurvatureLaneEncoder(LaneEncoder):
    inputs = (*LaneEncoder.inputs, "curvature")

    def __init__(self, config: ModelConfig) -> None:
        super().__init__(config)
        self.curvature = nn.Linear(1, config.hidden)

    def forward(self, *, curvature: torch.Tensor, **lane: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        return super().forward(**lane) + self.curvature(curvature[:, None] * 100.0)


@pytest.fixture(scope="module")
def graphs() -> list[SceneGraph]:
    return [
        with_curvature(build_scene_graph(generate_scenario(s, SynthConfig.preset("small")), CFG))
        for s in range(3)
    ]


def _read_shard(path: Path, gs: list[SceneGraph]) -> list[SceneGraph]:
    """What GraphCache.__getitem__ does for every scene of one shard, with ``LAYOUT``."""
    reader = open_shard_file(path)
    assert reader.schema.equals(cache_schema(CFG, LAYOUT), check_metadata=True)
    # open_cache with this version's layout compares the same way, and refuses such a shard
    assert not reader.schema.equals(cache_schema(CFG), check_metadata=True)
    shapes = cache_shapes(CFG, LAYOUT)
    out = []
    for i, g in enumerate(gs):
        counts = SceneCounts(
            g.scenario_ids[0], g.agents.num_nodes, g.lanes.num_nodes,
            {r: g.relations[r].num_edges for r in g.relations},
        )  # fmt: skip
        batch = reader.get_batch(i)
        check_scene(batch, shapes, counts, f"{path}, scene {i}", LAYOUT)
        back = batch_to_graph(batch, shapes, LAYOUT)
        check_graph(back, f"{path}, scene {i}", CFG, LAYOUT)
        out.append(back)
    return out


def test_extra_lane_field_flows_build_cache_collate_batch_model(
    graphs: list[SceneGraph], tmp_path: Path
) -> None:
    assert "curvature" not in SCHEMA.lanes  # the shared schema is untouched
    for g in graphs:
        g.validate(CFG, LAYOUT)
        assert np.abs(g.lanes.curvature).max() > 1e-3  # the synthetic maps have curved lanes
    # cache: the column exists, and every scene reads back equal, dtype and all
    path = tmp_path / "shard-00000.arrow"
    write_shard(graphs, path, CFG, LAYOUT)
    assert cache_schema(CFG, LAYOUT).field("lane.curvature").type.value_type == "float"
    back = _read_shard(path, graphs)
    for g, b in zip(graphs, back, strict=True):
        assert b.lanes.spec == LAYOUT.lanes and b.lanes.curvature.dtype == np.float32
        np.testing.assert_array_equal(b.lanes.curvature, g.lanes.curvature)
        np.testing.assert_array_equal(b.lanes.points, g.lanes.points)
    # collate and GraphBatch: same name, concatenated in scene order
    col = collate(back)
    col.validate(CFG, LAYOUT)
    want = np.concatenate([g.lanes.curvature for g in graphs])
    np.testing.assert_array_equal(col.lanes.curvature, want)
    batch = GraphBatch.from_graph(col)
    assert batch.lanes.curvature.dtype == torch.float32
    assert torch.equal(batch.lanes.curvature, torch.from_numpy(want))
    moved = batch.to("meta")
    assert moved.lanes.curvature.device.type == "meta"
    assert moved.lanes.signal_state.device.type == "meta"
    if torch.cuda.is_available():
        assert batch.pin_memory().lanes.curvature.is_pinned()
    # the model: a lane encoder that asks for the field by name gets it, and it matters
    torch.manual_seed(0)
    config = ModelConfig.preset("tiny")
    model = SparSceneModel(config)
    model.lane_encoder = CurvatureLaneEncoder(config)
    model.eval()
    with torch.no_grad():
        out = model(batch).trajectories
        flat = dataclasses.replace(
            batch, lanes=batch.lanes.replace(curvature=torch.zeros_like(batch.lanes.curvature))
        )
        changed = model(flat).trajectories
    assert out.shape == (batch.num_agents, config.num_modes, config.future_steps, 2)
    assert torch.isfinite(out).all() and not torch.equal(out, changed)


def test_to_and_pin_memory_map_every_tensor(graphs: list[SceneGraph]) -> None:
    batch = GraphBatch.from_graph(collate(graphs))
    seen: list[torch.Tensor] = []

    def record(t: torch.Tensor) -> torch.Tensor:
        seen.append(t)
        return t.to("meta")

    moved = map_tensors(record, batch)
    fields_per_set = len(LAYOUT.agents.fields) + len(LAYOUT.lanes.fields)
    # nodes + scene indices + decoder order + per relation (edge_index, ptr, kind, attr)
    assert len(seen) == fields_per_set + 2 + 1 + 4 * len(batch.edges)
    assert isinstance(moved.lanes, TensorSet) and moved.lanes.spec is batch.lanes.spec
    assert (
        moved.edges["A2L"].ptr.device.type == "meta"
        and moved.decoder_counts == batch.decoder_counts
    )
    assert moved.scenario_ids == batch.scenario_ids
