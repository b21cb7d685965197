"""Cache blocking: block plans are exact partitions, and blocked forward/backward equal unblocked."""

from __future__ import annotations

import pytest
import torch
from graph_factory import random_graph
from scenegraph.collate import collate
from sparmodel.attention import GatedGraphAttention
from sparmodel.batch import GraphBatch
from sparmodel.blocking import Blocking, HeadCSR, map_row_blocks, target_blocks
from sparmodel.config import ModelConfig
from sparmodel.model import SparSceneModel


def _csr(nd: int, degrees: list[int], ns: int = 50, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    deg = torch.tensor(degrees, dtype=torch.long)
    assert deg.numel() == nd
    dst = torch.repeat_interleave(torch.arange(nd), deg)
    src = torch.randint(0, ns, (dst.numel(),), generator=g)
    ptr = torch.zeros(nd + 1, dtype=torch.long)
    ptr[1:] = torch.cumsum(deg, 0)
    return torch.stack([src, dst]), ptr


@pytest.mark.parametrize("max_edges", [1, 3, 7, 16, 1000])
def test_target_blocks_partition_targets_and_edges(max_edges):
    # empty targets (first, middle, last) and one target with more edges than a block
    degrees = [0, 2, 5, 0, 1, 20, 3, 0, 4, 4, 1, 0]
    ei, ptr = _csr(len(degrees), degrees)
    dst = ei[1]
    blocks = target_blocks(ptr, dst, max_edges)
    t, e = blocks.targets, blocks.edges
    assert t[0] == 0 and t[-1] == len(degrees) and e[0] == 0 and e[-1] == dst.numel()
    assert all(a < b for a, b in zip(t[:-1], t[1:], strict=True))  # no empty target range
    for t0, t1, e0, e1, local_ptr in blocks.spans():
        assert (e0, e1) == (int(ptr[t0]), int(ptr[t1]))  # targets never split
        torch.testing.assert_close(local_ptr, ptr[t0 : t1 + 1] - e0, rtol=0, atol=0)
        torch.testing.assert_close(blocks.local_dst[e0:e1], dst[e0:e1] - t0, rtol=0, atol=0)
        assert e1 - e0 < max_edges + max(degrees)
    if max_edges >= dst.numel():
        assert blocks.num_blocks == 1


def test_target_blocks_none_and_degenerate_relations():
    ei, ptr = _csr(4, [1, 2, 3, 4])
    one = target_blocks(ptr, ei[1], None)
    assert one.num_blocks == 1 and one.targets == (0, 4) and one.edges == (0, 10)
    empty = target_blocks(torch.zeros(4, dtype=torch.long), torch.zeros(0, dtype=torch.long), 2)
    assert empty.num_blocks == 1 and empty.edges == (0, 0)
    no_targets = target_blocks(
        torch.zeros(1, dtype=torch.long), torch.zeros(0, dtype=torch.long), 2
    )
    assert no_targets.targets == (0, 0)


def test_blocking_presets_and_validation():
    assert Blocking.preset("cpu") == Blocking(edges=4096, rows=512, csr=True)
    assert Blocking.preset("none") == Blocking(edges=None, rows=None, csr=False)
    assert Blocking.for_device(torch.device("cpu")) == Blocking.preset("cpu")
    assert Blocking.for_device(torch.device("cuda")) == Blocking.preset("none")
    assert Blocking.for_device(torch.device("cpu"), autograd=True) == Blocking.preset("none")
    with pytest.raises(ValueError, match="Blocking.edges must be >= 1"):
        Blocking(edges=0)
    with pytest.raises(ValueError, match="Blocking.rows must be >= 1"):
        Blocking(rows=-3)
    with pytest.raises(ValueError, match="unknown Blocking preset 'gpu'"):
        Blocking.preset("gpu")


def test_map_row_blocks_equals_one_call():
    x, y = torch.randn(23, 4), torch.randn(23, 2)
    calls: list[int] = []

    def fn(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        calls.append(a.shape[0])
        return torch.cat([a.sum(1, keepdim=True), b], 1) * 2

    want = fn(x, y)
    calls.clear()
    torch.testing.assert_close(map_row_blocks(fn, (x, y), 5), want, rtol=0, atol=0)
    assert calls == [5, 5, 5, 5, 3]
    calls.clear()
    map_row_blocks(fn, (x, y), None)
    assert calls == [23]


def test_blocked_attention_equals_unblocked_with_gradients():
    torch.manual_seed(3)
    degrees = [0, 2, 5, 0, 1, 20, 3, 0, 4, 4, 1, 0]
    ei, ptr = _csr(len(degrees), degrees, ns=9, seed=5)
    layer = GatedGraphAttention(16, 4, ffn_mult=1).double()
    xs = torch.randn(9, 16, dtype=torch.float64, requires_grad=True)
    xd = torch.randn(len(degrees), 16, dtype=torch.float64, requires_grad=True)
    emb = torch.randn(ei.shape[1], 16, dtype=torch.float64, requires_grad=True)

    def run(max_edges):
        for t in (xs, xd, emb):
            t.grad = None
        layer.zero_grad()
        out = layer(xs, xd, ei, ptr, emb, target_blocks(ptr, ei[1], max_edges))
        (out * torch.linspace(-1, 1, out.numel(), dtype=out.dtype).view_as(out)).sum().backward()
        grads = [t.grad.clone() for t in (xs, xd, emb)]
        grads += [p.grad.clone() for p in layer.parameters()]
        return out.detach(), grads

    want, want_g = run(None)
    for max_edges in (1, 4, 9):
        got, got_g = run(max_edges)
        torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)
        for g, w in zip(got_g, want_g, strict=True):
            torch.testing.assert_close(g, w, rtol=1e-10, atol=1e-12)
    with torch.inference_mode():
        got = layer(xs, xd, ei, ptr, emb, target_blocks(ptr, ei[1], 4))
    torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)


