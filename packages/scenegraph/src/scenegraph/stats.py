"""Edge statistics of scene graphs: per scene, per setting, and sweeps over settings.

A *setting* is one way to build a scene's graph: the sparse topology-guided graph for an A2L
``radius`` and a ``strategy`` (:class:`~scenegraph.config.GraphConfig`), the distance baseline
for an ``(l2a_radius, a2a_radius)`` pair, the distance baseline at "equal reach" of a sparse
setting (radii covering 95 % of that setting's L2A and A2A edge lengths, pooled over the
scenes, :func:`scenegraph.baselines.equal_reach_radius`), or the dense baseline.

For every scene and setting :func:`edge_counts` gives the columns of :data:`EDGE_COUNT_COLUMNS`: node
counts, the number of edges of every relation, and per agent the mean and the maximum degree
(A2L: lanes an agent sends to, over all agents; L2A / A2A: edges an agent receives, over the
visible agents). :class:`EdgeStats` keeps the ``[settings, scenes, columns]`` array and writes
the mean and max over scenes as a rich table, CSV and JSON, and plots like the paper's
edge-count figures (``sparscene.tex``, Figs. "Number of edges against A2L radius" and
"... against lane topology search strategy"): mean edges per scene against the A2L radius under
``OFF``, and against the strategy at ``r = 10`` m.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt
from womd_io.atomic import atomic_path, atomic_write_text

from scenegraph.baselines import (
    DEFAULT_A2A_RADIUS,
    DEFAULT_L2A_RADIUS,
    build_dense_graph,
    build_distance_graph,
    edge_lengths,
)
from scenegraph.graph import SceneGraph

if TYPE_CHECKING:
    from rich.table import Table
    from womd_io.scenario import Scenario

    from scenegraph.config import GraphConfig

F64 = npt.NDArray[np.float64]

#: relations counted, in table order
RELATION_NAMES = ("L2L_F", "L2L_O", "A2L", "L2A", "A2A")
#: per-scene columns of :func:`edge_counts`
EDGE_COUNT_COLUMNS = (
    "agents",
    "visible",
    "lanes",
    *RELATION_NAMES,
    "A2L_per_agent",
    "L2A_per_agent",
    "A2A_per_agent",
    "A2L_agent_max",
    "L2A_agent_max",
    "A2A_agent_max",
)
#: distance baselines swept by default: ``(l2a_radius, a2a_radius)`` in metres
DEFAULT_DISTANCE_SETTINGS: tuple[tuple[float, float], ...] = (
    (DEFAULT_L2A_RADIUS, DEFAULT_A2A_RADIUS),
)
SETTING_KINDS = ("sparse", "distance", "equal_reach", "dense")


@dataclass(frozen=True)
class Setting:
    """One way to build a scene graph (see the module docstring).

    ``kind`` is one of :data:`SETTING_KINDS`. ``radius`` / ``strategy``: the sparse setting
    (for ``equal_reach`` the sparse setting whose reach is matched); ``l2a_radius`` /
    ``a2a_radius``: the distance baseline's radii (for ``equal_reach`` filled in once known).
    """

    kind: str
    radius: float | None = None
    strategy: str | None = None
    l2a_radius: float | None = None
    a2a_radius: float | None = None

    def __post_init__(self) -> None:
        if self.kind not in SETTING_KINDS:
            raise ValueError(f"Setting.kind must be one of {SETTING_KINDS}, got {self.kind!r}")
        if self.kind in ("sparse", "equal_reach") and (
            self.radius is None or self.strategy is None
        ):
            raise ValueError(f"a {self.kind} setting needs radius and strategy")
        if self.kind == "distance" and (self.l2a_radius is None or self.a2a_radius is None):
            raise ValueError("a distance setting needs l2a_radius and a2a_radius")

    @property
    def label(self) -> str:
        if self.kind == "sparse":
            return f"sparse r={self.radius:g} {self.strategy or '-'}"
        if self.kind == "distance":
            return f"distance L2A {self.l2a_radius:g} A2A {self.a2a_radius:g}"
        if self.kind == "equal_reach":
            return f"distance = reach of r={self.radius:g} {self.strategy or '-'}"
        return "dense"


def _safe_div(num: F64, den: F64) -> F64:
    out = np.zeros_like(num, dtype=np.float64)
    np.divide(num, den, out=out, where=den > 0)
    return out


def edge_counts(g: SceneGraph) -> F64:
    """``[num_scenes, len(EDGE_COUNT_COLUMNS)]`` float64 per-scene counts of ``g`` (collated or not).

    Edges are assigned to the scene of their target node. Relations missing from ``g`` count
    as zero edges.
    """
    ns = max(
        g.num_scenes,
        int(g.agent_scene.max(initial=-1)) + 1,
        int(g.lane_scene.max(initial=-1)) + 1,
    )
    a_scene = g.agent_scene.astype(np.int64)
    l_scene = g.lane_scene.astype(np.int64)
    out = np.zeros((ns, len(EDGE_COUNT_COLUMNS)), dtype=np.float64)
    col = {name: i for i, name in enumerate(EDGE_COUNT_COLUMNS)}
    agents = np.bincount(a_scene, minlength=ns).astype(np.float64)
    visible = np.bincount(a_scene[g.agents.visible], minlength=ns).astype(np.float64)
    out[:, col["agents"]] = agents
    out[:, col["visible"]] = visible
    out[:, col["lanes"]] = np.bincount(l_scene, minlength=ns)
    for name in RELATION_NAMES:
        rel = g.relations.get(name)
        if rel is None or rel.num_edges == 0:
            continue
        scene = a_scene if rel.dst == "agent" else l_scene
        out[:, col[name]] = np.bincount(scene[rel.targets()], minlength=ns)
    na = g.agents.num_nodes
    # A2L: lanes each agent sends to (out-degree), over all agents
    a2l = g.relations.get("A2L")
    deg = np.zeros(na) if a2l is None else np.bincount(a2l.indices, minlength=na).astype(float)
    out[:, col["A2L_per_agent"]] = _safe_div(out[:, col["A2L"]], agents)
    mx = np.zeros(ns)
    np.maximum.at(mx, a_scene, deg)
    out[:, col["A2L_agent_max"]] = mx
    # L2A, A2A: edges each agent receives (in-degree), over the visible agents
    for name in ("L2A", "A2A"):
        rel = g.relations.get(name)
        deg = np.zeros(na) if rel is None else np.diff(rel.indptr).astype(float)
        out[:, col[f"{name}_per_agent"]] = _safe_div(out[:, col[name]], visible)
        mx = np.zeros(ns)
        np.maximum.at(mx, a_scene, deg)
        out[:, col[f"{name}_agent_max"]] = mx
    return out


@dataclass(frozen=True)
class EdgeStats:
    """Counts of every setting on every scene.

    ``counts`` ``[len(settings), len(scenario_ids), len(EDGE_COUNT_COLUMNS)]`` float64 (see
    :func:`edge_counts`); ``quantile`` the share of edge lengths the equal-reach radii cover.
    """

    settings: tuple[Setting, ...]
    scenario_ids: tuple[str, ...]
    counts: F64
    quantile: float = 0.95
    columns: tuple[str, ...] = field(default=EDGE_COUNT_COLUMNS)

    def __post_init__(self) -> None:
        want = (len(self.settings), len(self.scenario_ids), len(self.columns))
        if self.counts.shape != want:
            raise ValueError(f"EdgeStats.counts must have shape {want}, got {self.counts.shape}")

    @property
    def num_scenes(self) -> int:
        return len(self.scenario_ids)

    def mean(self) -> F64:
        """``[settings, columns]`` mean over scenes (NaN when there are no scenes)."""
        if self.num_scenes == 0:
            return np.full((len(self.settings), len(self.columns)), np.nan)
        return np.asarray(self.counts.mean(axis=1))

    def max(self) -> F64:
        """``[settings, columns]`` max over scenes (NaN when there are no scenes)."""
        if self.num_scenes == 0:
            return np.full((len(self.settings), len(self.columns)), np.nan)
        return np.asarray(self.counts.max(axis=1))

    def value(self, setting: Setting, column: str, stat: str = "mean") -> float:
        """One summary number, e.g. ``value(Setting("sparse", 30.0, "OFF"), "A2A")``."""
        i = self.settings.index(setting)
        j = self.columns.index(column)
        return float((self.mean() if stat == "mean" else self.max())[i, j])

    def find(self, kind: str, radius: float | None = None, strategy: str | None = None) -> Setting:
        """The first setting of ``kind`` (and ``radius`` / ``strategy`` when given)."""
        for s in self.settings:
            if s.kind != kind:
                continue
            if radius is not None and (s.radius is None or not math.isclose(s.radius, radius)):
                continue
            if strategy is not None and s.strategy != strategy:
                continue
            return s
        raise KeyError(f"no {kind} setting with radius={radius} strategy={strategy}")

    # ------------------------------------------------------------------ outputs
    def rows(self) -> list[dict[str, Any]]:
        """One dict per setting: the setting's fields, then ``<column>_mean`` / ``_max``."""
        mean, mx = self.mean(), self.max()
        out: list[dict[str, Any]] = []
        for i, s in enumerate(self.settings):
            row: dict[str, Any] = {
                "setting": s.label,
                "kind": s.kind,
                "radius": s.radius,
                "strategy": s.strategy,
                "l2a_radius": s.l2a_radius,
                "a2a_radius": s.a2a_radius,
                "scenes": self.num_scenes,
            }
            for j, c in enumerate(self.columns):
                row[f"{c}_mean"] = _num(mean[i, j])
                row[f"{c}_max"] = _num(mx[i, j])
            out.append(row)
        return out

    def to_csv(self, path: str | os.PathLike[str]) -> Path:
        """Write :meth:`rows` as CSV (atomically); returns the path."""
        rows = self.rows()
        buf = io.StringIO()
        writer = csv.DictWriter(buf, fieldnames=list(rows[0]) if rows else ["setting"])
        writer.writeheader()
        for r in rows:
            writer.writerow({k: ("" if v is None else v) for k, v in r.items()})
        return atomic_write_text(Path(path), buf.getvalue())

    def to_json_dict(self) -> dict[str, Any]:
        return {
            "scenes": self.num_scenes,
            "scenario_ids": list(self.scenario_ids),
            "quantile": self.quantile,
            "columns": list(self.columns),
            "summary": self.rows(),
            "per_scene": [
                {
                    "setting": s.label,
                    "counts": [[_num(v) for v in scene] for scene in self.counts[i].tolist()],
                }
                for i, s in enumerate(self.settings)
            ],
        }

    def to_json(self, path: str | os.PathLike[str]) -> Path:
        """Write summary and per-scene counts as JSON (atomically); returns the path."""
        return atomic_write_text(Path(path), json.dumps(self.to_json_dict(), indent=1) + "\n")

    def table(self, per_agent: bool = True) -> Table:
        """A rich table: one row per setting, mean / max edges per scene per relation."""
        from rich.table import Table

        t = Table(
            title=f"edges per scene over {self.num_scenes} scene(s): mean / max",
            show_lines=False,
        )
        t.add_column("setting", no_wrap=True)
        t.add_column("agents\nvis/all", justify="right")
        t.add_column("lanes", justify="right")
        for name in RELATION_NAMES:
            t.add_column(name, justify="right")
        if per_agent:
            for name in ("A2L", "L2A", "A2A"):
                t.add_column(f"{name}/agent\nmean/max", justify="right")
        mean, mx = self.mean(), self.max()
        col = {c: j for j, c in enumerate(self.columns)}
        prev_kind = None
        for i, s in enumerate(self.settings):
            if prev_kind is not None and s.kind != prev_kind:
                t.add_section()
            prev_kind = s.kind
            label = s.label
            if s.kind == "equal_reach":
                label += f" ({s.l2a_radius:.1f}/{s.a2a_radius:.1f} m)"
            cells = [
                label,
                f"{mean[i, col['visible']]:.1f}/{mean[i, col['agents']]:.1f}",
                f"{mean[i, col['lanes']]:.1f}",
            ]
            for name in RELATION_NAMES:
                cells.append(_pair(mean[i, col[name]], mx[i, col[name]]))
            if per_agent:
                for name in ("A2L", "L2A", "A2A"):
                    cells.append(
                        _pair(mean[i, col[name + "_per_agent"]], mx[i, col[name + "_agent_max"]])
                    )
            t.add_row(*cells)
        return t

    # ------------------------------------------------------------------ plots
    def plot_edges_vs_radius(
        self, out: str | os.PathLike[str], strategy: str = "OFF", dpi: int = 150
    ) -> Path:
        """Mean edges per scene against the A2L radius under ``strategy`` (paper's figure)."""
        fig = _figure(1)
        self._radius_panel(fig.axes[0], strategy)
        return _save(fig, Path(out), dpi)

    def plot_edges_vs_strategy(
        self, out: str | os.PathLike[str], radius: float = 10.0, dpi: int = 150
    ) -> Path:
        """Mean edges per scene for each strategy at A2L ``radius`` (paper's figure)."""
        fig = _figure(1)
        self._strategy_panel(fig.axes[0], radius)
        return _save(fig, Path(out), dpi)

    def plot(
        self,
        out: str | os.PathLike[str],
        strategy: str = "OFF",
        radius: float = 10.0,
        dpi: int = 150,
    ) -> Path:
        """Both panels side by side: against radius (``strategy``), against strategy (``radius``).

        A panel whose settings are missing from the sweep says so instead of plotting.
        """
        fig = _figure(2)
        self._radius_panel(fig.axes[0], strategy)
        self._strategy_panel(fig.axes[1], radius)
        return _save(fig, Path(out), dpi)

    def _sparse(self, strategy: str | None = None, radius: float | None = None) -> list[int]:
        idx = []
        for i, s in enumerate(self.settings):
            if s.kind != "sparse":
                continue
            if strategy is not None and s.strategy != strategy:
                continue
            if radius is not None and not math.isclose(s.radius or 0.0, radius):
                continue
            idx.append(i)
        return idx

    def _radius_panel(self, ax: Any, strategy: str) -> None:
        idx = sorted(self._sparse(strategy=strategy), key=lambda i: self.settings[i].radius or 0)
        ax.set_title(
            f"edges vs A2L radius, strategy {strategy or '-'} ({_scenes(self.num_scenes)})"
        )
        if not idx:
            _no_data(ax, f"no sparse settings with strategy {strategy!r} in the sweep")
            return
        mean = self.mean()
        col = {c: j for j, c in enumerate(self.columns)}
        x = np.array([self.settings[i].radius for i in idx], dtype=float)
        for name, style in zip(RELATION_NAMES, _STYLES, strict=True):
            ax.plot(x, mean[idx, col[name]], marker="o", label=name, **style)
        # the distance graph reaching as far as each sparse setting
        eq = []
        for i in idx:
            s = self.settings[i]
            try:
                eq.append(self.settings.index(self.find("equal_reach", s.radius, s.strategy)))
            except KeyError:
                eq.append(-1)
        if all(j >= 0 for j in eq):
            ax.plot(x, mean[eq, col["A2A"]], ls="--", marker="x", color=_STYLES[4]["color"],
                    label="A2A distance, equal reach")  # fmt: skip
            ax.plot(x, mean[eq, col["L2A"]], ls="--", marker="x", color=_STYLES[3]["color"],
                    label="L2A distance, equal reach")  # fmt: skip
        ax.set_xlabel("A2L radius r (m)")
        ax.set_ylabel("mean edges per scene")
        ax.set_yscale("log")
        ax.set_xticks(x)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)

    def _strategy_panel(self, ax: Any, radius: float) -> None:
        idx = self._sparse(radius=radius)
        ax.set_title(f"edges vs strategy, A2L radius {radius:g} m ({_scenes(self.num_scenes)})")
        if not idx:
            _no_data(ax, f"no sparse settings with radius {radius:g} m in the sweep")
            return
        mean = self.mean()
        col = {c: j for j, c in enumerate(self.columns)}
        labels = [self.settings[i].strategy or '""' for i in idx]
        extra: list[tuple[str, int]] = []
        for s in self.settings:
            if s.kind == "dense":
                extra.append(("dense", self.settings.index(s)))
            elif s.kind == "distance":
                extra.append((f"dist\n{s.l2a_radius:g}/{s.a2a_radius:g}", self.settings.index(s)))
        labels += [e[0] for e in extra]
        rows = idx + [e[1] for e in extra]
        x = np.arange(len(rows), dtype=float)
        width = 0.8 / len(RELATION_NAMES)
        baseline = np.arange(len(rows)) >= len(idx)
        for k, (name, style) in enumerate(zip(RELATION_NAMES, _STYLES, strict=True)):
            vals = np.maximum(mean[rows, col[name]], 0.5)  # log axis: show zeros at the floor
            if name not in ("L2A", "A2A"):
                vals[baseline] = np.nan  # baselines differ from the sparse graph in L2A, A2A only
            ax.bar(x + (k - 2) * width, vals, width, label=name, color=style["color"])
        if extra:
            ax.axvline(len(idx) - 0.5, color="#555555", lw=0.8, ls=":")
        shown = mean[rows][:, [col[n] for n in RELATION_NAMES]]
        positive = shown[np.isfinite(shown) & (shown > 0)]
        if positive.size:  # bars of a log axis grow from the bottom: leave room below
            ax.set_ylim(bottom=max(0.5, float(positive.min()) / 2.0))
        ax.set_xticks(x)
        ax.set_xticklabels(labels, fontsize=8)
        ax.set_ylabel("mean edges per scene")
        ax.set_yscale("log")
        ax.grid(True, axis="y", which="both", alpha=0.3)
        ax.legend(fontsize=8)


