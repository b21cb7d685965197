"""Cache blocking: run the per-edge and per-row work of a forward pass in cache-sized blocks.

Why: on a CPU the per-edge tensors of an 80-scene batch (``[E, 2h]`` float32 for 300k A2A edges
is 390 MB) live in DRAM, and the attention makes about ten memory-bound passes over them
(gather, add, multiply, exp, segment sums). Blocks of a few thousand edges keep those temporaries
in a core's L2 cache; the same holds for the GRU encoders, whose ``[N, 3h]`` gate tensors are
re-read at every time step. On this project's 2-core CPU the attention sum of one A2A layer at
80 scenes went from 566 ms to 240 ms (blocks of 2,048 edges) and the lane encoder from 789 ms
to 364 ms (blocks of 512 lanes); ``docs/benchmarks.md``, "Cache blocking".

The rewrite is exact: every block computes the same per-edge and per-target values as the
whole tensor would, a target's edges are never split across blocks (its segment softmax stays
whole), and the results are concatenated in order. On CUDA there is nothing to gain (no
per-core cache to fit, and many small kernels cost launches), and with autograd every block's
tensors are kept for backward anyway (a CPU training step of the ``paper`` preset on 8 scenes
took 1.23 s blocked against 1.03 s unblocked), so :meth:`Blocking.for_device` gives one block
in both cases: blocking is an inference optimisation for CPUs.

Without autograd, a block's attention can also run on ``torch.sparse`` CSR kernels
(:class:`HeadCSR`, ``Blocking.csr``): the query-key products of all heads as one sampled
matrix product and the weighted sum of the values as one sparse-dense product, instead of
gathering the queries per edge and summing segments (one A2A attention sum at 80 scenes,
blocks of 4,096 edges: 249 ms -> 196 ms).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch

BLOCKING_PRESETS = ("cpu", "none")
#: what a command line may name: ``auto`` (chosen per forward pass) or a preset
BLOCKING_CHOICES = ("auto", *BLOCKING_PRESETS)


@dataclass(frozen=True)
class Blocking:
    """Block sizes: ``edges`` (at most about this many edges per block of targets; a target
    with more edges gets a block of its own) and ``rows`` (nodes per block of the GRU encoders).
    ``None`` means one block. ``csr``: run the attention of a block on CSR kernels when no
    gradient is needed (CPU, float32/float64; see :class:`HeadCSR`)."""

    edges: int | None = 4096
    rows: int | None = 512
    csr: bool = True

    def __post_init__(self) -> None:
        for name in ("edges", "rows"):
            value = getattr(self, name)
            if value is not None and value < 1:
                raise ValueError(f"Blocking.{name} must be >= 1 or None, got {value}")

    @classmethod
    def preset(cls, name: str) -> Blocking:
        """``cpu`` (4,096 edges, 512 rows, CSR kernels: measured best on this project's
        2 MiB-L2 cores, ``docs/benchmarks.md``) or ``none`` (one block, no CSR kernels)."""
        if name == "cpu":
            return cls(edges=4096, rows=512, csr=True)
        if name == "none":
            return cls(edges=None, rows=None, csr=False)
        raise ValueError(f"unknown Blocking preset {name!r}; choose from {BLOCKING_PRESETS}")

    @classmethod
    def from_name(cls, name: str) -> Blocking | None:
        """A :data:`BLOCKING_CHOICES` name: ``auto`` is ``None`` (the model then asks
        :meth:`for_device` on every forward pass), anything else :meth:`preset`."""
        return None if name == "auto" else cls.preset(name)

    @classmethod
    def for_device(cls, device: torch.device, autograd: bool = False) -> Blocking:
        """``cpu`` blocking for inference on a CPU; one block on other devices or when
        ``autograd`` records the pass (training)."""
        return cls.preset("cpu" if device.type == "cpu" and not autograd else "none")


@dataclass(frozen=True)
class HeadCSR:
    """The attention pattern of one block as a CSR matrix over (head, target) rows.

    Row ``h * Nb + i`` (head ``h``, block target ``i``) holds the target's edges in CSR order,
    so head ``h``'s rows are the block's CSR pattern shifted by ``h * Eb`` entries. With the
    block's per-edge ``[k | v]`` rows (``[Eb, 2h]``, heads of width ``D``) viewed as
    ``[Eb * 2H, D]``, entry (row ``h * Nb + i``, edge ``j``) reads row ``j * 2H + h`` (its key)
    through ``col_k`` and ``j * 2H + H + h`` (its value) through ``col_v``. ``crow``
    ``[H * Nb + 1]`` and ``col_k`` / ``col_v`` ``[H * Eb]`` are int32 (int64 past 2**31),
    ``offsets`` is ``crow`` as int64 (for ``segment_reduce``), ``row`` ``[H * Eb]`` int64 the
    row of every entry; ``num_rows`` and ``num_cols`` (``Eb * 2H``) are the matrix shape.
    """

    crow: torch.Tensor
    offsets: torch.Tensor
    col_k: torch.Tensor
    col_v: torch.Tensor
    row: torch.Tensor
    num_rows: int
    num_cols: int

    @staticmethod
    def of_block(local_ptr: torch.Tensor, local_dst: torch.Tensor, heads: int) -> HeadCSR:
        """The pattern of a block with CSR ``local_ptr`` ``[Nb + 1]`` (from 0) and per-edge
        ``local_dst`` ``[Eb]``."""
        nb, eb = local_ptr.shape[0] - 1, local_dst.shape[0]
        head = torch.arange(heads, device=local_ptr.device).unsqueeze(1)  # [H, 1]
        offsets = torch.cat(
            [
                (local_ptr[:-1].unsqueeze(0) + eb * head).reshape(-1),
                local_ptr.new_full((1,), heads * eb),
            ]
        )
        col_k = (torch.arange(eb, device=local_ptr.device) * (2 * heads) + head).reshape(-1)
        idx = torch.int32 if 2 * heads * eb < 2**31 else torch.int64  # MKL takes int32
        return HeadCSR(
            crow=offsets.to(idx),
            offsets=offsets,
            col_k=col_k.to(idx),
            col_v=(col_k + heads).to(idx),
            row=(local_dst.unsqueeze(0) + nb * head).reshape(-1),
            num_rows=heads * nb,
            num_cols=2 * heads * eb,
        )


@dataclass(frozen=True)
class TargetBlocks:
    """Target-aligned blocks of one CSR relation.

    Block ``b`` holds targets ``targets[b]:targets[b + 1]`` and their edges
    ``edges[b]:edges[b + 1]``; ``local_ptr[b]`` is its CSR row pointer relative to its first
    edge (``[targets[b + 1] - targets[b] + 1]`` int64) and ``local_dst`` ``[E]`` int64 is each
    edge's target index within its block. ``head_csr`` (optional) holds each block's
    :class:`HeadCSR` for ``heads`` attention heads.
    """

    targets: tuple[int, ...]
    edges: tuple[int, ...]
    local_ptr: tuple[torch.Tensor, ...]
    local_dst: torch.Tensor
    head_csr: tuple[HeadCSR, ...] | None = None
    heads: int | None = None

    def __post_init__(self) -> None:
        n = len(self.local_ptr)
        if len(self.targets) != n + 1 or len(self.edges) != n + 1:
            raise ValueError(
                f"TargetBlocks: {n} blocks need {n + 1} cut points, got "
                f"{len(self.targets)} target and {len(self.edges)} edge cuts"
            )
        if self.head_csr is not None and (len(self.head_csr) != n or not self.heads):
            raise ValueError(
                f"TargetBlocks: head_csr needs heads and one pattern per block ({n}), got "
                f"heads={self.heads} and {len(self.head_csr)} patterns"
            )

    @property
    def num_blocks(self) -> int:
        return len(self.local_ptr)

    def spans(self) -> list[tuple[int, int, int, int, torch.Tensor]]:
        """``(t0, t1, e0, e1, local_ptr)`` of every block."""
        t, e = self.targets, self.edges
        return [(t[b], t[b + 1], e[b], e[b + 1], self.local_ptr[b]) for b in range(self.num_blocks)]


def target_blocks(
    ptr: torch.Tensor, dst: torch.Tensor, max_edges: int | None, heads: int | None = None
) -> TargetBlocks:
    """Split the targets of a CSR relation (``ptr`` ``[Nd + 1]``, ``dst`` ``[E]`` sorted) into
    consecutive blocks of about ``max_edges`` edges; ``None`` (or a relation that fits) gives
    one block. ``heads`` also builds every block's :class:`HeadCSR`.

    A block starts at every target whose first edge crosses a multiple of ``max_edges``, so a
    block holds fewer than ``max_edges`` plus the largest in-degree edges.
    """
    nd, e = ptr.shape[0] - 1, dst.shape[0]
    targets: tuple[int, ...]
    edge_cuts: tuple[int, ...]
    local_ptr: tuple[torch.Tensor, ...]
    if max_edges is None or e <= max_edges or nd <= 1:
        # one block from the shapes alone: no copy of ptr to the host (no CUDA sync)
        targets, edge_cuts, local_ptr, local_dst = (0, nd), (0, e), (ptr,), dst
    else:
        p = ptr.detach().cpu().numpy()
        starts = np.flatnonzero(np.diff(p[:-1] // max_edges)) + 1
        cuts = np.concatenate([[0], starts, [nd]]).astype(np.int64)
        # first target of every target's block, then per edge: dst minus its block's first
        block_of_target = np.repeat(np.arange(len(cuts) - 1), np.diff(cuts))
        first = torch.from_numpy(cuts[block_of_target]).to(dst.device)
        local_dst = dst - first.index_select(0, dst)
        targets = tuple(int(c) for c in cuts)
        edge_cuts = tuple(int(c) for c in p[cuts])
        local_ptr = tuple(
            ptr[t0 : t1 + 1] - e0
            for t0, t1, e0 in zip(targets[:-1], targets[1:], edge_cuts[:-1], strict=True)
        )
    csr = None
    if heads:
        csr = tuple(
            HeadCSR.of_block(lp, local_dst[e0:e1], heads)
            for lp, e0, e1 in zip(local_ptr, edge_cuts[:-1], edge_cuts[1:], strict=True)
        )
    return TargetBlocks(targets, edge_cuts, local_ptr, local_dst, csr, heads or None)


def map_row_blocks(
    fn: Callable[..., torch.Tensor], tensors: Sequence[torch.Tensor], rows: int | None
) -> torch.Tensor:
    """``fn(*tensors)`` for a row-wise ``fn``, evaluated on blocks of ``rows`` rows and
    concatenated (one call when ``rows`` is ``None`` or the tensors fit)."""
    n = tensors[0].shape[0]
    if rows is None or n <= rows:
        return fn(*tensors)
    return torch.cat([fn(*(t[i : i + rows] for t in tensors)) for i in range(0, n, rows)])
