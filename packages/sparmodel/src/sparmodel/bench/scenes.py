"""Benchmark scenes through the real pipeline, and batches of 1, 2, 4, 32 and 80 of them.

``synthetic`` source: :func:`womd_io.synthetic.write_synthetic_shards` (TFRecord shards of
WOMD ``Scenario`` protos) -> ``womd-io convert`` (:mod:`womd_io.convert`, Parquet) ->
:func:`scenegraph.cache.build_cache` -> :func:`scenegraph.cache.open_cache`; or ``PATH``, an
existing graph cache (or a folder of caches, one per config). Never random tensors.

The batches are prefixes of one scene order: ``batch(n)`` is the first ``n`` scenes collated
with :func:`scenegraph.collate.collate`, as the paper batches WOMD scenes into one
block-diagonal graph ("Scaling to Regional-level Trajectory Generation"). The scenes are chosen
so that the 80-scene batch holds the paper's 5,620 agents and 17,463 lanes within 10 %
(:func:`select_scenes`) and ordered most typical first (:func:`order_typical`); every size's
counts are reported next to its timings.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scenegraph.cache import build_cache, open_cache
from scenegraph.collate import collate
from scenegraph.config import GraphConfig
from scenegraph.graph import SceneGraph
from womd_io.atomic import atomic_write_text

#: batch sizes of the paper's scalability table (Tab. "Inference scalability of SparScene")
PAPER_SIZES: tuple[int, ...] = (1, 2, 4, 32, 80)
#: agents and lanes of the paper's 80-scene batch (same table)
PAPER_AGENTS_80 = 5620
PAPER_LANES_80 = 17463
#: accepted relative deviation of the 80-scene batch from the paper's counts (issue 6)
SIZE_TOLERANCE = 0.10
#: scenes generated beyond the largest batch, so the selection has room to match the paper
DEFAULT_SPARE = 80
SOURCE_RECORD = "bench_source.json"

Log = Callable[[str], None]


@dataclass(frozen=True)
class SceneSource:
    """How the benchmark scenes are made: ``kind`` is ``"synthetic"`` or ``"cache"``.

    ``synthetic``: ``num_scenes`` scenes from ``seed`` with the ``synth_preset``
    :class:`womd_io.synthetic.SynthConfig` in ``num_shards`` shards, converted and cached
    under ``work_dir``. ``cache``: ``path`` is an existing graph cache.
    """

    kind: str = "synthetic"
    path: str | None = None
    work_dir: str | None = None
    num_scenes: int = max(PAPER_SIZES) + DEFAULT_SPARE
    num_shards: int = 4
    seed: int = 20240611
    synth_preset: str = "womd"
    graph_preset: str = "paper"

    def __post_init__(self) -> None:
        if self.kind not in ("synthetic", "cache"):
            raise ValueError(f"SceneSource.kind must be 'synthetic' or 'cache', got {self.kind!r}")
        if self.kind == "cache" and not self.path:
            raise ValueError("SceneSource(kind='cache') needs path= (a graph cache directory)")
        if self.kind == "synthetic" and not self.work_dir:
            raise ValueError("SceneSource(kind='synthetic') needs work_dir= for its artifacts")
        if self.num_scenes < 1 or self.num_shards < 1:
            raise ValueError(
                f"SceneSource needs num_scenes >= 1 and num_shards >= 1, got "
                f"{self.num_scenes}, {self.num_shards}"
            )

    @staticmethod
    def parse(source: str, work_dir: str | Path, num_scenes: int, **kw: Any) -> SceneSource:
        """``"synthetic"`` or a cache path, as the CLI's ``--source``."""
        if source == "synthetic":
            return SceneSource(
                kind="synthetic", work_dir=str(work_dir), num_scenes=num_scenes, **kw
            )
        if not Path(source).exists():
            raise FileNotFoundError(f"--source {source}: no such graph cache (or say 'synthetic')")
        return SceneSource(kind="cache", path=str(source), num_scenes=num_scenes, **kw)


@dataclass
class ScenePool:
    """Scenes ready for batching: ``graphs`` in cache order, with where they came from.

    ``timings_s`` holds the wall time of every pipeline stage that ran (``synth``,
    ``convert``, ``graph_cache``; absent when reused), ``parquet_dir`` the converted tables
    (``None`` for an external cache).
    """

    graphs: list[SceneGraph]
    cache_dir: Path
    parquet_dir: Path | None
    source: SceneSource
    timings_s: dict[str, float] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    def describe(self) -> dict[str, Any]:
        return {
            "source": asdict(self.source),
            "cache_dir": str(self.cache_dir),
            "parquet_dir": str(self.parquet_dir) if self.parquet_dir else None,
            "num_scenes": len(self.graphs),
            "pipeline_seconds": dict(self.timings_s),
            "notes": list(self.notes),
        }


