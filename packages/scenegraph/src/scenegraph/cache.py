"""The graph cache: scene graphs as memory-mapped Arrow IPC files, one per input shard.

Layout (``docs/formats.md``, section "scenegraph cache")::

    OUT/<config_hash[:16]>/             one cache per config (the hash names it)
        manifest.json                   format, schema version, config + hash, sources, and a
                                        view of the shard states (derived from the sidecars)
        shard-00000.arrow               Arrow IPC file: one record batch (one row) per scene
        shard-00000.json                sidecar, written last: status, size + CRC-32C of the
                                        Arrow file, per-scene ids and counts, skipped scenes

The schema is :mod:`scenegraph.cache_schema`; building (concurrent jobs, kills, reruns) is
:mod:`scenegraph.cache_build`; seals and the per-scene structural check are
:mod:`scenegraph.cache_checks`; ``scenegraph verify`` is :mod:`scenegraph.verify`.

Reading: :func:`open_cache` serves only shards whose sealed sidecar says ``done`` and whose
Arrow file has the recorded size, a readable footer with one batch per recorded scene and the
expected schema; with ``verify=True`` also the recorded CRC-32C (a full read). Every scene read
is checked structurally (ids, counts, CSR pointers, indices in range) before use. Anything else
is a :class:`CacheError` naming the file, or with ``allow_partial=True`` a skipped shard (listed
in a warning and in :attr:`GraphCache.skipped`). Opening a cache with another config or with
changed sources raises :class:`CacheError` saying what differs.
"""

from __future__ import annotations

import logging
import os
import shlex
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pyarrow as pa
import pyarrow.ipc as ipc
from womd_io.errors import ExitCode, UserError
from womd_io.integrity import IntegrityError, check_file, read_json
from womd_io.storage import (
    Location,
    exists,
    is_dir,
    is_file,
    join,
    list_names,
    location,
    name_of,
    open_random,
    parent_of,
)

from scenegraph.cache_build import (
    OnError,
    ShardWrite,
    Source,
    build_cache,
    cache_dir_for,
    discover_sources,
    same_files,
    write_shard,
)
from scenegraph.cache_checks import CacheError, SceneCounts, check_graph, check_scene, read_sealed
from scenegraph.cache_schema import (
    FORMAT_NAME,
    MANIFEST,
    SCHEMA_VERSION,
    batch_to_graph,
    cache_schema,
    cache_shapes,
    graph_to_batch,
)
from scenegraph.config import PRESETS, GraphConfig
from scenegraph.graph import RELATIONS, SceneGraph
from scenegraph.schema import SCHEMA, GraphSchema

log = logging.getLogger("scenegraph.cache")


