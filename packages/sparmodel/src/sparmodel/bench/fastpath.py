"""An inference-only rewrite of :meth:`SparSceneModel.encode` with the same math, for profiling.

It reads the weights of helper M's modules and computes the same decoder input with three
changes found by profiling (``docs/benchmarks.md``, "sparmodel bench"):

1. **Edge encoder, type-embedding folded**: the first edge-MLP layer sees
   ``[attr (4), type_embedding(code) (h)]``; its ``h``-wide part depends only on the code, so
   ``W[:, 4:] @ emb + b`` is a 25-row table: per edge ``attr @ W[:, :4]^T + table[code]``
   (``4 h`` instead of ``(4 + h) h`` multiply-adds).
2. **One GEMM per projection pair**: ``k``/``v`` of the nodes and ``edge_k``/``edge_v`` of the
   edges are concatenated (``[E, 2h]`` in one product) and the gathered ``k_j``/``v_j`` are added
   into that buffer in place (no separate ``k_j + ek`` / ``v_j + ev`` tensors).
3. **CSR segment softmax and sum** (``torch.segment_reduce`` over the target ``ptr``) instead
   of PyG's ``propagate`` (``scatter_add_`` by index, plus its per-call collect overhead);
   the query is pre-scaled by ``1/sqrt(D)`` once per node.

Not used by ``sparmodel bench`` (which times the model as it is); ``python -m
sparmodel.bench.fastpath --graph BATCH.npz`` prints the largest difference to ``model.encode``
and both latencies. :class:`FastPathUnsupported` is raised when the model's modules no longer
have the expected structure.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

import torch

from sparmodel.batch import RELATION_IDS


class FastPathUnsupported(RuntimeError):
    """The model's modules do not have the structure this rewrite expects."""


def _need(obj: Any, *names: str) -> None:
    missing = [n for n in names if not hasattr(obj, n)]
    if missing:
        raise FastPathUnsupported(f"{type(obj).__name__} has no {missing}")


def _edge_table(
    enc: Any, relation: int, cache: dict[Any, Any]
) -> tuple[torch.Tensor, torch.Tensor]:
    key = ("edge", id(enc))
    if key not in cache:
        _need(enc, "mlp", "type_embedding", "inv_scale", "norm")
        lin = enc.mlp[0]
        if (
            not isinstance(lin, torch.nn.Linear)
            or lin.in_features != 4 + enc.type_embedding.embedding_dim
        ):
            raise FastPathUnsupported("edge MLP's first layer is not Linear(4 + h, h)")
        w = lin.weight
        table = enc.type_embedding.weight @ w[:, 4:].T + lin.bias  # [codes, h]
        w4 = (w[:, :4] * enc.inv_scale).T.contiguous()  # [4, h], input scale folded in
        cache[key] = (table, w4)
    return cache[key]  # type: ignore[no-any-return]


def edge_encode(enc: Any, attr: torch.Tensor, relation: int, kind: torch.Tensor,
                cache: dict[Any, Any]) -> torch.Tensor:  # fmt: skip
    """Same as ``enc(attr, relation, kind)`` (``[E, h]``)."""
    from sparmodel.encoders import NUM_EDGE_KINDS

    table, w4 = _edge_table(enc, relation, cache)
    code = relation * NUM_EDGE_KINDS + kind.clamp(0, NUM_EDGE_KINDS - 1)
    y = torch.addmm(table.index_select(0, code), attr, w4)
    for m in list(enc.mlp)[1:]:
        y = m(y)
    return enc.norm(y)  # type: ignore[no-any-return]


