"""GatedGraphAttention against a direct per-target reference computation."""

from __future__ import annotations

import pytest
import torch
from sparmodel.attention import GatedGraphAttention


def _edge_kv(layer: GatedGraphAttention, xs, xd, ei, emb):
    """``(k, v)`` ``[E, H, D]`` of every edge, by the formula of the layer's message function
    (``mlp``: one explicit MLP on the concatenation ``[LN(x_i), LN(x_j), e_ij]``)."""
    h, d = layer.heads, layer.head_dim
    ns, nd = layer.norm_src(xs), layer.norm_dst(xd)
    if layer.message == "linear":
        k = layer.k(ns)[ei[0]] + layer.edge_k(emb)
        v = layer.v(ns)[ei[0]] + layer.edge_v(emb)
    else:
        msg = layer.msg
        w1 = torch.cat([msg["dst"].weight, msg["src"].weight, msg["edge"].weight], dim=1)
        z = torch.cat([nd[ei[1]], ns[ei[0]], emb], dim=1) @ w1.t() + msg["src"].bias
        k, v = msg["out"](torch.relu(z)).split(layer.hidden, dim=1)
    return k.view(-1, h, d), v.view(-1, h, d)


def _reference(layer: GatedGraphAttention, xs, xd, ei, emb):
    h, d = layer.heads, layer.head_dim
    q = layer.q(layer.norm_dst(xd)).view(-1, h, d)
    k, v = _edge_kv(layer, xs, xd, ei, emb)
    out = xd.clone()
    for i in range(xd.shape[0]):
        e = torch.nonzero(ei[1] == i).squeeze(1)
        if e.numel() == 0:
            continue
        logits = (q[i] * k[e]).sum(-1) / d**0.5  # [E_i, H]
        a = torch.softmax(logits, dim=0)
        m = layer.out((a.unsqueeze(-1) * v[e]).sum(0).reshape(-1))
        g = torch.sigmoid(layer.gate(torch.cat([xd[i], m])))
        x = xd[i] + g * (m - xd[i])
        out[i] = x + layer.ffn(x)
    return out


@pytest.mark.parametrize("message", ["linear", "mlp"])
def test_matches_reference_and_isolated_targets_keep_features(message):
    torch.manual_seed(0)
    hidden, heads = 8, 2
    layer = GatedGraphAttention(hidden, heads, ffn_mult=2, message=message)
    xs, xd = torch.randn(5, hidden), torch.randn(4, hidden)
    # CSR grouped by target; target 2 has no incoming edge
    src = torch.tensor([0, 3, 4, 1, 2, 0, 1, 4])
    dst = torch.tensor([0, 0, 0, 1, 1, 3, 3, 3])
    ptr = torch.tensor([0, 3, 5, 5, 8])
    emb = torch.randn(8, hidden)
    ei = torch.stack([src, dst])
    got = layer(xs, xd, ei, ptr, emb)
    want = _reference(layer, xs, xd, ei, emb)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(got[2], xd[2], rtol=0, atol=0)


def test_empty_relation():
    layer = GatedGraphAttention(8, 2)
    xs, xd = torch.randn(3, 8), torch.randn(2, 8)
    out = layer(
        xs,
        xd,
        torch.zeros(2, 0, dtype=torch.long),
        torch.zeros(3, dtype=torch.long),
        torch.zeros(0, 8),
    )
    torch.testing.assert_close(out, xd, rtol=0, atol=0)


def test_edge_encoder_fast_path_equals_concatenation():
    from sparmodel.config import ModelConfig
    from sparmodel.encoders import EdgeEncoder

    torch.manual_seed(0)
    enc = EdgeEncoder(ModelConfig.preset("tiny"))
    attr = torch.randn(50, 4) * torch.tensor([30.0, 30.0, 1.0, 1.0])
    kind = torch.randint(0, 5, (50,))
    torch.testing.assert_close(enc(attr, 1, kind), enc.forward_concat(attr, 1, kind))


