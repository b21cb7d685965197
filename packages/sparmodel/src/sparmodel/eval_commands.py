"""``sparmodel evaluate`` and ``sparmodel predict``: call :func:`register` on the CLI app."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NoReturn

import typer
from rich.console import Console
from womd_io.progress import ProgressBar

console = Console(stderr=True)

#: exit status when the input is refused (bad predictions, data without ground truth, a cache
#: built with another graph config); usage errors exit 2 (typer)
EXIT_INVALID_INPUT = 1

EVALUATE_HELP = """Score predictions with the official WOMD motion metrics (minADE, minFDE, miss rate,
overlap rate, mAP and Soft mAP at 3/5/8 s, per type and averaged). --interactive scores joint
predictions of the two interacting agents (Interaction Prediction).

Examples:

  sparmodel evaluate runs/ckpt.pt --cache graphs/val            # model on the cache

  sparmodel evaluate runs/ckpt.pt --cache graphs/val --data parquet/val   # exact GT

  sparmodel evaluate --predictions preds.parquet --data parquet/val

  sparmodel evaluate --predictions submission.tar.gz --data parquet/val

  sparmodel evaluate --baseline cv --data parquet/val_interactive --interactive

Exit status: 0 scored; 1 input refused (one line says what: missing, unknown or duplicated
objects, no ground truth, graph config mismatch); 2 usage error.
"""

PREDICT_HELP = """Predict 6 trajectories for every tracks_to_predict agent of a graph cache; works
without futures (WOMD test split). Writes Parquet (global x, y) and optionally the WOMD
submission: a .tar.gz of binproto shards (the upload format) or, for other names, one proto.
--interactive writes joint predictions (INTERACTION_PREDICTION) of each scene's two agents.

Example:

  sparmodel predict runs/ckpt.pt --cache graphs/test --out preds.parquet
  --submission submission.tar.gz --account-name me@example.com --method-name SparScene
  --author "A. Author" --affiliation "Lab"

