"""``python -m sparmodel.bench [OPTIONS]``: the ``sparmodel bench`` command on its own."""

from __future__ import annotations

import typer

from sparmodel.bench.cli import BENCH_HELP, bench_command


def main() -> None:
    app = typer.Typer(add_completion=False)
    app.command(help=BENCH_HELP)(bench_command)
    app()


if __name__ == "__main__":
    main()
