"""The graph cache: scene graphs as memory-mapped Arrow IPC files, one per input shard.

Layout (``docs/formats.md``, section "scenegraph cache")::

    OUT/<config_hash[:16]>/             one cache per config (the hash names it)
        manifest.json                   format, schema version, full config + hash, sources
        shard-00000.arrow               Arrow IPC file: one record batch (one row) per scene
        shard-00000.json                sidecar, written last: the shard is complete

Every scene is one single-row record batch of a fixed schema (:data:`SCHEMA_VERSION`): list
columns of flat primitive values (``agent.history``, ``lane.points``, ``A2A.indices``, ...),
reshaped on read by the trailing shapes stored in the schema metadata. No pickle: reading needs
pyarrow and numpy only and never runs code. Reads are zero-copy views into the memory-mapped
file (read-only arrays), except the CSR ``indptr``/``indices``, which are stored as int32 and
widened to the int64 of :class:`~scenegraph.graph.Relation` on read, and bool fields, stored as
uint8 and viewed as bool.

Safety: files are written under a temporary name and renamed; a shard counts as built only when
its sidecar (written after the Arrow file) exists and names the same schema version, config hash
and source fingerprint (bytes and mtime; when the mtime changed the sidecar's SHA-256 decides).
A build resumes by skipping such shards and rebuilds stale ones; ``shard_index``/``num_shards``
split the source list round-robin between independent jobs (cluster job arrays). Opening a
cache with another config or with changed sources raises :class:`CacheError` saying what differs.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pyarrow as pa
import pyarrow.ipc as ipc
from womd_io.atomic import atomic_write_text

from scenegraph.config import GraphConfig
from scenegraph.graph import RELATIONS, AgentNodes, LaneNodes, Relation, SceneGraph

SCHEMA_VERSION = 1
FORMAT_NAME = "scenegraph-cache"
MANIFEST = "manifest.json"


class CacheError(RuntimeError):
    """A cache that cannot be used as asked (other config, changed sources, incomplete, ...)."""


# ---------------------------------------------------------------------------- schema
# (column, arrow value type, numpy storage dtype); bools are stored as uint8
_AGENT_TYPES: dict[str, tuple[pa.DataType, type]] = {
    "history": (pa.float32(), np.float32),
    "static": (pa.float32(), np.float32),
    "object_type": (pa.int8(), np.int8),
    "pose": (pa.float64(), np.float64),
    "future": (pa.float32(), np.float32),
    "future_valid": (pa.uint8(), np.uint8),
    "visible": (pa.uint8(), np.uint8),
    "to_predict": (pa.uint8(), np.uint8),
    "is_sdc": (pa.uint8(), np.uint8),
    "object_id": (pa.int64(), np.int64),
    "track_index": (pa.int32(), np.int32),
}
_LANE_TYPES: dict[str, tuple[pa.DataType, type]] = {
    "points": (pa.float32(), np.float32),
    "pose": (pa.float64(), np.float64),
    "lane_type": (pa.int8(), np.int8),
    "speed_limit_mph": (pa.float32(), np.float32),
    "interpolating": (pa.uint8(), np.uint8),
    "signal_state": (pa.int8(), np.int8),
    "stop_sign": (pa.uint8(), np.uint8),
    "feature_id": (pa.int64(), np.int64),
    "piece": (pa.int32(), np.int32),
    "length": (pa.float32(), np.float32),
}
_REL_TYPES: dict[str, tuple[pa.DataType, type]] = {
    "indptr": (pa.int32(), np.int32),
    "indices": (pa.int32(), np.int32),
    "kind": (pa.int8(), np.int8),
    "attr": (pa.float32(), np.float32),
}
_BOOL_FIELDS = {
    "agent": {"future_valid", "visible", "to_predict", "is_sdc"},
    "lane": {"interpolating", "stop_sign"},
}


def _tails(cfg: GraphConfig) -> dict[str, tuple[int, ...]]:
    """Trailing shape of every column (the leading dimension is the node/edge count)."""
    t: dict[str, tuple[int, ...]] = {f"agent.{k}": () for k in _AGENT_TYPES}
    t |= {f"lane.{k}": () for k in _LANE_TYPES}
    t |= {
        "agent.history": (cfg.history_steps, 7),
        "agent.static": (3,),
        "agent.pose": (3,),
        "agent.future": (cfg.future_steps, 2),
        "agent.future_valid": (cfg.future_steps,),
        "lane.points": (cfg.lane_points, 2),
        "lane.pose": (3,),
    }
    for rel in RELATIONS:
        t |= {f"{rel}.{k}": () for k in _REL_TYPES} | {f"{rel}.attr": (4,)}
    return t


def cache_schema(cfg: GraphConfig) -> pa.Schema:
    """The fixed Arrow schema of a shard file for ``cfg`` (metadata: version, config, shapes)."""
    cols: list[pa.Field] = [
        pa.field("scenario_id", pa.string(), nullable=False),
        pa.field("num_agents", pa.int32(), nullable=False),
        pa.field("num_lanes", pa.int32(), nullable=False),
    ]
    for prefix, types in (("agent", _AGENT_TYPES), ("lane", _LANE_TYPES)):
        cols += [
            pa.field(f"{prefix}.{k}", pa.list_(t), nullable=False) for k, (t, _) in types.items()
        ]
    for rel in RELATIONS:
        cols += [
            pa.field(f"{rel}.{k}", pa.list_(t), nullable=False) for k, (t, _) in _REL_TYPES.items()
        ]
    meta = {
        "format": FORMAT_NAME,
        "schema_version": str(SCHEMA_VERSION),
        "config": cfg.canonical_json(),
        "config_hash": cfg.config_hash(),
        "shapes": json.dumps({k: list(v) for k, v in _tails(cfg).items()}),
        "relations": json.dumps({k: list(v) for k, v in RELATIONS.items()}),
    }
    return pa.schema(cols, metadata=meta)


def _list(values: np.ndarray, vtype: pa.DataType) -> pa.Array:
    flat = pa.array(np.ascontiguousarray(values).reshape(-1), type=vtype)
    return pa.ListArray.from_arrays(pa.array([0, len(flat)], pa.int32()), flat)


def graph_to_batch(g: SceneGraph, schema: pa.Schema) -> pa.RecordBatch:
    """One scene graph as a single-row record batch of ``schema``."""
    if g.num_scenes != 1:
        raise ValueError("a cache row holds one scene; got a collated graph")
    cols: list[pa.Array] = [
        pa.array([g.scenario_ids[0]], pa.string()),
        pa.array([g.agents.num_nodes], pa.int32()),
        pa.array([g.lanes.num_nodes], pa.int32()),
    ]
    for nodes, types in ((g.agents, _AGENT_TYPES), (g.lanes, _LANE_TYPES)):
        for k, (t, dt) in types.items():
            cols.append(_list(np.asarray(getattr(nodes, k)).astype(dt, copy=False), t))
    for rel in RELATIONS:
        r = g.relations[rel]
        if r.indptr.size and max(int(r.indptr[-1]), g.agents.num_nodes, g.lanes.num_nodes) >= 2**31:
            raise ValueError(f"relation {rel} too large for the int32 cache layout")
        for k, (t, dt) in _REL_TYPES.items():
            cols.append(_list(np.asarray(getattr(r, k)).astype(dt, copy=False), t))
    return pa.RecordBatch.from_arrays(cols, schema=schema)


def _np(col: pa.Array, dtype: type) -> np.ndarray:
    # a single-row list column: its child array is exactly that row's values (offsets [0, n])
    flat = col.values if isinstance(col, pa.ListArray) else col
    out: np.ndarray = flat.to_numpy(zero_copy_only=True)
    return out.astype(dtype, copy=False) if out.dtype != dtype else out


def batch_to_graph(batch: pa.RecordBatch, shapes: dict[str, tuple[int, ...]]) -> SceneGraph:
    """Inverse of :func:`graph_to_batch` (arrays are views into ``batch``'s buffers)."""
    if batch.num_rows != 1:
        raise CacheError(f"a cache record batch holds one scene, got {batch.num_rows} rows")
    cols = dict(zip(batch.schema.names, batch.columns, strict=True))
    sid = str(cols["scenario_id"][0].as_py())
    na = int(cols["num_agents"][0].as_py())
    nl = int(cols["num_lanes"][0].as_py())

    def node_arrays(prefix: str, types: dict[str, tuple[pa.DataType, type]], n: int) -> dict:
        out = {}
        for k, (_, dt) in types.items():
            a = _np(cols[f"{prefix}.{k}"], dt).reshape((n, *shapes[f"{prefix}.{k}"]))
            out[k] = a.view(np.bool_) if k in _BOOL_FIELDS[prefix] else a
        return out

    agents = AgentNodes(**node_arrays("agent", _AGENT_TYPES, na))
    lanes = LaneNodes(**node_arrays("lane", _LANE_TYPES, nl))
    relations = {}
    for rel, (src, dst) in RELATIONS.items():
        indices = _np(cols[f"{rel}.indices"], np.int32).astype(np.int64)
        relations[rel] = Relation(
            src=src,
            dst=dst,
            indptr=_np(cols[f"{rel}.indptr"], np.int32).astype(np.int64),
            indices=indices,
            kind=_np(cols[f"{rel}.kind"], np.int8),
            attr=_np(cols[f"{rel}.attr"], np.float32).reshape(-1, 4),
        )
    return SceneGraph(
        scenario_ids=(sid,),
        agents=agents,
        lanes=lanes,
        relations=relations,
        agent_scene=np.zeros(na, np.int32),
        lane_scene=np.zeros(nl, np.int32),
    )


# ---------------------------------------------------------------------------- sources
@dataclass(frozen=True)
class Source:
    """One input shard: the files it consists of and how to read its scenarios."""

    name: str  # path relative to the source root, unique
    files: tuple[Path, ...]
    kind: str  # "tfrecord" | "parquet"

    def read(self) -> Iterator[Any]:
        if self.kind == "tfrecord":
            yield from _read_tfrecord(self.files[0])
        else:
            yield from _read_parquet(self.files[0])


def _read_tfrecord(path: Path) -> Iterator[Any]:
    import womd_io

    yield from womd_io.read_tfrecord_scenarios(path)


def _read_parquet(path: Path) -> Iterator[Any]:
    import womd_io

    yield from womd_io.read_scenarios(path)


_TFRECORD_RE = re.compile(r"\.tfrecords?(-\d+-of-\d+)?(\.gz)?$|tfrecord-\d+-of-\d+$")


def _parquet_sources(p: Path) -> tuple[Path, list[Source]]:
    from womd_io.reader import dataset_shards

    shards = dataset_shards(p)
    if not shards:
        raise CacheError(f"{p}: the Parquet dataset has no shards")
    root = shards[0]["scenarios"].parent.parent.resolve()
    out = []
    for files in shards:
        ordered = [files["scenarios"]] + [f for t, f in sorted(files.items()) if t != "scenarios"]
        out.append(Source(files["scenarios"].name, tuple(f.resolve() for f in ordered), "parquet"))
    return root, out


def discover_sources(src: str | os.PathLike[str]) -> tuple[Path, list[Source]]:
    """``(root, shards)`` of an input, sorted by name so that every job sees the same list.

    Accepted: a womd_io Parquet dataset folder (``scenarios/``, ``tracks/``, ... with one file
    per shard and table; a shard is the files of one name, ``womd_io.reader.dataset_shards``),
    one Parquet file of such a dataset (its shard), a TFRecord file, or a folder of TFRecord
    files (one shard each).
    """
    p = Path(src).resolve()
    if not p.exists():
        raise FileNotFoundError(f"input {src} does not exist")
    if p.is_file():
        if p.suffix == ".parquet":
            return _parquet_sources(p)
        return p.parent, [Source(p.name, (p,), "tfrecord")]
    if (p / "scenarios").is_dir():
        return _parquet_sources(p)
    tf = sorted(f for f in p.rglob("*") if f.is_file() and _TFRECORD_RE.search(f.name))
    if tf:
        return p, [Source(str(f.relative_to(p)), (f,), "tfrecord") for f in tf]
    raise CacheError(f"{p}: neither a womd_io Parquet dataset (scenarios/ folder) nor TFRecords")


def file_fingerprint(path: Path, with_hash: bool = False) -> dict[str, Any]:
    st = path.stat()
    out: dict[str, Any] = {"bytes": st.st_size, "mtime_ns": st.st_mtime_ns}
    if with_hash:
        out["sha256"] = _sha256(path)
    return out


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 22), b""):
            h.update(chunk)
    return h.hexdigest()