Exit status: 0 written; 1 input refused (nothing written); 2 usage error.
"""


def fail(problem: BaseException | str) -> NoReturn:
    """One ``error:`` line and the exit code of ``docs/errors.md`` (``womd_io.errors.fail``):
    a refusal of bad input exits with :data:`EXIT_INVALID_INPUT`."""
    from womd_io.errors import fail as report

    report(problem)


class ConfigMismatchError(ValueError):
    """The cache was built with another graph config than the checkpoint was trained on."""


def check_graph_config(checkpoint: Path, graphs: Any, allow: bool) -> None:
    """Compare the checkpoint's training ``graph_config`` with the cache's; refuse a mismatch
    (naming both) unless ``allow``. Skipped, with a note, when either is not recorded."""
    import json
    import warnings
    from dataclasses import fields

    from scenegraph.config import GraphConfig

    from sparmodel.checkpoint import UnverifiedCheckpointWarning, load_checkpoint

    with warnings.catch_warnings():  # the model's own load has warned already
        warnings.simplefilter("ignore", UnverifiedCheckpointWarning)
        raw = load_checkpoint(checkpoint).get("graph_config")
    built = getattr(graphs, "config", None)
    if raw is None or not isinstance(built, GraphConfig):
        console.print("note: graph config not recorded in the checkpoint or cache; not checked")
        return
    trained = GraphConfig.from_dict(json.loads(raw))
    if trained == built:
        return
    diff = ", ".join(
        f"{f.name} {getattr(trained, f.name)!r} != {getattr(built, f.name)!r}"
        for f in fields(GraphConfig)
        if getattr(trained, f.name) != getattr(built, f.name)
    )
    msg = (
        f"checkpoint {checkpoint} was trained on graphs with {trained.describe()}, but the "
        f"cache was built with {built.describe()} ({diff}); --allow-config-mismatch runs anyway"
    )
    if not allow:
        raise ConfigMismatchError(msg)
    console.print(f"warning: {msg}")


@contextmanager
def _progress(total: int, what: str) -> Iterator[Any]:
    with ProgressBar(
        (f"[bold]{what}", "bar", "count", "elapsed"), console=console, enabled=True
    ) as prog:
        task = prog.add_task(what, total=total)
        yield lambda n: prog.advance(task, n)


def _read_scenarios(path: Path) -> Any:
    """Scenarios of a Parquet dataset (dir or file) or of a TFRecord file."""
    from sparmodel.evaluate import read_scenarios_any

    if not path.exists():
        raise typer.BadParameter(f"{path} does not exist", param_hint="--data")
    return read_scenarios_any(path)


def _load_predictions(path: Path, interactive: bool) -> Any:
    """Marginal :class:`Predictions` or :class:`JointPredictions` from a Parquet file or a
    submission (``.bin``, folder of shards, ``.tar.gz``), of the kind ``interactive`` asks for."""
    from sparmodel.interactive import joint_from_scenario_groups
    from sparmodel.predictions import read_predictions
    from sparmodel.submission_check import check_files, load_submission, predictions_from_files

    if not path.exists():
        raise typer.BadParameter(f"{path} does not exist", param_hint="--predictions")
    if path.suffix == ".parquet":
        preds = read_predictions(path)
        return joint_from_scenario_groups(preds) if interactive else preds
    files = load_submission(path)
    # repeated entries are listed with the other coverage problems by the scoring
    report = check_files(files, duplicates=False)
    if report.problems:
        fail(f"{path}: {len(report.problems)} problems: " + "; ".join(report.lines(limit=10)))
    if report.interactive != interactive:
        have = (
            "joint (INTERACTION_PREDICTION)"
            if report.interactive
            else "marginal (MOTION_PREDICTION)"
        )
        want = "joint ones (--interactive)" if interactive else "marginal ones (no --interactive)"
        fail(f"{path}: holds {have} predictions where {want} are expected")
    return predictions_from_files(files, duplicates=False)


@dataclass(frozen=True)
class CacheFlags:
    """``--verify`` (every shard's CRC-32C on open) and ``--allow-partial`` (serve the intact
    shards, warn about the rest) of a command that reads a graph cache."""

    verify: bool = False
    allow_partial: bool = False


VERIFY_HELP = "Check every cache shard's CRC-32C on open (reads the whole cache once)."
ALLOW_PARTIAL_HELP = "Use the intact shards of a damaged cache, with a warning listing the rest."


def verify_option() -> Any:
    return typer.Option(False, "--verify", help=VERIFY_HELP)


def allow_partial_option() -> Any:
    return typer.Option(False, "--allow-partial", help=ALLOW_PARTIAL_HELP)


def open_graphs(cache: Path, flags: CacheFlags = CacheFlags()) -> Any:
    """``scenegraph.cache.open_cache`` of a ``--cache`` option, with the command's flags."""
    from scenegraph.cache import open_cache

    if not cache.exists():
        raise typer.BadParameter(f"graph cache {cache} does not exist", param_hint="--cache")
    return open_cache(cache, verify=flags.verify, allow_partial=flags.allow_partial)


def _emit(metrics: Any, json_out: Path | None, title: str) -> None:
    Console().print(metrics.table(title))
    if json_out is not None:
        from womd_io.atomic import atomic_write_text

        atomic_write_text(json_out, metrics.to_json())
        console.print(f"metrics written to {json_out}")