_STYLES: tuple[dict[str, Any], ...] = (
    {"color": "#7f7f7f"},
    {"color": "#bcbd22"},
    {"color": "#1f77b4"},
    {"color": "#2ca02c"},
    {"color": "#d62728"},
)


def _scenes(n: int) -> str:
    return f"{n} scene" if n == 1 else f"{n} scenes"


def _pair(mean: float, mx: float) -> str:
    return "-" if not np.isfinite(mean) else f"{mean:.1f} / {mx:.0f}"


def _num(v: float) -> float | int | None:
    if not math.isfinite(v):
        return None
    return int(v) if float(v).is_integer() else round(float(v), 6)


def _figure(panels: int) -> Any:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.5 * panels, 4.8), layout="constrained")
    fig.subplots(1, panels, squeeze=False)
    return fig


def _no_data(ax: Any, text: str) -> None:
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes)
    ax.set_axis_off()


def save_figure(fig: Any, path: str | os.PathLike[str], dpi: int) -> Path:
    """``fig.savefig`` as PNG to ``path`` atomically (temporary name, then rename)."""
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=dpi, format="png")
    return Path(path)


_save = save_figure


def sweep_settings(
    radii: Sequence[float],
    strategies: Sequence[str],
    distance: Sequence[tuple[float, float]] = DEFAULT_DISTANCE_SETTINGS,
    equal_reach: bool = True,
    dense: bool = True,
) -> tuple[Setting, ...]:
    """The settings of a sweep: every ``radius x strategy``, then the baselines.

    ``equal_reach`` settings get their radii only in :func:`compute_stats` (they depend on the
    data); here they carry ``None``.
    """
    if not radii or not strategies:
        raise ValueError("a sweep needs at least one radius and one strategy")
    out: list[Setting] = []
    seen: set[tuple[float, str]] = set()
    for r in radii:
        for s in strategies:
            key = (float(r), s.strip().upper())
            if key in seen:
                continue
            seen.add(key)
            out.append(Setting("sparse", radius=key[0], strategy=key[1]))
    if equal_reach:
        out += [Setting("equal_reach", radius=s.radius, strategy=s.strategy) for s in list(out)]
    for l2a_r, a2a_r in distance:
        out.append(Setting("distance", l2a_radius=float(l2a_r), a2a_radius=float(a2a_r)))
    if dense:
        out.append(Setting("dense"))
    return tuple(out)