def _source_fingerprint(root: Path, s: Source, with_hash: bool = False) -> dict[str, Any]:
    return {
        "name": s.name,
        "kind": s.kind,
        "files": {str(f.relative_to(root)): file_fingerprint(f, with_hash) for f in s.files},
    }


def _same_files(recorded: dict[str, Any], root: Path) -> str | None:
    """``None`` when the files of a recorded source fingerprint are unchanged, else why."""
    for rel, fp in recorded["files"].items():
        f = root / rel
        if not f.exists():
            return f"source file {f} no longer exists"
        st = f.stat()
        if st.st_size != fp["bytes"]:
            return f"source file {f} changed size ({fp['bytes']} -> {st.st_size} bytes)"
        if st.st_mtime_ns != fp["mtime_ns"]:
            if "sha256" not in fp or _sha256(f) != fp["sha256"]:
                return f"source file {f} was modified after the cache was built"
    return None


# ---------------------------------------------------------------------------- writing
def write_shard(
    graphs: Iterable[SceneGraph], path: Path, config: GraphConfig
) -> tuple[list[str], list[int], list[int]]:
    """Write graphs to one Arrow IPC file atomically; returns ids and node counts."""
    schema = cache_schema(config)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    ids: list[str] = []
    na: list[int] = []
    nl: list[int] = []
    try:
        with pa.OSFile(str(tmp), "wb") as sink, ipc.new_file(sink, schema) as writer:
            for g in graphs:
                writer.write_batch(graph_to_batch(g, schema))
                ids.append(g.scenario_ids[0])
                na.append(g.agents.num_nodes)
                nl.append(g.lanes.num_nodes)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return ids, na, nl


