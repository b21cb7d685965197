"""``sparmodel demo``: call :func:`register` on the sparmodel CLI app (``sparmodel.cli``)."""

from __future__ import annotations

from dataclasses import fields
from pathlib import Path
from typing import Optional  # noqa: UP035 - typer reads the annotation at runtime

import typer

DEMO_HELP = """Run the whole pipeline on this machine's CPU in a few minutes: generate synthetic
WOMD-format shards, convert them to Parquet, build the sparse scene graphs, train the cpu-small
SparScene model for --minutes, evaluate it on held-out synthetic scenes against constant
velocity with the official WOMD metrics, and write a report folder (metrics table, training
curve, prediction pictures). When the real WOMD sample is found (--womd PATH, else
$SPARSCENE_DATA/womd or ../shared/data/womd next to the repository) its scene is drawn too.

Example:

  sparmodel demo --out demo_out --minutes 3 --scenes 250 --seed 0

The report is demo_out/report/metrics.md; the headline line gives held-out minFDE@8s of the
model against constant velocity.
"""


def register(app: typer.Typer) -> None:
    """Add the ``demo`` command to ``app``."""
    from types import SimpleNamespace

    from sparmodel.demo_config import DemoConfig

    # the declared defaults, without validating an instance (that imports numpy and torch)
    defaults = SimpleNamespace(**{f.name: f.default for f in fields(DemoConfig)})

    @app.command(
        "demo", help=DEMO_HELP, epilog="Example: sparmodel demo --out demo_out --minutes 3"
    )
    def demo_cmd(
        out: Path = typer.Option(defaults.out, "--out", help="output folder (created)"),
        minutes: float = typer.Option(
            defaults.minutes, "--minutes", min=0.05, help="training budget, minutes of wall time"
        ),
        scenes: int = typer.Option(
            defaults.scenes,
            "--scenes",
            min=2,
            help="synthetic scenes in all, 20 % held out (at least 8)",
        ),  # fmt: skip
        womd: Optional[Path] = typer.Option(  # noqa: UP045
            None, "--womd", help="real WOMD TFRecord (or folder) to draw predictions on"
        ),
        no_womd: bool = typer.Option(False, "--no-womd", help="do not look for the real sample"),
        seed: int = typer.Option(
            defaults.seed, "--seed", help="seed of data, initialisation and batches"
        ),
        pictures: int = typer.Option(
            defaults.pictures, "--pictures", min=0, help="held-out scenes drawn"
        ),
        require_target: bool = typer.Option(
            False,
            "--require-target",
            help="exit with status 3 when minFDE@8s is not 15 % below constant velocity",
        ),  # fmt: skip
        threads: Optional[int] = typer.Option(  # noqa: UP045
            None,
            "--threads",
            min=1,
            help="torch CPU threads (default: all cores when idle, else 1)",
        ),
        progress: bool = typer.Option(True, help="show progress"),
    ) -> None:
        from rich.console import Console

        from sparmodel.demo import DemoConfig, run_demo, with_overrides

        console = Console(stderr=True)
        try:
            cfg = with_overrides(
                DemoConfig(out=out, seed=seed, womd=womd, search_womd=not no_womd),
                minutes=minutes, scenes=scenes, pictures=pictures, threads=threads,
            )  # fmt: skip
        except ValueError as exc:
            raise typer.BadParameter(str(exc)) from exc
        if womd is not None and not womd.exists():
            raise typer.BadParameter(f"--womd {womd}: no such file or folder")
        result = run_demo(cfg, console=console, progress=progress)
        h = result.headline
        style = "bold green" if h.reached else "bold yellow"
        console.print(f"[{style}]{h.sentence()}")
        console.print(
            f"report: {result.report_dir} ({len(result.files)} files); total "
            f"{result.timings['total']:.0f} s"
        )
        typer.echo(str(result.report_dir / "metrics.md"))
        if require_target and not h.reached:
            raise typer.Exit(3)
