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
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from collections.abc import Iterable
from dataclasses import dataclass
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
from sparmodel.loss import per_mode_errors, supervised_mask, trajectory_loss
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


@dataclass
class TrainResult:
    model: nn.Module
    config: ModelConfig
    metrics: list[dict[str, Any]]
    last_checkpoint: Path | None


# -- pieces shared by the loop, the DDP test and the benchmark -------------------------------


def cosine_factor(step: int, total_steps: int, lr: float, min_lr: float) -> float:
    """Multiplier of the base lr: cosine from 1 down to ``min_lr / lr`` at ``total_steps``."""
    progress = min(step / max(total_steps, 1), 1.0)
    floor = min_lr / lr
    return floor + (1.0 - floor) * 0.5 * (1.0 + math.cos(math.pi * progress))


def make_optimizer(
    model: nn.Module, lr: float = 3e-4, weight_decay: float = 1e-4
) -> torch.optim.AdamW:
    return torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=weight_decay)


def make_scheduler(
    optimizer: torch.optim.Optimizer, total_steps: int, lr: float, min_lr: float
) -> torch.optim.lr_scheduler.LambdaLR:
    def factor(step: int) -> float:
        return cosine_factor(step, total_steps, lr, min_lr)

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
) -> StepStats:
    """Forward, loss, backward, clip, optimizer step. Raises :class:`NonFiniteLossError`
    before touching the weights when the (global) loss is not finite."""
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
    )
    reg_sum, n = _all_reduce_sum([float(lo.regression_sum), float(lo.num_supervised)], device)
    loss_value = reg_sum / max(n, 1.0)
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


