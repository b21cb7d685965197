"""``scenegraph`` command line (typer): ``build`` here; ``stats``/``draw`` are registered from
``scenegraph.inspect_commands`` when that module is present."""

from __future__ import annotations

from pathlib import Path

import typer

from scenegraph.config import PRESETS, GraphConfig

app = typer.Typer(
    name="scenegraph",
    help="Sparse heterogeneous scene graphs (agents, lanes) from WOMD Parquet tables.",
    no_args_is_help=True,
    add_completion=False,
)


@app.command(
    "build",
    epilog="Example: scenegraph build data/parquet --out data/graphs --preset paper --workers 4",
)
def build_cmd(
    parquet_dir: Path = typer.Argument(
        ..., help="womd_io Parquet dataset (or TFRecord file/directory)", exists=True
    ),
    out: Path = typer.Option(..., "--out", help="cache root; the cache is OUT/<config hash>"),
    preset: str = typer.Option("paper", help=f"config preset: {', '.join(sorted(PRESETS))}"),
    radius: float | None = typer.Option(None, help="A2L radius in m (overrides the preset)"),
    strategy: str | None = typer.Option(
        None, help="expansion hops over {O,F}, e.g. OFF; '' for none (overrides the preset)"
    ),
    max_lane_length: float | None = typer.Option(
        None, help="cut lanes longer than this (m) into pieces; default: no cut"
    ),
    workers: int = typer.Option(1, min=1, help="parallel processes (one shard each)"),
    shard_index: int = typer.Option(0, min=0, help="this job's index in a job array"),
    num_shards: int = typer.Option(1, min=1, help="number of jobs in the job array"),
    progress: bool = typer.Option(True, help="show a progress bar"),
) -> None:
    """Build (or resume) the graph cache of PARQUET_DIR under OUT."""
    from scenegraph.cache import build_cache, open_cache

    try:
        cfg = GraphConfig.preset(
            preset, radius=radius, strategy=strategy, max_lane_length=max_lane_length
        )
    except (ValueError, TypeError) as e:
        raise typer.BadParameter(str(e)) from e
    if shard_index >= num_shards:
        raise typer.BadParameter(f"--shard-index {shard_index} must be < --num-shards {num_shards}")
    path = build_cache(
        parquet_dir,
        out,
        cfg,
        workers=workers,
        shard_index=shard_index,
        num_shards=num_shards,
        progress=progress,
    )
    typer.echo(f"cache: {path} ({cfg.describe()}, config hash {cfg.config_hash()[:16]})")
    if num_shards == 1:
        cache = open_cache(path, cfg)
        typer.echo(f"{len(cache)} scenes")


def _register_optional(module: str) -> bool:
    """Call ``module.register(app)`` when ``module`` exists (stats / draw, helper SG-INSPECT);
    the app works without it, but an import error *inside* it is not hidden."""
    import importlib

    try:
        mod = importlib.import_module(module)
    except ModuleNotFoundError as e:
        if e.name != module:
            raise
        return False
    mod.register(app)
    return True


_register_optional("scenegraph.inspect_commands")


def main() -> None:  # pragma: no cover
    app()


if __name__ == "__main__":  # pragma: no cover
    main()
