"""Training loop: AdamW + cosine decay, AMP on CUDA, DDP through ``torchrun``, exact resume.

Hyper-parameters from the paper (Sec. IV.A "Implementation Details"): AdamW, lr 3e-4, weight
decay 1e-4, cosine annealing to about 1e-6, 64 epochs, batch 64 scenes. Not in the paper, our
choices: gradient clipping at a global norm of 5, the cosine applied per optimizer step, bf16
autocast on CUDA (fp16 + GradScaler where bf16 is unsupported).

Distributed: run under ``torchrun --nproc-per-node N -m sparmodel.cli train ...``; the process
group is initialised from the environment (NCCL on CUDA, gloo on CPU). ``batch_scenes`` is per
rank; the loss is the mean over the supervised agents of the global batch (see
:mod:`sparmodel.loss`).

Exact resume: a checkpoint is written after every epoch with model, optimizer, scheduler, RNG
states and sampler position; the sampler's shuffle depends only on ``(seed, epoch)``, so on CPU
two epochs straight equal one epoch + ``--resume`` + one epoch bit for bit.

Ends: ``epochs`` (0: none), ``max_steps`` optimiser steps in all, ``time_budget_s`` seconds of
training work (fetching batches and optimiser steps; validation and checkpoints are not counted),
whichever comes first; the cosine follows the fraction of the nearest end (:class:`Schedule`).
A run that stops inside an epoch writes that part-epoch's record (``"partial": true``) and a
``last.pt`` that resumes at the next batch. This is the only training loop: ``sparmodel demo``
(:mod:`sparmodel.demo`) and the studies in ``tools/`` run it with a time or step budget on
in-memory graphs (``SceneDataset(graphs)``).

Parts: :func:`_setup` (folder checks, model, data, optimizer, resume, DDP), :func:`_run_epoch`
(one epoch of steps), :func:`_validate`, :func:`_finish_epoch` (record, checkpoint, keep policy)
and :func:`train`, which strings them together.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import os
import time
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
import torch.distributed as dist
from torch import nn

from sparmodel.batch import GraphBatch
from sparmodel.checkpoint import (
    copy_checkpoint,
    load_checkpoint,
    save_checkpoint,
    set_rng_state,
    unwrap,
)
from sparmodel.config import ModelConfig, TrainConfig
from sparmodel.data import SceneBatchSampler, SceneDataset, make_loader, seed_everything
from sparmodel.loss import agent_weights, per_mode_errors, supervised_mask, trajectory_loss
from sparmodel.model import SparSceneModel, count_parameters

if TYPE_CHECKING:
    from sparmodel.tracking import RunLogger

LAST_CHECKPOINT = "last.pt"
METRICS_FILE = "metrics.jsonl"


class NonFiniteLossError(RuntimeError):
    """Raised when a batch's loss is NaN or inf; the message names epoch, step and scenes."""


@dataclass
class StepStats:
    """Global (all ranks) mean loss of the step, supervised count, gradient norm."""

    loss: float
    num_supervised: int
    grad_norm: float


@dataclass(frozen=True)
class StepRecord:
    """What :func:`train` reports after every optimiser step (its ``on_step`` callback).

    ``step``: optimiser steps done (1-based, the TensorBoard step); ``epoch``: 0-based epoch of
    the step; ``epochs_done``: fractional epochs done; ``loss``: mean best-of-M loss over the
    supervised agents of the global batch; ``lr``: the lr the step used; ``scenes``: scenes of
    the global batch; ``elapsed_s``: the training clock; ``progress``: fraction of the schedule
    done (0..1, see :class:`Schedule`)."""

    step: int
    epoch: int
    epochs_done: float
    loss: float
    lr: float
    grad_norm: float
    scenes: int
    elapsed_s: float
    progress: float


@dataclass
class TrainResult:
    """``stopped``: what ended the run (``epochs``, ``stop_after``, ``max_steps`` or
    ``time_budget``); ``train_time_s``: the training clock at the end (resumes add up)."""

    model: nn.Module
    config: ModelConfig
    metrics: list[dict[str, Any]]
    last_checkpoint: Path | None
    stopped: str = "epochs"
    train_time_s: float = 0.0
    global_step: int = 0


