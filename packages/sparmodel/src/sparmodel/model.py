"""SparSceneModel: encoders -> TiL -> L2A -> A2A -> type-specific multi-modal decoders.

Paper Sec. III.C-III.F. The whole (collated) batch is one block-diagonal graph: no Python loop
over scenes or agents; the only loop over groups is over the three decoders (vehicle,
pedestrian, cyclist), which select their agents with ``index_select``.

Decoder routing (WOMD ``ObjectType`` code -> decoder): VEHICLE (1) -> vehicle, PEDESTRIAN (2) ->
pedestrian, CYCLIST (3) -> cyclist, UNSET (0) and OTHER (4) -> vehicle (WOMD never asks to
predict them; they still get a trajectory so every agent row is filled).
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import TypeVar

import torch
from torch import nn

from sparmodel.attention import GatedGraphAttention
from sparmodel.batch import DECODER_NAMES, DECODER_OF_TYPE, RELATION_IDS, GraphBatch, TensorSet
from sparmodel.blocking import Blocking, TargetBlocks, map_row_blocks, target_blocks
from sparmodel.config import CLOSED_GATE_BIAS, ModelConfig
from sparmodel.encoders import AgentEncoder, EdgeEncoder, LaneEncoder, mlp

_M = TypeVar("_M", bound=nn.Module)


def _build(base: int, name: str, make: Callable[[], _M]) -> _M:
    """``make()`` with its parameters drawn from a random stream of their own, seeded by
    ``(base, name)``; the global torch RNG is left where it was."""
    digest = hashlib.blake2b(f"{base}/{name}".encode(), digest_size=8).digest()
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int.from_bytes(digest, "little") >> 1)
        return make()


@dataclass
class ModelOutput:
    """``trajectories`` ``[Na, M, F, 2]`` in each agent's frame (metres);
    ``scores`` ``[Na, M]`` mode logits when ``ModelConfig.mode_scores`` else ``None``."""

    trajectories: torch.Tensor
    scores: torch.Tensor | None


def bezier_basis(future_steps: int, degree: int) -> torch.Tensor:
    """``[F, degree]`` Bernstein polynomials ``C(n, k) u^k (1 - u)^(n - k)``, ``k = 1..n``, at
    ``u = j / F`` for the future steps ``j = 1..F``: a Bezier curve whose control point 0 is the
    agent's current position (the origin of its frame), so that point is left out."""
    u = torch.arange(1, future_steps + 1, dtype=torch.float64) / future_steps
    k = torch.arange(1, degree + 1, dtype=torch.float64)
    binom = torch.exp(
        torch.lgamma(torch.tensor(degree + 1.0))
        - torch.lgamma(k + 1)
        - torch.lgamma(degree - k + 1)
    )
    return (binom * u[:, None] ** k * (1 - u[:, None]) ** (degree - k)).float()