def evaluate_cmd(
    checkpoint: Path | None = typer.Argument(
        None, help="model checkpoint (omit with --predictions or --baseline)"
    ),
    cache: Path | None = typer.Option(None, "--cache", help="graph cache dir"),
    predictions: Path | None = typer.Option(
        None, "--predictions", help="predictions .parquet, or a submission .bin/.tar.gz/folder"
    ),
    data: Path | None = typer.Option(
        None, "--data", help="Parquet dataset dir/file or .tfrecord with ground truth"
    ),
    baseline: str | None = typer.Option(
        None, "--baseline", help="score a baseline instead of a model: 'cv' (constant velocity)"
    ),
    interactive: bool = typer.Option(
        False, "--interactive", help="joint metrics of the 2 interacting agents (interactive split)"
    ),
    json_out: Path | None = typer.Option(None, "--json", help="also write metrics JSON"),
    batch_size: int = typer.Option(8, "--batch-size", min=1, help="scenes per forward pass"),
    device: str = typer.Option("cpu", "--device", help="torch device for the model"),
    allow_missing: bool = typer.Option(
        False, "--allow-missing", help="score predicted scenarios/objects only instead of failing"
    ),
    allow_config_mismatch: bool = typer.Option(
        False, "--allow-config-mismatch", help="run a checkpoint on a cache of another graph config"
    ),
    no_map: bool = typer.Option(False, "--no-map", help="skip the mAP computation"),
    verify: bool = verify_option(),
    allow_partial: bool = allow_partial_option(),
) -> None:
    from scenegraph.cache import CacheError

    modes = sum(x is not None for x in (checkpoint, predictions, baseline))
    if modes != 1:
        raise typer.BadParameter("give exactly one of CHECKPOINT, --predictions, --baseline")
    if baseline is not None and baseline != "cv":
        raise typer.BadParameter(f"unknown baseline {baseline!r} (known: cv)")
    try:
        metrics, title = _evaluate(
            checkpoint, cache, predictions, data, baseline, interactive, batch_size, device,
            allow_missing, allow_config_mismatch, not no_map, CacheFlags(verify, allow_partial),
        )  # fmt: skip
    except (ValueError, CacheError, OSError) as exc:
        fail(exc)
    _emit(metrics, json_out, title + (" (joint)" if interactive else ""))


def _evaluate(
    checkpoint: Path | None,
    cache: Path | None,
    predictions: Path | None,
    data: Path | None,
    baseline: str | None,
    interactive: bool,
    batch_size: int,
    device: str,
    allow_missing: bool,
    allow_config_mismatch: bool,
    with_map: bool,
    flags: CacheFlags,
) -> tuple[Any, str]:
    from sparmodel.evaluate import (
        evaluate_constant_velocity,
        evaluate_constant_velocity_graphs,
        evaluate_joint_predictions,
        evaluate_model,
        evaluate_predictions,
    )
    from sparmodel.interactive import JointPredictions

    if baseline is not None:
        if data is not None:
            scn = _read_scenarios(data)
            return evaluate_constant_velocity(scn, with_map=with_map, interactive=interactive), "cv"
        if cache is None:
            raise typer.BadParameter("--baseline needs --data or --cache")
        graphs = open_graphs(cache, flags)
        return (
            evaluate_constant_velocity_graphs(graphs, with_map=with_map, interactive=interactive),
            "constant velocity",
        )
    if predictions is not None:
        if data is None:
            raise typer.BadParameter("--predictions needs --data (ground truth)")
        preds = _load_predictions(predictions, interactive)
        score = (
            evaluate_joint_predictions
            if isinstance(preds, JointPredictions)
            else evaluate_predictions
        )
        metrics = score(
            preds, _read_scenarios(data), allow_missing=allow_missing, with_map=with_map
        )  # type: ignore[arg-type]
        return metrics, predictions.name
    if cache is None:
        raise typer.BadParameter("a CHECKPOINT needs --cache")
    from sparmodel.checkpoint import load_model

    assert checkpoint is not None
    model, _ = load_model(checkpoint, map_location=device)  # a bad checkpoint is named first
    graphs = open_graphs(cache, flags)
    check_graph_config(checkpoint, graphs, allow_config_mismatch)
    scen = _read_scenarios(data) if data is not None else None
    with _progress(len(graphs), "evaluate") as adv:
        metrics = evaluate_model(
            model, graphs, batch_size=batch_size, device=device, scenarios=scen,
            progress=adv, with_map=with_map, interactive=interactive,
        )  # fmt: skip
    if scen is None:
        console.print("ground truth from the cache (future headings estimated; --data is exact)")
    return metrics, checkpoint.name


