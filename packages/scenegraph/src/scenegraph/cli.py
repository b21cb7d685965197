"""``scenegraph`` command line (typer): ``build`` and ``verify`` here; ``stats``/``draw`` are
registered from ``scenegraph.inspect_commands`` when that module is present.

The console entry point is :func:`main`: errors are one line with the exit code of
``docs/errors.md`` (``womd_io.errors.run_cli``; ``--debug`` for the traceback). Heavy modules
(numpy, pyarrow) are imported inside the commands, so ``--help`` stays fast."""

from __future__ import annotations

from pathlib import Path

import typer

from scenegraph.config import PRESETS, GraphConfig

app = typer.Typer(
    name="scenegraph",
    help="Sparse heterogeneous scene graphs (agents, lanes) from WOMD Parquet tables.",
    no_args_is_help=True,
    add_completion=False,
    # plain click help and usage errors: rich's help renderer alone costs ~0.3 s of imports
    rich_markup_mode=None,
)


@app.command(
    "build",
    epilog="Example: scenegraph build data/parquet --out data/graphs --preset paper --workers 4"
    "   (remote, on Ray: scenegraph build gs://bucket/womd/parquet --out gs://bucket/womd/graphs "
    "--engine ray --ray-address auto)",
)
def build_cmd(
    parquet_dir: str = typer.Argument(
        ...,
        metavar="PARQUET_DIR",
        help="womd_io Parquet dataset (or TFRecord file/directory): a path or an fsspec URL "
        "(gs://, s3://, https://, file://)",
    ),
    out: str = typer.Option(
        ..., "--out", help="cache root, a path or a URL; the cache is OUT/<config hash>"
    ),
    preset: str = typer.Option("paper", help=f"config preset: {', '.join(sorted(PRESETS))}"),
    radius: float | None = typer.Option(None, help="A2L radius in m (overrides the preset)"),
    strategy: str | None = typer.Option(
        None, help="expansion hops over {O,F}, e.g. OFF; '-' or '' for none (overrides the preset)"
    ),
    max_lane_length: float | None = typer.Option(
        None, help="cut lanes longer than this (m) into pieces; default: no cut"
    ),
    a2a_max_senders: int | None = typer.Option(
        None, help="keep each agent's K nearest A2A senders; default: all the reach gives"
    ),
    workers: int = typer.Option(
        1, min=1, help="parallel processes (one shard each), or the CPUs of a local Ray"
    ),
    engine: str = typer.Option(
        "local", help="local (a process pool) or ray (one Ray task per shard, retried by Ray)"
    ),
    ray_address: str | None = typer.Option(
        None, help="the Ray cluster to join (auto, ray://HOST:10001); default: a local Ray"
    ),
    shard_index: int = typer.Option(0, min=0, help="this job's index in a job array"),
    num_shards: int = typer.Option(1, min=1, help="number of jobs in the job array"),
    progress: bool = typer.Option(True, help="show a progress bar"),
    on_error: str = typer.Option(
        "fail", help="a scene that cannot be built: fail (stop, naming it) or skip (list it)"
    ),
    allow_partial: bool = typer.Option(
        False,
        "--allow-partial",
        help="build the usable shards of a Parquet dataset whose other shards failed, with a "
        "warning listing those",
    ),
) -> None:
    """Build (or resume) the graph cache of PARQUET_DIR under OUT.

    Several jobs (--shard-index/--num-shards, or plain reruns) may build into one OUT at once
    and be killed at any time; a rerun finishes the work and gives the bytes of one clean run.
    Exit codes: 0 done, 1 bad input (or a shard whose Ray worker died beyond the retries),
    2 done with skipped scenes (--on-error skip; listed in the manifest), 3 OUT cannot be
    written.
    """
    from womd_io.engine import EngineKind
    from womd_io.storage import join, location

    from scenegraph.cache import OnError, build_cache, open_cache, read_manifest

    try:
        cfg = GraphConfig.preset(
            preset,
            radius=radius,
            strategy=strategy,
            max_lane_length=max_lane_length,
            a2a_max_senders=a2a_max_senders,
        )
    except (ValueError, TypeError) as e:
        raise typer.BadParameter(str(e)) from e
    if shard_index >= num_shards:
        raise typer.BadParameter(f"--shard-index {shard_index} must be < --num-shards {num_shards}")
    if on_error not in {m.value for m in OnError}:
        raise typer.BadParameter(f"--on-error must be fail or skip, got {on_error!r}")
    src = location(parquet_dir)
    if isinstance(src, Path) and not src.exists():
        raise typer.BadParameter(f"{src} does not exist", param_hint="PARQUET_DIR")
    if engine not in {k.value for k in EngineKind}:
        raise typer.BadParameter(f"--engine must be local or ray, got {engine!r}")
    if ray_address is not None and engine != EngineKind.RAY:
        raise typer.BadParameter("--ray-address needs --engine ray")
    path = build_cache(
        parquet_dir,
        out,
        cfg,
        workers=workers,
        shard_index=shard_index,
        num_shards=num_shards,
        progress=progress,
        on_error=on_error,
        allow_partial=allow_partial,
        engine=engine,
        ray_address=ray_address,
    )
    typer.echo(f"cache: {path} ({cfg.describe()}, config hash {cfg.config_hash()[:16]})")
    if num_shards == 1:
        cache = open_cache(path, cfg)
        typer.echo(f"{len(cache)} scenes")
    manifest = read_manifest(path)
    mine = set(manifest["shards"][shard_index::num_shards])
    skipped = [s for s in manifest["skipped"] if s["shard"] in mine]
    if skipped:
        first = "; ".join(f"{s['source']} scene {s['index']}: {s['error']}" for s in skipped[:3])
        typer.echo(
            f"warning: skipped {len(skipped)} scene(s), listed in {join(path, 'manifest.json')}: "
            f"{first}",
            err=True,
        )
        raise typer.Exit(code=2)


@app.command(
    "verify",
    epilog="Example: scenegraph verify data/graphs   (a cache root or one cache directory)",
)
def verify_cmd(
    cache: str = typer.Argument(
        ...,
        metavar="CACHE",
        help="graph cache directory, or the root holding several (a path or a URL)",
    ),
) -> None:
    """Check every byte (CRC-32C) and every scene (structure) of the graph cache(s) at CACHE.

    Prints one line per problem and a summary; exit code 0 when all is intact, 4 when a shard
    is corrupt, incomplete or unreadable (rebuild it with `scenegraph build`).
    """
    from scenegraph.verify import verify_caches

    report = verify_caches(cache)
    for line in report.problems:
        typer.echo(f"corrupt: {line}", err=True)
    typer.echo(report.summary())
    if not report.ok:
        raise typer.Exit(code=4)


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


def main() -> None:  # pragma: no cover - run in a subprocess by the tests
    from womd_io.errors import run_cli

    run_cli(app, prog_name="scenegraph")


if __name__ == "__main__":  # pragma: no cover
    main()