def test_blocked_model_equals_unblocked_forward_and_backward():
    g = collate([random_graph(1), random_graph(2), random_graph(3)])
    b = GraphBatch.from_graph(g)
    assert b.edges["L2A"].num_edges > 40 and b.lanes.points.shape[0] > 10
    torch.manual_seed(0)
    model = SparSceneModel(ModelConfig.preset("tiny", mode_scores=True)).double()
    for nodes, f in (("agents", "history"), ("agents", "static"), ("lanes", "points"),
                     ("lanes", "speed_limit_mph")):  # fmt: skip
        getattr(b, nodes).tensors[f] = getattr(b, nodes).tensors[f].double()
    for es in b.edges.values():
        es.tensors["attr"] = es.attr.double()

    def run(blocking):
        model.blocking = blocking
        model.zero_grad()
        out = model(b)
        assert out.scores is not None
        (out.trajectories.sum() + out.scores.sum()).backward()
        return out.trajectories.detach(), [p.grad.clone() for p in model.parameters()]

    want, want_g = run(Blocking.preset("none"))
    got, got_g = run(Blocking(edges=7, rows=3))
    torch.testing.assert_close(got, want, rtol=1e-10, atol=1e-10)
    for gg, w in zip(got_g, want_g, strict=True):
        torch.testing.assert_close(gg, w, rtol=1e-8, atol=1e-10)
    # the default on a CPU batch is the cpu preset, and gives the same result
    model.blocking = None
    with torch.no_grad():
        torch.testing.assert_close(model(b).trajectories, want, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("max_edges", [None, 5])
def test_head_csr_pattern_reads_each_edge_key_and_value_per_head(max_edges):
    degrees = [0, 2, 5, 0, 1, 9, 3, 0]
    heads = 3
    ei, ptr = _csr(len(degrees), degrees)
    blocks = target_blocks(ptr, ei[1], max_edges, heads)
    assert blocks.head_csr is not None and blocks.heads == heads
    for b, (t0, t1, e0, e1, _) in enumerate(blocks.spans()):
        csr = blocks.head_csr[b]
        nb, eb = t1 - t0, e1 - e0
        assert (csr.num_rows, csr.num_cols) == (heads * nb, 2 * heads * eb)
        assert csr.crow.dtype == csr.col_k.dtype == torch.int32
        torch.testing.assert_close(csr.offsets, csr.crow.long(), rtol=0, atol=0)
        # brute force: row h * nb + i lists edges of target t0 + i; key h, value H + h
        want_k, want_v, want_row, want_len = [], [], [], []
        for h in range(heads):
            for i in range(nb):
                edges = range(int(ptr[t0 + i]) - e0, int(ptr[t0 + i + 1]) - e0)
                want_len.append(len(edges))
                want_k += [j * 2 * heads + h for j in edges]
                want_v += [j * 2 * heads + heads + h for j in edges]
                want_row += [h * nb + i] * len(edges)
        assert csr.crow.diff().tolist() == want_len
        assert csr.col_k.tolist() == want_k and csr.col_v.tolist() == want_v
        assert csr.row.tolist() == want_row


def test_head_csr_of_an_empty_block():
    csr = HeadCSR.of_block(torch.zeros(4, dtype=torch.long), torch.zeros(0, dtype=torch.long), 2)
    assert csr.crow.tolist() == [0] * 7 and csr.col_k.numel() == 0 and csr.num_cols == 0


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_csr_attention_equals_segment_attention(dtype):
    """The inference-only CSR kernels give the segment path's values, with empty targets,
    a target larger than a block, and blocks of one target."""
    torch.manual_seed(4)
    degrees = [0, 2, 5, 0, 1, 20, 3, 0, 4, 4, 1, 0]
    ei, ptr = _csr(len(degrees), degrees, ns=9, seed=6)
    layer = GatedGraphAttention(16, 4, ffn_mult=1).to(dtype)
    xs, xd = torch.randn(9, 16, dtype=dtype) * 3, torch.randn(len(degrees), 16, dtype=dtype) * 3
    emb = torch.randn(ei.shape[1], 16, dtype=dtype)
    tol = 1e-12 if dtype == torch.float64 else 1e-5
    with torch.no_grad():
        want = layer(xs, xd, ei, ptr, emb, target_blocks(ptr, ei[1], None))
        for max_edges in (None, 1, 6):
            blocks = target_blocks(ptr, ei[1], max_edges, heads=4)
            torch.testing.assert_close(
                layer(xs, xd, ei, ptr, emb, blocks), want, rtol=tol, atol=tol
            )
        with torch.inference_mode():
            blocks = target_blocks(ptr, ei[1], 6, heads=4)
            torch.testing.assert_close(
                layer(xs, xd, ei, ptr, emb, blocks), want, rtol=tol, atol=tol
            )
        # an empty relation on the CSR path leaves every target as it was
        none = torch.zeros(2, 0, dtype=torch.long)
        zptr = torch.zeros(len(degrees) + 1, dtype=torch.long)
        out = layer(xs, xd, none, zptr, emb[:0], target_blocks(zptr, none[1], 6, heads=4))
        torch.testing.assert_close(out, xd, rtol=0, atol=0)
    # with autograd the CSR patterns are ignored (their kernels have no backward): same result
    got = layer(xs, xd, ei, ptr, emb, target_blocks(ptr, ei[1], 6, heads=4))
    assert got.requires_grad
    torch.testing.assert_close(got.detach(), want, rtol=tol, atol=tol)


def test_model_inference_with_csr_kernels_equals_without():
    g = collate([random_graph(4), random_graph(5)])
    b = GraphBatch.from_graph(g)
    torch.manual_seed(1)
    model = SparSceneModel(ModelConfig.preset("tiny")).eval()
    with torch.inference_mode():
        model.blocking = Blocking(edges=9, rows=4, csr=False)
        want = model(b).trajectories
        model.blocking = Blocking(edges=9, rows=4, csr=True)
        got = model(b).trajectories
        model.blocking = Blocking.preset("cpu")
        default = model(b).trajectories
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(default, want, rtol=1e-5, atol=1e-5)