@dataclass
class TrainHistory:
    """A per-step record of a run for curves and summaries, filled by passing
    :meth:`on_step` as :func:`train`'s ``on_step`` and :meth:`add_validation` with its epoch
    records (``TrainResult.metrics``).

    Per optimiser step: ``step``, ``loss``, ``lr``, ``elapsed_s`` (training clock); per
    validation: ``val_step``, ``val_loss``, ``val_min_fde`` (best of M at the last step, m)."""

    step: list[int] = field(default_factory=list)
    loss: list[float] = field(default_factory=list)
    lr: list[float] = field(default_factory=list)
    elapsed_s: list[float] = field(default_factory=list)
    val_step: list[int] = field(default_factory=list)
    val_loss: list[float] = field(default_factory=list)
    val_min_fde: list[float] = field(default_factory=list)
    scenes_seen: int = 0
    epochs: float = 0.0

    def on_step(self, rec: StepRecord) -> None:
        self.step.append(rec.step)
        self.loss.append(rec.loss)
        self.lr.append(rec.lr)
        self.elapsed_s.append(rec.elapsed_s)
        self.scenes_seen += rec.scenes
        self.epochs = rec.epochs_done

    def add_validation(self, records: Iterable[dict[str, Any]]) -> None:
        for r in records:
            if "val_minFDE" in r:
                self.val_step.append(int(r["global_step"]))
                self.val_loss.append(float(r["val_loss"]))
                self.val_min_fde.append(float(r["val_minFDE"]))

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


# -- pieces shared by the loop, the DDP test and the benchmark -------------------------------


def cosine_factor(step: int, total_steps: int, lr: float, min_lr: float) -> float:
    """Multiplier of the base lr: cosine from 1 down to ``min_lr / lr`` at ``total_steps``."""
    return _cosine(min(step / max(total_steps, 1), 1.0), lr, min_lr)


def _cosine(progress: float, lr: float, min_lr: float) -> float:
    floor = min_lr / lr
    return floor + (1.0 - floor) * 0.5 * (1.0 + math.cos(math.pi * progress))


@dataclass(frozen=True)
class Schedule:
    """When a run ends and the lr multiplier of every step.

    ``planned_steps``: the step end (``epochs`` x steps per epoch, capped by ``max_steps``;
    ``None``: none); ``time_budget_s``: the time end (``None``: none). ``progress`` is the
    larger of the two fractions done, so the cosine from 1 to ``min_lr / lr`` reaches its floor
    at whichever end comes first; the first ``warmup_steps`` steps scale it by
    ``(step + 1) / warmup_steps``."""

    lr: float
    min_lr: float
    planned_steps: int | None = None
    time_budget_s: float | None = None
    warmup_steps: int = 0

    def __post_init__(self) -> None:
        if self.planned_steps is None and self.time_budget_s is None:
            raise ValueError("Schedule needs an end: planned_steps or time_budget_s")

    def progress(self, step: int, elapsed_s: float) -> float:
        done = 0.0
        if self.planned_steps is not None:
            done = step / max(self.planned_steps, 1)
        if self.time_budget_s is not None:
            done = max(done, elapsed_s / self.time_budget_s)
        return min(done, 1.0)

    def finished(self, step: int, elapsed_s: float) -> bool:
        if self.planned_steps is not None and step >= self.planned_steps:
            return True
        return self.time_budget_s is not None and elapsed_s >= self.time_budget_s

    def factor(self, step: int, elapsed_s: float) -> float:
        f = _cosine(self.progress(step, elapsed_s), self.lr, self.min_lr)
        if self.warmup_steps and step < self.warmup_steps:
            f *= (step + 1) / self.warmup_steps
        return f

    def lr_at(self, step: int, elapsed_s: float) -> float:
        return self.lr * self.factor(step, elapsed_s)


def make_optimizer(
    model: nn.Module, lr: float = 3e-4, weight_decay: float = 1e-4
) -> torch.optim.AdamW:
    return torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=weight_decay)


def make_scheduler(
    optimizer: torch.optim.Optimizer, schedule: Schedule, clock: Callable[[], float]
) -> torch.optim.lr_scheduler.LambdaLR:
    """``schedule`` as a LambdaLR; ``clock()`` gives the training clock (seconds) at each step."""

    def factor(step: int) -> float:
        return schedule.factor(step, clock())

    return torch.optim.lr_scheduler.LambdaLR(optimizer, factor)