class GraphCache(Sequence[SceneGraph]):
    """Random access to the scenes of a cache (``len``, ``[i]``, :meth:`by_id`).

    Shard files are memory-mapped lazily on first access; the object pickles without its
    open files (safe for DataLoader workers). ``skipped``: ``(shard file, reason)`` of the
    shards left out by ``open_cache(..., allow_partial=True)``; ``schema``: the layout the
    scenes are read with (:data:`scenegraph.schema.SCHEMA` unless given).
    """

    def __init__(
        self,
        path: Location,
        manifest: dict[str, Any],
        sidecars: list[dict[str, Any]],
        skipped: Sequence[tuple[str, str]] = (),
        schema: GraphSchema = SCHEMA,
    ):
        self.path = path
        self.schema = schema
        self.manifest = manifest
        self.config = GraphConfig.from_dict(manifest["config"])
        self.skipped: tuple[tuple[str, str], ...] = tuple(skipped)
        self._files = [join(path, s["file"]["file"]) for s in sidecars]
        counts = np.array([s["num_scenes"] for s in sidecars], dtype=np.int64)
        self._offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        self._ids: tuple[str, ...] = tuple(i for s in sidecars for i in s["scenario_ids"])
        self._index = {sid: k for k, sid in enumerate(self._ids)}
        self._agents = np.array([a for s in sidecars for a in s["num_agents"]], dtype=np.int64)
        self._lanes = np.array([a for s in sidecars for a in s["num_lanes"]], dtype=np.int64)
        self._edges = {
            r: np.array([e for s in sidecars for e in s["num_edges"][r]], dtype=np.int64)
            for r in RELATIONS
        }
        self._shapes = cache_shapes(self.config, schema)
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
        return self._agents + self._lanes

    def _reader(self, shard: int) -> ipc.RecordBatchFileReader:
        r = self._readers.get(shard)
        if r is None:
            r = open_shard_file(self._files[shard])
            self._readers[shard] = r
        return r

    def _counts(self, i: int) -> SceneCounts:
        return SceneCounts(
            scenario_id=self._ids[i],
            num_agents=int(self._agents[i]),
            num_lanes=int(self._lanes[i]),
            num_edges={r: int(e[i]) for r, e in self._edges.items()},
        )

    def __getitem__(self, index: int) -> SceneGraph:  # type: ignore[override]
        if isinstance(index, slice):
            raise TypeError("GraphCache supports integer indices only")
        n = len(self)
        i = int(index) + n if int(index) < 0 else int(index)
        if not 0 <= i < n:
            raise IndexError(f"scene index {index} out of range for a cache of {n} scenes")
        shard = int(np.searchsorted(self._offsets, i, side="right") - 1)
        row = i - int(self._offsets[shard])
        where = f"{self._files[shard]}, scene {row}"
        try:
            batch = self._reader(shard).get_batch(row)
        except (pa.ArrowException, OSError) as exc:
            raise CacheError(f"{where}: unreadable record batch ({exc}) (corrupt)") from None
        check_scene(batch, self._shapes, self._counts(i), where, self.schema)
        g = batch_to_graph(batch, self._shapes, self.schema)
        check_graph(g, where, self.config, self.schema)
        return g

    def by_id(self, scenario_id: str) -> SceneGraph:
        try:
            return self[self._index[scenario_id]]
        except KeyError:
            raise KeyError(f"scenario {scenario_id!r} is not in the cache {self.path}") from None

    def __iter__(self) -> Iterator[SceneGraph]:
        for i in range(len(self)):
            yield self[i]


def open_shard_file(path: Location) -> ipc.RecordBatchFileReader:
    """Memory-map an Arrow IPC shard (a remote one: read through a seekable fsspec file);
    :class:`CacheError` naming it if the footer is broken."""
    try:
        if not isinstance(path, Path):
            return ipc.open_file(pa.PythonFile(open_random(path), mode="r"))
        return ipc.open_file(pa.memory_map(str(path), "r"))
    except (pa.ArrowException, OSError) as exc:
        raise CacheError(f"{path}: not a readable Arrow IPC file ({exc}) (corrupt)") from None


def _resolve_cache_dir(path: Location, config: GraphConfig | None) -> Location:
    if is_file(join(path, MANIFEST)):
        return path
    if not is_dir(path):
        raise CacheError(f"{path}: no graph cache here (no {MANIFEST})", ExitCode.INPUT)
    if config is not None:
        sub = join(path, config.config_hash()[:16])  # cache_dir_for
        if is_file(join(sub, MANIFEST)):
            return sub
    subs = [join(path, n) for n in sorted(list_names(path)) if is_file(join(path, n, MANIFEST))]
    if config is None and len(subs) == 1:
        return subs[0]
    if not subs:
        raise CacheError(f"{path}: no graph cache here (no {MANIFEST})", ExitCode.INPUT)
    listing = "; ".join(f"{name_of(d)}: {_describe(d)}" for d in subs)
    want = "" if config is None else f" for {config.describe()}"
    raise CacheError(f"{path}: no unique graph cache{want}; found {listing}", ExitCode.INPUT)


def _describe(cache: Location) -> str:
    try:
        return GraphConfig.from_dict(read_json(join(cache, MANIFEST))["config"]).describe()
    except (IntegrityError, KeyError, TypeError, ValueError):
        return "unreadable manifest"


def read_manifest(cache: Location) -> dict[str, Any]:
    """The sealed manifest of a cache directory; an older layout gets a one-line rebuild hint."""
    path = join(cache, MANIFEST)
    try:
        raw = read_json(path) if is_file(path) else None
    except IntegrityError as exc:
        raise CacheError(f"{exc}; rebuild with `scenegraph build`") from None
    if not isinstance(raw, dict) or raw.get("format") != FORMAT_NAME:
        raise CacheError(f"{path}: not a {FORMAT_NAME} manifest", ExitCode.INPUT)
    if raw.get("schema_version") != SCHEMA_VERSION:
        raise CacheError(
            f"{cache}: schema version {raw.get('schema_version')} but this scenegraph reads "
            f"version {SCHEMA_VERSION}; rebuild the cache with `{rebuild_command(cache, raw)}`"
        )
    return read_sealed(path)