def _build_one_shard(
    root: str, source: Source, shard_file: str, config_json: str
) -> dict[str, Any]:
    """Worker: read one source shard, build every scene, write the shard and its sidecar."""
    from scenegraph.build import build_scene_graph

    cfg = GraphConfig.from_dict(json.loads(config_json))
    rootp = Path(root)
    fp = _source_fingerprint(rootp, source, with_hash=True)
    path = Path(shard_file)

    def graphs() -> Iterator[SceneGraph]:
        for i, scn in enumerate(source.read()):
            try:
                yield build_scene_graph(scn, cfg)
            except ValueError as e:
                raise ValueError(f"{source.name}, scene {i}: {e}") from e

    ids, na, nl = write_shard(graphs(), path, cfg)
    side = {
        "format": FORMAT_NAME,
        "schema_version": SCHEMA_VERSION,
        "config_hash": cfg.config_hash(),
        "source": fp,
        "file": path.name,
        "file_bytes": path.stat().st_size,
        "num_scenes": len(ids),
        "scenario_ids": ids,
        "num_agents": na,
        "num_lanes": nl,
    }
    atomic_write_text(path.with_suffix(".json"), json.dumps(side))
    return side


def cache_dir_for(out_dir: str | os.PathLike[str], config: GraphConfig) -> Path:
    """The directory of the cache for ``config`` under ``out_dir``."""
    return Path(out_dir) / config.config_hash()[:16]