def _csr_graph(ns: int, nd: int, e: int, seed: int):
    """Random target-grouped CSR edges; the first and the last target get no incoming edge."""
    g = torch.Generator().manual_seed(seed)
    dst = torch.sort(torch.randint(1, nd - 1, (e,), generator=g)).values
    src = torch.randint(0, ns, (e,), generator=g)
    ptr = torch.zeros(nd + 1, dtype=torch.long)
    ptr[1:] = torch.cumsum(torch.bincount(dst, minlength=nd), 0)
    return torch.stack([src, dst]), ptr


@pytest.mark.parametrize("message", ["linear", "mlp"])
def test_gradients_match_reference(message):
    torch.manual_seed(1)
    hidden, heads = 8, 2
    layer = GatedGraphAttention(hidden, heads, ffn_mult=1, message=message).double()
    xs = torch.randn(6, hidden, dtype=torch.float64, requires_grad=True)
    xd = torch.randn(5, hidden, dtype=torch.float64, requires_grad=True)
    ei, ptr = _csr_graph(6, 5, 14, seed=3)
    emb = torch.randn(14, hidden, dtype=torch.float64, requires_grad=True)

    def grads(fn):
        layer.zero_grad()
        for t in (xs, xd, emb):
            t.grad = None
        (fn() * torch.linspace(-1, 1, hidden, dtype=torch.float64)).sum().backward()
        return {n: p.grad.clone() for n, p in layer.named_parameters()}, [
            t.grad.clone() for t in (xs, xd, emb)
        ]

    got_p, got_x = grads(lambda: layer(xs, xd, ei, ptr, emb))
    want_p, want_x = grads(lambda: _reference(layer, xs, xd, ei, emb))
    assert got_p.keys() == want_p.keys()
    for n in want_p:
        torch.testing.assert_close(
            got_p[n], want_p[n], rtol=1e-9, atol=1e-12, msg=lambda m, n=n: f"{n}: {m}"
        )
    for g, w in zip(got_x, want_x, strict=True):
        torch.testing.assert_close(g, w, rtol=1e-9, atol=1e-12)


