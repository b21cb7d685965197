"""SparSceneModel: shapes, variants, equivariance, symmetry, parameter counts."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from graph_factory import permute_agents, random_graph, transform_poses
from scenegraph.collate import collate
from sparmodel.batch import GraphBatch
from sparmodel.config import VARIANTS, ModelConfig
from sparmodel.model import DECODER_NAMES, SparSceneModel, count_parameters


def _model(**kw) -> SparSceneModel:
    torch.manual_seed(0)
    return SparSceneModel(ModelConfig.preset("tiny", **kw)).eval()


@pytest.mark.parametrize("variant", VARIANTS)
def test_each_variant_builds_runs_and_backprops(variant):
    g = collate([random_graph(1), random_graph(2)])
    b = GraphBatch.from_graph(g)
    model = _model(variant=variant, mode_scores=True)
    out = model(b)
    assert out.trajectories.shape == (b.num_agents, 6, 80, 2)
    assert out.scores is not None and out.scores.shape == (b.num_agents, 6)
    assert torch.isfinite(out.trajectories).all()
    out.trajectories.square().mean().backward()
    expected_stages = {"full": (1, 2, 2), "AL+G12": (1, 2, 0), "AL+G2": (0, 2, 0)}[variant]
    assert (len(model.til), len(model.l2a), len(model.a2a)) == expected_stages
    # every built parameter receives a gradient (no dead modules for DDP)
    missing = [n for n, p in model.named_parameters() if p.grad is None and "score" not in n]
    assert missing == []


def test_scores_none_when_disabled_and_paper_preset_has_none():
    b = GraphBatch.from_graph(random_graph(3))
    assert _model(mode_scores=False)(b).scores is None
    assert ModelConfig.preset("paper").mode_scores is False


def test_dropped_stage_passes_feature_on():
    """AL+G2 has no A2A: the third decoder block equals the second (after L2A)."""
    b = GraphBatch.from_graph(random_graph(4))
    feats = _model(variant="AL+G2").encode(b)
    h = ModelConfig.preset("tiny").hidden
    assert feats.shape == (b.num_agents, 3 * h)
    torch.testing.assert_close(feats[:, h : 2 * h], feats[:, 2 * h :], rtol=0, atol=0)


def test_agents_without_incoming_edges_keep_their_feature():
    """Invisible agents receive no L2A/A2A edges: their L2A and A2A features equal the
    encoder feature (the gate is closed where a target has no edges)."""
    g = random_graph(5, num_agents=10)
    b = GraphBatch.from_graph(g)
    feats = _model().encode(b)
    h = ModelConfig.preset("tiny").hidden
    lonely = ~torch.from_numpy(g.agents.visible)
    assert lonely.any()
    torch.testing.assert_close(feats[lonely, h : 2 * h], feats[lonely, :h], rtol=0, atol=0)
    torch.testing.assert_close(feats[lonely, 2 * h :], feats[lonely, :h], rtol=0, atol=0)
    assert not torch.equal(feats[~lonely, h : 2 * h], feats[~lonely, :h])


def test_type_routing_uses_the_type_decoder():
    """Changing only the pedestrian decoder changes only pedestrian outputs; OTHER/UNSET use the
    vehicle decoder."""
    g = random_graph(6, num_agents=10)
    b = GraphBatch.from_graph(g)
    model = _model()
    before = model(b).trajectories.detach()
    with torch.no_grad():
        for p in model.decoders["pedestrian"].parameters():
            p.add_(0.5)
    after = model(b).trajectories.detach()
    changed = (before - after).abs().flatten(1).amax(1) > 0
    assert torch.equal(changed, b.agents.object_type == 2)
    with torch.no_grad():
        for p in model.decoders["vehicle"].parameters():
            p.add_(0.5)
    after2 = model(b).trajectories.detach()
    changed_v = (after - after2).abs().flatten(1).amax(1) > 0
    assert torch.equal(changed_v, torch.isin(b.agents.object_type, torch.tensor([0, 1, 4])))
    assert DECODER_NAMES == ("vehicle", "pedestrian", "cyclist")


def test_permutation_equivariance():
    g = random_graph(7, num_agents=11, num_lanes=13)
    perm = np.random.default_rng(0).permutation(g.agents.num_nodes)
    model = _model(mode_scores=True)
    out = model(GraphBatch.from_graph(g))
    out_p = model(GraphBatch.from_graph(permute_agents(g, perm)))
    p = torch.from_numpy(perm)
    torch.testing.assert_close(out_p.trajectories, out.trajectories[p], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(out_p.scores, out.scores[p], rtol=1e-5, atol=1e-5)


def test_scenes_in_a_batch_do_not_interact():
    g1, g2 = random_graph(8), random_graph(9)
    model = _model()
    both = model(GraphBatch.from_graph(collate([g1, g2]))).trajectories
    alone = model(GraphBatch.from_graph(g2)).trajectories
    torch.testing.assert_close(both[g1.agents.num_nodes :], alone, rtol=1e-5, atol=1e-5)


def test_rotation_translation_symmetry_factory():
    """Same scene rotated and shifted (edge geometry recomputed from the new poses): the
    agent-frame outputs do not change."""
    g = random_graph(10)
    g2 = transform_poses(g, angle=1.234, shift=(-5432.1, 789.0))
    assert not np.allclose(g.agents.pose, g2.agents.pose)
    model = _model()
    a = model(GraphBatch.from_graph(g)).trajectories
    b = model(GraphBatch.from_graph(g2)).trajectories
    torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4)


def test_parameter_counts():
    counts = count_parameters(SparSceneModel(ModelConfig.preset("paper")))
    assert 3.0e6 <= counts["total"] <= 3.4e6  # the paper reports 3.2 M (Tab. II)
    assert sum(v for k, v in counts.items() if k != "total") == counts["total"]
    assert set(counts) == {
        "agent_encoder",
        "lane_encoder",
        "edge_encoder",
        "til",
        "l2a",
        "a2a",
        "decoders",
        "total",
    }
    small = count_parameters(SparSceneModel(ModelConfig.preset("cpu-small", variant="AL+G2")))
    assert "til" not in small and "a2a" not in small


def test_config_validation_and_json_roundtrip():
    cfg = ModelConfig.preset("cpu-small", variant="AL+G12", mode_scores=True)
    assert ModelConfig.from_json(cfg.to_json()) == cfg
    with pytest.raises(ValueError, match="variant"):
        ModelConfig(variant="G3")
    with pytest.raises(ValueError, match="divisible"):
        ModelConfig(hidden=30, heads=4)
    with pytest.raises(ValueError, match="unknown ModelConfig preset"):
        ModelConfig.preset("huge")
    with pytest.raises(ValueError, match="unknown fields"):
        ModelConfig.from_dict({"hidden": 8, "bogus": 1})


def test_decoder_plan_from_the_batch_spares_nonzero_and_changes_nothing(monkeypatch):
    """The batch carries the per-type decoder routing made on the host (no ``nonzero`` host
    sync on CUDA); the forward with it is bit-identical to routing in the model."""
    import dataclasses

    g = collate([random_graph(6), random_graph(7)])
    b = GraphBatch.from_graph(g)
    types = b.agents.object_type.numpy()
    assert b.decoder_counts is not None and b.decoder_order is not None
    assert sum(b.decoder_counts) == b.num_agents and len(set(types.tolist())) > 1
    model = _model(mode_scores=True)
    expected = model(dataclasses.replace(b, decoder_order=None, decoder_counts=None))

    def no_nonzero(*args, **kwargs):
        raise AssertionError("nonzero called in the forward pass")

    monkeypatch.setattr(torch, "nonzero", no_nonzero)
    got = model(b)
    assert torch.equal(got.trajectories, expected.trajectories)
    assert got.scores is not None and expected.scores is not None
    assert torch.equal(got.scores, expected.scores)
    moved = b.to("cpu", non_blocking=True)
    assert moved.decoder_counts == b.decoder_counts and torch.equal(
        moved.decoder_order, b.decoder_order
    )


def test_a2a_closed_init_changes_only_the_a2a_gates_and_feed_forward_outputs():
    """``a2a_closed_init``: the same random draws as the default model, except the A2A gates
    (weight 0, bias CLOSED_GATE_BIAS) and A2A feed-forward output layers (0), so each A2A
    layer moves an agent's feature by sigmoid(-3) of its message; AL+G12 is unaffected."""
    from sparmodel.config import CLOSED_GATE_BIAS

    default, closed = _model(), _model(a2a_closed_init=True)
    sd, sc = default.state_dict(), closed.state_dict()
    changed = sorted(k for k in sd if not torch.equal(sd[k], sc[k]))
    assert changed == sorted(
        f"a2a.{i}.{p}"
        for i in range(2)
        for p in ("gate.weight", "gate.bias", "ffn.3.weight", "ffn.3.bias")
    )
    assert torch.equal(
        sc["a2a.1.gate.bias"], torch.full_like(sc["a2a.1.gate.bias"], CLOSED_GATE_BIAS)
    )
    b = GraphBatch.from_graph(random_graph(6, num_agents=10))
    h = ModelConfig.preset("tiny").hidden
    with torch.no_grad():
        f_default, f_closed = default.encode(b), closed.encode(b)
    torch.testing.assert_close(f_closed[:, : 2 * h], f_default[:, : 2 * h], rtol=0, atol=0)
    moved = (f_closed[:, 2 * h :] - f_closed[:, h : 2 * h]).abs().max()
    moved_default = (f_default[:, 2 * h :] - f_default[:, h : 2 * h]).abs().max()
    assert 0 < float(moved) < 0.2 * float(moved_default)
    g12 = _model(variant="AL+G12", a2a_closed_init=True).state_dict()
    assert all(torch.equal(v, _model(variant="AL+G12").state_dict()[k]) for k, v in g12.items())
    # older configs (no field) load as the default
    old = {k: v for k, v in closed.config.to_dict().items() if k != "a2a_closed_init"}
    assert ModelConfig.from_dict(old).a2a_closed_init is False
    assert ModelConfig.from_json(closed.config.to_json()) == closed.config