def _sidecar_ok(side_path: Path, cfg_hash: str, root: Path, source: Source) -> bool:
    if not side_path.exists():
        return False
    try:
        side = json.loads(side_path.read_text())
    except (OSError, json.JSONDecodeError):
        return False
    if side.get("schema_version") != SCHEMA_VERSION or side.get("config_hash") != cfg_hash:
        return False
    arrow = side_path.with_name(side.get("file", ""))
    if not arrow.exists() or arrow.stat().st_size != side.get("file_bytes"):
        return False
    rec = side.get("source", {})
    if set(rec.get("files", {})) != {str(f.relative_to(root)) for f in source.files}:
        return False
    return _same_files(rec, root) is None


def build_cache(
    parquet_dir: str | os.PathLike[str],
    out_dir: str | os.PathLike[str],
    config: GraphConfig | None = None,
    workers: int = 1,
    shard_index: int = 0,
    num_shards: int = 1,
    progress: bool | Callable[[int, int], None] = False,
) -> Path:
    """Build (or resume) the cache of ``parquet_dir`` for ``config``; returns its directory.

    ``parquet_dir``: a womd_io Parquet dataset, or TFRecord file(s). The cache goes to
    ``out_dir/<config_hash[:16]>``. This job builds the sources ``k`` with
    ``k % num_shards == shard_index`` (all when ``num_shards == 1``) with ``workers``
    processes; finished, unchanged shards are skipped. ``progress``: ``True`` shows a rich
    progress bar, a callable receives ``(done, total)`` after every shard.
    """
    cfg = config if config is not None else GraphConfig.preset("paper")
    if num_shards < 1 or not 0 <= shard_index < num_shards:
        raise ValueError(f"need 0 <= shard_index < num_shards, got {shard_index}, {num_shards}")
    root, sources = discover_sources(parquet_dir)
    cache = cache_dir_for(out_dir, cfg)
    cache.mkdir(parents=True, exist_ok=True)
    cfg_hash = cfg.config_hash()
    manifest = {
        "format": FORMAT_NAME,
        "schema_version": SCHEMA_VERSION,
        "config": cfg.to_dict(),
        "config_hash": cfg_hash,
        "source_input": str(Path(parquet_dir).resolve()),
        "source_root": str(root),
        "sources": [_source_fingerprint(root, s) for s in sources],
        "shards": [f"shard-{k:05d}.arrow" for k in range(len(sources))],
    }
    atomic_write_text(cache / MANIFEST, json.dumps(manifest, indent=1))
    todo = [
        k
        for k in range(len(sources))
        if k % num_shards == shard_index
        and not _sidecar_ok(cache / f"shard-{k:05d}.json", cfg_hash, root, sources[k])
    ]
    jobs = [(str(root), sources[k], str(cache / f"shard-{k:05d}.arrow"), cfg.canonical_json())
            for k in todo]  # fmt: skip
    _run_jobs(jobs, workers, progress)
    return cache