Builder = Callable[["Scenario", "GraphConfig"], SceneGraph]


def compute_stats(
    scenarios: Iterable[Scenario],
    radii: Sequence[float] = (5.0, 10.0, 30.0, 50.0),
    strategies: Sequence[str] = ("F", "FFF", "O", "OF", "OFF", "OOO"),
    *,
    distance: Sequence[tuple[float, float]] = DEFAULT_DISTANCE_SETTINGS,
    equal_reach: bool = True,
    dense: bool = True,
    quantile: float = 0.95,
    base_config: GraphConfig | None = None,
    max_scenes: int | None = None,
    builder: Builder | None = None,
    progress: Callable[[int, str], None] | None = None,
) -> EdgeStats:
    """Build every sparse setting on every scene and count edges; add the baselines.

    ``base_config`` supplies the fields other than ``radius`` / ``strategy`` (default
    ``GraphConfig()``); ``builder`` defaults to :func:`scenegraph.build.build_scene_graph`.
    Baselines are built from each scene's first sparse graph (same nodes; they replace L2A
    and A2A and keep its A2L and L2L). ``equal_reach`` radii are pooled over all scenes:
    each scene's graph is kept until the end (a few hundred kB per scene). ``progress`` is
    called with ``(scenes_done, scenario_id)`` after every scene.
    """
    from dataclasses import replace

    builder_fn: Builder
    if builder is None:
        from scenegraph.build import build_scene_graph

        builder_fn = build_scene_graph
    else:
        builder_fn = builder
    if base_config is None:
        from scenegraph.config import GraphConfig

        base_config = GraphConfig()
    settings = list(sweep_settings(radii, strategies, distance, equal_reach, dense))
    sparse_idx = [i for i, s in enumerate(settings) if s.kind == "sparse"]
    ids: list[str] = []
    per_scene: list[F64] = []  # [settings, columns] per scene
    kept: list[dict[float, SceneGraph]] = []  # per scene: slim graph per A2L radius
    lengths: dict[int, dict[str, list[F64]]] = {i: {"A2A": [], "L2A": []} for i in sparse_idx}
    for n, scn in enumerate(scenarios):
        if max_scenes is not None and n >= max_scenes:
            break
        counts = np.zeros((len(settings), len(EDGE_COUNT_COLUMNS)))
        by_radius: dict[float, SceneGraph] = {}
        for i in sparse_idx:
            s = settings[i]
            assert s.radius is not None
            g = builder_fn(scn, replace(base_config, radius=s.radius, strategy=s.strategy or ""))
            by_radius.setdefault(s.radius, _slim(g))
            counts[i] = edge_counts(g)[0]
            if equal_reach:
                for rel in ("A2A", "L2A"):
                    lengths[i][rel].append(edge_lengths(g, rel))
        first = next(iter(by_radius.values()))
        for i, s in enumerate(settings):
            if s.kind == "distance":
                # the distance baseline's A2L: agents within its lane radius
                assert s.l2a_radius is not None and s.a2a_radius is not None
                base = by_radius.get(s.l2a_radius)
                if base is None:
                    base = _slim(builder_fn(scn, replace(base_config, radius=s.l2a_radius,
                                                         strategy="")))  # fmt: skip
                d = build_distance_graph(base, s.l2a_radius, s.a2a_radius)
                counts[i] = edge_counts(d)[0]
            elif s.kind == "dense":
                counts[i] = edge_counts(build_dense_graph(first))[0]
                counts[i, _A2L_COLUMNS] = np.nan  # the dense baseline has no A2L of its own
        ids.append(scn.scenario_id)
        per_scene.append(counts)
        if equal_reach:
            kept.append(by_radius)
        if progress is not None:
            progress(n + 1, scn.scenario_id)
    arr = (
        np.stack(per_scene, axis=1)
        if per_scene
        else np.zeros((len(settings), 0, len(EDGE_COUNT_COLUMNS)))
    )
    if equal_reach:
        for i, s in enumerate(settings):
            if s.kind != "equal_reach":
                continue
            src = settings.index(Setting("sparse", radius=s.radius, strategy=s.strategy))
            r_eq = {}
            for rel in ("L2A", "A2A"):
                pooled = np.concatenate(lengths[src][rel]) if lengths[src][rel] else np.zeros(0)
                # no sparse edges at all: a distance graph of (almost) zero reach
                q = (
                    float(np.quantile(pooled, quantile, method="inverted_cdf"))
                    if pooled.size
                    else 0
                )
                r_eq[rel] = max(q, _MIN_RADIUS)
            settings[i] = Setting(
                "equal_reach",
                radius=s.radius,
                strategy=s.strategy,
                l2a_radius=r_eq["L2A"],
                a2a_radius=r_eq["A2A"],
            )
            for k, by_radius in enumerate(kept):
                assert s.radius is not None
                d = build_distance_graph(by_radius[s.radius], r_eq["L2A"], r_eq["A2A"])
                arr[i, k] = edge_counts(d)[0]
    return EdgeStats(tuple(settings), tuple(ids), arr, quantile=quantile)


#: columns left NaN ("-") for the dense baseline
_A2L_COLUMNS = [EDGE_COUNT_COLUMNS.index(c) for c in ("A2L", "A2L_per_agent", "A2L_agent_max")]
#: reach of an equal-reach distance graph when the sparse graph has no edges at all (m)
_MIN_RADIUS = 1e-6


def _slim(g: SceneGraph) -> SceneGraph:
    """``g`` without agent histories and futures (all the baselines need are poses)."""
    from dataclasses import replace

    a = g.agents
    agents = a.replace(
        history=np.zeros((a.num_nodes, 0, a.history.shape[-1]), np.float32),  # no view: frees
        future=np.zeros((a.num_nodes, 0, 2), np.float32),
        future_valid=np.zeros((a.num_nodes, 0), np.bool_),
    )
    return replace(g, agents=agents)