def attention(layer: Any, x_src: torch.Tensor, x_dst: torch.Tensor, edge_index: torch.Tensor,
              ptr: torch.Tensor, emb: torch.Tensor, cache: dict[Any, Any]) -> torch.Tensor:  # fmt: skip
    """Same as ``layer(x_src, x_dst, edge_index, ptr, emb)`` (``[Nd, h]``)."""
    _need(layer, "q", "k", "v", "edge_k", "edge_v", "out", "gate", "norm_src", "norm_dst",
          "heads", "head_dim", "hidden", "scale", "ffn")  # fmt: skip
    e = edge_index.shape[1]
    hh, dd, h = layer.heads, layer.head_dim, layer.hidden
    src, dst = edge_index[0], edge_index[1]
    key = ("attn", id(layer))
    if key not in cache:

        def bias(lin: torch.nn.Linear) -> torch.Tensor:
            return lin.bias if lin.bias is not None else torch.zeros(h, device=lin.weight.device)

        cache[key] = (
            torch.cat([layer.k.weight, layer.v.weight]).T.contiguous(),
            torch.cat([bias(layer.k), bias(layer.v)]),
            torch.cat([layer.edge_k.weight, layer.edge_v.weight]).T.contiguous(),
            torch.cat([bias(layer.edge_k), bias(layer.edge_v)]),
        )
    wkv, bkv, wekv, bekv = cache[key]
    q = layer.q(layer.norm_dst(x_dst)) * layer.scale
    kv = torch.addmm(bkv, layer.norm_src(x_src), wkv)  # [Ns, 2h]
    ekv = torch.addmm(bekv, emb, wekv)  # [E, 2h]
    ekv += kv.index_select(0, src)  # [k_j + ek | v_j + ev]
    kj, vj = ekv[:, :h], ekv[:, h:]
    logits = (q.index_select(0, dst).view(e, hh, dd) * kj.reshape(e, hh, dd)).sum(-1)  # [E, H]
    mx = torch.segment_reduce(logits, "max", offsets=ptr, axis=0)
    ex = (logits - mx.index_select(0, dst)).exp_()
    den = torch.segment_reduce(ex, "sum", offsets=ptr, axis=0).clamp_min_(1e-30)
    alpha = ex / den.index_select(0, dst)
    msg = (vj.reshape(e, hh, dd) * alpha.unsqueeze(-1)).view(e, h)
    m = layer.out(torch.segment_reduce(msg, "sum", offsets=ptr, axis=0))
    has_in = (ptr[1:] > ptr[:-1]).unsqueeze(-1).to(m.dtype)
    g = torch.sigmoid(layer.gate(torch.cat([x_dst, m], dim=-1))) * has_in
    x = x_dst + g * (m - x_dst)
    if layer.ffn is not None:
        x = x + layer.ffn(x) * has_in
    return x


def fast_encode(model: Any, batch: Any, cache: dict[Any, Any] | None = None) -> torch.Tensor:
    """Same as ``model.encode(batch)``: ``[Na, 3 h]``. ``cache`` keeps the folded weights
    between calls (pass the same dict; build a new one after the weights change)."""
    cache = {} if cache is None else cache
    _need(model, "agent_encoder", "lane_encoder", "edge_encoder", "til", "l2a", "a2a")
    h_agent = model.agent_encoder(batch.agent_history, batch.agent_static, batch.agent_type)
    h_lane = model.lane_encoder(batch.lane_points, batch.lane_type, batch.lane_signal,
                                batch.lane_speed_limit, batch.lane_stop_sign,
                                batch.lane_interpolating)  # fmt: skip

    def edges(name: str) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        es = batch.edges[name]
        emb = edge_encode(model.edge_encoder, es.attr, RELATION_IDS[name], es.kind, cache)
        return es.edge_index, es.ptr, emb

    if len(model.til):
        ei, ptr, emb = edges("A2L")
        for layer in model.til:
            h_lane = attention(layer, h_agent, h_lane, ei, ptr, emb, cache)
    h_l2a = h_agent
    if len(model.l2a):
        ei, ptr, emb = edges("L2A")
        for layer in model.l2a:
            h_l2a = attention(layer, h_lane, h_l2a, ei, ptr, emb, cache)
    h_a2a = h_l2a
    if len(model.a2a):
        ei, ptr, emb = edges("A2A")
        for layer in model.a2a:
            h_a2a = attention(layer, h_a2a, h_a2a, ei, ptr, emb, cache)
    return torch.cat([h_agent, h_l2a, h_a2a], dim=-1)


def main(argv: list[str] | None = None) -> int:
    from sparmodel.batch import GraphBatch
    from sparmodel.bench.graphio import load_graph
    from sparmodel.bench.models import ModelSpec, build_model
    from sparmodel.bench.timing import time_interleaved

    p = argparse.ArgumentParser(prog="python -m sparmodel.bench.fastpath", description=__doc__)
    p.add_argument("--graph", required=True)
    p.add_argument("--preset", default="paper")
    p.add_argument("--runs", type=int, default=10)
    p.add_argument("--threads", type=int, default=0)
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    model, _ = build_model(ModelSpec(preset=args.preset))
    batch = GraphBatch.from_graph(load_graph(args.graph))
    cache: dict[Any, Any] = {}
    with torch.inference_mode():
        diff = (fast_encode(model, batch, cache) - model.encode(batch)).abs().max()
    print(f"max |fast - model.encode| = {float(diff):.3g}")
    st = time_interleaved(
        {"model.encode": lambda: model.encode(batch),
         "fast_encode": lambda: fast_encode(model, batch, cache)},
        "cpu", runs=args.runs, warmup=1,
    )  # fmt: skip
    for k, s in st.items():
        print(f"{k:13s} median {s.median_ms:10.2f} ms  p90 {s.p90_ms:10.2f} ms  ({s.runs} runs)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
