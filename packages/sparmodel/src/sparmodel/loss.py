"""Best-of-M smooth-L1 regression loss (paper Sec. III.G; ``docs/design.md``, "Loss").

Rule, per supervised agent ``i`` and mode ``m``:
``L_im = mean over valid future steps t of sum_{x,y} SmoothL1_{beta=1 m}(yhat_imt - y_it)``;
``L_i = min_m L_im``; the batch loss is ``sum_i L_i / N`` where ``N`` counts the supervised
agents of the GLOBAL batch (all DDP ranks, ``all_reduce`` of the counts).

**Supervised agents**: agents visible at the current step (``visible``) with at least one valid
future step (``future_valid.any()``); on the WOMD test split there are none and the loss is 0.

The value returned for ``backward`` is ``world_size * sum_local / N``: DDP averages gradients over
ranks, which turns it into the gradient of ``sum_all / N``, the global mean.

Optional mode scores (``ModelConfig.mode_scores``): cross-entropy of the logits against the best
mode (the ``argmin`` above, detached), averaged the same way and weighted by ``score_weight``.

Optional agent weights ``w_i`` (:func:`agent_weights`, ``TrainConfig.target_weight``): both terms
become ``sum_i w_i L_i / W`` with ``W = sum_i w_i`` over the global batch; without weights every
``w_i`` is 1 and the code path is the paper's, bit for bit.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.distributed as dist
import torch.nn.functional as F


@dataclass
class LossOutput:
    """``loss``: scalar to back-propagate; ``regression_sum`` / ``score_sum``: detached local
    sums; ``num_supervised`` local and ``num_supervised_global`` counts; ``best_mode`` ``[S]``;
    ``per_agent`` ``[S]`` detached ``L_i``; ``supervised`` ``[Na]`` bool mask; ``weight_sum``
    the local ``sum_i w_i`` (``num_supervised`` without weights)."""

    loss: torch.Tensor
    regression_sum: torch.Tensor
    score_sum: torch.Tensor | None
    num_supervised: int
    num_supervised_global: int
    best_mode: torch.Tensor
    per_agent: torch.Tensor
    supervised: torch.Tensor
    weight_sum: float


def agent_weights(to_predict: torch.Tensor, target_weight: float) -> torch.Tensor | None:
    """``[Na]`` float32 loss weights: ``target_weight`` for the ``tracks_to_predict`` agents (the
    agents the WOMD metrics score), 1 for the other supervised agents; ``None`` when
    ``target_weight`` is 1 (the paper's unweighted mean)."""
    if target_weight == 1.0:
        return None
    if not target_weight > 0:
        raise ValueError(f"target_weight must be > 0, got {target_weight}")
    return torch.where(to_predict, float(target_weight), 1.0).to(torch.float32)


def supervised_mask(visible: torch.Tensor, future_valid: torch.Tensor) -> torch.Tensor:
    """``[Na]`` bool: visible now and at least one valid future step."""
    return visible & future_valid.any(dim=-1)


def per_mode_errors(
    trajectories: torch.Tensor, future: torch.Tensor, future_valid: torch.Tensor
) -> torch.Tensor:
    """``[S, M]`` smooth-L1 (beta 1 m, summed over x and y) averaged over valid steps.

    ``trajectories`` ``[S, M, F, 2]``, ``future`` ``[S, F, 2]``, ``future_valid`` ``[S, F]``.
    """
    err = F.smooth_l1_loss(
        trajectories.float(),
        future.float().unsqueeze(1).expand_as(trajectories),
        reduction="none",
        beta=1.0,
    ).sum(-1)  # [S, M, F]
    w = future_valid.to(err.dtype).unsqueeze(1)  # [S, 1, F]
    return (err * w).sum(-1) / w.sum(-1).clamp_min(1.0)


def _world() -> tuple[int, bool]:
    if dist.is_available() and dist.is_initialized():
        return dist.get_world_size(), True
    return 1, False


def trajectory_loss(
    trajectories: torch.Tensor,
    future: torch.Tensor,
    future_valid: torch.Tensor,
    visible: torch.Tensor,
    scores: torch.Tensor | None = None,
    score_weight: float = 1.0,
    distributed: bool | None = None,
    weights: torch.Tensor | None = None,
) -> LossOutput:
    """The training loss for one (local) batch; see the module docstring for the rule.

    ``trajectories`` ``[Na, M, F, 2]``, ``future`` ``[Na, F, 2]``, ``future_valid`` ``[Na, F]``,
    ``visible`` ``[Na]``, ``scores`` ``[Na, M]`` or ``None``, ``weights`` ``[Na]`` or ``None``
    (all 1). ``distributed=None`` reduces the supervised count (the weight sum) across ranks
    whenever a process group is initialised.
    """
    world, initialised = _world()
    if distributed is None:
        distributed = initialised
    if not distributed:
        world = 1
    sup = supervised_mask(visible, future_valid)
    idx = torch.nonzero(sup).squeeze(1)
    errors = per_mode_errors(
        trajectories.index_select(0, idx),
        future.index_select(0, idx),
        future_valid.index_select(0, idx),
    )
    per_agent, best = errors.min(dim=-1) if idx.numel() else (errors.sum(-1), idx)
    w = None if weights is None else weights.index_select(0, idx).to(per_agent.dtype)
    n_local = int(idx.numel())
    w_local = float(n_local) if w is None else float(w.sum())
    if distributed and world > 1:
        count = torch.tensor([n_local, w_local], dtype=torch.float64, device=trajectories.device)
        dist.all_reduce(count)
        n_global, w_global = int(count[0].item()), float(count[1].item())
    else:
        n_global, w_global = n_local, w_local
    denom = float(max(n_global, 1)) if w is None else max(w_global, 1e-12)
    reg_sum = per_agent.sum() if w is None else (per_agent * w).sum()
    loss = reg_sum * (world / denom)
    score_sum = None
    if scores is not None:
        picked = scores.index_select(0, idx).float()
        if w is None:
            ce = F.cross_entropy(picked, best.detach(), reduction="sum")
        else:
            ce = (F.cross_entropy(picked, best.detach(), reduction="none") * w).sum()
        loss = loss + score_weight * ce * (world / denom)
        score_sum = ce.detach()
    if n_local == 0:
        # keep every parameter in the graph (DDP) with a zero gradient
        loss = loss + 0.0 * trajectories.sum()
    return LossOutput(
        loss=loss,
        regression_sum=reg_sum.detach(),
        score_sum=score_sum,
        num_supervised=n_local,
        num_supervised_global=n_global,
        best_mode=best.detach(),
        per_agent=per_agent.detach(),
        supervised=sup,
        weight_sum=w_local,
    )