def rebuild_command(cache: Location, manifest: dict[str, Any]) -> str:
    """The ``scenegraph build`` command line that rebuilds ``cache`` from its recorded sources
    and config (``SRC`` where the manifest does not say; build options beyond the command's
    flags, such as ``lane_points``, keep their defaults)."""
    src = manifest.get("source_input") or manifest.get("source_root") or "SRC"
    flags = ""
    try:
        cfg = GraphConfig.from_dict(manifest["config"])
    except (KeyError, TypeError, ValueError):
        cfg = None
    if cfg is not None:
        named = [n for n, p in sorted(PRESETS.items()) if p == cfg]
        if named:
            flags = f" --preset {named[0]}"
        else:
            flags = f" --radius {cfg.radius:g} --strategy {shlex.quote(cfg.strategy or '-')}"
            if cfg.max_lane_length is not None:
                flags += f" --max-lane-length {cfg.max_lane_length:g}"
            if cfg.a2a_max_senders is not None:
                flags += f" --a2a-max-senders {cfg.a2a_max_senders}"
    return f"scenegraph build {shlex.quote(str(src))} --out {shlex.quote(str(parent_of(cache)))}{flags}"


def load_shard(
    cache: Location,
    fname: str,
    manifest: dict[str, Any],
    k: int,
    verify: bool,
    schema: GraphSchema = SCHEMA,
) -> dict[str, Any]:
    """The sidecar of shard ``k`` once the shard passed the open-time checks (else CacheError)."""
    side_path = join(cache, Path(fname).with_suffix(".json").name)
    if not is_file(side_path):
        raise CacheError(
            f"{cache}: incomplete, shard {fname} (source {manifest['sources'][k]['name']}) "
            "is not built; rerun `scenegraph build` with the same arguments to finish it"
        )
    side = read_sealed(side_path)
    if side.get("config_hash") != manifest["config_hash"]:
        raise CacheError(f"{side_path}: built with another config than {join(cache, MANIFEST)}")
    if side.get("status") != "done":
        raise CacheError(f"{side_path}: shard status {side.get('status')!r}, not done")
    if side["source"]["name"] != manifest["sources"][k]["name"]:
        raise CacheError(f"{side_path}: built from {side['source']['name']}, not from "
                         f"{manifest['sources'][k]['name']}; rerun `scenegraph build`")  # fmt: skip
    n = side["num_scenes"]
    lists = [side["scenario_ids"], side["num_agents"], side["num_lanes"]]
    lists += [side["num_edges"][r] for r in RELATIONS]
    if any(len(x) != n for x in lists):
        raise CacheError(f"{side_path}: per-scene lists do not hold {n} entries (corrupt)")
    arrow = join(cache, side["file"]["file"])
    try:
        check_file(arrow, side["file"], full=verify)
    except IntegrityError as exc:
        raise CacheError(f"{exc}; rebuild with `scenegraph build`") from None
    reader = open_shard_file(arrow)
    if reader.num_record_batches != n:
        raise CacheError(f"{arrow}: {reader.num_record_batches} scenes, its sidecar says {n}")
    config = GraphConfig.from_dict(manifest["config"])
    if not reader.schema.equals(cache_schema(config, schema), check_metadata=True):
        raise CacheError(f"{arrow}: its schema is not the cache schema of {join(cache, MANIFEST)}")
    return side


def _check_sources(
    cache: Location, manifest: dict[str, Any], inp: Location, sidecars: list[dict[str, Any]]
) -> list[str | None]:
    """Why each served shard is stale (``None``: fresh); raise when the source set changed."""
    if not exists(inp):
        raise CacheError(f"source {inp} does not exist", ExitCode.INPUT)
    import warnings

    from womd_io.reader import PartialDatasetWarning

    try:
        # the sources as a partial read serves them: a cache built with --allow-partial is
        # fresh while they stay so; a recorded shard that now failed counts as removed
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", PartialDatasetWarning)
            root, now = discover_sources(inp, allow_partial=True)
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
    return [same_files(side["source"], root) for side in sidecars]