def _all_reduce_sum(values: list[float], device: torch.device) -> list[float]:
    t = torch.tensor(values, dtype=torch.float64, device=device)
    if dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1:
        dist.all_reduce(t)
    return t.tolist()


def train_step(
    model: nn.Module,
    batch: GraphBatch,
    optimizer: torch.optim.Optimizer,
    grad_clip: float | None = 5.0,
    autocast_dtype: torch.dtype | None = None,
    scaler: torch.amp.GradScaler | None = None,
    score_weight: float = 1.0,
    where: str = "",
    target_weight: float = 1.0,
) -> StepStats:
    """Forward, loss, backward, clip, optimizer step (``target_weight``: the loss weight of the
    ``tracks_to_predict`` agents, :func:`sparmodel.loss.agent_weights`). Raises
    :class:`NonFiniteLossError` before touching the weights when the (global) loss is not
    finite."""
    model.train()
    optimizer.zero_grad(set_to_none=True)
    device = batch.device
    if autocast_dtype is not None:
        with torch.autocast(device_type=device.type, dtype=autocast_dtype):
            out = model(batch)
    else:
        out = model(batch)
    lo = trajectory_loss(
        out.trajectories,
        batch.agents.future,
        batch.agents.future_valid,
        batch.agents.visible,
        out.scores,
        score_weight=score_weight,
        weights=agent_weights(batch.agents.to_predict, target_weight),
    )
    reg_sum, n, w_sum = _all_reduce_sum(
        [float(lo.regression_sum), float(lo.num_supervised), lo.weight_sum], device
    )
    loss_value = reg_sum / w_sum if w_sum > 0 else 0.0  # w_sum is n without weights
    if not math.isfinite(loss_value) or not torch.isfinite(lo.loss.detach()).item():
        raise NonFiniteLossError(
            f"non-finite loss ({loss_value}) {where}; scenes of the batch: "
            f"{', '.join(batch.scenario_ids)}"
        )
    if scaler is not None:
        scaler.scale(lo.loss).backward()
        scaler.unscale_(optimizer)
    else:
        lo.loss.backward()
    if grad_clip is not None:
        gn = float(torch.nn.utils.clip_grad_norm_(model.parameters(), grad_clip))
    else:
        gn = float(
            torch.linalg.vector_norm(
                torch.stack([p.grad.norm() for p in model.parameters() if p.grad is not None])
            )
        )
    if scaler is not None:
        scaler.step(optimizer)
        scaler.update()
    else:
        if not math.isfinite(gn):
            raise NonFiniteLossError(
                f"non-finite gradient norm ({gn}) {where}; scenes of the "
                f"batch: {', '.join(batch.scenario_ids)}"
            )
        optimizer.step()
    return StepStats(loss=loss_value, num_supervised=int(n), grad_norm=gn)


@torch.no_grad()
def evaluate_loss(
    model: nn.Module,
    batches: Iterable[GraphBatch],
    device: torch.device,
    autocast_dtype: torch.dtype | None = None,
) -> dict[str, float]:
    """Validation loss plus minADE / minFDE over the 6 modes (all 80 steps, valid-masked; not the
    official WOMD metric, which lives in :mod:`sparmodel.metrics`), summed over ranks."""
    model.eval()
    sums = [0.0, 0.0, 0.0, 0.0, 0.0]  # loss, ade, fde, agents, fde-agents
    for batch in batches:
        batch = batch.to(device, non_blocking=True)
        if autocast_dtype is not None:
            with torch.autocast(device_type=device.type, dtype=autocast_dtype):
                out = model(batch)
        else:
            out = model(batch)
        sup = supervised_mask(batch.agents.visible, batch.agents.future_valid)
        idx = torch.nonzero(sup).squeeze(1)
        traj = out.trajectories.index_select(0, idx).float()
        a = batch.agents
        fut, fv = a.future.index_select(0, idx), a.future_valid.index_select(0, idx)
        if idx.numel() == 0:
            continue
        sums[0] += float(per_mode_errors(traj, fut, fv).min(-1).values.sum())
        dist_ = torch.linalg.vector_norm(traj - fut.unsqueeze(1), dim=-1)  # [S, M, F]
        w = fv.unsqueeze(1).float()
        ade = (dist_ * w).sum(-1) / w.sum(-1).clamp_min(1.0)
        sums[1] += float(ade.min(-1).values.sum())
        last = fv[:, -1]
        if bool(last.any()):
            sums[2] += float(dist_[last, :, -1].min(-1).values.sum())
            sums[4] += float(last.sum())
        sums[3] += float(idx.numel())
    s = _all_reduce_sum(sums, device)
    return {
        "val_loss": s[0] / max(s[3], 1.0),
        "val_minADE": s[1] / max(s[3], 1.0),
        "val_minFDE": s[2] / max(s[4], 1.0),
        "val_agents": s[3],
    }