def _run_jobs(
    jobs: list[tuple[str, Source, str, str]],
    workers: int,
    progress: bool | Callable[[int, int], None],
) -> None:
    total = len(jobs)
    bar: Any = None
    task: Any = None
    if progress is True:
        from rich.progress import Progress

        bar = Progress()
        bar.start()
        task = bar.add_task("building graph shards", total=total)

    def tick(done: int, scenes: int) -> None:
        if bar is not None:
            bar.update(task, completed=done, description=f"graph shards ({scenes} scenes)")
        elif callable(progress):
            progress(done, total)

    try:
        scenes = 0
        if workers <= 1 or total <= 1:
            for i, job in enumerate(jobs):
                scenes += _build_one_shard(*job)["num_scenes"]
                tick(i + 1, scenes)
        else:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor, as_completed

            ctx = mp.get_context("spawn")
            with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as ex:
                futs = [ex.submit(_build_one_shard, *job) for job in jobs]
                for i, fut in enumerate(as_completed(futs)):
                    scenes += fut.result()["num_scenes"]
                    tick(i + 1, scenes)
    finally:
        if bar is not None:
            bar.stop()


# ---------------------------------------------------------------------------- reading
class GraphCache(Sequence[SceneGraph]):
    """Random access to the scenes of a cache (``len``, ``[i]``, :meth:`by_id`).

    Shard files are memory-mapped lazily on first access; the object pickles without its
    open files (safe for DataLoader workers).
    """

    def __init__(self, path: Path, manifest: dict[str, Any], sidecars: list[dict[str, Any]]):
        self.path = path
        self.manifest = manifest
        self.config = GraphConfig.from_dict(manifest["config"])
        self._files = [path / s["file"] for s in sidecars]
        counts = np.array([s["num_scenes"] for s in sidecars], dtype=np.int64)
        self._offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        self._ids: tuple[str, ...] = tuple(i for s in sidecars for i in s["scenario_ids"])
        self._index = {sid: k for k, sid in enumerate(self._ids)}
        self._counts = np.array(
            [a + b for s in sidecars for a, b in zip(s["num_agents"], s["num_lanes"], strict=True)],
            dtype=np.int64,
        )
        self._shapes = {k: tuple(v) for k, v in _tails(self.config).items()}
        self._readers: dict[int, ipc.RecordBatchFileReader] = {}

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_readers"] = {}
        return state

    def __len__(self) -> int:
        return int(self._offsets[-1])

    @property
    def scenario_ids(self) -> tuple[str, ...]:
        return self._ids

    def node_counts(self) -> npt.NDArray[np.int64]:
        """``[N]`` agents + lanes of every scene (from the sidecars, no shard is read)."""
        return self._counts

    def _reader(self, shard: int) -> ipc.RecordBatchFileReader:
        r = self._readers.get(shard)
        if r is None:
            r = ipc.open_file(pa.memory_map(str(self._files[shard]), "r"))
            self._readers[shard] = r
        return r

    def __getitem__(self, index: int) -> SceneGraph:  # type: ignore[override]
        if isinstance(index, slice):
            raise TypeError("GraphCache supports integer indices only")
        n = len(self)
        i = int(index) + n if int(index) < 0 else int(index)
        if not 0 <= i < n:
            raise IndexError(f"scene index {index} out of range for a cache of {n} scenes")
        shard = int(np.searchsorted(self._offsets, i, side="right") - 1)
        batch = self._reader(shard).get_batch(i - int(self._offsets[shard]))
        return batch_to_graph(batch, self._shapes)

    def by_id(self, scenario_id: str) -> SceneGraph:
        try:
            return self[self._index[scenario_id]]
        except KeyError:
            raise KeyError(f"scenario {scenario_id!r} is not in the cache {self.path}") from None

    def __iter__(self) -> Iterator[SceneGraph]:
        for i in range(len(self)):
            yield self[i]