def _resolved(loc: Location) -> Location:
    return loc.resolve() if isinstance(loc, Path) else loc


def _reachable(inp: Location) -> bool:
    """Whether the recorded sources are there to check against; a remote store that cannot
    be reached from here (no network, no credentials, no gcsfs) counts as not there."""
    try:
        return exists(inp)
    except (UserError, OSError) as exc:
        log.debug("sources %s not checked: %s", inp, exc)
        return False


def open_cache(
    path: str | os.PathLike[str],
    config: GraphConfig | None = None,
    source: str | os.PathLike[str] | None = None,
    verify_sources: bool = True,
    *,
    verify: bool = False,
    allow_partial: bool = False,
    schema: GraphSchema = SCHEMA,
) -> GraphCache:
    """Open a cache directory (or the directory holding one cache per config).

    ``config``: when given, the cache must have been built with it (else :class:`CacheError`
    naming both configs). Sources are checked against the recorded fingerprints when
    ``verify_sources`` and the recorded source root (or ``source``) exists: a changed, grown or
    deleted source file raises :class:`CacheError`. A cache copied away from its sources opens
    without that check. ``verify``: also check every shard's CRC-32C (reads every byte; cost in
    ``docs/formats.md``). A shard that is not built, corrupt or stale raises, or with
    ``allow_partial`` is left out, logged as a warning and listed in ``GraphCache.skipped``.
    ``schema``: the layout the shards must have (a layout with extra fields,
    :meth:`scenegraph.schema.GraphSchema.with_fields`, reads caches written with it).
    """
    cache = _resolve_cache_dir(location(path), config)
    manifest = read_manifest(cache)
    built = GraphConfig.from_dict(manifest["config"])
    if config is not None and config.config_hash() != manifest["config_hash"]:
        raise CacheError(
            f"{cache} was built with config {built.describe()} (hash {manifest['config_hash'][:16]}), "
            f"but {config.describe()} (hash {config.config_hash()[:16]}) was asked for; "
            "build a cache for it with `scenegraph build`",
            ExitCode.INPUT,
        )
    sidecars: list[dict[str, Any]] = []
    skipped: list[tuple[str, str]] = []
    for k, fname in enumerate(manifest["shards"]):
        try:
            sidecars.append(load_shard(cache, fname, manifest, k, verify, schema))
        except CacheError as exc:
            if not allow_partial:
                raise
            skipped.append((fname, str(exc)))
    given = _resolved(location(source)) if source is not None else None
    inp = given or location(manifest.get("source_input", manifest["source_root"]))
    if verify_sources and (given is not None or _reachable(inp)):
        stale = _check_sources(cache, manifest, inp, sidecars)
        if any(stale) and not allow_partial:
            why = next(w for w in stale if w)
            raise CacheError(
                f"{cache} is stale: {why}; rebuild it with `scenegraph build` "
                "(stale shards are rebuilt, the rest is reused)"
            )
        skipped += [
            (s["file"]["file"], f"stale: {w}") for s, w in zip(sidecars, stale, strict=True) if w
        ]
        sidecars = [s for s, w in zip(sidecars, stale, strict=True) if not w]
    if skipped:
        if not sidecars:
            raise CacheError(f"{cache}: no usable shard ({skipped[0][1]})")
        listing = "; ".join(f"{f}: {why}" for f, why in skipped)
        log.warning("%s: serving %d of %d shards, skipped %s", cache, len(sidecars),
                    len(manifest["shards"]), listing)  # fmt: skip
    return GraphCache(cache, manifest, sidecars, skipped, schema)


__all__ = [
    "SCHEMA_VERSION",
    "CacheError",
    "GraphCache",
    "OnError",
    "ShardWrite",
    "Source",
    "batch_to_graph",
    "build_cache",
    "cache_dir_for",
    "cache_schema",
    "discover_sources",
    "graph_to_batch",
    "load_shard",
    "open_cache",
    "open_shard_file",
    "read_manifest",
    "rebuild_command",
    "write_shard",
]