def _convert(tfrecord_dir: Path, parquet_dir: Path, log: Log) -> None:
    """TFRecord shards -> Parquet dataset with :func:`womd_io.convert.convert`."""
    from womd_io.convert import convert

    shards = sorted(p for p in tfrecord_dir.iterdir() if p.is_file() and ".tfrecord" in p.name)
    if not shards:
        raise FileNotFoundError(f"{tfrecord_dir}: no TFRecord shards to convert")
    log(f"converting {len(shards)} shards to Parquet in {parquet_dir}")
    report = convert(shards, parquet_dir, workers=1, progress=False)
    if report.exit_code != 0:
        bad = [(s.name, s.error) for s in report.shards if s.status == "failed" or s.skipped]
        raise RuntimeError(f"womd_io.convert into {parquet_dir} failed: {bad[:3]}")


def prepare_synthetic(source: SceneSource, log: Log = lambda s: None) -> ScenePool:
    """Run (or reuse) synth -> convert -> graph cache under ``source.work_dir``.

    A stage is reused when the record of a previous run in ``work_dir`` names the same
    parameters; otherwise ``work_dir`` is refilled. Returns the opened pool.
    """
    from womd_io.synthetic import SynthConfig, write_synthetic_shards

    work = Path(source.work_dir or ".")
    work.mkdir(parents=True, exist_ok=True)
    synth_cfg = SynthConfig.preset(source.synth_preset)
    graph_cfg = GraphConfig.preset(source.graph_preset)
    num_shards = min(source.num_shards, source.num_scenes)  # no empty shards
    want = {
        "num_scenes": source.num_scenes,
        "num_shards": num_shards,
        "seed": source.seed,
        "synth_config_hash": synth_cfg.config_hash(),
    }
    record_path = work / SOURCE_RECORD
    record = json.loads(record_path.read_text()) if record_path.exists() else {}
    tf_dir, pq_dir, cache_root = work / "tfrecords", work / "parquet", work / "graph_cache"
    timings: dict[str, float] = {}
    notes: list[str] = []
    if record.get("synth") != want:
        for d in (tf_dir, pq_dir):
            _clear(d)
        log(f"generating {source.num_scenes} synthetic scenes (seed {source.seed})")
        t0 = time.perf_counter()
        write_synthetic_shards(tf_dir, source.num_scenes, num_shards, source.seed, config=synth_cfg)
        timings["synth"] = time.perf_counter() - t0
        record = {"synth": want}
        _write_json(record_path, record)
    if not record.get("converted"):
        t0 = time.perf_counter()
        try:
            _convert(tf_dir, pq_dir, log)
            timings["convert"] = time.perf_counter() - t0
            record["converted"] = True
        except ImportError as e:  # the converter is not installed: cache straight from shards
            notes.append(f"womd_io.convert unavailable ({e}); graph cache built from TFRecords")
            record["converted"] = False
        _write_json(record_path, record)
    graph_input = pq_dir if record.get("converted") else tf_dir
    log(f"building the graph cache ({graph_cfg.describe()}) from {graph_input}")
    t0 = time.perf_counter()
    cache_dir = build_cache(graph_input, cache_root, graph_cfg, workers=1)
    timings["graph_cache"] = time.perf_counter() - t0
    cache = open_cache(cache_dir, graph_cfg)
    graphs = [cache[i] for i in range(len(cache))]
    return ScenePool(
        graphs=graphs,
        cache_dir=Path(cache_dir),
        parquet_dir=pq_dir if record.get("converted") else None,
        source=source,
        timings_s=timings,
        notes=notes,
    )


def open_pool(source: SceneSource, log: Log = lambda s: None) -> ScenePool:
    """The scenes of ``source`` (runs the synthetic pipeline when needed)."""
    if source.kind == "synthetic":
        return prepare_synthetic(source, log)
    graph_cfg = GraphConfig.preset(source.graph_preset)
    path = Path(source.path or "")
    try:
        cache = open_cache(path, graph_cfg)
    except Exception:  # noqa: BLE001 - a cache of another config: take it as it is
        cache = open_cache(path)
    n = min(len(cache), source.num_scenes)
    log(f"reading {n} scenes from the graph cache {cache.path}")
    return ScenePool(
        graphs=[cache[i] for i in range(n)],
        cache_dir=Path(cache.path),
        parquet_dir=None,
        source=source,
        notes=[f"graph config of the cache: {cache.config.describe()}"],
    )


def scene_counts(graphs: Sequence[SceneGraph]) -> tuple[np.ndarray, np.ndarray]:
    """``([S] agents, [S] lanes)`` of every scene."""
    agents = np.array([g.agents.num_nodes for g in graphs], dtype=np.int64)
    lanes = np.array([g.lanes.num_nodes for g in graphs], dtype=np.int64)
    return agents, lanes


