"""GatedGraphAttention against a direct per-target reference computation."""

from __future__ import annotations

import torch
from sparmodel.attention import GatedGraphAttention


def _reference(layer: GatedGraphAttention, xs, xd, ei, emb):
    h, d = layer.heads, layer.head_dim
    q = layer.q(layer.norm_dst(xd)).view(-1, h, d)
    ns = layer.norm_src(xs)
    k, v = layer.k(ns).view(-1, h, d), layer.v(ns).view(-1, h, d)
    ek, ev = layer.edge_k(emb).view(-1, h, d), layer.edge_v(emb).view(-1, h, d)
    out = xd.clone()
    for i in range(xd.shape[0]):
        e = torch.nonzero(ei[1] == i).squeeze(1)
        if e.numel() == 0:
            continue
        logits = (q[i] * (k[ei[0, e]] + ek[e])).sum(-1) / d**0.5  # [E_i, H]
        a = torch.softmax(logits, dim=0)
        m = layer.out((a.unsqueeze(-1) * (v[ei[0, e]] + ev[e])).sum(0).reshape(-1))
        g = torch.sigmoid(layer.gate(torch.cat([xd[i], m])))
        x = xd[i] + g * (m - xd[i])
        out[i] = x + layer.ffn(x)
    return out


def test_matches_reference_and_isolated_targets_keep_features():
    torch.manual_seed(0)
    hidden, heads = 8, 2
    layer = GatedGraphAttention(hidden, heads, ffn_mult=2)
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
