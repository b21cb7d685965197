"""Model configuration: one frozen dataclass, named presets, JSON round trip.

Architecture facts come from the paper (``shared/paper/sparscene.tex``): GRU encoders for agent
history and lane points (Sec. III.C), edge geometry ``[dx, dy, cos, sin]`` plus a type embedding
(III.D), a unified attention message passing with the gated update
``x <- x + g * (m - x)`` (III.E), TiL 1 layer, L2A 2 layers, A2A 2 layers, M = 6 modes,
80 future steps (IV.A "Implementation Details"), type-specific decoders with learnable mode
embeddings (III.F) and about 3.2 M parameters (Tab. II). The paper gives no hidden size; the
``paper`` preset picks one so the total lands near 3.2 M (``sparmodel params --preset paper``).
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from typing import Any

#: ablation variants (paper Tab. "ablation"): which interaction stages run.
#: ``AL+G2``: L2A only; ``AL+G12``: TiL + L2A; ``full``: TiL + L2A + A2A.
VARIANTS = ("full", "AL+G12", "AL+G2")
PRESETS = ("paper", "cpu-small", "tiny")
#: ``--keep-best`` names -> (key of the epoch record in metrics.jsonl, whether larger is better)
KEEP_BEST_METRICS: dict[str, tuple[str, bool]] = {
    "loss": ("val_loss", False),
    "minADE": ("val_minADE", False),
    "minFDE": ("val_minFDE", False),
    "train_loss": ("train_loss", False),
}
#: decoder outputs: ``positions`` (the paper's: the MLP emits the future positions directly) or
#: ``bezier`` (it emits ``bezier_degree`` control points of a Bezier curve that starts at the
#: agent, so every mode is a polynomial of that degree in time: smooth by construction)
TRAJECTORY_PARAMS = ("positions", "bezier")
#: message function of the attention layers (:mod:`sparmodel.attention`): ``linear`` (key and
#: value are sums of a source and an edge projection) or ``mlp`` (one non-linear
#: ``phi(x_i, x_j, e_ij)``; the paper, Sec. III.E, names a "learnable message function" without
#: fixing its form)
MESSAGE_FUNCTIONS = ("linear", "mlp")
#: gate bias of an A2A layer that starts closed (``ModelConfig.a2a_closed_init``):
#: ``sigmoid(-3) = 0.047``, so at the first step an agent's feature takes under 5 % of its A2A
#: message, and Adam (whose steps do not shrink with the gradient) can still open the gate
CLOSED_GATE_BIAS = -3.0

# Default DataLoader workers of `sparmodel train`, from the measured loader rate
# (docs/benchmarks.md, "Training data loading"): one worker (SceneDataset + collate_scenes,
# batch 64) delivers at least WORKER_SCENES_PER_S scenes per CPU-second; the paper's schedule
# (64 epochs of ~487k scenes in 21 h on one GPU) needs GPU_SCENES_PER_S. Rule: enough workers
# for twice the need (a worker's core is shared with other work, the page cache may be cold).
GPU_SCENES_PER_S = 412.0
WORKER_SCENES_PER_S = 555.0
DEFAULT_WORKERS = math.ceil(2 * GPU_SCENES_PER_S / WORKER_SCENES_PER_S)


@dataclass(frozen=True)
class ModelConfig:
    """Hyper-parameters of :class:`sparmodel.model.SparSceneModel`.

    ``hidden`` is the node/edge embedding width, ``heads`` the attention heads (``hidden`` must be
    divisible), ``ffn_mult`` the width multiplier of the per-layer feed-forward block (0 disables
    it), ``decoder_hidden`` the width of the decoder MLPs. Input scales divide raw metric inputs
    (metres, m/s) before the first linear layer; ``output_scale`` multiplies the decoder output.
    ``trajectory_param`` picks the decoder output (:data:`TRAJECTORY_PARAMS`), ``message`` the
    attention layers' message function (:data:`MESSAGE_FUNCTIONS`). ``a2a_closed_init`` starts
    the A2A layers closed (:meth:`sparmodel.attention.GatedGraphAttention.start_closed` with
    :data:`CLOSED_GATE_BIAS`): ``full`` then begins as ``AL+G12`` and opens A2A as far as the
    loss asks (not in the paper, which gives no initialisation; docs/results.md, fifth round).
    """

    hidden: int = 128
    heads: int = 4
    ffn_mult: int = 2
    decoder_hidden: int = 256
    num_modes: int = 6
    history_steps: int = 11
    future_steps: int = 80
    til_layers: int = 1
    l2a_layers: int = 2
    a2a_layers: int = 2
    variant: str = "full"
    mode_scores: bool = False
    dropout: float = 0.0
    position_scale: float = 10.0
    velocity_scale: float = 10.0
    lane_scale: float = 20.0
    edge_scale: float = 50.0
    speed_limit_scale: float = 30.0
    output_scale: float = 10.0
    trajectory_param: str = "positions"
    bezier_degree: int = 7
    message: str = "linear"
    a2a_closed_init: bool = False

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise ValueError(f"ModelConfig.variant must be one of {VARIANTS}, got {self.variant!r}")
        if self.trajectory_param not in TRAJECTORY_PARAMS:
            raise ValueError(
                f"ModelConfig.trajectory_param must be one of {TRAJECTORY_PARAMS}, "
                f"got {self.trajectory_param!r}"
            )
        if self.message not in MESSAGE_FUNCTIONS:
            raise ValueError(
                f"ModelConfig.message must be one of {MESSAGE_FUNCTIONS}, got {self.message!r}"
            )
        for name in (
            "hidden",
            "heads",
            "decoder_hidden",
            "num_modes",
            "history_steps",
            "future_steps",
            "bezier_degree",
        ):
            if getattr(self, name) <= 0:
                raise ValueError(f"ModelConfig.{name} must be positive, got {getattr(self, name)}")
        for name in ("til_layers", "l2a_layers", "a2a_layers", "ffn_mult"):
            if getattr(self, name) < 0:
                raise ValueError(f"ModelConfig.{name} must be >= 0, got {getattr(self, name)}")
        if self.hidden % self.heads:
            raise ValueError(
                f"ModelConfig.hidden ({self.hidden}) must be divisible by heads ({self.heads})"
            )
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"ModelConfig.dropout must be in [0, 1), got {self.dropout}")
        for name in (
            "position_scale",
            "velocity_scale",
            "lane_scale",
            "edge_scale",
            "speed_limit_scale",
            "output_scale",
        ):
            if not getattr(self, name) > 0:
                raise ValueError(f"ModelConfig.{name} must be > 0, got {getattr(self, name)}")

    # -- stages ---------------------------------------------------------------------------
    @property
    def use_til(self) -> bool:
        """TiL (agent -> lane over ``A2L``) runs in ``full`` and ``AL+G12``."""
        return self.variant in ("full", "AL+G12") and self.til_layers > 0

    @property
    def use_l2a(self) -> bool:
        return self.l2a_layers > 0

    @property
    def use_a2a(self) -> bool:
        """A2A runs only in ``full``."""
        return self.variant == "full" and self.a2a_layers > 0

    # -- presets and serialisation --------------------------------------------------------
    @classmethod
    def preset(cls, name: str, **overrides: Any) -> ModelConfig:
        """``paper`` (about 3.2 M parameters), ``cpu-small`` (fast CPU training), ``tiny`` (tests)."""
        if name == "paper":
            base = cls(hidden=160, heads=8, ffn_mult=2, decoder_hidden=300)
        elif name == "cpu-small":
            base = cls(hidden=64, heads=4, ffn_mult=2, decoder_hidden=128)
        elif name == "tiny":
            base = cls(hidden=16, heads=2, ffn_mult=1, decoder_hidden=32)
        else:
            raise ValueError(f"unknown ModelConfig preset {name!r}; choose from {PRESETS}")
        return dataclasses.replace(base, **overrides) if overrides else base

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ModelConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"ModelConfig: unknown fields {unknown}")
        return cls(**data)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> ModelConfig:
        return cls.from_dict(json.loads(text))


@dataclass(frozen=True)
class TrainConfig:
    """Everything ``sparmodel train`` takes. ``batch_scenes`` is per rank; ``max_nodes`` bounds
    agents + lanes per batch; ``stop_after`` ends this invocation after that many completed
    epochs (the schedule still spans ``epochs``); ``max_steps_per_epoch`` truncates epochs
    (smoke runs, benchmarks); ``model_overrides`` replace :class:`ModelConfig` fields;
    ``grad_clip`` 0 turns clipping off; ``target_weight`` is the loss weight of the
    ``tracks_to_predict`` agents against 1 for the other supervised agents (1: the paper's
    plain mean; :func:`sparmodel.loss.agent_weights`). ``logger`` (``tensorboard`` | ``none``) and
    ``pictures`` (prediction pictures per epoch) are :mod:`sparmodel.tracking`; ``keep``,
    ``keep_best`` (:data:`KEEP_BEST_METRICS`) and ``checkpoint_minutes``
    (a mid-epoch ``last.pt`` every so many minutes) the checkpoint policy. ``verify`` checks
    every cache shard's CRC-32C on open, ``allow_partial`` trains on the intact shards of a
    damaged cache with a warning (``scenegraph.cache.open_cache``).
    These defaults are the command line's (``sparmodel train --help`` shows them).
    With ``max_nodes`` the batch count of an epoch depends on its shuffle; every epoch runs the
    first epoch's count of steps (the cosine schedule's length), skipping a surplus batch.

    Ends (:class:`sparmodel.train.Schedule`): ``epochs`` (0: no epoch end), ``max_steps``
    optimiser steps in all, ``time_budget_s`` seconds of training work (validation and
    checkpoints not counted), whichever comes first; the cosine reaches ``min_lr`` there, after
    a linear warm-up over ``warmup_steps`` steps. :meth:`cpu_budget` is the recipe of
    ``sparmodel demo`` and of the synthetic studies in ``tools/``."""

    cache: str
    out: str
    val_cache: str | None = None
    preset: str = "paper"
    variant: str | None = None
    mode_scores: bool | None = None
    model_overrides: dict[str, Any] = field(default_factory=dict)
    epochs: int = 64
    max_steps: int | None = None
    time_budget_s: float | None = None
    batch_scenes: int = 64
    max_nodes: int | None = None
    lr: float = 3e-4
    weight_decay: float = 1e-4
    min_lr: float = 1e-6
    warmup_steps: int = 0
    grad_clip: float = 5.0
    score_weight: float = 1.0
    target_weight: float = 1.0
    seed: int = 0
    workers: int = DEFAULT_WORKERS
    device: str = "auto"
    amp: bool = True
    resume: bool = False
    stop_after: int | None = None
    max_steps_per_epoch: int | None = None
    progress: bool = True
    logger: str = "tensorboard"
    pictures: int = 2
    keep: int | None = None
    keep_best: str | None = None
    checkpoint_minutes: float | None = None
    verify: bool = False
    allow_partial: bool = False

    def __post_init__(self) -> None:
        from sparmodel.tracking import LoggerKind

        LoggerKind.parse(self.logger)
        if self.grad_clip < 0:
            raise ValueError(f"TrainConfig.grad_clip must be >= 0 (0: off), got {self.grad_clip}")
        if self.keep is not None and self.keep < 1:
            raise ValueError(f"TrainConfig.keep must be >= 1, got {self.keep}")
        if self.keep_best is not None and self.keep_best not in KEEP_BEST_METRICS:
            raise ValueError(
                f"TrainConfig.keep_best {self.keep_best!r}: choose from "
                f"{', '.join(KEEP_BEST_METRICS)}"
            )
        if self.checkpoint_minutes is not None and not self.checkpoint_minutes > 0:
            raise ValueError(
                f"TrainConfig.checkpoint_minutes must be > 0, got {self.checkpoint_minutes}"
            )
        if self.pictures < 0 or self.workers < 0:
            raise ValueError("TrainConfig.pictures and workers must be >= 0")
        if self.epochs < 0:
            raise ValueError(
                f"TrainConfig.epochs must be >= 0 (0: no epoch end), got {self.epochs}"
            )
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"TrainConfig.max_steps must be >= 1, got {self.max_steps}")
        if self.time_budget_s is not None and not self.time_budget_s > 0:
            raise ValueError(f"TrainConfig.time_budget_s must be > 0, got {self.time_budget_s}")
        if not self.epochs and self.max_steps is None and self.time_budget_s is None:
            raise ValueError("TrainConfig needs an end: epochs > 0, max_steps or time_budget_s")
        if not self.target_weight > 0:
            raise ValueError(f"TrainConfig.target_weight must be > 0, got {self.target_weight}")
        if self.warmup_steps < 0:
            raise ValueError(f"TrainConfig.warmup_steps must be >= 0, got {self.warmup_steps}")
        if self.batch_scenes <= 0:
            raise ValueError(f"TrainConfig.batch_scenes must be positive, got {self.batch_scenes}")
        if self.lr <= 0 or self.min_lr < 0 or self.min_lr > self.lr:
            raise ValueError(
                f"TrainConfig: need 0 <= min_lr <= lr, lr > 0 ({self.min_lr}, {self.lr})"
            )

    @classmethod
    def cpu_budget(cls, cache: str, out: str, **overrides: Any) -> TrainConfig:
        """The CPU recipe of ``sparmodel demo`` and of the synthetic studies: the
        ``cpu-small`` model, 8 scenes per step, AdamW lr 1e-3 with a 20-step warm-up and a
        cosine to 1e-5, no epoch end (give ``time_budget_s`` or ``max_steps``), in-process
        data loading, no AMP, no TensorBoard, no progress bar, only the newest epoch
        checkpoint kept (besides ``last.pt``); ``overrides`` replace any field."""
        recipe: dict[str, Any] = dict(
            preset="cpu-small", epochs=0, batch_scenes=8, lr=1e-3, min_lr=1e-5,
            warmup_steps=20, workers=0, device="cpu", amp=False, progress=False,
            logger="none", pictures=0, keep=1,
        )  # fmt: skip
        return cls(cache=cache, out=out, **{**recipe, **overrides})

    def model_config(self) -> ModelConfig:
        overrides = dict(self.model_overrides)
        if self.variant is not None:
            overrides["variant"] = self.variant
        if self.mode_scores is not None:
            overrides["mode_scores"] = self.mode_scores
        return ModelConfig.preset(self.preset, **overrides)