def predict_cmd(
    checkpoint: Path = typer.Argument(..., help="model checkpoint"),
    cache: Path = typer.Option(..., "--cache", help="graph cache dir"),
    out: Path = typer.Option(..., "--out", help="predictions Parquet file to write"),
    submission: Path | None = typer.Option(
        None, "--submission", help="also write the submission: NAME.tar.gz (upload) or NAME.bin"
    ),
    data: Path | None = typer.Option(
        None, "--data", help="take the required tracks_to_predict from this dataset instead"
    ),
    interactive: bool = typer.Option(
        False, "--interactive", help="INTERACTION_PREDICTION: joint modes of the 2 agents"
    ),
    allow_config_mismatch: bool = typer.Option(
        False, "--allow-config-mismatch", help="run a checkpoint on a cache of another graph config"
    ),
    account_name: str = typer.Option("", "--account-name", help="waymo.com/open account email"),
    method_name: str = typer.Option("", "--method-name", help="unique_method_name"),
    authors: list[str] | None = typer.Option(None, "--author", help="repeat per author"),
    affiliation: str = typer.Option("", "--affiliation"),
    description: str = typer.Option("", "--description"),
    method_link: str = typer.Option("", "--method-link"),
    uses_lidar_data: bool = typer.Option(False, "--uses-lidar-data/--no-lidar-data"),
    uses_camera_data: bool = typer.Option(False, "--uses-camera-data/--no-camera-data"),
    uses_public_model_pretraining: bool = typer.Option(
        False, "--uses-public-model-pretraining/--no-public-model-pretraining"
    ),
    public_model_names: list[str] | None = typer.Option(None, "--public-model-name"),
    num_model_parameters: str = typer.Option(
        "", "--num-model-parameters", help="e.g. 3200K; default: counted from the model"
    ),
    batch_size: int = typer.Option(8, "--batch-size", min=1),
    device: str = typer.Option("cpu", "--device"),
    verify: bool = verify_option(),
    allow_partial: bool = allow_partial_option(),
) -> None:
    from scenegraph.cache import CacheError

    from sparmodel.checkpoint import load_model
    from sparmodel.predict import count_parameters, predict_cache, required_from_scenarios
    from sparmodel.submission import (
        INTERACTION,
        MOTION,
        SubmissionError,
        SubmissionHeader,
        format_num_parameters,
        is_archive,
    )

    try:
        model, _ = load_model(checkpoint, map_location=device)  # a bad checkpoint first
        graphs = open_graphs(cache, CacheFlags(verify, allow_partial))
        check_graph_config(checkpoint, graphs, allow_config_mismatch)
    except (ValueError, CacheError, OSError) as exc:
        fail(exc)
    header = None
    if submission is not None:
        try:
            header = SubmissionHeader(
                account_name=account_name,
                unique_method_name=method_name,
                authors=tuple(authors or ()),
                affiliation=affiliation,
                num_model_parameters=num_model_parameters
                or format_num_parameters(count_parameters(model)),
                description=description,
                method_link=method_link,
                uses_lidar_data=uses_lidar_data,
                uses_camera_data=uses_camera_data,
                uses_public_model_pretraining=uses_public_model_pretraining,
                public_model_names=tuple(public_model_names or ()),
                submission_type=INTERACTION if interactive else MOTION,
            )
        except SubmissionError as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(2) from exc
    try:
        required = required_from_scenarios(_read_scenarios(data)) if data is not None else None
        with _progress(len(graphs), "predict") as adv:
            summary = predict_cache(
                model, graphs, out, submission, header, required, batch_size, device, adv,
                interactive=interactive,
            )  # fmt: skip
    except (ValueError, CacheError, OSError) as exc:
        fail(exc)
    console.print(
        f"{summary.num_objects} objects x {summary.num_modes} modes over {summary.num_scenes} "
        f"scenes -> {summary.predictions_path}"
        + (f", submission {summary.submission_path}" if summary.submission_path else "")
    )
    if submission is not None and not is_archive(submission):
        console.print(
            "note: the challenge server reads a .tar.gz of binary protos, not a bare file; "
            f"--submission {submission.with_suffix('.tar.gz').name} writes one"
        )


def register(app: typer.Typer) -> None:
    """Add ``evaluate`` and ``predict`` to ``app``."""
    app.command("evaluate", help=EVALUATE_HELP)(evaluate_cmd)
    app.command("predict", help=PREDICT_HELP)(predict_cmd)
