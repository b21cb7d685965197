"""``scenegraph stats`` and ``scenegraph draw``: look at graphs without building a cache.

:func:`register` adds both commands to the package's typer app (``scenegraph.cli``). SRC is
what ``womd-io convert`` writes (a Parquet dataset directory or one Parquet file), a TFRecord
file of ``Scenario`` protos (plain or gzip), or a directory of TFRecord shards (what
``womd-io synth`` writes); a local path or an fsspec URL (``gs://``, ``s3://``, ``https://``,
``memory://``; the sources of ``scenegraph build``, read in a stream).
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

if TYPE_CHECKING:
    from womd_io.scenario import Scenario

    from scenegraph.config import GraphConfig
    from scenegraph.graph import SceneGraph

from scenegraph.config import normalize_strategy


def _is_parquet_dir(p: Path) -> bool:
    return (p / "manifest.json").is_file() or any(p.rglob("*.parquet"))


def _tfrecord_files(p: Path) -> list[Path]:
    return sorted(
        f
        for f in p.iterdir()
        if f.is_file() and not f.name.startswith(".") and "tfrecord" in f.name.lower()
    )


def _read_tfrecord(path: Path) -> Iterator[Scenario]:
    from womd_io import read_tfrecord_scenarios

    yield from read_tfrecord_scenarios(path)


def iter_source(src: str | Path) -> Iterator[Scenario]:
    """Scenarios of SRC in file order (see the module docstring for what SRC may be).

    Raises ``FileNotFoundError`` for a missing path and ``ValueError`` for a directory that
    holds neither Parquet tables nor TFRecord files.
    """
    from womd_io.storage import location

    where = location(src)
    if not isinstance(where, Path):
        yield from _iter_remote(where)
        return
    p = where
    if not p.exists():
        raise FileNotFoundError(f"{p}: no such file or directory")
    if p.is_dir():
        if _is_parquet_dir(p):
            import womd_io

            yield from womd_io.read_scenarios(p)
            return
        files = _tfrecord_files(p)
        if not files:
            raise ValueError(
                f"{p}: holds neither a Parquet dataset (manifest.json / *.parquet) nor "
                "TFRecord files (names containing 'tfrecord')"
            )
        for f in files:
            yield from _read_tfrecord(f)
        return
    if p.suffix == ".parquet":
        import womd_io

        yield from womd_io.read_scenarios(p)
        return
    yield from _read_tfrecord(p)


def _iter_remote(url: str) -> Iterator[Scenario]:
    """Scenarios of a remote SRC: what ``scenegraph build`` accepts as a URL, in its order."""
    from scenegraph.cache_build import discover_sources

    for source in discover_sources(url)[1]:
        yield from source.read()


def find_scenario(src: str | Path, scenario_id: str) -> Scenario:
    """The scenario ``scenario_id`` of SRC; ``KeyError`` listing some ids when absent."""
    seen: list[str] = []
    for scn in iter_source(src):
        if scn.scenario_id == scenario_id:
            return scn
        seen.append(scn.scenario_id)
    shown = ", ".join(seen[:10]) + (f", ... ({len(seen)} in all)" if len(seen) > 10 else "")
    raise KeyError(f"{src}: no scenario {scenario_id!r}; it holds {shown or 'no scenarios'}")


def parse_floats(text: str, name: str) -> list[float]:
    """``"5,10,30"`` -> ``[5.0, 10.0, 30.0]`` (``typer.BadParameter`` naming ``name``)."""
    try:
        vals = [float(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise typer.BadParameter(
            f"{name}: expected numbers separated by commas, got {text!r}"
        ) from None
    if not vals:
        raise typer.BadParameter(f"{name}: give at least one value")
    return vals


def parse_strategies(text: str) -> list[str]:
    """``"F,OFF,-"`` -> ``["F", "OFF", ""]``; ``-``, ``none`` or a lone ``''`` is the empty
    strategy (:data:`scenegraph.config.EMPTY_STRATEGY`), as for ``scenegraph build``."""
    if normalize_strategy(text) == "":
        return [""]
    out = []
    for t in text.split(","):
        t = t.strip()
        if not t:
            continue
        s = normalize_strategy(t)
        if set(s) - set("OF"):
            raise typer.BadParameter(
                f"--strategy: {t!r} may only contain O and F (use - for no expansion)"
            )
        out.append(s)
    if not out:
        raise typer.BadParameter("--strategy: give at least one strategy")
    return out


def parse_distance(text: str) -> list[tuple[float, float]]:
    """``"30:50,6:100"`` -> ``[(30.0, 50.0), (6.0, 100.0)]`` (L2A radius : A2A radius)."""
    out = []
    for t in text.split(","):
        t = t.strip()
        if not t:
            continue
        parts = t.split(":")
        try:
            if len(parts) != 2:
                raise ValueError
            l2a_r, a2a_r = float(parts[0]), float(parts[1])
        except ValueError:
            raise typer.BadParameter(
                f"--distance: expected L2A:A2A radius pairs like 30:50, got {t!r}"
            ) from None
        if not (l2a_r > 0 and a2a_r > 0):
            raise typer.BadParameter(f"--distance: radii must be > 0, got {t!r}")
        out.append((l2a_r, a2a_r))
    return out


def _base_config(max_lane_length: float | None) -> GraphConfig:
    from scenegraph.config import GraphConfig

    return GraphConfig(max_lane_length=max_lane_length)


def stats_command(
    src: Annotated[
        str,
        typer.Argument(
            metavar="SRC", help="Parquet dataset dir/file or TFRecord file/dir (a path or a URL)."
        ),
    ],
    radius: Annotated[str, typer.Option(help="A2L radii in m, comma separated.")] = "5,10,30,50",
    strategy: Annotated[
        str,
        typer.Option(help="Strategies over {O, F}, comma separated; '-' or '' = no expansion."),
    ] = "F,FFF,O,OF,OFF,OOO",
    scenes: Annotated[int | None, typer.Option(help="Use only the first N scenes.", min=1)] = None,
    distance: Annotated[
        str, typer.Option(help="Distance baselines as L2A:A2A radii (m), comma separated.")
    ] = "30:50",
    equal_reach: Annotated[
        bool,
        typer.Option(
            help="Add, per sparse setting, the distance graph of equal reach (radii covering "
            "--quantile of its L2A and A2A edge lengths)."
        ),
    ] = True,
    dense: Annotated[bool, typer.Option(help="Add the dense (full attention) graph.")] = True,
    quantile: Annotated[float, typer.Option(help="Share of edge lengths equal reach covers.")] = (
        0.95
    ),
    max_lane_length: Annotated[
        float | None, typer.Option(help="Cut lanes into pieces of at most this length (m).")
    ] = None,
    csv: Annotated[Path | None, typer.Option(help="Write the summary as CSV.")] = None,
    json: Annotated[
        Path | None, typer.Option(help="Write summary and per-scene counts as JSON.")
    ] = None,
    plot: Annotated[
        Path | None,
        typer.Option(help="PNG with both edge-count panels (vs radius, vs strategy)."),
    ] = None,
    plot_radius: Annotated[
        Path | None, typer.Option(help="PNG: edges vs A2L radius under --plot-strategy-name.")
    ] = None,
    plot_strategy: Annotated[
        Path | None, typer.Option(help="PNG: edges vs strategy at --plot-at-radius.")
    ] = None,
    plot_strategy_name: Annotated[
        str, typer.Option(help="Strategy of the edges-vs-radius panel.")
    ] = "OFF",
    plot_at_radius: Annotated[
        float, typer.Option(help="A2L radius (m) of the edges-vs-strategy panel.")
    ] = 10.0,
    table: Annotated[bool, typer.Option(help="Print the table on the terminal.")] = True,
) -> None:
    """Edges per relation per scene (mean, max) over a radius x strategy sweep and baselines.

    For every A2L radius and strategy the sparse graph of every scene is built and its edges counted; beside them the distance graph (LaneGCN/HiVT style, --distance), the distance graph reaching as far as each sparse setting (--equal-reach) and the dense graph.

    Example: scenegraph stats data/parquet --radius 5,10,30,50 --strategy F,FFF,O,OF,OFF,OOO --scenes 20 --csv stats.csv --json stats.json --plot edges.png
    """
    from rich.console import Console
    from womd_io.progress import ProgressBar

    from scenegraph.stats import compute_stats

    if not 0.0 < quantile <= 1.0:
        raise typer.BadParameter(f"--quantile must be in (0, 1], got {quantile}")
    radii = parse_floats(radius, "--radius")
    if any(r <= 0 for r in radii):
        raise typer.BadParameter(f"--radius: radii must be > 0, got {radius!r}")
    strategies = parse_strategies(strategy)
    pairs = parse_distance(distance)
    console = Console(stderr=True)
    try:
        source = iter_source(src)
        # a redirected stderr gets no bar (nor its blank line)
        columns = ("[bold]stats", "bar", "count", "{task.description}")
        with ProgressBar(columns, console=console, transient=True) as bar:
            task = bar.add_task("", total=scenes)
            result = compute_stats(
                source,
                radii,
                strategies,
                distance=pairs,
                equal_reach=equal_reach,
                dense=dense,
                quantile=quantile,
                base_config=_base_config(max_lane_length),
                max_scenes=scenes,
                progress=lambda n, sid: bar.update(task, completed=n, description=sid),
            )
    except (FileNotFoundError, ValueError, KeyError) as exc:
        console.print(f"[red]error:[/red] {exc}", soft_wrap=True)
        raise typer.Exit(code=1) from None
    if result.num_scenes == 0:
        console.print(f"[red]error:[/red] {src}: no scenarios", soft_wrap=True)
        raise typer.Exit(code=1)
    if table:
        Console(width=max(Console().width, 200)).print(result.table())
    for path, write in (
        (csv, result.to_csv),
        (json, result.to_json),
        (plot, lambda p: result.plot(p, strategy=plot_strategy_name, radius=plot_at_radius)),
        (plot_radius, lambda p: result.plot_edges_vs_radius(p, strategy=plot_strategy_name)),
        (plot_strategy, lambda p: result.plot_edges_vs_strategy(p, radius=plot_at_radius)),
    ):
        if path is not None:
            console.print(f"wrote {write(path)}")


def draw_command(
    src: Annotated[
        str,
        typer.Argument(
            metavar="SRC", help="Parquet dataset dir/file or TFRecord file/dir (a path or a URL)."
        ),
    ],
    scene: Annotated[str, typer.Option(help="Scenario id to draw.")],
    out: Annotated[Path, typer.Option(help="Output PNG.")],
    agent: Annotated[
        int | None,
        typer.Option(help="Agent node index (default: the SDC, else a track to predict)."),
    ] = None,
    object_id: Annotated[
        int | None, typer.Option(help="Pick the agent by its WOMD object id instead.")
    ] = None,
    radius: Annotated[float, typer.Option(help="A2L radius of the sparse graph (m).")] = 30.0,
    strategy: Annotated[
        str, typer.Option(help="Strategy of the sparse graph ('-' or '' = none).")
    ] = ("OFF"),
    max_lane_length: Annotated[
        float | None, typer.Option(help="Cut lanes into pieces of at most this length (m).")
    ] = None,
    baseline: Annotated[
        str, typer.Option(help="Right panel: distance, equal-reach or dense.")
    ] = "distance",
    l2a_radius: Annotated[float, typer.Option(help="Distance baseline L2A radius (m).")] = 30.0,
    a2a_radius: Annotated[float, typer.Option(help="Distance baseline A2A radius (m).")] = 50.0,
    width: Annotated[int, typer.Option(help="Image width in pixels.", min=200)] = 1800,
    height: Annotated[int, typer.Option(help="Image height in pixels.", min=200)] = 900,
) -> None:
    """Picture of one scene with one agent's A2L, L2A and A2A edges, beside a baseline.

    Left: the sparse graph (--radius, --strategy); right: --baseline (distance graph with --l2a-radius/--a2a-radius, the distance graph of equal reach, or the dense graph).

    Example: scenegraph draw data/womd/motion_data_one_scenario.tfrecord --scene 637f20cafde22ff8 --agent 42 --radius 10 --out scene.png
    """
    from rich.console import Console

    from scenegraph.baselines import (
        build_dense_graph,
        build_distance_graph,
        equal_reach_radius,
    )
    from scenegraph.build import build_scene_graph
    from scenegraph.config import GraphConfig
    from scenegraph.draw import draw_scene

    console = Console(stderr=True)
    strategies = parse_strategies(strategy)
    if len(strategies) != 1:
        raise typer.BadParameter("--strategy: give one strategy")
    if baseline not in ("distance", "equal-reach", "dense"):
        raise typer.BadParameter(f"--baseline must be distance, equal-reach or dense: {baseline!r}")
    if agent is not None and object_id is not None:
        raise typer.BadParameter("give --agent or --object-id, not both")
    try:
        scn = find_scenario(src, scene)
        cfg = GraphConfig(radius=radius, strategy=strategies[0], max_lane_length=max_lane_length)
        g: SceneGraph = build_scene_graph(scn, cfg)
        if object_id is not None:
            hits = [int(i) for i in (g.agents.object_id == object_id).nonzero()[0]]
            if not hits:
                raise ValueError(f"scenario {scene}: no agent with object id {object_id}")
            agent = hits[0]
        if baseline == "distance":
            base = build_distance_graph(g, l2a_radius, a2a_radius)
            label = f"distance graph (L2A {l2a_radius:g} m, A2A {a2a_radius:g} m)"
        elif baseline == "equal-reach":
            r_l2a, r_a2a = equal_reach_radius(g, relation="L2A"), equal_reach_radius(g)
            base = build_distance_graph(g, r_l2a, r_a2a)
            label = f"distance graph at equal reach (L2A {r_l2a:.1f} m, A2A {r_a2a:.1f} m)"
        else:
            base = build_dense_graph(g)
            label = "dense graph"
        path = draw_scene(
            scn,
            g,
            agent=agent,
            out=out,
            baseline=base,
            graph_label=f"sparse graph (A2L {radius:g} m, {strategies[0] or 'no expansion'})",
            baseline_label=label,
            size=(width, height),
        )
    except (FileNotFoundError, ValueError, KeyError) as exc:
        console.print(
            f"[red]error:[/red] {exc.args[0] if isinstance(exc, KeyError) else exc}", soft_wrap=True
        )
        raise typer.Exit(code=1) from None
    console.print(f"wrote {path}")


def register(app: typer.Typer) -> None:
    """Add ``stats`` and ``draw`` to ``app``."""
    app.command("stats")(stats_command)
    app.command("draw")(draw_command)