def train(
    cfg: TrainConfig,
    train_set: SceneDataset | None = None,
    val_set: SceneDataset | None = None,
) -> TrainResult:
    """Run (or resume) training; returns the model, its config, per-epoch metrics and the last
    checkpoint path. Raises :class:`NonFiniteLossError` on a NaN/inf loss (the last good
    checkpoint stays in ``cfg.out``). ``train_set`` / ``val_set`` replace the datasets opened
    from ``cfg.cache`` / ``cfg.val_cache`` (in-memory graphs in tests and benchmarks)."""
    from sparmodel.checkpoint import CheckpointKeeper
    from sparmodel.run_config import write_run_config
    from sparmodel.tracking import NullLogger, open_logger

    rank, world, device, created_group = _setup_distributed(cfg.device)
    out = Path(cfg.out)
    _check_run_folder(cfg, out, val_set is not None or cfg.val_cache is not None)
    model_cfg = cfg.model_config()
    ckpt: dict[str, Any] | None = None
    last_path = out / LAST_CHECKPOINT
    if cfg.resume:
        ckpt = load_checkpoint(last_path, map_location="cpu")
        saved = ModelConfig.from_json(ckpt["config"])
        if saved != model_cfg:
            raise ValueError(
                f"--resume: model config in {last_path} differs from the requested one: "
                f"{saved} vs {model_cfg}"
            )
    logger: RunLogger = NullLogger()
    keeper: CheckpointKeeper | None = None
    if rank == 0:
        logger = open_logger(cfg.logger, out, int(ckpt["global_step"]) if ckpt else None)
        out.mkdir(parents=True, exist_ok=True)
        write_run_config(cfg, out)
        keeper = CheckpointKeeper(out, cfg.keep, cfg.keep_best)

    seed_everything(cfg.seed)
    model = SparSceneModel(model_cfg).to(device)
    if rank == 0 and ckpt is None:
        counts = count_parameters(model)
        print("parameters per module: " + ", ".join(f"{k} {v:,}" for k, v in counts.items()))
    if train_set is None:
        train_set = SceneDataset(cfg.cache, verify=cfg.verify, allow_partial=cfg.allow_partial)
    sizes = train_set.node_counts() if cfg.max_nodes is not None else len(train_set)
    sampler = SceneBatchSampler(
        sizes,
        cfg.batch_scenes,
        cfg.max_nodes,
        shuffle=True,
        seed=cfg.seed,
        num_replicas=world,
        rank=rank,
    )
    steps_per_epoch = len(sampler.rank_batches())
    if cfg.max_steps_per_epoch is not None:
        steps_per_epoch = min(steps_per_epoch, cfg.max_steps_per_epoch)
    if steps_per_epoch == 0:
        raise ValueError(f"training cache {cfg.cache} gives no batches")
    total_steps = steps_per_epoch * cfg.epochs
    optimizer = make_optimizer(model, cfg.lr, cfg.weight_decay)
    scheduler = make_scheduler(optimizer, total_steps, cfg.lr, cfg.min_lr)
    use_amp = cfg.amp and device.type == "cuda"
    amp_dtype: torch.dtype | None = None
    scaler: torch.amp.GradScaler | None = None
    if use_amp:
        if torch.cuda.is_bf16_supported():
            amp_dtype = torch.bfloat16
        else:
            amp_dtype = torch.float16
            scaler = torch.amp.GradScaler("cuda")

    start_epoch, global_step = 0, 0
    if ckpt is not None:
        unwrap(model).load_state_dict(ckpt["model"])
        optimizer.load_state_dict(ckpt["optimizer"])
        scheduler.load_state_dict(ckpt["scheduler"])
        sampler.load_state_dict(ckpt["sampler"])
        start_epoch, global_step = int(ckpt["epoch"]), int(ckpt["global_step"])
        if ckpt.get("rng") is not None:
            set_rng_state(ckpt["rng"])
    ddp_model: nn.Module = model
    if world > 1:
        ddp_model = nn.parallel.DistributedDataParallel(
            model,
            device_ids=[device.index] if device.type == "cuda" else None,
            find_unused_parameters=False,
        )

    val_loader = None
    if val_set is None and cfg.val_cache is not None:
        val_set = SceneDataset(cfg.val_cache, verify=cfg.verify, allow_partial=cfg.allow_partial)
    if val_set is not None:
        gt, gv = train_set.graph_config, val_set.graph_config
        if gt is not None and gv is not None and gt != gv:
            raise ValueError(
                f"training cache {cfg.cache} and validation cache {cfg.val_cache} were built "
                f"with different graph configs: {gt} vs {gv}"
            )
        val_sampler = SceneBatchSampler(
            len(val_set),
            cfg.batch_scenes,
            shuffle=False,
            num_replicas=world,
            even=False,
            rank=rank,
        )
        val_loader = make_loader(val_set, val_sampler, cfg.workers, device.type == "cuda")

    def save(path: Path, epoch: int, sampler_state: dict[str, int], record: dict[str, Any]) -> Path:
        return save_checkpoint(
            path, model, model_cfg, optimizer, scheduler, epoch, global_step, sampler_state,
            dataclasses.asdict(cfg), record, graph_config=train_set.graph_config,
        )  # fmt: skip

    progress = _Progress(cfg.progress and rank == 0)
    metrics: list[dict[str, Any]] = []
    saved_path: Path | None = last_path if ckpt is not None else None
    end_epoch = cfg.epochs if cfg.stop_after is None else min(cfg.epochs, cfg.stop_after)
    save_every = cfg.checkpoint_minutes * 60.0 if cfg.checkpoint_minutes else None
    last_save = time.monotonic()
    try:
        for epoch in range(start_epoch, end_epoch):
            start_batch = sampler.start_batch if epoch == start_epoch and ckpt else 0
            sampler.set_epoch(epoch, start_batch)
            loader = make_loader(train_set, sampler, cfg.workers, device.type == "cuda")
            task = progress.task(f"epoch {epoch + 1}/{cfg.epochs}", steps_per_epoch)
            t0 = time.perf_counter()
            scenes, loss_sum, agents = 0, 0.0, 0
            for step, batch in enumerate(loader, start=start_batch):
                if step >= steps_per_epoch:
                    break
                t_step = time.perf_counter()
                batch = batch.to(device, non_blocking=True)
                lr_now = float(optimizer.param_groups[0]["lr"])
                stats = train_step(
                    ddp_model,
                    batch,
                    optimizer,
                    cfg.grad_clip or None,
                    amp_dtype,
                    scaler,
                    cfg.score_weight,
                    where=f"at epoch {epoch + 1}/{cfg.epochs} step {step} (rank {rank}; last good checkpoint: "
                    f"{saved_path if saved_path else 'none'})",
                )
                scheduler.step()
                global_step += 1
                scenes += batch.num_scenes * world
                loss_sum += stats.loss * stats.num_supervised
                agents += stats.num_supervised
                rate = scenes / max(time.perf_counter() - t0, 1e-9)
                progress.update(task, loss=stats.loss, rate=rate)
                logger.scalar("train/loss", stats.loss, global_step)
                logger.scalar("train/lr", lr_now, global_step)
                logger.scalar("train/grad_norm", stats.grad_norm, global_step)
                step_rate = batch.num_scenes * world / max(time.perf_counter() - t_step, 1e-9)
                logger.scalar("train/scenes_per_s", step_rate, global_step)
                if (
                    save_every is not None
                    and rank == 0
                    and step + 1 < steps_per_epoch
                    and time.monotonic() - last_save >= save_every
                ):
                    # mid-epoch: epoch = epochs completed, the sampler resumes at the next batch
                    state = dict(sampler.state_dict(), start_batch=step + 1)
                    partial = {"epoch": epoch, "global_step": global_step, "partial": True}
                    saved_path = save(last_path, epoch, state, partial)
                    last_save = time.monotonic()
            elapsed = time.perf_counter() - t0
            record: dict[str, Any] = {
                "epoch": epoch + 1,
                "global_step": global_step,
                "train_loss": loss_sum / max(agents, 1),
                "lr": optimizer.param_groups[0]["lr"],
                "scenes_per_s": scenes / max(elapsed, 1e-9),
                "epoch_time_s": elapsed,
            }
            if val_loader is not None:
                record.update(evaluate_loss(ddp_model, val_loader, device, amp_dtype))
            metrics.append(record)
            sampler.set_epoch(epoch + 1, 0)
            if rank == 0:
                _write_metrics(out / METRICS_FILE, record)
                _log_epoch(logger, record, global_step)
                if cfg.pictures and not isinstance(logger, NullLogger):
                    _log_pictures(logger, model, val_set or train_set, cfg.pictures, global_step)
                path = save(out / f"checkpoint_epoch{epoch + 1:03d}.pt", epoch + 1,
                            sampler.state_dict(), record)  # fmt: skip
                copy_checkpoint(path, last_path)
                saved_path = last_path
                last_save = time.monotonic()
                assert keeper is not None
                keeper.after_epoch(path, record)
            if world > 1:
                dist.barrier()
    finally:
        progress.close()
        logger.close()
        if created_group and dist.is_initialized():
            dist.destroy_process_group()
    return TrainResult(model=model, config=model_cfg, metrics=metrics, last_checkpoint=saved_path)
