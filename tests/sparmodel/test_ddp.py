"""DDP on 2 CPU ranks (gloo) equals one process on the union of both ranks' batches."""

from __future__ import annotations

import os

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from graph_factory import random_graph
from sparmodel.config import ModelConfig
from sparmodel.data import collate_scenes
from sparmodel.model import SparSceneModel
from sparmodel.train import make_optimizer, train_step

CFG = ModelConfig.preset("tiny", mode_scores=True)
# Adam's first step is lr * g / (|g| + eps): for near-zero gradients it amplifies the float32
# summation-order noise between the two reductions, bounded by lr; 1e-4 keeps that under 1e-6
LR = 1e-4


def _graphs():
    # different sizes per rank so the global-count normalisation matters
    return [random_graph(i, num_agents=5 + 3 * i, num_lanes=8) for i in range(4)]


def _worker(rank: int, init: str, out: str, target_weight: float) -> None:
    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=init, rank=rank, world_size=2)
    try:
        torch.manual_seed(0)
        model = SparSceneModel(CFG)
        ddp = torch.nn.parallel.DistributedDataParallel(model)
        opt = make_optimizer(ddp, lr=LR)
        graphs = _graphs()
        batch = collate_scenes(graphs[:1] if rank == 0 else graphs[1:])
        stats = train_step(ddp, batch, opt, grad_clip=0.5, target_weight=target_weight)
        if rank == 0:
            grads = {n: p.grad.clone() for n, p in model.named_parameters()}
            torch.save({"state": model.state_dict(), "loss": stats.loss, "grads": grads}, out)
    finally:
        dist.destroy_process_group()


# 3.0: the weighted mean divides by the weight sum of both ranks, not by the local one
@pytest.mark.parametrize("target_weight", [1.0, 3.0])
def test_two_rank_step_equals_single_process_union(tmp_path, target_weight):
    init = f"file://{tmp_path / 'pg_init'}"
    out = str(tmp_path / "rank0.pt")
    # fork where available: the children inherit the imported modules (spawn re-imports torch
    # and PyG in each child, ~10x slower on a busy machine); the parent runs with one intra-op
    # thread (conftest), so there is no OpenMP pool to break across fork
    method = "fork" if "fork" in mp.get_all_start_methods() else "spawn"
    mp.start_processes(
        _worker, args=(init, out, target_weight), nprocs=2, join=True, start_method=method
    )
    ddp_result = torch.load(out, weights_only=True)

    torch.manual_seed(0)
    model = SparSceneModel(CFG)
    initial = {k: v.clone() for k, v in model.state_dict().items()}
    opt = make_optimizer(model, lr=LR)
    stats = train_step(
        model, collate_scenes(_graphs()), opt, grad_clip=0.5, target_weight=target_weight
    )
    assert abs(stats.loss - ddp_result["loss"]) < 1e-6 * max(1.0, stats.loss)
    for n, p in model.named_parameters():  # all-reduced (clipped) gradients agree
        torch.testing.assert_close(ddp_result["grads"][n], p.grad, rtol=1e-5, atol=1e-7)
    moved = 0
    grads = {n: p.grad for n, p in model.named_parameters()}
    for k, v in model.state_dict().items():
        after = ddp_result["state"][k]
        # AdamW's first step moves a weight by lr * g / (|g| + eps): where |g| is within the
        # gradients' tolerance of 0 its sign is rounding noise, so there both steps are only
        # bounded by lr; elsewhere the two steps agree
        sure = grads[k].abs() > 1e-6 if k in grads else torch.ones_like(v, dtype=torch.bool)
        torch.testing.assert_close(after[sure], v[sure], rtol=0, atol=1e-6)
        if not sure.all():
            assert float((after[~sure] - v[~sure]).abs().max()) <= 2 * LR * (1 + 1e-3)
        moved += int(not torch.equal(v, initial[k]))
    assert moved > 10  # the step really changed the weights
    assert not os.environ.get("WORLD_SIZE")