class TrajectoryDecoder(nn.Module):
    """One object type: context MLP, ``M`` learnable mode embeddings, trajectory MLP.

    ``x`` ``[N, 3 * hidden]`` -> ``([N, M, F, 2], [N, M] | None)``. The MLP emits the ``F``
    positions (``trajectory_param="positions"``, the paper's) or ``bezier_degree`` control
    points mapped to the positions by :func:`bezier_basis` (``"bezier"``).
    """

    basis: torch.Tensor | None

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        d = config.decoder_hidden
        self.num_modes, self.future_steps = config.num_modes, config.future_steps
        self.output_scale = config.output_scale
        self.context = mlp(3 * config.hidden, d, d, config.dropout)
        self.mode_embedding = nn.Parameter(torch.randn(config.num_modes, d) * 0.5)
        if config.trajectory_param == "bezier":
            self.register_buffer(
                "basis", bezier_basis(config.future_steps, config.bezier_degree), persistent=False
            )
            outputs = config.bezier_degree
        else:
            self.basis = None
            outputs = config.future_steps
        self.outputs = outputs
        self.head = mlp(d, d, 2 * outputs, config.dropout)
        self.score: nn.Module | None = None
        if config.mode_scores:
            # no output bias: a bias shared by all modes cancels in the softmax
            self.score = nn.Sequential(
                nn.Linear(d, d // 2),
                nn.LayerNorm(d // 2),
                nn.ReLU(),
                nn.Linear(d // 2, 1, bias=False),
            )

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        z = torch.relu(self.context(x).unsqueeze(1) + self.mode_embedding)  # [N, M, d]
        raw = self.head(z).view(x.shape[0], self.num_modes, self.outputs, 2)
        traj = raw if self.basis is None else torch.einsum("fk,nmkc->nmfc", self.basis, raw)
        scores = self.score(z).squeeze(-1) if self.score is not None else None
        return traj * self.output_scale, scores


class SparSceneModel(nn.Module):
    """The SparScene scene encoder with its lightweight decoders.

    ``forward(batch: GraphBatch) -> ModelOutput``. Stages by ``config.variant``: ``full`` runs TiL
    (``A2L``, agent -> lane), L2A (``L2A``, lane -> agent) and A2A (``A2A``); ``AL+G12`` drops A2A;
    ``AL+G2`` keeps only L2A. A dropped stage passes its input feature on to the decoder.

    ``blocking`` sets the cache blocking of the forward pass (:mod:`sparmodel.blocking`;
    ``None``: :meth:`Blocking.for_device` of the batch, i.e. blocked for inference on a CPU and
    unblocked for training or CUDA). It changes the schedule, not the result, and is not part
    of the checkpoint.

    Initial weights: one draw from the global torch RNG seeds a stream per module, named as in
    the state dict (``til.0``, ``decoders.vehicle``, ...). Variants built after the same seed
    start their common modules alike, so seed-paired runs differ by the stages alone.
    """

    decoder_of_type: torch.Tensor

    def __init__(self, config: ModelConfig, blocking: Blocking | None = None) -> None:
        super().__init__()
        self.config = config
        self.blocking = blocking
        h = config.hidden
        # one draw from the global RNG seeds every module's own stream, by the module's name:
        # variants built after the same seed share the initial weights of the modules they
        # have in common (AL+G12's decoders are full's), and the global RNG moves on alike
        base = int(torch.randint(0, 2**62, (), dtype=torch.int64))

        def attention(name: str) -> GatedGraphAttention:
            return _build(base, name, lambda: GatedGraphAttention(
                h, config.heads, config.ffn_mult, config.dropout, config.message
            ))  # fmt: skip

        def stack(stage: str, n: int) -> nn.ModuleList:
            return nn.ModuleList(attention(f"{stage}.{i}") for i in range(n))

        self.agent_encoder = _build(base, "agent_encoder", lambda: AgentEncoder(config))
        self.lane_encoder = _build(base, "lane_encoder", lambda: LaneEncoder(config))
        self.edge_encoder = _build(base, "edge_encoder", lambda: EdgeEncoder(config))
        self.til = stack("til", config.til_layers if config.use_til else 0)
        self.l2a = stack("l2a", config.l2a_layers if config.use_l2a else 0)
        self.a2a = stack("a2a", config.a2a_layers if config.use_a2a else 0)
        if config.a2a_closed_init:
            for layer in self.a2a:
                assert isinstance(layer, GatedGraphAttention)
                layer.start_closed(CLOSED_GATE_BIAS)
        self.decoders = nn.ModuleDict({
            name: _build(base, f"decoders.{name}", lambda: TrajectoryDecoder(config))
            for name in DECODER_NAMES
        })  # fmt: skip
        self.register_buffer(
            "decoder_of_type", torch.tensor(DECODER_OF_TYPE, dtype=torch.int64), persistent=False
        )

    def _blocking(self, device: torch.device) -> Blocking:
        if self.blocking is not None:
            return self.blocking
        return Blocking.for_device(device, autograd=torch.is_grad_enabled())

    def _edges(
        self, batch: GraphBatch, name: str, blocking: Blocking
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, TargetBlocks]:
        """Edge index, CSR ``ptr``, encoded edges ``[E, hidden]`` and the blocks of a relation."""
        es = batch.edges[name]
        relation = RELATION_IDS[name]
        emb = map_row_blocks(
            lambda attr, kind: self.edge_encoder(attr, relation, kind),
            (es.attr, es.kind),
            blocking.edges,
        )
        # the CSR attention kernels serve inference on a CPU (they have no backward)
        csr = blocking.csr and not torch.is_grad_enabled() and es.ptr.device.type == "cpu"
        heads = self.config.heads if csr else None
        blocks = target_blocks(es.ptr, es.edge_index[1], blocking.edges, heads)
        return es.edge_index, es.ptr, emb, blocks

    @staticmethod
    def _encode_nodes(
        encoder: AgentEncoder | LaneEncoder, nodes: TensorSet, rows: int | None
    ) -> torch.Tensor:
        """``encoder`` on the fields it names (``encoder.inputs``), in blocks of ``rows``."""
        names = encoder.inputs
        return map_row_blocks(
            lambda *t: encoder(**dict(zip(names, t, strict=True))),
            [nodes[n] for n in names],
            rows,
        )

    def encode(self, batch: GraphBatch) -> torch.Tensor:
        """Decoder input ``[Na, 3 * hidden]``: agent feature after encoder, after L2A, after A2A."""
        blocking = self._blocking(batch.device)
        h_agent = self._encode_nodes(self.agent_encoder, batch.agents, blocking.rows)
        h_lane = self._encode_nodes(self.lane_encoder, batch.lanes, blocking.rows)
        if len(self.til):
            ei, ptr, emb, blocks = self._edges(batch, "A2L", blocking)
            for layer in self.til:
                h_lane = layer(h_agent, h_lane, ei, ptr, emb, blocks)
        h_l2a = h_agent
        if len(self.l2a):
            ei, ptr, emb, blocks = self._edges(batch, "L2A", blocking)
            for layer in self.l2a:
                h_l2a = layer(h_lane, h_l2a, ei, ptr, emb, blocks)
        h_a2a = h_l2a
        if len(self.a2a):
            ei, ptr, emb, blocks = self._edges(batch, "A2A", blocking)
            for layer in self.a2a:
                h_a2a = layer(h_a2a, h_a2a, ei, ptr, emb, blocks)
        return torch.cat([h_agent, h_l2a, h_a2a], dim=-1)

    def decode(
        self,
        features: torch.Tensor,
        object_type: torch.Tensor,
        plan: tuple[torch.Tensor, tuple[int, ...]] | None = None,
    ) -> ModelOutput:
        """Route every agent to its type's decoder (masking by index, no per-agent loop; the
        agents of a type are decoded in blocks of ``Blocking.rows``). ``plan``: the batch's
        ``(decoder_order, decoder_counts)`` made on the host, which spares the per-type
        ``nonzero`` (a host sync on CUDA); without it the routing is computed here."""
        n, cfg = features.shape[0], self.config
        rows = self._blocking(features.device).rows
        traj = features.new_zeros(n, cfg.num_modes, cfg.future_steps, 2)
        scores = features.new_zeros(n, cfg.num_modes) if cfg.mode_scores else None
        if plan is not None:
            per_type = list(plan[0].split(list(plan[1])))
        else:
            route = self.decoder_of_type[object_type.clamp(0, len(DECODER_OF_TYPE) - 1)]
            per_type = [torch.nonzero(route == d).squeeze(1) for d in range(len(DECODER_NAMES))]
        for name, idx in zip(DECODER_NAMES, per_type, strict=True):
            # an empty type still runs once (on no rows), so every decoder takes part in backward
            for part in idx.split(rows or max(idx.numel(), 1)):
                t, s = self.decoders[name](features.index_select(0, part))
                # in place into fresh zeros: autograd records the copies, nothing is overwritten
                traj.index_copy_(0, part, t.to(traj.dtype))
                if scores is not None and s is not None:
                    scores.index_copy_(0, part, s.to(scores.dtype))
        return ModelOutput(trajectories=traj, scores=scores)

    def forward(self, batch: GraphBatch) -> ModelOutput:
        plan = None
        if batch.decoder_order is not None and batch.decoder_counts is not None:
            plan = (batch.decoder_order, batch.decoder_counts)
        return self.decode(self.encode(batch), batch.agents.object_type, plan)


def count_parameters(model: nn.Module) -> dict[str, int]:
    """Trainable parameters per top-level child module, plus ``"total"``."""
    counts = {
        name: sum(p.numel() for p in child.parameters() if p.requires_grad)
        for name, child in model.named_children()
    }
    counts = {k: v for k, v in counts.items() if v}
    counts["total"] = sum(p.numel() for p in model.parameters() if p.requires_grad)
    return counts
