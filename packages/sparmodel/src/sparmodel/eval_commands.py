"""``sparmodel evaluate`` and ``sparmodel predict``: call :func:`register` on the CLI app."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

console = Console(stderr=True)

EVALUATE_HELP = """Score predictions with the official WOMD motion metrics (minADE, minFDE, miss rate,
overlap rate, mAP at 3/5/8 s, per type and averaged).

Examples:

  sparmodel evaluate runs/ckpt.pt --cache graphs/val            # model on the cache

  sparmodel evaluate runs/ckpt.pt --cache graphs/val --data parquet/val   # exact GT

  sparmodel evaluate --predictions preds.parquet --data parquet/val

  sparmodel evaluate --predictions submission.bin --data parquet/val

  sparmodel evaluate --baseline cv --data parquet/val            # constant velocity
"""

PREDICT_HELP = """Predict 6 trajectories for every tracks_to_predict agent of a graph cache; works
without futures (WOMD test split). Writes Parquet (global x, y) and optionally the WOMD
MotionChallengeSubmission proto.

Example:

  sparmodel predict runs/ckpt.pt --cache graphs/test --out preds.parquet
  --submission submission.bin --account-name me@example.com --method-name SparScene
  --author "A. Author" --affiliation "Lab"
"""


@contextmanager
def _progress(total: int, what: str) -> Iterator[Any]:
    with Progress(
        TextColumn(f"[bold]{what}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=console,
        transient=False,
    ) as prog:
        task = prog.add_task(what, total=total)
        yield lambda n: prog.advance(task, n)


def _read_scenarios(path: Path) -> Any:
    """Scenarios of a Parquet dataset (dir or file) or of a TFRecord file."""
    from sparmodel.evaluate import read_scenarios_any

    if not path.exists():
        raise typer.BadParameter(f"{path} does not exist", param_hint="--data")
    return read_scenarios_any(path)


def _load_predictions(path: Path) -> Any:
    from sparmodel.predictions import read_predictions
    from sparmodel.submission import read_submission

    if not path.is_file():
        raise typer.BadParameter(f"{path} is not a file", param_hint="--predictions")
    if path.suffix == ".parquet":
        return read_predictions(path)
    return read_submission(path)[1]


def _open_graphs(cache: Path) -> Any:
    from scenegraph.cache import open_cache

    if not cache.exists():
        raise typer.BadParameter(f"graph cache {cache} does not exist", param_hint="--cache")
    return open_cache(cache)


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
        None, "--predictions", help="predictions .parquet or submission .bin to score"
    ),
    data: Path | None = typer.Option(
        None, "--data", help="Parquet dataset dir/file or .tfrecord with ground truth"
    ),
    baseline: str | None = typer.Option(
        None, "--baseline", help="score a baseline instead of a model: 'cv' (constant velocity)"
    ),
    json_out: Path | None = typer.Option(None, "--json", help="also write metrics JSON"),
    batch_size: int = typer.Option(8, "--batch-size", min=1, help="scenes per forward pass"),
    device: str = typer.Option("cpu", "--device", help="torch device for the model"),
    allow_missing: bool = typer.Option(
        False, "--allow-missing", help="score predicted objects only instead of failing"
    ),
    no_map: bool = typer.Option(False, "--no-map", help="skip the mAP computation"),
) -> None:
    from sparmodel.evaluate import (
        evaluate_constant_velocity,
        evaluate_constant_velocity_graphs,
        evaluate_model,
        evaluate_predictions,
    )

    modes = sum(x is not None for x in (checkpoint, predictions, baseline))
    if modes != 1:
        raise typer.BadParameter("give exactly one of CHECKPOINT, --predictions, --baseline")
    with_map = not no_map
    if baseline is not None:
        if baseline != "cv":
            raise typer.BadParameter(f"unknown baseline {baseline!r} (known: cv)")
        if data is not None:
            metrics = evaluate_constant_velocity(_read_scenarios(data), with_map=with_map)
        elif cache is not None:
            metrics = evaluate_constant_velocity_graphs(_open_graphs(cache), with_map=with_map)
        else:
            raise typer.BadParameter("--baseline needs --data or --cache")
        _emit(metrics, json_out, "constant velocity")
        return
    if predictions is not None:
        if data is None:
            raise typer.BadParameter("--predictions needs --data (ground truth)")
        try:
            preds = _load_predictions(predictions)
            metrics = evaluate_predictions(
                preds, _read_scenarios(data), allow_missing=allow_missing, with_map=with_map
            )
        except ValueError as exc:
            console.print(f"[red]error:[/red] {exc}")
            raise typer.Exit(1) from exc
        _emit(metrics, json_out, f"{predictions.name}")
        return
    if cache is None:
        raise typer.BadParameter("a CHECKPOINT needs --cache")
    from sparmodel.checkpoint import load_model

    model, _ = load_model(checkpoint, map_location=device)  # type: ignore[arg-type]
    graphs = _open_graphs(cache)
    scen = _read_scenarios(data) if data is not None else None
    with _progress(len(graphs), "evaluate") as adv:
        metrics = evaluate_model(
            model, graphs, batch_size=batch_size, device=device, scenarios=scen,
            progress=adv, with_map=with_map,
        )  # fmt: skip
    if scen is None:
        console.print("ground truth from the cache (future headings estimated; --data is exact)")
    _emit(metrics, json_out, f"{Path(str(checkpoint)).name}")


def predict_cmd(
    checkpoint: Path = typer.Argument(..., help="model checkpoint"),
    cache: Path = typer.Option(..., "--cache", help="graph cache dir"),
    out: Path = typer.Option(..., "--out", help="predictions Parquet file to write"),
    submission: Path | None = typer.Option(
        None, "--submission", help="also write the MotionChallengeSubmission binary proto"
    ),
    data: Path | None = typer.Option(
        None, "--data", help="take the required tracks_to_predict from this dataset instead"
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
) -> None:
    from sparmodel.checkpoint import load_model
    from sparmodel.predict import count_parameters, predict_cache, required_from_scenarios
    from sparmodel.submission import SubmissionError, SubmissionHeader, format_num_parameters

    model, _ = load_model(checkpoint, map_location=device)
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
            )
        except SubmissionError as exc:
            console.print(f"[red]error:[/red] {exc}")
            raise typer.Exit(2) from exc
    required = required_from_scenarios(_read_scenarios(data)) if data is not None else None
    graphs = _open_graphs(cache)
    try:
        with _progress(len(graphs), "predict") as adv:
            summary = predict_cache(
                model, graphs, out, submission, header, required, batch_size, device, adv
            )
    except SubmissionError as exc:
        console.print(f"[red]error:[/red] {exc}")
        raise typer.Exit(1) from exc
    console.print(
        f"{summary.num_objects} objects x {summary.num_modes} modes over {summary.num_scenes} "
        f"scenes -> {summary.predictions_path}"
        + (f", submission {summary.submission_path}" if summary.submission_path else "")
    )


def register(app: typer.Typer) -> None:
    """Add ``evaluate`` and ``predict`` to ``app``."""
    app.command("evaluate", help=EVALUATE_HELP)(evaluate_cmd)
    app.command("predict", help=PREDICT_HELP)(predict_cmd)
