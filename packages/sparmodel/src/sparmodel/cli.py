"""``sparmodel`` command line (typer): ``train``, ``params`` here; ``evaluate`` / ``predict``
(:mod:`sparmodel.eval_commands`), ``viz`` / ``export`` (:mod:`sparmodel.tool_commands`), ``bench`` (:mod:`sparmodel.bench.cli`) and ``demo``
(:mod:`sparmodel.demo_cli`) are registered from their own modules."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated, Any

import typer

from sparmodel.eval_commands import ALLOW_PARTIAL_HELP, VERIFY_HELP

app = typer.Typer(
    name="sparmodel",
    help="SparScene model: training, evaluation, prediction and benchmarks on a scenegraph cache.",
    no_args_is_help=True,
    add_completion=False,
    # plain click help and usage errors: rich's help renderer alone costs ~0.3 s of imports
    rich_markup_mode=None,
)


def _default(name: str) -> str:
    """``--help``'s default of a train option: the :class:`TrainConfig` field's own default."""
    import dataclasses

    from sparmodel.config import TrainConfig

    f = {f.name: f for f in dataclasses.fields(TrainConfig)}[name]
    return "none" if f.default is None else str(f.default)


def _opt(name: str, help: str, *flags: str) -> Any:
    return typer.Option(*flags, help=help, show_default=_default(name))


TRAIN_EPILOG = (
    "Example: sparmodel train --cache graphs/train --val-cache graphs/val --out runs/paper "
    "--keep-best minFDE --keep 3.  From a file (flags override it): sparmodel train --config "
    "run.toml --epochs 10.  Repeat a run: sparmodel train --config runs/paper/run.toml --out "
    "runs/again.  Multi-GPU: torchrun --nproc-per-node 4 -m sparmodel.cli train --cache "
    "graphs/train --out runs/ddp (batch-scenes is per rank)."
)


@app.command(epilog=TRAIN_EPILOG)
def train(
    config: Annotated[
        Path | None,
        typer.Option(help="Run file (TOML with a train and a model table); flags override it."),
    ] = None,
    cache: Annotated[
        Path | None, typer.Option(help="Training graph cache directory (scenegraph build).")
    ] = None,
    out: Annotated[
        Path | None, typer.Option(help="Run directory: checkpoints, metrics.jsonl, run.toml.")
    ] = None,
    val_cache: Annotated[
        Path | None, _opt("val_cache", "Validation graph cache (loss, minADE, minFDE per epoch).")
    ] = None,
    preset: Annotated[str | None, _opt("preset", "Model preset: paper | cpu-small | tiny.")] = None,
    variant: Annotated[
        str | None, _opt("variant", "Ablation variant: full | AL+G12 | AL+G2.")
    ] = None,
    mode_scores: Annotated[
        bool | None, _opt("mode_scores", "Mode-score head.", "--mode-scores/--no-mode-scores")
    ] = None,
    hidden: Annotated[
        int | None, typer.Option(help="Override the hidden size (ModelConfig.hidden).")
    ] = None,
    epochs: Annotated[
        int | None, _opt("epochs", "Epochs of the cosine schedule (0: no epoch end).")
    ] = None,
    max_steps: Annotated[
        int | None, _opt("max_steps", "End after this many optimiser steps in all.")
    ] = None,
    time_budget_s: Annotated[
        float | None,
        _opt("time_budget_s", "End after this many seconds of training (not validation)."),
    ] = None,
    batch_scenes: Annotated[
        int | None, _opt("batch_scenes", "Scenes per batch (per rank).")
    ] = None,
    max_nodes: Annotated[
        int | None, _opt("max_nodes", "Upper bound of agent + lane nodes per batch.")
    ] = None,
    lr: Annotated[float | None, _opt("lr", "AdamW learning rate.")] = None,
    weight_decay: Annotated[float | None, _opt("weight_decay", "AdamW weight decay.")] = None,
    min_lr: Annotated[float | None, _opt("min_lr", "Final lr of the cosine decay.")] = None,
    warmup_steps: Annotated[
        int | None, _opt("warmup_steps", "Linear lr warm-up over the first steps.")
    ] = None,
    grad_clip: Annotated[
        float | None, _opt("grad_clip", "Global gradient-norm clip (0: off).")
    ] = None,
    score_weight: Annotated[
        float | None, _opt("score_weight", "Weight of the mode-score loss (--mode-scores).")
    ] = None,
    target_weight: Annotated[
        float | None,
        _opt("target_weight", "Loss weight of the tracks_to_predict agents (others 1)."),
    ] = None,
    seed: Annotated[int | None, _opt("seed", "Seed for init and shuffling.")] = None,
    workers: Annotated[int | None, _opt("workers", "DataLoader worker processes.")] = None,
    device: Annotated[str | None, _opt("device", "auto | cpu | cuda.")] = None,
    amp: Annotated[bool | None, _opt("amp", "Mixed precision on CUDA.", "--amp/--no-amp")] = None,
    resume: Annotated[bool, typer.Option(help="Continue from OUT/last.pt.")] = False,
    stop_after: Annotated[
        int | None, _opt("stop_after", "Stop after this many completed epochs (resume later).")
    ] = None,
    max_steps_per_epoch: Annotated[
        int | None, _opt("max_steps_per_epoch", "Truncate every epoch (smoke runs).")
    ] = None,
    progress: Annotated[
        bool | None, _opt("progress", "Progress bar.", "--progress/--no-progress")
    ] = None,
    logger: Annotated[str | None, _opt("logger", "tensorboard (OUT/tensorboard) | none.")] = None,
    pictures: Annotated[
        int | None, _opt("pictures", "Prediction pictures per epoch in TensorBoard.")
    ] = None,
    keep: Annotated[
        int | None, _opt("keep", "Keep only the newest N epoch checkpoints (none: all).")
    ] = None,
    keep_best: Annotated[
        str | None,
        _opt(
            "keep_best",
            "Copy the best epoch to OUT/best.pt by minFDE | minADE | loss | "
            "train_loss (validation metrics need --val-cache).",
        ),  # fmt: skip
    ] = None,
    checkpoint_minutes: Annotated[
        float | None,
        _opt("checkpoint_minutes", "Also write OUT/last.pt mid-epoch every M minutes."),
    ] = None,
    verify: Annotated[bool | None, _opt("verify", VERIFY_HELP, "--verify")] = None,
    allow_partial: Annotated[
        bool | None, _opt("allow_partial", ALLOW_PARTIAL_HELP, "--allow-partial")
    ] = None,
) -> None:
    """Train SparScene (AdamW 3e-4, wd 1e-4, cosine to 1e-6; checkpoint every epoch).

    Ends at --epochs, --max-steps or --time-budget-s, whichever comes first."""
    from womd_io.errors import UserError

    from sparmodel.config import TrainConfig
    from sparmodel.run_config import RunConfigError, read_run_config
    from sparmodel.tracking import TensorBoardFolderError
    from sparmodel.train import NonFiniteLossError
    from sparmodel.train import train as run_train

    flags = {k: v for k, v in locals().items() if k in _TRAIN_FLAGS and v is not None}
    try:
        kwargs = read_run_config(config) if config is not None else {}
        if hidden is not None:
            kwargs["model_overrides"] = {**kwargs.get("model_overrides", {}), "hidden": hidden}
        kwargs.update({k: str(v) if isinstance(v, Path) else v for k, v in flags.items()})
        kwargs["resume"] = resume
        for required in ("cache", "out"):
            if required not in kwargs:
                raise RunConfigError(
                    f"train needs --{required} (or {required} in the [train] table of --config)"
                )
        cfg = TrainConfig(**kwargs)
        result = run_train(cfg)
    except NonFiniteLossError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(code=2) from exc
    except UserError:
        raise  # a CacheError, a bad checkpoint: one line with its own exit code (main())
    except (FileNotFoundError, ValueError, TensorBoardFolderError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(code=1) from exc
    if int(os.environ.get("RANK", "0")) != 0:
        return
    if result.metrics:
        typer.echo(f"last epoch: {result.metrics[-1]}")
    typer.echo(f"checkpoint: {result.last_checkpoint}")


#: train options that map one to one onto TrainConfig fields
_TRAIN_FLAGS = (
    "cache", "out", "val_cache", "preset", "variant", "mode_scores", "epochs", "max_steps",
    "time_budget_s", "batch_scenes", "max_nodes", "lr", "weight_decay", "min_lr",
    "warmup_steps", "grad_clip", "score_weight", "target_weight", "seed", "workers", "device", "amp",
    "stop_after", "max_steps_per_epoch", "progress", "logger", "pictures", "keep", "keep_best",
    "checkpoint_minutes", "verify", "allow_partial",
)  # fmt: skip


@app.command(epilog="Example: sparmodel params --preset paper --variant full")
def params(
    preset: Annotated[str, typer.Option(help="paper | cpu-small | tiny.")] = "paper",
    variant: Annotated[str, typer.Option(help="full | AL+G12 | AL+G2.")] = "full",
    mode_scores: Annotated[bool, typer.Option("--mode-scores/--no-mode-scores")] = False,
) -> None:
    """Print the parameter count of every module of a preset."""
    from sparmodel.config import ModelConfig
    from sparmodel.model import SparSceneModel, count_parameters

    cfg = ModelConfig.preset(preset, variant=variant, mode_scores=mode_scores)
    for name, n in count_parameters(SparSceneModel(cfg)).items():
        typer.echo(f"{name:<14}{n:>12,}")


def _register_commands() -> None:
    # Each command group lives beside the code it drives; importing them here keeps `--help`
    # complete. Their heavy imports (torch, matplotlib) happen inside the commands.
    from sparmodel.bench.cli import register as register_bench
    from sparmodel.demo_cli import register as register_demo
    from sparmodel.eval_commands import register as register_eval
    from sparmodel.submission_commands import register as register_submission
    from sparmodel.tool_commands import register as register_tools

    register_eval(app)
    register_tools(app)
    register_submission(app)
    register_bench(app)
    register_demo(app)


_register_commands()


def main() -> None:
    """Console entry point: one-line errors with the exit codes of ``docs/errors.md``
    (``womd_io.errors.run_cli``; ``--debug`` or ``SPARSCENE_DEBUG=1`` for the traceback)."""
    from womd_io.errors import run_cli

    run_cli(app, prog_name="sparmodel")


if __name__ == "__main__":
    main()
