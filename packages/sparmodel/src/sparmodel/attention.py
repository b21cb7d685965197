"""The unified message-passing operator of SparScene (paper Sec. III.E, "Unified Message Passing").

For an edge ``j -> i`` with edge embedding ``e_ij`` and ``H`` heads of width ``D``:

* ``q_i = W_q LN(x_i)``, ``k_j = W_k LN(x_j)``, ``v_j = W_v LN(x_j)``, ``(k_e, v_e) = W_e e_ij``,
* ``a_ij = softmax_{j in N(i)} (q_i . (k_j + k_e) / sqrt(D))`` per head (PyG's segment softmax
  over the target-grouped CSR ``ptr``),
* ``m_i = W_o sum_j a_ij (v_j + v_e)``,
* gated update ``x_i <- x_i + g_i * (m_i - x_i)`` with ``g_i = sigmoid(W_g [x_i, m_i])``;
  a target without incoming edges keeps ``x_i`` (``g_i = 0``),
* optionally a position-wise feed-forward block ``x <- x + FFN(LN(x))`` (``ffn_mult > 0``; not
  in the paper, our addition to reach its parameter budget), again only where messages arrived:
  a node without incoming edges leaves the layer unchanged.

Node projections (``W_q``, ``W_k``, ``W_v``) are applied once per node and then gathered per
edge, so the per-edge work is only the edge projection, the dot products and the weighted sum.
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch_geometric.nn import MessagePassing
from torch_geometric.utils import softmax


class GatedGraphAttention(MessagePassing):
    """One layer of multi-head graph attention with the gated update.

    ``forward(x_src [Ns, h], x_dst [Nd, h], edge_index [2, E], ptr [Nd + 1], edge_emb [E, h])
    -> [Nd, h]``; edges must be grouped by target in CSR order (``ptr`` is the CSR row pointer).
    """

    def __init__(self, hidden: int, heads: int, ffn_mult: int = 2, dropout: float = 0.0) -> None:
        super().__init__(aggr="add", node_dim=0)
        if hidden % heads:
            raise ValueError(f"hidden ({hidden}) must be divisible by heads ({heads})")
        self.hidden, self.heads, self.head_dim = hidden, heads, hidden // heads
        self.scale = 1.0 / math.sqrt(self.head_dim)
        self.norm_src = nn.LayerNorm(hidden)
        self.norm_dst = nn.LayerNorm(hidden)
        self.q = nn.Linear(hidden, hidden)
        # no key biases: a bias on k_j or k_e adds the same logit to every edge of a target,
        # which the softmax cancels (its gradient is exactly zero)
        self.k = nn.Linear(hidden, hidden, bias=False)
        self.v = nn.Linear(hidden, hidden)
        self.edge_k = nn.Linear(hidden, hidden, bias=False)
        self.edge_v = nn.Linear(hidden, hidden)
        self.out = nn.Linear(hidden, hidden)
        self.gate = nn.Linear(2 * hidden, hidden)
        self.dropout = nn.Dropout(dropout) if dropout else nn.Identity()
        self.ffn: nn.Module | None = None
        if ffn_mult > 0:
            self.ffn = nn.Sequential(
                nn.LayerNorm(hidden),
                nn.Linear(hidden, ffn_mult * hidden),
                nn.ReLU(),
                nn.Linear(ffn_mult * hidden, hidden),
            )

    def forward(  # type: ignore[override]
        self,
        x_src: torch.Tensor,
        x_dst: torch.Tensor,
        edge_index: torch.Tensor,
        ptr: torch.Tensor,
        edge_emb: torch.Tensor,
    ) -> torch.Tensor:
        ns, nd, e = x_src.shape[0], x_dst.shape[0], edge_index.shape[1]
        hh, dd = self.heads, self.head_dim
        q = self.q(self.norm_dst(x_dst)).view(nd, hh, dd)
        xs = self.norm_src(x_src)
        k, v = self.k(xs).view(ns, hh, dd), self.v(xs).view(ns, hh, dd)
        ek, ev = self.edge_k(edge_emb).view(e, hh, dd), self.edge_v(edge_emb).view(e, hh, dd)
        agg = self.propagate(
            edge_index, q=q, k=k, v=v, ek=ek, ev=ev, csr_ptr=ptr, size=(ns, nd)
        )  # [Nd, H, D]
        m = self.dropout(self.out(agg.reshape(nd, self.hidden)))
        has_in = (ptr[1:] > ptr[:-1]).unsqueeze(-1).to(m.dtype)
        g = torch.sigmoid(self.gate(torch.cat([x_dst, m], dim=-1))) * has_in
        x = x_dst + g * (m - x_dst)
        if self.ffn is not None:
            x = x + self.ffn(x) * has_in
        return x

    def message(  # type: ignore[override]
        self,
        q_i: torch.Tensor,
        k_j: torch.Tensor,
        v_j: torch.Tensor,
        ek: torch.Tensor,
        ev: torch.Tensor,
        index: torch.Tensor,
        csr_ptr: torch.Tensor,
        size_i: int | None,
    ) -> torch.Tensor:
        logits = (q_i * (k_j + ek)).sum(-1) * self.scale  # [E, H]
        # softmax in float32 even under autocast; ``csr_ptr`` selects PyG's segment path
        alpha = softmax(logits.float(), index, ptr=csr_ptr, num_nodes=size_i).to(v_j.dtype)
        return (v_j + ev) * alpha.unsqueeze(-1)