def _misfit(a: float, ln: float, ta: float, tl: float) -> float:
    return max(abs(a / ta - 1.0), abs(ln / tl - 1.0))


def select_scenes(
    graphs: Sequence[SceneGraph],
    count: int = 80,
    target_agents: int = PAPER_AGENTS_80,
    target_lanes: int = PAPER_LANES_80,
    max_swaps: int = 200,
) -> list[int]:
    """Indices of ``count`` scenes (in cache order) whose totals are closest to the targets.

    Starts from the first ``count`` scenes and greedily swaps one chosen scene for one spare
    scene while that reduces ``max(|agents/target - 1|, |lanes/target - 1|)``; deterministic.
    When fewer than ``count`` scenes exist, all are returned (the report shows the counts).
    """
    n = len(graphs)
    if n <= count:
        return list(range(n))
    agents, lanes = scene_counts(graphs)
    chosen = list(range(count))
    spare = list(range(count, n))
    ta, tl = float(target_agents), float(target_lanes)
    sa, sl = float(agents[chosen].sum()), float(lanes[chosen].sum())
    best = _misfit(sa, sl, ta, tl)
    for _ in range(max_swaps):
        if best <= 0.02:
            break
        ca = np.asarray(chosen)
        sp = np.asarray(spare)
        # misfit of every (out, in) swap, vectorised
        na = sa - agents[ca][:, None] + agents[sp][None, :]
        nl = sl - lanes[ca][:, None] + lanes[sp][None, :]
        mis = np.maximum(np.abs(na / ta - 1.0), np.abs(nl / tl - 1.0))
        i, j = np.unravel_index(int(np.argmin(mis)), mis.shape)
        if mis[i, j] >= best - 1e-12:
            break
        best = float(mis[i, j])
        out_s, in_s = chosen[i], spare[j]
        chosen[i], spare[j] = in_s, out_s
        sa, sl = float(na[i, j]), float(nl[i, j])
    return sorted(chosen)


def order_typical(
    graphs: Sequence[SceneGraph],
    indices: Sequence[int],
    agents_per_scene: float = PAPER_AGENTS_80 / 80,
    lanes_per_scene: float = PAPER_LANES_80 / 80,
) -> list[int]:
    """``indices`` reordered so the most typical scenes come first.

    A scene's distance from typical is ``|agents / agents_per_scene - 1| + |lanes /
    lanes_per_scene - 1|`` (the paper's 80-scene means: 70.25 agents, 218.3 lanes), so the 1-,
    2- and 4-scene batches are WOMD-average scenes rather than whatever comes first; ties keep
    cache order. The set of scenes (and so the largest batch) is unchanged.
    """
    agents, lanes = scene_counts([graphs[i] for i in indices])
    score = np.abs(agents / agents_per_scene - 1.0) + np.abs(lanes / lanes_per_scene - 1.0)
    order = np.argsort(score, kind="stable")
    return [int(indices[k]) for k in order]


def make_batches(
    graphs: Sequence[SceneGraph], sizes: Sequence[int]
) -> tuple[dict[int, SceneGraph], dict[int, float]]:
    """``({n: first n scenes collated}, {n: collate seconds})`` for every size ``n``.

    Raises ``ValueError`` when a size exceeds the number of scenes.
    """
    out: dict[int, SceneGraph] = {}
    secs: dict[int, float] = {}
    for n in sizes:
        if n < 1 or n > len(graphs):
            raise ValueError(f"batch size {n} needs 1..{len(graphs)} scenes, have {len(graphs)}")
        t0 = time.perf_counter()
        out[n] = collate(list(graphs[:n]))
        secs[n] = time.perf_counter() - t0
    return out, secs


def paper_fit(g: SceneGraph) -> dict[str, Any]:
    """How the batch compares with the paper's 80-scene counts (ratio and within-tolerance)."""
    ra = g.agents.num_nodes / PAPER_AGENTS_80
    rl = g.lanes.num_nodes / PAPER_LANES_80
    return {
        "paper_agents": PAPER_AGENTS_80,
        "paper_lanes": PAPER_LANES_80,
        "agent_ratio": ra,
        "lane_ratio": rl,
        "within_tolerance": bool(abs(ra - 1) <= SIZE_TOLERANCE and abs(rl - 1) <= SIZE_TOLERANCE),
        "tolerance": SIZE_TOLERANCE,
    }


def _clear(d: Path) -> None:
    if d.exists():
        for p in sorted(d.rglob("*"), reverse=True):
            if p.is_dir():
                p.rmdir()
            else:
                p.unlink()
        d.rmdir()


def _write_json(path: Path, obj: Any) -> None:
    atomic_write_text(path, json.dumps(obj, indent=1))