def test_variants_built_after_one_seed_share_the_weights_of_their_common_modules():
    """Each module draws its initial weights from a stream seeded by (one global draw, its
    name): full, AL+G12 and AL+G2 built after one seed start with the same encoders, TiL, L2A
    and decoders (so a seed-paired comparison compares the stages, not the random draw), and
    leave the global RNG at the same place; another seed draws other weights."""
    built = {}
    after = {}
    for variant in VARIANTS:
        built[variant] = _model(variant=variant).state_dict()
        after[variant] = torch.rand(3)
    full = built["full"]
    for variant, sd in built.items():
        assert set(sd) <= set(full)
        assert all(torch.equal(v, full[k]) for k, v in sd.items()), variant
        torch.testing.assert_close(after[variant], after["full"], rtol=0, atol=0)
    assert any(k.startswith("a2a.") for k in full) and any(k.startswith("til.") for k in full)
    torch.manual_seed(1)
    other = SparSceneModel(ModelConfig.preset("tiny")).state_dict()
    for k in (
        "decoders.vehicle.head.3.weight",
        "til.0.gate.weight",
        "agent_encoder.gru.weight_hh_l0",
    ):
        assert not torch.equal(other[k], full[k]), k
    # modules of one kind draw different weights (their streams are named apart)
    assert not torch.equal(full["a2a.0.gate.weight"], full["a2a.1.gate.weight"])
    assert not torch.equal(
        full["decoders.vehicle.mode_embedding"], full["decoders.cyclist.mode_embedding"]
    )