# -- the loop -------------------------------------------------------------------------------


def _setup_distributed(device_pref: str) -> tuple[int, int, torch.device, bool]:
    """(rank, world size, device, whether this call created the process group)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if device_pref == "auto":
        device_pref = "cuda" if torch.cuda.is_available() else "cpu"
    created = world > 1 and not dist.is_initialized()
    if created:
        backend = "nccl" if device_pref == "cuda" else "gloo"
        dist.init_process_group(backend=backend)
    rank = dist.get_rank() if dist.is_initialized() else 0
    world = dist.get_world_size() if dist.is_initialized() else 1
    if device_pref == "cuda":
        local = int(os.environ.get("LOCAL_RANK", "0"))
        torch.cuda.set_device(local)
        device = torch.device("cuda", local)
    else:
        device = torch.device(device_pref)
    return rank, world, device, created


def _write_metrics(path: Path, record: dict[str, Any]) -> None:
    """Append one JSON line atomically (:func:`womd_io.atomic.atomic_append_text`)."""
    from womd_io.atomic import atomic_append_text

    atomic_append_text(path, json.dumps(record, sort_keys=True) + "\n")


class _Progress:
    """rich progress bar (rank 0) showing loss and scenes/s; silent when disabled."""

    def __init__(self, enabled: bool) -> None:
        self.bar: Any = None
        if enabled:
            from womd_io.progress import ProgressBar

            columns = ("[bold]{task.description}", "bar", "count", "loss {task.fields[loss]:.4f}",
                       "{task.fields[rate]:.1f} scenes/s", "elapsed", "remaining")  # fmt: skip
            self.bar = ProgressBar(columns, enabled=True).start()

    def task(self, description: str, total: int) -> Any:
        if self.bar is None:
            return None
        return self.bar.add_task(description, total=total, loss=float("nan"), rate=0.0)

    def update(self, task: Any, **fields: Any) -> None:
        if self.bar is not None:
            self.bar.update(task, advance=1, **fields)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.stop()


def _check_run_folder(cfg: TrainConfig, out: Path, has_val: bool) -> None:
    """Refuse what would lose or mix up results before any work is done."""
    from sparmodel.config import KEEP_BEST_METRICS

    last = out / LAST_CHECKPOINT
    if cfg.resume and not last.exists():
        raise FileNotFoundError(f"--resume: no checkpoint {last}")
    if not cfg.resume and last.exists():
        raise ValueError(
            f"{out} already holds a run ({last}); pass --resume to continue it or choose "
            "another --out"
        )
    if cfg.keep_best is not None and not has_val:
        key = KEEP_BEST_METRICS[cfg.keep_best][0]
        if key.startswith("val_"):
            raise ValueError(f"--keep-best {cfg.keep_best} needs a validation cache (--val-cache)")


def _log_epoch(logger: RunLogger, record: dict[str, Any], step: int) -> None:
    """The epoch record as scalars: ``val_x`` under ``val/x``, the rest under ``epoch/``."""
    for key, value in record.items():
        if key in ("epoch", "global_step") or not isinstance(value, (int, float)):
            continue
        tag = f"val/{key[4:]}" if key.startswith("val_") else f"epoch/{key}"
        logger.scalar(tag, value, step)


def _log_pictures(
    logger: RunLogger, model: nn.Module, dataset: SceneDataset, count: int, step: int
) -> None:
    from sparmodel.viz import graph_prediction_pictures

    graphs = [dataset[i] for i in range(min(len(dataset), 4 * count))]
    for i, (sid, rgb) in enumerate(graph_prediction_pictures(model, graphs, count)):
        logger.image(f"predictions/{i}_{sid}", rgb, step)


@dataclass
class _Clock:
    """The training clock (seconds of batch fetching and optimiser steps), shared by the run
    and its lr schedule."""

    seconds: float = 0.0


@dataclass
class _Run:
    """Everything :func:`_setup` builds for one invocation of :func:`train`, plus the counters
    the epochs advance (``global_step``, the clock, the last checkpoint written)."""

    cfg: TrainConfig
    rank: int
    world: int
    device: torch.device
    created_group: bool
    model: nn.Module
    ddp_model: nn.Module
    train_set: SceneDataset
    val_set: SceneDataset | None
    val_loader: Any
    sampler: SceneBatchSampler
    steps_per_epoch: int
    schedule: Schedule
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LambdaLR
    clock: _Clock
    amp_dtype: torch.dtype | None
    scaler: torch.amp.GradScaler | None
    logger: RunLogger
    keeper: Any
    resumed: bool
    start_epoch: int = 0
    global_step: int = 0
    saved_path: Path | None = None
    last_save: float = field(default_factory=time.monotonic)

    @property
    def out(self) -> Path:
        return Path(self.cfg.out)

    @property
    def model_cfg(self) -> ModelConfig:
        return self.cfg.model_config()

    @property
    def last_path(self) -> Path:
        return self.out / LAST_CHECKPOINT

    def epoch_name(self, epoch: int) -> str:
        return f"{epoch + 1}/{self.cfg.epochs}" if self.cfg.epochs else f"{epoch + 1}"

    def finished(self) -> bool:
        return self.schedule.finished(self.global_step, self.clock.seconds)

    def save(self, path: Path, epoch: int, sampler_state: dict[str, int],
             record: dict[str, Any]) -> Path:  # fmt: skip
        return save_checkpoint(
            path, self.model, self.model_cfg, self.optimizer, self.scheduler, epoch,
            self.global_step, sampler_state, dataclasses.asdict(self.cfg), record,
            graph_config=self.train_set.graph_config,
        )  # fmt: skip


def _amp(cfg: TrainConfig, device: torch.device) -> tuple[torch.dtype | None, Any]:
    """(autocast dtype, GradScaler): bf16 on CUDA, fp16 + scaler where bf16 is unsupported."""
    if not (cfg.amp and device.type == "cuda"):
        return None, None
    if torch.cuda.is_bf16_supported():
        return torch.bfloat16, None
    return torch.float16, torch.amp.GradScaler("cuda")


def _val_loader(
    cfg: TrainConfig, train_set: SceneDataset, val_set: SceneDataset | None, world: int,
    rank: int, device: torch.device,
) -> Any:  # fmt: skip
    if val_set is None:
        return None
    gt, gv = train_set.graph_config, val_set.graph_config
    if gt is not None and gv is not None and gt != gv:
        raise ValueError(
            f"training cache {cfg.cache} and validation cache {cfg.val_cache} were built "
            f"with different graph configs: {gt} vs {gv}"
        )
    sampler = SceneBatchSampler(
        len(val_set), cfg.batch_scenes, shuffle=False, num_replicas=world, even=False, rank=rank
    )
    return make_loader(val_set, sampler, cfg.workers, device.type == "cuda")


def _open_run_folder(
    cfg: TrainConfig, rank: int, has_val: bool
) -> tuple[dict[str, Any] | None, RunLogger, Any]:
    """Refuse a folder that would mix runs; on rank 0 create it, write ``run.toml`` and open the
    logger and the keep policy. Returns (the checkpoint to resume or None, logger, keeper)."""
    from sparmodel.checkpoint import CheckpointKeeper
    from sparmodel.run_config import write_run_config
    from sparmodel.tracking import NullLogger, open_logger

    out = Path(cfg.out)
    _check_run_folder(cfg, out, has_val)
    ckpt: dict[str, Any] | None = None
    if cfg.resume:
        ckpt = load_checkpoint(out / LAST_CHECKPOINT, map_location="cpu")
        saved, wanted = ModelConfig.from_json(ckpt["config"]), cfg.model_config()
        if saved != wanted:
            raise ValueError(
                f"--resume: model config in {out / LAST_CHECKPOINT} differs from the requested "
                f"one: {saved} vs {wanted}"
            )
    if rank != 0:
        return ckpt, NullLogger(), None
    logger = open_logger(cfg.logger, out, int(ckpt["global_step"]) if ckpt else None)
    out.mkdir(parents=True, exist_ok=True)
    write_run_config(cfg, out)
    return ckpt, logger, CheckpointKeeper(out, cfg.keep, cfg.keep_best)


def _training_batches(
    cfg: TrainConfig, train_set: SceneDataset, world: int, rank: int
) -> tuple[SceneBatchSampler, int]:
    """The shuffling sampler of this rank and the steps of every epoch."""
    sizes = train_set.node_counts() if cfg.max_nodes is not None else len(train_set)
    sampler = SceneBatchSampler(
        sizes, cfg.batch_scenes, cfg.max_nodes, shuffle=True, seed=cfg.seed,
        num_replicas=world, rank=rank,
    )  # fmt: skip
    steps_per_epoch = len(sampler.rank_batches())
    if cfg.max_steps_per_epoch is not None:
        steps_per_epoch = min(steps_per_epoch, cfg.max_steps_per_epoch)
    if steps_per_epoch == 0:
        raise ValueError(f"training cache {cfg.cache} gives no batches")
    return sampler, steps_per_epoch


def _schedule(cfg: TrainConfig, steps_per_epoch: int) -> Schedule:
    planned = steps_per_epoch * cfg.epochs if cfg.epochs else None
    if cfg.max_steps is not None:
        planned = min(planned, cfg.max_steps) if planned is not None else cfg.max_steps
    return Schedule(cfg.lr, cfg.min_lr, planned, cfg.time_budget_s, cfg.warmup_steps)


def _setup(cfg: TrainConfig, train_set: SceneDataset | None, val_set: SceneDataset | None) -> _Run:
    """Check the run folder, build model, data, optimizer and schedule, restore a checkpoint
    (``--resume``) and wrap the model in DDP when there are several ranks."""
    rank, world, device, created_group = _setup_distributed(cfg.device)
    ckpt, logger, keeper = _open_run_folder(
        cfg, rank, val_set is not None or cfg.val_cache is not None
    )
    seed_everything(cfg.seed)
    model = SparSceneModel(cfg.model_config()).to(device)
    if rank == 0 and ckpt is None:
        counts = count_parameters(model)
        print("parameters per module: " + ", ".join(f"{k} {v:,}" for k, v in counts.items()))
    if train_set is None:
        train_set = SceneDataset(cfg.cache, verify=cfg.verify, allow_partial=cfg.allow_partial)
    if val_set is None and cfg.val_cache is not None:
        val_set = SceneDataset(cfg.val_cache, verify=cfg.verify, allow_partial=cfg.allow_partial)
    sampler, steps_per_epoch = _training_batches(cfg, train_set, world, rank)
    schedule = _schedule(cfg, steps_per_epoch)
    optimizer = make_optimizer(model, cfg.lr, cfg.weight_decay)
    clock = _Clock()
    amp_dtype, scaler = _amp(cfg, device)
    run = _Run(
        cfg=cfg, rank=rank, world=world, device=device, created_group=created_group,
        model=model, ddp_model=model, train_set=train_set, val_set=val_set,
        val_loader=_val_loader(cfg, train_set, val_set, world, rank, device), sampler=sampler,
        steps_per_epoch=steps_per_epoch, schedule=schedule, optimizer=optimizer,
        scheduler=make_scheduler(optimizer, schedule, lambda: clock.seconds), clock=clock,
        amp_dtype=amp_dtype, scaler=scaler, logger=logger, keeper=keeper,
        resumed=ckpt is not None,
    )  # fmt: skip
    if ckpt is not None:
        _restore(run, ckpt)
    if world > 1:
        run.ddp_model = nn.parallel.DistributedDataParallel(
            model,
            device_ids=[device.index] if device.type == "cuda" else None,
            find_unused_parameters=False,
        )
    return run


def _restore(run: _Run, ckpt: dict[str, Any]) -> None:
    """Weights, optimizer, scheduler, sampler position, counters and RNG states of ``ckpt``."""
    unwrap(run.model).load_state_dict(ckpt["model"])
    run.optimizer.load_state_dict(ckpt["optimizer"])
    run.scheduler.load_state_dict(ckpt["scheduler"])
    run.sampler.load_state_dict(ckpt["sampler"])
    run.start_epoch, run.global_step = int(ckpt["epoch"]), int(ckpt["global_step"])
    record = json.loads(ckpt["metrics"]) if ckpt.get("metrics") else {}
    run.clock.seconds = float(record.get("train_time_s", 0.0))
    run.saved_path = run.last_path
    if ckpt.get("rng") is not None:
        set_rng_state(ckpt["rng"])


@dataclass
class _EpochTotals:
    steps: int = 0
    scenes: int = 0
    loss_sum: float = 0.0
    agents: int = 0
    stopped: bool = False  # the schedule ended inside this epoch


def _run_epoch(
    run: _Run, epoch: int, start_batch: int, progress: _Progress,
    on_step: Callable[[StepRecord], None] | None,
) -> _EpochTotals:  # fmt: skip
    """Optimiser steps over the epoch's batches from ``start_batch`` on, until the epoch or the
    schedule ends; the training clock counts batch fetching and steps."""
    cfg, sampler = run.cfg, run.sampler
    sampler.set_epoch(epoch, start_batch)
    loader = iter(make_loader(run.train_set, sampler, cfg.workers, run.device.type == "cuda"))
    task = progress.task(f"epoch {run.epoch_name(epoch)}", run.steps_per_epoch)
    totals = _EpochTotals()
    t0 = tick = time.perf_counter()
    save_every = cfg.checkpoint_minutes * 60.0 if cfg.checkpoint_minutes else None
    for step in range(start_batch, run.steps_per_epoch):
        if run.finished():
            totals.stopped = True
            break
        batch = next(loader, None)
        if batch is None:
            break
        t_step = time.perf_counter()
        batch = batch.to(run.device, non_blocking=True)
        lr_now = float(run.optimizer.param_groups[0]["lr"])
        stats = train_step(
            run.ddp_model, batch, run.optimizer, cfg.grad_clip or None, run.amp_dtype,
            run.scaler, cfg.score_weight, target_weight=cfg.target_weight,
            where=f"at epoch {run.epoch_name(epoch)} step {step} (rank {run.rank}; last good "
            f"checkpoint: {run.saved_path if run.saved_path else 'none'})",
        )  # fmt: skip
        now = time.perf_counter()
        run.clock.seconds += now - tick
        tick = now
        run.scheduler.step()
        run.global_step += 1
        scenes = batch.num_scenes * run.world
        totals.steps += 1
        totals.scenes += scenes
        totals.loss_sum += stats.loss * stats.num_supervised
        totals.agents += stats.num_supervised
        progress.update(task, loss=stats.loss, rate=totals.scenes / max(now - t0, 1e-9))
        g = run.global_step
        run.logger.scalar("train/loss", stats.loss, g)
        run.logger.scalar("train/lr", lr_now, g)
        run.logger.scalar("train/grad_norm", stats.grad_norm, g)
        run.logger.scalar("train/scenes_per_s", scenes / max(now - t_step, 1e-9), g)
        if on_step is not None:
            on_step(StepRecord(
                step=g, epoch=epoch, epochs_done=epoch + (step + 1) / run.steps_per_epoch,
                loss=stats.loss, lr=lr_now, grad_norm=stats.grad_norm, scenes=scenes,
                elapsed_s=run.clock.seconds,
                progress=run.schedule.progress(g, run.clock.seconds),
            ))  # fmt: skip
        if (
            save_every is not None
            and run.rank == 0
            and step + 1 < run.steps_per_epoch
            and time.monotonic() - run.last_save >= save_every
        ):
            _save_partial(run, epoch, step + 1, {"partial": True})
        tick = time.perf_counter()  # checkpoints and callbacks are not training time
    return totals


def _save_partial(run: _Run, epoch: int, next_batch: int, extra: dict[str, Any]) -> None:
    """``last.pt`` inside epoch ``epoch`` (0-based: epochs completed), resuming at batch
    ``next_batch``."""
    state = dict(run.sampler.state_dict(), start_batch=next_batch)
    record = {"epoch": epoch, "global_step": run.global_step, "train_time_s": run.clock.seconds,
              **extra}  # fmt: skip
    run.saved_path = run.save(run.last_path, epoch, state, record)
    run.last_save = time.monotonic()


def _validate(run: _Run) -> dict[str, float]:
    """Validation metrics of the current weights (empty without a validation set)."""
    if run.val_loader is None:
        return {}
    return evaluate_loss(run.ddp_model, run.val_loader, run.device, run.amp_dtype)


def _epoch_record(run: _Run, epoch: int, totals: _EpochTotals, elapsed: float) -> dict[str, Any]:
    record: dict[str, Any] = {
        "epoch": epoch + 1,
        "global_step": run.global_step,
        "train_loss": totals.loss_sum / max(totals.agents, 1),
        "lr": run.optimizer.param_groups[0]["lr"],
        "scenes_per_s": totals.scenes / max(elapsed, 1e-9),
        "epoch_time_s": elapsed,
        "train_time_s": run.clock.seconds,
    }
    if totals.stopped:
        record["partial"] = True
    return record


def _finish_epoch(run: _Run, epoch: int, record: dict[str, Any], next_batch: int | None) -> None:
    """Rank 0: append the record to ``metrics.jsonl``, log it, and checkpoint. A whole epoch
    (``next_batch`` None) gets ``checkpoint_epochNNN.pt``, copied to ``last.pt``, and the keep
    policy; a part-epoch only ``last.pt``, resuming at ``next_batch``."""
    from sparmodel.tracking import NullLogger

    if run.rank != 0:
        return
    _write_metrics(run.out / METRICS_FILE, record)
    _log_epoch(run.logger, record, run.global_step)
    if run.cfg.pictures and not isinstance(run.logger, NullLogger):
        _log_pictures(run.logger, run.model, run.val_set or run.train_set, run.cfg.pictures,
                      run.global_step)  # fmt: skip
    if next_batch is not None:
        _save_partial(run, epoch, next_batch, record)
        return
    path = run.save(run.out / f"checkpoint_epoch{epoch + 1:03d}.pt", epoch + 1,
                    run.sampler.state_dict(), record)  # fmt: skip
    copy_checkpoint(path, run.last_path)
    run.saved_path = run.last_path
    run.last_save = time.monotonic()
    run.keeper.after_epoch(path, record)


def train(
    cfg: TrainConfig,
    train_set: SceneDataset | None = None,
    val_set: SceneDataset | None = None,
    on_step: Callable[[StepRecord], None] | None = None,
) -> TrainResult:
    """Run (or resume) training; returns the model, its config, the epoch records of this
    invocation and the last checkpoint path. Raises :class:`NonFiniteLossError` on a NaN/inf
    loss (the last good checkpoint stays in ``cfg.out``). ``train_set`` / ``val_set`` replace
    the datasets opened from ``cfg.cache`` / ``cfg.val_cache`` (in-memory graphs: the demo, the
    studies, tests). ``on_step`` is called after every optimiser step with a
    :class:`StepRecord` (on every rank)."""
    run = _setup(cfg, train_set, val_set)
    progress = _Progress(cfg.progress and run.rank == 0)
    metrics: list[dict[str, Any]] = []
    stopped = "epochs"
    epochs = range(run.start_epoch, cfg.epochs) if cfg.epochs else itertools.count(run.start_epoch)
    try:
        for epoch in epochs:
            if cfg.stop_after is not None and epoch >= cfg.stop_after:
                stopped = "stop_after"
                break
            if run.finished():
                break
            start_batch = run.sampler.start_batch if epoch == run.start_epoch and run.resumed else 0
            t0 = time.perf_counter()
            totals = _run_epoch(run, epoch, start_batch, progress, on_step)
            if totals.steps == 0:  # the schedule ended exactly at the end of the last epoch
                break
            record = _epoch_record(run, epoch, totals, time.perf_counter() - t0)
            record.update(_validate(run))
            metrics.append(record)
            next_batch = start_batch + totals.steps if totals.stopped else None
            if next_batch is None:
                run.sampler.set_epoch(epoch + 1, 0)
            _finish_epoch(run, epoch, record, next_batch)
            if run.world > 1:
                dist.barrier()
            if totals.stopped:
                break
    finally:
        progress.close()
        run.logger.close()
        if run.created_group and dist.is_initialized():
            dist.destroy_process_group()
    if run.finished():
        stopped = _end_reason(run)
    return TrainResult(
        model=run.model, config=run.model_cfg, metrics=metrics, last_checkpoint=run.saved_path,
        stopped=stopped, train_time_s=run.clock.seconds, global_step=run.global_step,
    )  # fmt: skip


def _end_reason(run: _Run) -> str:
    s = run.schedule
    if s.time_budget_s is not None and run.clock.seconds >= s.time_budget_s:
        return "time_budget"
    if run.cfg.max_steps is not None and run.global_step >= run.cfg.max_steps:
        return "max_steps"
    return "epochs"
