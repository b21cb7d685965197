"""Building the graph cache: sources, shard writing, per-shard sidecars and the derived manifest.

Safe under concurrency and kills (``docs/formats.md``, "scenegraph cache"): every file is
written under a temporary name carrying host and pid (``womd_io.atomic``) and renamed; a shard
counts as built only when its sealed sidecar (written after the Arrow file) says ``done`` and
names the same schema version, config hash, source fingerprint and the Arrow file's size and
CRC-32C. The manifest is a view derived from the sidecars: every job writes the same bytes for
the same state, and rewrites it until it matches what is on disk, so concurrent jobs cannot
clobber each other. Start-up cleanup removes only temps of dead writers (same host, pid gone)
or expired ones (``womd_io.integrity.remove_dead_temps``), and so does the end of a run (a
worker killed mid-shard, whose job the engine reran).

Sources and outputs may be fsspec URLs (``womd_io.storage``): remote source shards are
downloaded once and remote shards uploaded with their sidecar last (``scenegraph.cache_stage``).
Shards run on ``womd_io.engine`` (``local``: this process or a process pool; ``ray``: one Ray
task per shard), one :data:`BuildJob` each.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager, suppress
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any, overload

import pyarrow as pa
import pyarrow.ipc as ipc
from womd_io.atomic import atomic_path
from womd_io.engine import Engine, EngineKind, engine_for
from womd_io.engine import run as run_engine
from womd_io.errors import ExitCode, InputError, OutputError, UserError, describe_os_error
from womd_io.integrity import (
    IntegrityError,
    check_file,
    crc32c_file,
    remove_dead_temps,
    source_change,
)
from womd_io.integrity import source_fingerprint as integrity_source_fingerprint
from womd_io.progress import ProgressBar
from womd_io.storage import (
    Location,
    canonical,
    exists,
    glob,
    has_magic,
    is_dir,
    is_file,
    is_remote,
    join,
    list_names,
    location,
    make_dirs,
    name_of,
    parent_of,
    read_bytes,
    version_of,
)

from scenegraph.cache_checks import CacheError, read_sealed, write_sealed
from scenegraph.cache_schema import (
    FORMAT_NAME,
    MANIFEST,
    SCHEMA_VERSION,
    cache_schema,
    graph_to_batch,
)
from scenegraph.cache_stage import (
    download,
    gone,
    publish_shard,
    rel_name,
    stage_dir,
    stage_sidecar,
)
from scenegraph.config import GraphConfig
from scenegraph.graph import RELATIONS, SceneGraph
from scenegraph.schema import SCHEMA, GraphSchema


class OnError(StrEnum):
    """What a build does with a scene that cannot become a graph (or a record that cannot be
    decoded): ``fail`` stops with a one-line error, ``skip`` leaves it out and lists it."""

    FAIL = "fail"
    SKIP = "skip"


# ---------------------------------------------------------------------------- sources
@dataclass(frozen=True)
class Source:
    """One input shard: the files it consists of and how to read its scenarios."""

    name: str  # path relative to the source root, unique
    files: tuple[Location, ...]  # local paths or URLs (womd_io.storage)
    kind: str  # "tfrecord" | "parquet"
    # per file: {"bytes", "crc32c"} its womd_io shard sidecar records (Parquet), else None
    recorded: tuple[dict[str, Any] | None, ...] = ()
    # the files named in error messages when ``files`` are a local copy of remote ones
    origin: tuple[Location, ...] = ()

    @property
    def shown(self) -> Location:
        """The first file as the user named it (the URL of a staged copy)."""
        return (self.origin or self.files)[0]

    def scenes(self, skip_bad_records: bool = False) -> Iterator[tuple[int, Any]]:
        """``(index, Scenario)`` in file order. With ``skip_bad_records`` an undecodable
        TFRecord record gives ``(index, InputError)`` and reading goes on."""
        try:
            if self.kind == "tfrecord":
                yield from _tfrecord_scenes(self.files[0], skip_bad_records)
            else:
                import womd_io

                yield from enumerate(womd_io.read_scenarios(self.files[0]))
        except OSError as exc:
            raise InputError(f"{self.shown}: cannot read ({_gone(exc)})") from exc

    def inputs(self, skip_bad_records: bool = False) -> Iterator[tuple[int, Any]]:
        """``(index, SceneInput)`` in file order, as :meth:`scenes`; Parquet shards are read
        straight from their Arrow columns (``womd_io.columnar``), with no ``Scenario``."""
        from scenegraph.scene_input import SceneInput

        if self.kind == "tfrecord":
            for i, scn in self.scenes(skip_bad_records):
                yield i, scn if isinstance(scn, InputError) else SceneInput.from_scenario(scn)
            return
        from womd_io.columnar import read_scene_columns

        try:
            for i, cols in enumerate(read_scene_columns(self.files[0], complete=False)):
                yield i, SceneInput.from_columns(cols)
        except OSError as exc:
            raise InputError(f"{self.shown}: cannot read ({_gone(exc)})") from exc
        except IntegrityError as exc:
            if all(exists(f) for f in self.files):
                raise  # damage, not a file gone
            raise InputError(
                f"{self.shown}: source shard {self.name} is no longer usable (deleted or "
                f"reconverted while the build ran: {exc}); rerun `scenegraph build`"
            ) from None

    def read(self) -> Iterator[Any]:
        """The scenarios of this source in file order."""
        for _, scn in self.scenes():
            yield scn


def _gone(exc: OSError) -> str:
    what = describe_os_error(exc)
    if isinstance(exc, FileNotFoundError):
        return f"{what}; deleted while the build ran? restore it and rerun `scenegraph build`"
    return what


def _tfrecord_scenes(path: Location, skip_bad_records: bool) -> Iterator[tuple[int, Any]]:
    from womd_io.codec import DecodeError, decode_scenario
    from womd_io.tfrecord import RecordError, iter_records

    try:
        for rec in iter_records(path):
            try:
                yield rec.index, decode_scenario(rec.payload)
            except DecodeError as exc:
                err = InputError(f"{path}: record {rec.index} at byte {rec.offset}: {exc}")
                if not skip_bad_records:
                    raise err from None
                yield rec.index, err
    except RecordError as exc:
        raise InputError(str(exc)) from None


def _parquet_sources(p: Location, allow_partial: bool) -> tuple[Location, list[Source]]:
    from womd_io.reader import usable_shards

    shards = usable_shards(p, allow_partial=allow_partial)
    if not shards:
        raise CacheError(f"{p}: the Parquet dataset has no shards", ExitCode.INPUT)
    out = []
    for shard in shards:
        files = {t: _resolved(f) for t, f in shard.files.items()}
        tables = ["scenarios"] + sorted(t for t in files if t != "scenarios")
        recs = shard.sidecar["files"]
        out.append(
            Source(
                name_of(files["scenarios"]),
                tuple(files[t] for t in tables),
                "parquet",
                tuple({"bytes": recs[t]["bytes"], "crc32c": recs[t]["crc32c"]} for t in tables),
            )
        )
    return parent_of(parent_of(out[0].files[0])), out


def _resolved(loc: Location) -> Location:
    return loc.resolve() if isinstance(loc, Path) else loc.rstrip("/")


def _tfrecord_like(name: str) -> bool:
    import re

    return re.search(r"\.tfrecords?(-\d+-of-\d+)?(\.gz)?$|tfrecord-\d+-of-\d+$", name) is not None


def _unique(root: Location, sources: list[Source]) -> list[Source]:
    seen: dict[str, Source] = {}
    for s in sources:
        if s.name in seen:
            raise InputError(
                f"{root}: two sources named {s.name} ({seen[s.name].files[0]} and {s.files[0]}); "
                "each source must have its own name"
            )
        seen[s.name] = s
    return sources


def discover_sources(
    src: str | os.PathLike[str], allow_partial: bool = False
) -> tuple[Location, list[Source]]:
    """``(root, shards)`` of an input, sorted by name so that every job sees the same list.

    Accepted: a womd_io Parquet dataset folder (``scenarios/``, ``tracks/``, ... with one file
    per shard and table; a shard is the files of one name, ``womd_io.reader.dataset_shards``),
    one Parquet file of such a dataset (its shard), a TFRecord file, or a folder of TFRecord
    files (one shard each). A Parquet dataset serves only its intact, finished shards: with
    ``allow_partial`` the others are left out with a ``womd_io.reader.PartialDatasetWarning``,
    else they raise ``IntegrityError`` naming them. ``src`` may be an fsspec URL
    (:func:`_remote_sources`).
    """
    where = location(src)
    if not isinstance(where, Path):
        return _remote_sources(where.rstrip("/"), allow_partial)
    p = where.resolve()
    if not p.exists():
        raise FileNotFoundError(f"input {src} does not exist")
    if p.is_file():
        if p.suffix == ".parquet":
            return _parquet_sources(p, allow_partial)
        return p.parent, [Source(p.name, (p,), "tfrecord")]
    if (p / "scenarios").is_dir():
        return _parquet_sources(p, allow_partial)
    tf = sorted(f for f in p.rglob("*") if f.is_file() and _tfrecord_like(f.name))
    if tf:
        return p, _unique(p, [Source(str(f.relative_to(p)), (f,), "tfrecord") for f in tf])
    raise CacheError(
        f"{p}: neither a womd_io Parquet dataset (scenarios/ folder) nor TFRecords", ExitCode.INPUT
    )


def _remote_sources(url: str, allow_partial: bool) -> tuple[Location, list[Source]]:
    """The sources of a URL: a womd_io dataset (its ``manifest.json`` or ``scenarios/``
    folder), one Parquet file of one, a TFRecord file, a folder of TFRecord files (not
    recursive) or a quoted glob pattern of them (``gs://b/training.tfrecord-*``)."""
    if has_magic(url):
        files = [str(f) for f in glob(url) if _tfrecord_like(name_of(f))]
        if not files:
            raise CacheError(f"{url}: matches no TFRecord file", ExitCode.INPUT)
        root = parent_of(files[0])
        return root, _unique(root, [Source(rel_name(f, root), (f,), "tfrecord") for f in files])
    if url.endswith(".parquet"):
        return _parquet_sources(url, allow_partial)
    if _tfrecord_like(name_of(url)):
        try:  # one shard: the first read is its own (is_file hides refused credentials)
            version_of(url)
            return parent_of(url), [Source(name_of(url), (url,), "tfrecord")]
        except FileNotFoundError:
            pass  # a folder named like a shard, or nothing: see below
    if is_file(join(url, "manifest.json")) or is_dir(join(url, "scenarios")):
        return _parquet_sources(url, allow_partial)
    if is_dir(url):
        files = sorted(str(join(url, n)) for n in list_names(url) if _tfrecord_like(n))
        if files:
            return url, [Source(name_of(f), (f,), "tfrecord") for f in files]
        raise CacheError(
            f"{url}: neither a womd_io Parquet dataset (manifest.json) nor TFRecords",
            ExitCode.INPUT,
        )
    if not is_file(url):
        raise FileNotFoundError(2, "input does not exist (or is not reachable)", url)
    return parent_of(url), [Source(name_of(url), (url,), "tfrecord")]


def file_fingerprint(
    path: Location, with_hash: bool = False, recorded: dict[str, Any] | None = None
) -> dict[str, Any]:
    """:func:`womd_io.integrity.source_fingerprint` of a source file (``crc32c`` only when
    ``with_hash``).

    ``recorded``: the file's ``{"bytes", "crc32c"}`` from its womd_io shard sidecar; when the
    size matches, that CRC-32C is taken instead of reading the file once more (womd_io computed
    it from the bytes it wrote, and the build reads the file with Parquet page checksums on).
    A remote file has ``{"size", "version"}`` (its ETag or generation) instead of ``mtime_ns``.
    """
    return integrity_source_fingerprint(path, with_hash, recorded=recorded)


def source_fingerprint(root: Location, s: Source, with_hash: bool = False) -> dict[str, Any]:
    recorded = s.recorded or (None,) * len(s.files)
    return {
        "name": s.name,
        "kind": s.kind,
        "files": {
            rel_name(f, root): file_fingerprint(f, with_hash, rec)
            for f, rec in zip(s.files, recorded, strict=True)
        },
    }


def same_files(recorded: dict[str, Any], root: Location) -> str | None:
    """``None`` when the files of a recorded source fingerprint are unchanged, else why."""
    for rel, fp in recorded["files"].items():
        f = join(root, *rel.split("/")) if is_remote(root) else Path(root) / rel
        try:
            change = source_change(f, fp, artifact="the cache")
        except FileNotFoundError:
            return f"source file {f} no longer exists"
        if change is not None:
            return change
    return None


# ---------------------------------------------------------------------------- writing
@contextmanager
def _writing(path: Location) -> Iterator[None]:
    """Turn a failed write (permissions, disk full, a file in the way) into one line naming it."""
    try:
        yield
    except UserError:
        raise
    except OSError as exc:
        what = describe_os_error(exc)
        raise OutputError(f"cannot write {what if exc.filename else f'{path}: {what}'}") from exc


@dataclass
class ShardWrite:
    """What :func:`write_shard` wrote: per-scene ids and counts, and the file's record."""

    scenario_ids: list[str] = field(default_factory=list)
    num_agents: list[int] = field(default_factory=list)
    num_lanes: list[int] = field(default_factory=list)
    num_edges: dict[str, list[int]] = field(default_factory=lambda: {r: [] for r in RELATIONS})
    record: dict[str, Any] = field(default_factory=dict)

    def add(self, g: SceneGraph) -> None:
        self.scenario_ids.append(g.scenario_ids[0])
        self.num_agents.append(g.agents.num_nodes)
        self.num_lanes.append(g.lanes.num_nodes)
        for rel in RELATIONS:
            self.num_edges[rel].append(int(g.relations[rel].indices.shape[0]))


def write_shard(
    graphs: Iterable[SceneGraph], path: Path, config: GraphConfig, layout: GraphSchema = SCHEMA
) -> ShardWrite:
    """Write graphs to one Arrow IPC file atomically; returns ids, counts and the file record
    (``{"file", "bytes", "crc32c"}``, taken from the complete file before it is renamed).
    ``layout``: the graphs' schema (:data:`scenegraph.schema.SCHEMA` unless extended)."""
    schema = cache_schema(config, layout)
    out = ShardWrite()
    with _writing(path), atomic_path(path, suffix="") as tmp:
        with pa.OSFile(str(tmp), "wb") as sink, ipc.new_file(sink, schema) as writer:
            for g in graphs:
                writer.write_batch(graph_to_batch(g, schema, layout))
                out.add(g)
        out.record = {"file": path.name, "bytes": tmp.stat().st_size, "crc32c": crc32c_file(tmp)}
    return out


def _shard_graphs(
    source: Source,
    cfg: GraphConfig,
    on_error: OnError,
    skipped: list[dict[str, Any]],
    progress: Callable[[int], None],
) -> Iterator[SceneGraph]:
    from scenegraph.build import build_scene_graph

    for i, scn in source.inputs(skip_bad_records=on_error is OnError.SKIP):
        if isinstance(scn, InputError):
            skipped.append({"index": i, "scenario_id": None, "error": str(scn)})
            continue
        try:
            g = build_scene_graph(scn, cfg)
        except ValueError as exc:
            if on_error is OnError.FAIL:
                raise InputError(f"{source.shown}, scene {i}: {exc}") from exc
            skipped.append({"index": i, "scenario_id": scn.scenario_id, "error": str(exc)})
            continue
        yield g
        progress(1)


@contextmanager
def _local_source(root: Location, source: Source) -> Iterator[tuple[Source, dict[str, Any]]]:
    """``(source as local files, its fingerprint)``: a local source as it is; a remote one
    downloaded once into a staging folder and checked (``scenegraph.cache_stage``)."""
    if not is_remote(root):
        try:
            fp = source_fingerprint(root, source, with_hash=True)
        except FileNotFoundError as exc:
            raise gone(exc.filename or source.shown, source.name) from None
        yield source, fp
        return
    with stage_dir("scenegraph-source-") as stage:
        if source.kind == "parquet":  # the womd_io sidecar first: the staged copy is a dataset
            shard = source.name[: -len(".parquet")]
            side = f"shards/{shard}.json"
            stage_sidecar(str(join(root, *side.split("/"))), stage / side, source.name)
        files: list[Location] = []
        fps: dict[str, Any] = {}
        recorded = source.recorded or (None,) * len(source.files)
        for f, rec in zip(source.files, recorded, strict=True):
            rel = rel_name(f, root)
            try:
                before = version_of(str(f))  # {size, version}: the fingerprint's stamp
            except FileNotFoundError:
                raise gone(f, source.name) from None
            local = stage.joinpath(*rel.split("/"))
            crc = download(str(f), local, source.name)
            size = local.stat().st_size
            want = rec if rec is not None else {"bytes": before["size"], "crc32c": crc}
            if size != want["bytes"] or crc != want["crc32c"]:
                raise InputError(
                    f"{f}: source shard {source.name} changed while the build read it "
                    f"({size} bytes, CRC-32C {crc}; expected {want['bytes']} bytes, "
                    f"{want['crc32c']}); rerun `scenegraph build`"
                )
            fps[rel] = {**before, "crc32c": crc}
            files.append(local)
        staged = Source(source.name, tuple(files), source.kind, source.recorded, source.files)
        yield staged, {"name": source.name, "kind": source.kind, "files": fps}


def build_one_shard(
    root: str,
    source: Source,
    shard_file: str,
    config_json: str,
    on_error: str = "fail",
    progress: Callable[[int], None] = lambda n: None,
) -> dict[str, Any]:
    """Worker: read one source shard, build every scene, write the shard and its sidecar.

    ``root`` and ``shard_file`` are local paths or URLs; a remote shard is written locally and
    uploaded with its sidecar last (``scenegraph.cache_stage``). ``progress(1)`` per scene."""
    cfg = GraphConfig.from_dict(json.loads(config_json))
    dest = location(shard_file)
    mode = OnError(on_error)
    with _local_source(location(root), source) as (local, fp):
        if isinstance(dest, Path):
            return _build_into(local, fp, dest, cfg, mode, progress)
        with stage_dir("scenegraph-shard-") as stage:
            arrow = stage / name_of(dest)
            side = _build_into(local, fp, arrow, cfg, mode, progress)
            with _writing(dest):
                publish_shard(arrow, arrow.with_suffix(".json"), dest)
            return side


def _build_into(
    source: Source, fp: dict[str, Any], path: Path, cfg: GraphConfig, mode: OnError,
    progress: Callable[[int], None],
) -> dict[str, Any]:  # fmt: skip
    skipped: list[dict[str, Any]] = []
    w = write_shard(_shard_graphs(source, cfg, mode, skipped, progress), path, cfg)
    side = {
        "format": FORMAT_NAME,
        "schema_version": SCHEMA_VERSION,
        "status": "done",
        "config_hash": cfg.config_hash(),
        "source": fp,
        "file": w.record,
        "num_scenes": len(w.scenario_ids),
        "scenario_ids": w.scenario_ids,
        "num_agents": w.num_agents,
        "num_lanes": w.num_lanes,
        "num_edges": w.num_edges,
        "skipped": skipped,
    }
    side_path = path.with_suffix(".json")
    with _writing(side_path):
        write_sealed(side_path, side)
    return side


#: one shard for an engine: (source root, source, shard file, config JSON, on_error)
BuildJob = tuple[str, Source, str, str, str]


@dataclass(frozen=True)
class ShardFailure:
    """A job's error carried back to this process (the exit code survives pickling)."""

    error: UserError
    exit_code: int


def build_job(job: BuildJob, progress: Callable[[int], None]) -> dict[str, Any] | ShardFailure:
    """:func:`build_one_shard` of one job, as the engines run it (``womd_io.engine``). An
    error the user can act on comes back as a :class:`ShardFailure`, raised in this process,
    so Ray does not report it as a lost worker."""
    try:
        return build_one_shard(*job, progress=progress)
    except UserError as exc:
        return ShardFailure(exc, int(exc.exit_code))


def _describe_job(job: BuildJob) -> str:
    return f"{job[1].shown} (source shard {job[1].name})"


@overload
def cache_dir_for(out_dir: os.PathLike[str], config: GraphConfig) -> Path: ...
@overload
def cache_dir_for(out_dir: str, config: GraphConfig) -> Location: ...
def cache_dir_for(out_dir: str | os.PathLike[str], config: GraphConfig) -> Location:
    """The directory of the cache for ``config`` under ``out_dir`` (a ``Path`` for a local
    ``out_dir``, a URL for a remote one)."""
    return join(location(out_dir), config.config_hash()[:16])


def _sidecar_of(shard_file: Location) -> Location:
    name = name_of(shard_file)
    return join(parent_of(shard_file), name[: -len(".arrow")] + ".json")


def sidecar_ok(
    side_path: Location, cfg_hash: str, root: Location, source: Source, on_error: OnError
) -> bool:
    """True when the shard of ``side_path`` is built, intact (full CRC-32C) and up to date."""
    try:
        side = read_sealed(side_path)
    except CacheError:
        return False
    if side.get("schema_version") != SCHEMA_VERSION or side.get("config_hash") != cfg_hash:
        return False
    if side.get("status") != "done" or (on_error is OnError.FAIL and side.get("skipped")):
        return False
    rec = side.get("source", {})
    if set(rec.get("files", {})) != {rel_name(f, root) for f in source.files}:
        return False
    if rec.get("name") != source.name or same_files(rec, root) is not None:
        return False
    try:
        check_file(join(parent_of(side_path), side["file"]["file"]), side["file"], full=True)
    except (IntegrityError, KeyError, TypeError):
        return False
    return True


# ---------------------------------------------------------------------------- manifest
def manifest_view(cache: Location, header: dict[str, Any]) -> dict[str, Any]:
    """The manifest: ``header`` plus the state of every shard as its sidecar tells it.

    ``status``: ``done`` or ``missing`` per shard file; ``skipped``: the scenes left out by
    ``--on-error skip`` (shard, source, index, scenario id, error). A deterministic function of
    the files on disk, so equal states give equal bytes.
    """
    status: dict[str, str] = {}
    skipped: list[dict[str, Any]] = []
    for fname, src in zip(header["shards"], header["sources"], strict=True):
        try:
            side = read_sealed(_sidecar_of(join(cache, fname)))
            ok = side.get("status") == "done" and side.get("config_hash") == header["config_hash"]
        except CacheError:
            ok = False
        status[fname] = "done" if ok else "missing"
        if ok:
            skipped += [{"shard": fname, "source": src["name"], **s} for s in side["skipped"]]
    return {**header, "status": status, "skipped": skipped}


def refresh_manifest(cache: Location, header: dict[str, Any]) -> dict[str, Any]:
    """Write the manifest view until the sidecars on disk still give it after the write."""
    path = join(cache, MANIFEST)
    view = manifest_view(cache, header)
    for _ in range(100):
        with _writing(path):
            write_sealed(path, view)
        again = manifest_view(cache, header)
        if again == view:
            return view
        view = again
    return view  # pragma: no cover - sidecars changing 100 times in a row


def _check_out(out: Location) -> None:
    """Refuse an ``--out`` that is a file or an artifact folder itself (one line, exit 3)."""
    if isinstance(out, Path) and out.exists() and not out.is_dir():
        raise OutputError(f"{out}: is a file; --out must be a folder (the cache root)")
    if is_remote(out) and is_file(out):
        raise OutputError(f"{out}: is a file; --out must be a folder (the cache root)")
    manifest = join(out, MANIFEST)
    if is_file(manifest):
        try:
            fmt = json.loads(read_bytes(manifest)).get("format")
        except (ValueError, AttributeError, OSError):
            fmt = None
        what = "a graph cache itself" if fmt == FORMAT_NAME else f"another artifact ({fmt})"
        hint = f"; give its parent {parent_of(out)}" if fmt == FORMAT_NAME else ""
        raise OutputError(f"{out}: holds {what} ({MANIFEST}); --out must be the cache root{hint}")


def _header(
    cfg: GraphConfig, parquet_dir: str | os.PathLike[str], root: Location, sources: list[Source]
) -> dict[str, Any]:
    return {
        "format": FORMAT_NAME,
        "schema_version": SCHEMA_VERSION,
        "config": cfg.to_dict(),
        "config_hash": cfg.config_hash(),
        "source_input": canonical(location(parquet_dir)),
        "source_root": canonical(root),
        "sources": [source_fingerprint(root, s) for s in sources],
        "shards": [f"shard-{k:05d}.arrow" for k in range(len(sources))],
    }


def _check_same_input(cache: Location, header: dict[str, Any]) -> None:
    try:
        old = read_sealed(join(cache, MANIFEST))
    except CacheError:
        return  # none yet, or broken or older: the manifest is a view, rewritten below
    if old.get("source_input") != header["source_input"]:
        raise OutputError(
            f"{cache}: holds the graph cache of {old.get('source_input')}, not of "
            f"{header['source_input']}; give another --out (or delete that cache)"
        )


@overload
def build_cache(
    parquet_dir: str | os.PathLike[str], out_dir: os.PathLike[str], config: GraphConfig | None = ...,
    workers: int = ..., shard_index: int = ..., num_shards: int = ...,
    progress: bool | Callable[[int, int], None] = ..., on_error: OnError | str = ...,
    allow_partial: bool = ..., *, engine: EngineKind | str = ..., ray_address: str | None = ...,
    max_retries: int = ...,
) -> Path: ...  # fmt: skip
@overload
def build_cache(
    parquet_dir: str | os.PathLike[str], out_dir: str, config: GraphConfig | None = ...,
    workers: int = ..., shard_index: int = ..., num_shards: int = ...,
    progress: bool | Callable[[int, int], None] = ..., on_error: OnError | str = ...,
    allow_partial: bool = ..., *, engine: EngineKind | str = ..., ray_address: str | None = ...,
    max_retries: int = ...,
) -> Location: ...  # fmt: skip
def build_cache(
    parquet_dir: str | os.PathLike[str],
    out_dir: str | os.PathLike[str],
    config: GraphConfig | None = None,
    workers: int = 1,
    shard_index: int = 0,
    num_shards: int = 1,
    progress: bool | Callable[[int, int], None] = False,
    on_error: OnError | str = OnError.FAIL,
    allow_partial: bool = False,
    *,
    engine: EngineKind | str = EngineKind.LOCAL,
    ray_address: str | None = None,
    max_retries: int = 3,
) -> Location:
    """Build (or resume) the cache of ``parquet_dir`` for ``config``; returns its directory.

    ``parquet_dir``: a womd_io Parquet dataset, or TFRecord file(s); a local path or an fsspec
    URL (``gs://``, ``s3://``, ``https://``, ``file://``, ``memory://``), as is ``out_dir``.
    The cache goes to ``out_dir/<config_hash[:16]>``. This job builds the sources ``k`` with
    ``k % num_shards == shard_index`` (all when ``num_shards == 1``) on ``engine``: ``local``
    (``workers`` processes) or ``ray`` (one Ray task per shard on the cluster at
    ``ray_address``, or a local Ray of ``workers`` CPUs; ``max_retries`` per task when its
    worker dies); finished, intact, unchanged shards are skipped. Any number of jobs may build
    into one ``out_dir`` at once and be killed at any time; a rerun gives the bytes of one
    clean run. ``on_error``: ``fail`` (stop at the first bad scene, naming it) or ``skip``
    (leave bad scenes out; the sidecars and the manifest list them). ``progress``: ``True``
    shows a rich progress bar, a callable receives ``(done, total)`` after every shard.
    ``allow_partial``: build the usable shards of a Parquet dataset whose other shards failed
    or are unfinished (:func:`discover_sources`).
    """
    cfg = config if config is not None else GraphConfig.preset("paper")
    mode = OnError(on_error)
    if num_shards < 1 or not 0 <= shard_index < num_shards:
        raise ValueError(f"need 0 <= shard_index < num_shards, got {shard_index}, {num_shards}")
    out = location(out_dir)
    eng = engine_for(engine, workers, ray_address, [out, location(parquet_dir)], max_retries)
    _check_out(out)  # before the sources are listed: an unusable --out fails fast
    root, sources = discover_sources(parquet_dir, allow_partial)
    cache = cache_dir_for(out, cfg)
    with _writing(cache):
        make_dirs(cache)
    _remove_dead_temps(cache)
    header = _header(cfg, parquet_dir, root, sources)
    _check_same_input(cache, header)
    refresh_manifest(cache, header)
    todo = [
        k
        for k in range(len(sources))
        if k % num_shards == shard_index
        and not sidecar_ok(
            join(cache, f"shard-{k:05d}.json"), header["config_hash"], root, sources[k], mode
        )
    ]
    jobs: list[BuildJob] = [
        (str(root), sources[k], str(join(cache, f"shard-{k:05d}.arrow")), cfg.canonical_json(),
         mode.value) for k in todo
    ]  # fmt: skip
    try:
        _run_jobs(jobs, eng, progress)
    except BaseException:
        with suppress(UserError, OSError):  # keep the first error, not a follow-up one
            _remove_dead_temps(cache)
            refresh_manifest(cache, header)
        raise
    _remove_dead_temps(cache)  # a worker killed mid-shard (its job rerun) left its temps
    refresh_manifest(cache, header)
    return cache


def _remove_dead_temps(cache: Location) -> None:
    """Local caches only: a remote cache gets no temporary files (shards are staged)."""
    if isinstance(cache, Path):
        remove_dead_temps([cache])


class _Bar:
    """Progress over shards with a scene count: a bar on stderr (``womd_io.progress``), or
    ``(done, total)`` to a callable after every shard."""

    def __init__(self, total: int, progress: bool | Callable[[int, int], None]) -> None:
        self.total, self.done, self.scenes = total, 0, 0
        self.callback = progress if callable(progress) else None
        columns = ("[progress.description]{task.description}", "bar", "percent", "remaining")
        self.bar = ProgressBar(columns, enabled=progress is True).start()
        self.task = self.bar.add_task("graph shards (0 scenes)", total=total)

    def scene(self, n: int) -> None:
        self.scenes += n
        self._show()

    def shard(self) -> None:
        self.done += 1
        self._show()
        if self.callback is not None:
            self.callback(self.done, self.total)

    def _show(self) -> None:
        what = f"graph shards ({self.scenes} scenes)"
        self.bar.update(self.task, completed=self.done, description=what)

    def close(self) -> None:
        self.bar.stop()


def _run_jobs(
    jobs: list[BuildJob], engine: Engine, progress: bool | Callable[[int, int], None]
) -> None:
    """Run the shard jobs on ``engine``; the first failure stops the run and is raised here."""
    bar = _Bar(len(jobs), progress)
    failed: list[ShardFailure] = []

    def on_result(res: dict[str, Any] | ShardFailure) -> bool:
        if isinstance(res, ShardFailure):
            failed.append(res)
            return False
        bar.shard()
        return True

    try:
        run_engine(jobs, build_job, engine, on_progress=bar.scene, on_result=on_result,
                   describe=_describe_job)  # fmt: skip
    finally:
        bar.close()
    if failed:
        err = failed[0].error
        err.exit_code = ExitCode(failed[0].exit_code)
        raise err


__all__ = [
    "BuildJob",
    "OnError",
    "ShardFailure",
    "ShardWrite",
    "Source",
    "build_cache",
    "build_job",
    "build_one_shard",
    "cache_dir_for",
    "discover_sources",
    "manifest_view",
    "refresh_manifest",
    "sidecar_ok",
    "write_shard",
]