def test_matches_pyg_segment_softmax_on_a_larger_graph():
    """The CSR segment softmax and sum equal PyG's ``softmax`` + index scatter (the previous
    implementation) on a graph with many edges per target and large logits."""
    from torch_geometric.utils import softmax as pyg_softmax

    torch.manual_seed(2)
    hidden, heads = 32, 4
    layer = GatedGraphAttention(hidden, heads, ffn_mult=0)
    xs, xd = torch.randn(40, hidden) * 3, torch.randn(30, hidden) * 3
    ei, ptr = _csr_graph(40, 30, 600, seed=4)
    emb = torch.randn(600, hidden)
    with torch.no_grad():
        got = layer.aggregate(xs, xd, ei, ptr, emb)
        h, d = heads, hidden // heads
        q = layer.q(layer.norm_dst(xd)).view(-1, h, d)
        ns = layer.norm_src(xs)
        k = (layer.k(ns)[ei[0]] + layer.edge_k(emb)).view(-1, h, d)
        v = (layer.v(ns)[ei[0]] + layer.edge_v(emb)).view(-1, h, d)
        alpha = pyg_softmax((q[ei[1]] * k).sum(-1) / d**0.5, ei[1], ptr=ptr, num_nodes=30)
        want = torch.zeros(30, h, d).index_add_(0, ei[1], v * alpha.unsqueeze(-1))
        # inference mode takes the in-place branch; both must agree
        with torch.inference_mode():
            got_inf = layer.aggregate(xs, xd, ei, ptr, emb)
    torch.testing.assert_close(got, want.reshape(30, hidden), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(got_inf, got, rtol=0, atol=0)
    empty = ptr[1:] == ptr[:-1]
    assert bool(empty.any())
    assert float(got[empty].abs().max()) == 0.0


def test_edge_encoder_gradients_equal_concatenation():
    from sparmodel.config import ModelConfig
    from sparmodel.encoders import EdgeEncoder

    torch.manual_seed(0)
    # float64: the two forms are equal in exact arithmetic; in float32 the weight gradients
    # (sums over edges with cancellation) differ by ~1e-3 relative
    enc = EdgeEncoder(ModelConfig.preset("tiny")).double()
    attr = (torch.randn(40, 4) * torch.tensor([30.0, 30.0, 1.0, 1.0])).double()
    kind = torch.randint(0, 5, (40,))
    out = {}
    for name, fn in (("fast", enc.forward), ("concat", enc.forward_concat)):
        enc.zero_grad()
        fn(attr, 2, kind).square().sum().backward()
        out[name] = {n: p.grad.clone() for n, p in enc.named_parameters()}
    for n, g in out["concat"].items():
        torch.testing.assert_close(
            out["fast"][n], g, rtol=1e-9, atol=1e-12, msg=lambda m, n=n: f"{n}: {m}"
        )


def test_message_option_validation_default_and_parameters():
    from sparmodel.config import ModelConfig
    from sparmodel.model import SparSceneModel

    assert ModelConfig().message == "linear"  # the default reading of the paper's phi
    with pytest.raises(ValueError, match="message must be one of"):
        ModelConfig(message="gru")
    with pytest.raises(ValueError, match="message must be 'linear' or 'mlp'"):
        GatedGraphAttention(8, 2, message="gru")
    linear = {k for k in GatedGraphAttention(8, 2).state_dict() if not k.startswith("ffn")}
    # the linear layer keeps its parameter names (checkpoints of the default still load)
    assert {"k.weight", "v.weight", "v.bias", "edge_k.weight", "edge_v.weight"} <= linear
    assert not any(k.startswith("msg.") for k in linear)
    mlp = set(GatedGraphAttention(8, 2, message="mlp").state_dict())
    assert not mlp & {"k.weight", "v.weight", "edge_k.weight", "edge_v.weight"}
    assert {"msg.src.weight", "msg.dst.weight", "msg.edge.weight", "msg.out.weight"} <= mlp
    model = SparSceneModel(ModelConfig.preset("tiny", message="mlp"))
    assert all(layer.message == "mlp" for layer in [*model.til, *model.l2a, *model.a2a])


def test_start_closed_mixes_in_sigmoid_bias_of_the_message_and_draws_nothing():
    torch.manual_seed(0)
    layer = GatedGraphAttention(8, 2, ffn_mult=2)
    xs, xd = torch.randn(5, 8), torch.randn(4, 8)
    src = torch.tensor([0, 3, 4, 1, 2, 0, 1, 4])
    ptr = torch.tensor([0, 3, 5, 5, 8])  # target 2 has no incoming edge
    ei = torch.stack([src, torch.tensor([0, 0, 0, 1, 1, 3, 3, 3])])
    emb = torch.randn(8, 8)
    rng = torch.get_rng_state()
    layer.start_closed(-3.0)
    assert torch.equal(torch.get_rng_state(), rng)
    out = layer(xs, xd, ei, ptr, emb)
    m = layer.out(layer.aggregate(xs, xd, ei, ptr, emb))
    # the gate is sigmoid(-3) for every target and the feed-forward block adds nothing
    want = xd + torch.sigmoid(torch.tensor(-3.0)) * (m - xd)
    want[2] = xd[2]
    torch.testing.assert_close(out, want, rtol=1e-6, atol=1e-6)
    assert 0.02 < float(((out - xd).abs().max() / (m - xd).abs().max()).detach()) < 0.05
    # every part still learns: messages, gate and the zeroed feed-forward output
    out.square().sum().backward()
    for p in (layer.v.weight, layer.q.weight, layer.gate.weight, layer.gate.bias):
        assert p.grad is not None and float(p.grad.abs().max()) > 0
    assert layer.ffn is not None and float(layer.ffn[-1].weight.grad.abs().max()) > 0