def _resolve_cache_dir(path: Path, config: GraphConfig | None) -> Path:
    if (path / MANIFEST).exists():
        return path
    if not path.is_dir():
        raise CacheError(f"{path}: no graph cache here (no {MANIFEST})")
    if config is not None:
        sub = cache_dir_for(path, config)
        if (sub / MANIFEST).exists():
            return sub
    subs = sorted(d for d in path.iterdir() if (d / MANIFEST).exists())
    if config is None and len(subs) == 1:
        return subs[0]
    if not subs:
        raise CacheError(f"{path}: no graph cache here (no {MANIFEST})")
    listing = "; ".join(
        f"{d.name}: {GraphConfig.from_dict(json.loads((d / MANIFEST).read_text())['config']).describe()}"
        for d in subs
    )
    want = "" if config is None else f" for {config.describe()}"
    raise CacheError(f"{path}: no unique graph cache{want}; found {listing}")


def open_cache(
    path: str | os.PathLike[str],
    config: GraphConfig | None = None,
    source: str | os.PathLike[str] | None = None,
    verify_sources: bool = True,
) -> GraphCache:
    """Open a cache directory (or the directory holding one cache per config).

    ``config``: when given, the cache must have been built with it (else :class:`CacheError`
    naming both configs). Sources are checked against the recorded fingerprints when
    ``verify_sources`` and the recorded source root (or ``source``) exists: a changed, grown or
    deleted source file raises :class:`CacheError`. A cache copied away from its sources opens
    without that check. An incomplete cache (a shard not built yet) raises too.
    """
    cache = _resolve_cache_dir(Path(path), config)
    try:
        manifest = json.loads((cache / MANIFEST).read_text())
    except json.JSONDecodeError as e:
        raise CacheError(f"{cache / MANIFEST}: not valid JSON ({e})") from e
    if manifest.get("format") != FORMAT_NAME:
        raise CacheError(f"{cache}: not a {FORMAT_NAME} manifest")
    if manifest.get("schema_version") != SCHEMA_VERSION:
        raise CacheError(
            f"{cache}: schema version {manifest.get('schema_version')} but this scenegraph reads "
            f"version {SCHEMA_VERSION}; rebuild the cache with `scenegraph build`"
        )
    built = GraphConfig.from_dict(manifest["config"])
    if config is not None and config.config_hash() != manifest["config_hash"]:
        raise CacheError(
            f"{cache} was built with config {built.describe()} (hash {manifest['config_hash'][:16]}), "
            f"but {config.describe()} (hash {config.config_hash()[:16]}) was asked for; "
            "build a cache for it with `scenegraph build`"
        )
    given = Path(source).resolve() if source is not None else None
    inp = (
        given if given is not None else Path(manifest.get("source_input", manifest["source_root"]))
    )
    sidecars = []
    for k, fname in enumerate(manifest["shards"]):
        side_path = cache / Path(fname).with_suffix(".json")
        if not side_path.exists():
            raise CacheError(
                f"{cache}: incomplete, shard {fname} (source {manifest['sources'][k]['name']}) "
                "is not built; rerun `scenegraph build` with the same arguments to finish it"
            )
        side = json.loads(side_path.read_text())
        if side.get("config_hash") != manifest["config_hash"]:
            raise CacheError(f"{side_path}: built with another config than {cache / MANIFEST}")
        sidecars.append(side)
    if verify_sources and (given is not None or inp.exists()):
        if not inp.exists():
            raise CacheError(f"source {inp} does not exist")
        try:
            root, now = discover_sources(inp)
        except (CacheError, ValueError) as e:
            raise CacheError(f"{cache} is stale: its sources {inp} are unreadable ({e})") from e
        recorded = {s["name"] for s in manifest["sources"]}
        current = {s.name for s in now}
        if recorded != current:
            added = sorted(current - recorded)[:3]
            gone = sorted(recorded - current)[:3]
            raise CacheError(
                f"{cache} is stale: the sources under {inp} changed (added {added}, "
                f"removed {gone}); rebuild it with `scenegraph build`"
            )
        for side in sidecars:
            why = _same_files(side["source"], root)
            if why is not None:
                raise CacheError(
                    f"{cache} is stale: {why}; rebuild it with `scenegraph build` "
                    "(stale shards are rebuilt, the rest is reused)"
                )
    return GraphCache(cache, manifest, sidecars)


__all__ = [
    "SCHEMA_VERSION",
    "CacheError",
    "GraphCache",
    "Source",
    "batch_to_graph",
    "build_cache",
    "cache_dir_for",
    "cache_schema",
    "discover_sources",
    "graph_to_batch",
    "open_cache",
    "write_shard",
]
