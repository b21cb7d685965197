"""The unified message-passing operator of SparScene (paper Sec. III.E, "Unified Message Passing").

For an edge ``j -> i`` with edge embedding ``e_ij`` and ``H`` heads of width ``D``:

* ``q_i = W_q LN(x_i)``, ``k_j = W_k LN(x_j)``, ``v_j = W_v LN(x_j)``, ``(k_e, v_e) = W_e e_ij``,
* ``a_ij = softmax_{j in N(i)} (q_i . (k_j + k_e) / sqrt(D))`` per head (segment softmax over
  the target-grouped CSR ``ptr``),
* ``m_i = W_o sum_j a_ij (v_j + v_e)``,
* with ``message="mlp"`` (:data:`sparmodel.config.MESSAGE_FUNCTIONS`) the key and value of an
  edge are instead one non-linear message function of the target, the source and the edge,
  ``[k_ij | v_ij] = W_2 relu(W_d LN(x_i) + W_s LN(x_j) + W_e e_ij + b_1) + b_2`` (the paper's
  ``phi(x_i, x_j, e_ij)``, Sec. III.E, which names it "a learnable message function" without
  fixing its form), so a message can depend on a combination such as "stopped *and* directly
  ahead" before the attention sums it; ``linear`` (the default) is the sum of projections above,
* gated update ``x_i <- x_i + g_i * (m_i - x_i)`` with ``g_i = sigmoid(W_g [x_i, m_i])``;
  a target without incoming edges keeps ``x_i`` (``g_i = 0``),
* optionally a position-wise feed-forward block ``x <- x + FFN(LN(x))`` (``ffn_mult > 0``; not
  in the paper, our addition to reach its parameter budget), again only where messages arrived:
  a node without incoming edges leaves the layer unchanged.

Implementation (exact rewrites of the formulas above, measured in ``docs/benchmarks.md``,
"Optimisations applied to the model"):

* node projections are applied once per node and then gathered per edge; ``[k | v]`` of the
  sources is one GEMM (``[Ns, 2h]``) and ``[k_e | v_e]`` of the edges another (``[E, 2h]``,
  without bias: the edge biases are added to the node biases, since only ``v_j + v_e`` is
  used), and the gathered ``[k_j | v_j]`` is added into the edge buffer in place;
* the query is scaled by ``1/sqrt(D)`` once per node;
* the softmax and the sum run over the CSR ``ptr`` with :func:`torch.segment_reduce` (edges are
  grouped by target), not an index scatter: per target the (detached) maximum is subtracted,
  ``exp`` is taken, the un-normalised messages ``exp(l_ij) (v_j + v_e)`` are summed per segment
  and the sum is divided by the segment's ``sum exp(l_ij)`` once per target and head;
* on a CPU the per-edge work runs in blocks of targets that keep its temporaries in cache
  (:mod:`sparmodel.blocking`; ``blocks=`` of :meth:`GatedGraphAttention.forward`);
* without autograd (``torch.no_grad`` / ``inference_mode``) the query-key product is formed in
  place in the gathered queries; with autograd every op is out of place where backward needs
  the input, so training gets the same gradients as the formulas above.

This used to be a ``torch_geometric`` ``MessagePassing`` with PyG's segment softmax; the
rewrite is numerically equal (``tests/sparmodel/test_attention.py`` checks both a per-target
loop and PyG's ``softmax``) and faster, and the model no longer imports ``torch_geometric``.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import nn

from sparmodel.blocking import HeadCSR, TargetBlocks, target_blocks

#: ``edge_kv(edge_emb, src, e0, e1) -> [e1 - e0, 2h]``: keys and values of a range of edges
EdgeMessages = Callable[[torch.Tensor, torch.Tensor, int, int], torch.Tensor]


def _cat_bias(lin_a: nn.Linear, lin_b: nn.Linear) -> torch.Tensor | None:
    """Bias of the stacked ``[lin_a; lin_b]`` (zeros where a layer has none)."""
    if lin_a.bias is None and lin_b.bias is None:
        return None
    w = lin_a.weight
    ba = lin_a.bias if lin_a.bias is not None else w.new_zeros(lin_a.out_features)
    bb = lin_b.bias if lin_b.bias is not None else w.new_zeros(lin_b.out_features)
    return torch.cat([ba, bb])


class GatedGraphAttention(nn.Module):
    """One layer of multi-head graph attention with the gated update.

    ``forward(x_src [Ns, h], x_dst [Nd, h], edge_index [2, E], ptr [Nd + 1], edge_emb [E, h])
    -> [Nd, h]``; edges must be grouped by target in CSR order (``ptr`` is the CSR row pointer,
    ``edge_index[1][ptr[i]:ptr[i + 1]] == i``). ``blocks`` (optional, a
    :class:`~sparmodel.blocking.TargetBlocks` of the same ``ptr``) only changes how the work is
    scheduled, not the result. ``message``: ``linear`` (sum of projections) or ``mlp``
    (non-linear ``phi(x_i, x_j, e_ij)``), see the module docstring.
    """

    # the linear message's projections (``message="linear"`` only)
    k: nn.Linear
    v: nn.Linear
    edge_k: nn.Linear
    edge_v: nn.Linear

    def __init__(
        self,
        hidden: int,
        heads: int,
        ffn_mult: int = 2,
        dropout: float = 0.0,
        message: str = "linear",
    ) -> None:
        super().__init__()
        if hidden % heads:
            raise ValueError(f"hidden ({hidden}) must be divisible by heads ({heads})")
        if message not in ("linear", "mlp"):
            raise ValueError(f"message must be 'linear' or 'mlp', got {message!r}")
        self.message = message
        self.hidden, self.heads, self.head_dim = hidden, heads, hidden // heads
        self.scale = 1.0 / math.sqrt(self.head_dim)
        self.norm_src = nn.LayerNorm(hidden)
        self.norm_dst = nn.LayerNorm(hidden)
        self.q = nn.Linear(hidden, hidden)
        self.msg: nn.ModuleDict | None = None
        if message == "linear":
            # no key biases: a bias on k_j or k_e adds the same logit to every edge of a
            # target, which the softmax cancels (its gradient is exactly zero)
            self.k = nn.Linear(hidden, hidden, bias=False)
            self.v = nn.Linear(hidden, hidden)
            self.edge_k = nn.Linear(hidden, hidden, bias=False)
            self.edge_v = nn.Linear(hidden, hidden)
        else:
            # phi(x_i, x_j, e_ij): first layer split by input (each part is projected once per
            # node or edge and gathered), hidden width = hidden, output [k | v]
            self.msg = nn.ModuleDict(
                {
                    "src": nn.Linear(hidden, hidden),
                    "dst": nn.Linear(hidden, hidden, bias=False),
                    "edge": nn.Linear(hidden, hidden, bias=False),
                    "out": nn.Linear(hidden, 2 * hidden),
                }
            )
        self.out = nn.Linear(hidden, hidden)
        self.gate = nn.Linear(2 * hidden, hidden)
        self.dropout = nn.Dropout(dropout) if dropout else nn.Identity()
        self.ffn: nn.Sequential | None = None
        if ffn_mult > 0:
            self.ffn = nn.Sequential(
                nn.LayerNorm(hidden),
                nn.Linear(hidden, ffn_mult * hidden),
                nn.ReLU(),
                nn.Linear(ffn_mult * hidden, hidden),
            )

    @torch.no_grad()
    def start_closed(self, gate_bias: float) -> None:
        """Start as (nearly) the identity: gate weights 0 and bias ``gate_bias``, so every
        target's gate is ``sigmoid(gate_bias)``, and the feed-forward block's output layer 0.
        The messages themselves keep their random initialisation (they learn while the gate
        is nearly shut, and the gate opens where they help). Draws no random numbers."""
        self.gate.weight.zero_()
        self.gate.bias.fill_(gate_bias)
        if self.ffn is not None:
            last = self.ffn[-1]
            assert isinstance(last, nn.Linear)
            last.weight.zero_()
            last.bias.zero_()

    def aggregate(
        self,
        x_src: torch.Tensor,
        x_dst: torch.Tensor,
        edge_index: torch.Tensor,
        ptr: torch.Tensor,
        edge_emb: torch.Tensor,
        blocks: TargetBlocks | None = None,
    ) -> torch.Tensor:
        """``sum_j a_ij (v_j + v_e)`` per target, ``[Nd, h]`` (zeros where no edge arrives).

        ``blocks`` (:func:`sparmodel.blocking.target_blocks` of this ``ptr``) runs the per-edge
        work block by block so its temporaries stay in cache; ``None`` is one block.
        """
        src = edge_index[0]
        if blocks is None:
            blocks = target_blocks(ptr, edge_index[1], None)
        x_dst_n = self.norm_dst(x_dst)
        q = self.q(x_dst_n) * self.scale  # [Nd, h], pre-scaled
        edge_kv = self._linear_messages(x_src) if self.msg is None else self._mlp_messages(
            x_src, x_dst_n, edge_index[1]
        )  # fmt: skip
        use_csr = (
            blocks.head_csr is not None
            and blocks.heads == self.heads
            and not torch.is_grad_enabled()
            and q.dtype in (torch.float32, torch.float64)
            and q.device.type == "cpu"
        )
        parts = []
        with warnings.catch_warnings():
            # torch.sparse CSR says once per process that it is in beta
            warnings.filterwarnings("ignore", "Sparse CSR tensor support", UserWarning)
            for b, (t0, t1, e0, e1, local_ptr) in enumerate(blocks.spans()):
                ekv = edge_kv(edge_emb, src, e0, e1)  # [Eb, 2h] = [k_ij | v_ij]
                if use_csr:
                    assert blocks.head_csr is not None
                    parts.append(self._attend_csr(q[t0:t1], ekv, blocks.head_csr[b]))
                else:
                    parts.append(
                        self._attend_segments(q[t0:t1], ekv, blocks.local_dst[e0:e1], local_ptr)
                    )
        return parts[0] if len(parts) == 1 else torch.cat(parts)

    def _linear_messages(self, x_src: torch.Tensor) -> EdgeMessages:
        """``[k_j + k_e | v_j + v_e]`` of the edges ``e0:e1`` (the paper's default form)."""
        # biases of the node and the edge projections are summed once per node (k_j + k_e needs
        # only their sum); the edge GEMM then has no bias to broadcast into its [E, 2h] output
        b_kv, b_ekv = _cat_bias(self.k, self.v), _cat_bias(self.edge_k, self.edge_v)
        if b_kv is not None and b_ekv is not None:
            b_kv = b_kv + b_ekv
        elif b_ekv is not None:
            b_kv = b_ekv
        kv = F.linear(  # [Ns, 2h] = [k | v] (+ edge biases), one GEMM
            self.norm_src(x_src), torch.cat([self.k.weight, self.v.weight]), b_kv
        )
        w_ekv = torch.cat([self.edge_k.weight, self.edge_v.weight])  # [2h, h]

        def edge_kv(edge_emb: torch.Tensor, src: torch.Tensor, e0: int, e1: int) -> torch.Tensor:
            ekv = F.linear(edge_emb[e0:e1], w_ekv)  # [Eb, 2h]
            # in place is autograd-safe: a linear layer does not keep its output
            return ekv.add_(kv.index_select(0, src[e0:e1]))

        return edge_kv

    def _mlp_messages(
        self, x_src: torch.Tensor, x_dst_n: torch.Tensor, dst: torch.Tensor
    ) -> EdgeMessages:
        """``phi(x_i, x_j, e_ij) = [k_ij | v_ij]`` of the edges ``e0:e1`` (``message="mlp"``):
        the first layer's node terms are computed once per node and gathered per edge."""
        assert self.msg is not None
        hs = self.msg["src"](self.norm_src(x_src))  # [Ns, h] (with the first layer's bias)
        hd = self.msg["dst"](x_dst_n)  # [Nd, h]
        w_e, out = self.msg["edge"], self.msg["out"]

        def edge_kv(edge_emb: torch.Tensor, src: torch.Tensor, e0: int, e1: int) -> torch.Tensor:
            z = w_e(edge_emb[e0:e1])  # [Eb, h]
            z = z.add_(hs.index_select(0, src[e0:e1])).add_(hd.index_select(0, dst[e0:e1]))
            return out(torch.relu(z))  # [Eb, 2h]

        return edge_kv

    def _attend_csr(self, q: torch.Tensor, ekv: torch.Tensor, csr: HeadCSR) -> torch.Tensor:
        """One block on CSR kernels (no autograd): ``q`` ``[Nb, h]`` pre-scaled, ``ekv``
        ``[Eb, 2h]`` -> ``[Nb, h]``; the same values as :meth:`_attend_segments`.

        Logits are one sampled product (``q`` per (target, head) row against the key rows of
        ``ekv`` viewed as ``[Eb * 2H, D]``), the softmax runs over the CSR rows, and the
        weighted sum of values is one sparse-dense product with the value rows.
        """
        nd, hh, dd = q.shape[0], self.heads, self.head_dim
        rows = ekv.view(-1, dd)  # [Eb * 2H, D]
        shape = (csr.num_rows, csr.num_cols)
        pattern = torch.sparse_csr_tensor(
            csr.crow, csr.col_k, q.new_zeros(csr.col_k.shape[0]), shape, check_invariants=False
        )
        q_heads = q.view(nd, hh, dd).transpose(0, 1).reshape(hh * nd, dd)  # (head, target) rows
        # beta=0 still reads the pattern's values (0 * NaN = NaN), hence zeros above
        logits = torch.sparse.sampled_addmm(pattern, q_heads, rows.t(), beta=0.0).values()
        # empty rows get max = -inf and den = 0; no entry reads them and their sum below is 0
        mx = torch.segment_reduce(logits, "max", offsets=csr.offsets, axis=0)  # [H * Nb]
        ex = (logits - mx.index_select(0, csr.row)).exp_()  # [H * Eb]
        den = torch.segment_reduce(ex, "sum", offsets=csr.offsets, axis=0)
        weights = torch.sparse_csr_tensor(csr.crow, csr.col_v, ex, shape, check_invariants=False)
        agg = torch.sparse.mm(weights, rows)  # [H * Nb, D]
        agg /= den.clamp_min(1e-30).unsqueeze(-1)
        return agg.view(hh, nd, dd).transpose(0, 1).reshape(nd, hh * dd)

    def _attend_segments(
        self, q: torch.Tensor, ekv: torch.Tensor, dst: torch.Tensor, ptr: torch.Tensor
    ) -> torch.Tensor:
        """One block by gathers and segment reductions (autograd-safe): ``q`` ``[Nb, h]``
        (the block's targets, pre-scaled), ``ekv`` ``[Eb, 2h]`` (``[k_j + k_e | v_j + v_e]``),
        ``dst`` ``[Eb]`` (target within the block), ``ptr`` ``[Nb + 1]`` (from 0) -> ``[Nb, h]``."""
        nd, e = q.shape[0], ekv.shape[0]
        h, hh, dd = self.hidden, self.heads, self.head_dim
        in_place = not torch.is_grad_enabled()
        kj, vj = ekv[:, :h], ekv[:, h:]
        qd = q.index_select(0, dst)  # [E, h]
        prod = qd.mul_(kj) if in_place else qd * kj
        logits = prod.view(e, hh, dd).sum(-1)  # [E, H]
        if logits.dtype in (torch.float16, torch.bfloat16):
            logits = logits.float()  # the softmax runs in fp32 under autocast
        # the maximum only shifts the logits (the softmax cancels it): detached, as PyG does
        mx = torch.segment_reduce(logits.detach(), "max", offsets=ptr, axis=0)  # [Nd, H]
        ex = (logits - mx.index_select(0, dst)).exp_()  # [E, H]
        den = torch.segment_reduce(ex, "sum", offsets=ptr, axis=0)  # [Nd, H]
        w = ex.to(vj.dtype).unsqueeze(-1)  # [E, H, 1]
        # a new contiguous tensor: segment_reduce would copy a strided view of ekv anyway
        msg = vj.view(e, hh, dd) * w  # [E, H, D] un-normalised messages
        agg = torch.segment_reduce(msg.view(e, h), "sum", offsets=ptr, axis=0)  # [Nd, h]
        # empty targets: den = 0 and agg = 0, so agg / tiny = 0 (PyG's add aggregation gives 0)
        agg = agg.view(nd, hh, dd) / den.clamp_min(1e-30).unsqueeze(-1)
        return agg.reshape(nd, h)

    def forward(
        self,
        x_src: torch.Tensor,
        x_dst: torch.Tensor,
        edge_index: torch.Tensor,
        ptr: torch.Tensor,
        edge_emb: torch.Tensor,
        blocks: TargetBlocks | None = None,
    ) -> torch.Tensor:
        agg = self.aggregate(x_src, x_dst, edge_index, ptr, edge_emb, blocks)
        m = self.dropout(self.out(agg))
        has_in = (ptr[1:] > ptr[:-1]).unsqueeze(-1).to(m.dtype)
        g = torch.sigmoid(self.gate(torch.cat([x_dst, m], dim=-1))) * has_in
        x = x_dst + g * (m - x_dst)
        if self.ffn is not None:
            x = x + self.ffn(x) * has_in
        return x
