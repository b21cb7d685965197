"""Building the graph cache: sources, shard writing, per-shard sidecars and the derived manifest.

Safe under concurrency and kills (``docs/formats.md``, "scenegraph cache"): every file is
written under a temporary name carrying host and pid (``womd_io.atomic``) and renamed; a shard
counts as built only when its sealed sidecar (written after the Arrow file) says ``done`` and
names the same schema version, config hash, source fingerprint and the Arrow file's size and
CRC-32C. The manifest is a view derived from the sidecars: every job writes the same bytes for
the same state, and rewrites it until it matches what is on disk, so concurrent jobs cannot
clobber each other. Start-up cleanup removes only temps of dead writers (same host, pid gone)
or expired ones (``womd_io.integrity.remove_dead_temps``).
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager, suppress
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.ipc as ipc
from womd_io.atomic import atomic_path
from womd_io.errors import ExitCode, InputError, OutputError, UserError, describe_os_error
from womd_io.integrity import IntegrityError, check_file, crc32c_file, remove_dead_temps

from scenegraph.cache_checks import CacheError, read_sealed, write_sealed
from scenegraph.cache_schema import (
    FORMAT_NAME,
    MANIFEST,
    SCHEMA_VERSION,
    cache_schema,
    graph_to_batch,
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
    files: tuple[Path, ...]
    kind: str  # "tfrecord" | "parquet"
    # per file: {"bytes", "crc32c"} its womd_io shard sidecar records (Parquet), else None
    recorded: tuple[dict[str, Any] | None, ...] = ()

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
            raise InputError(f"{self.files[0]}: cannot read ({describe_os_error(exc)})") from exc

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
            raise InputError(f"{self.files[0]}: cannot read ({describe_os_error(exc)})") from exc

    def read(self) -> Iterator[Any]:
        """The scenarios of this source in file order."""
        for _, scn in self.scenes():
            yield scn


def _tfrecord_scenes(path: Path, skip_bad_records: bool) -> Iterator[tuple[int, Any]]:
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


def _parquet_sources(p: Path, allow_partial: bool) -> tuple[Path, list[Source]]:
    from womd_io.reader import usable_shards

    shards = usable_shards(p, allow_partial=allow_partial)
    if not shards:
        raise CacheError(f"{p}: the Parquet dataset has no shards", ExitCode.INPUT)
    out = []
    for shard in shards:
        files = {t: f for t, f in shard.files.items() if isinstance(f, Path)}
        if len(files) != len(shard.files):  # usable_shards keeps a local input local
            raise CacheError(f"{p}: scenegraph build reads local datasets only", ExitCode.INPUT)
        tables = ["scenarios"] + sorted(t for t in files if t != "scenarios")
        recs = shard.sidecar["files"]
        out.append(
            Source(
                files["scenarios"].name,
                tuple(files[t].resolve() for t in tables),
                "parquet",
                tuple({"bytes": recs[t]["bytes"], "crc32c": recs[t]["crc32c"]} for t in tables),
            )
        )
    first = shards[0].files["scenarios"]
    assert isinstance(first, Path)  # checked in the loop
    return first.parent.parent.resolve(), out


def _tfrecord_like(name: str) -> bool:
    import re

    return re.search(r"\.tfrecords?(-\d+-of-\d+)?(\.gz)?$|tfrecord-\d+-of-\d+$", name) is not None


def _unique(root: Path, sources: list[Source]) -> list[Source]:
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
) -> tuple[Path, list[Source]]:
    """``(root, shards)`` of an input, sorted by name so that every job sees the same list.

    Accepted: a womd_io Parquet dataset folder (``scenarios/``, ``tracks/``, ... with one file
    per shard and table; a shard is the files of one name, ``womd_io.reader.dataset_shards``),
    one Parquet file of such a dataset (its shard), a TFRecord file, or a folder of TFRecord
    files (one shard each). A Parquet dataset serves only its intact, finished shards: with
    ``allow_partial`` the others are left out with a ``womd_io.reader.PartialDatasetWarning``,
    else they raise ``IntegrityError`` naming them.
    """
    p = Path(src).resolve()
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


def file_fingerprint(
    path: Path, with_hash: bool = False, recorded: dict[str, Any] | None = None
) -> dict[str, Any]:
    """``{"bytes", "mtime_ns"}`` of a source file, with its ``crc32c`` when ``with_hash``.

    ``recorded``: the file's ``{"bytes", "crc32c"}`` from its womd_io shard sidecar; when the
    size matches, that CRC-32C is taken instead of reading the file once more (womd_io computed
    it from the bytes it wrote, and the build reads the file with Parquet page checksums on).
    """
    st = path.stat()
    out: dict[str, Any] = {"bytes": st.st_size, "mtime_ns": st.st_mtime_ns}
    if with_hash:
        known = recorded is not None and recorded.get("bytes") == st.st_size
        out["crc32c"] = recorded["crc32c"] if recorded is not None and known else crc32c_file(path)
    return out


def source_fingerprint(root: Path, s: Source, with_hash: bool = False) -> dict[str, Any]:
    recorded = s.recorded or (None,) * len(s.files)
    return {
        "name": s.name,
        "kind": s.kind,
        "files": {
            str(f.relative_to(root)): file_fingerprint(f, with_hash, rec)
            for f, rec in zip(s.files, recorded, strict=True)
        },
    }


def same_files(recorded: dict[str, Any], root: Path) -> str | None:
    """``None`` when the files of a recorded source fingerprint are unchanged, else why."""
    for rel, fp in recorded["files"].items():
        f = root / rel
        if not f.exists():
            return f"source file {f} no longer exists"
        st = f.stat()
        if st.st_size != fp["bytes"]:
            return f"source file {f} changed size ({fp['bytes']} -> {st.st_size} bytes)"
        if st.st_mtime_ns != fp["mtime_ns"]:
            if "crc32c" not in fp or crc32c_file(f) != fp["crc32c"]:
                return f"source file {f} was modified after the cache was built"
    return None


# ---------------------------------------------------------------------------- writing
@contextmanager
def _writing(path: Path) -> Iterator[None]:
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
    source: Source, cfg: GraphConfig, on_error: OnError, skipped: list[dict[str, Any]]
) -> Iterator[SceneGraph]:
    from scenegraph.build import build_scene_graph

    for i, scn in source.inputs(skip_bad_records=on_error is OnError.SKIP):
        if isinstance(scn, InputError):
            skipped.append({"index": i, "scenario_id": None, "error": str(scn)})
            continue
        try:
            yield build_scene_graph(scn, cfg)
        except ValueError as exc:
            if on_error is OnError.FAIL:
                raise InputError(f"{source.files[0]}, scene {i}: {exc}") from exc
            skipped.append({"index": i, "scenario_id": scn.scenario_id, "error": str(exc)})


def build_one_shard(
    root: str, source: Source, shard_file: str, config_json: str, on_error: str = "fail"
) -> dict[str, Any]:
    """Worker: read one source shard, build every scene, write the shard and its sidecar."""
    cfg = GraphConfig.from_dict(json.loads(config_json))
    fp = source_fingerprint(Path(root), source, with_hash=True)
    path = Path(shard_file)
    skipped: list[dict[str, Any]] = []
    w = write_shard(_shard_graphs(source, cfg, OnError(on_error), skipped), path, cfg)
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


def cache_dir_for(out_dir: str | os.PathLike[str], config: GraphConfig) -> Path:
    """The directory of the cache for ``config`` under ``out_dir``."""
    return Path(out_dir) / config.config_hash()[:16]


def sidecar_ok(
    side_path: Path, cfg_hash: str, root: Path, source: Source, on_error: OnError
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
    if set(rec.get("files", {})) != {str(f.relative_to(root)) for f in source.files}:
        return False
    if rec.get("name") != source.name or same_files(rec, root) is not None:
        return False
    try:
        check_file(side_path.with_name(side["file"]["file"]), side["file"], full=True)
    except (IntegrityError, KeyError, TypeError):
        return False
    return True


# ---------------------------------------------------------------------------- manifest
def manifest_view(cache: Path, header: dict[str, Any]) -> dict[str, Any]:
    """The manifest: ``header`` plus the state of every shard as its sidecar tells it.

    ``status``: ``done`` or ``missing`` per shard file; ``skipped``: the scenes left out by
    ``--on-error skip`` (shard, source, index, scenario id, error). A deterministic function of
    the files on disk, so equal states give equal bytes.
    """
    status: dict[str, str] = {}
    skipped: list[dict[str, Any]] = []
    for fname, src in zip(header["shards"], header["sources"], strict=True):
        try:
            side = read_sealed(cache / Path(fname).with_suffix(".json"))
            ok = side.get("status") == "done" and side.get("config_hash") == header["config_hash"]
        except CacheError:
            ok = False
        status[fname] = "done" if ok else "missing"
        if ok:
            skipped += [{"shard": fname, "source": src["name"], **s} for s in side["skipped"]]
    return {**header, "status": status, "skipped": skipped}


def refresh_manifest(cache: Path, header: dict[str, Any]) -> dict[str, Any]:
    """Write the manifest view until the sidecars on disk still give it after the write."""
    path = cache / MANIFEST
    view = manifest_view(cache, header)
    for _ in range(100):
        with _writing(path):
            write_sealed(path, view)
        again = manifest_view(cache, header)
        if again == view:
            return view
        view = again
    return view  # pragma: no cover - sidecars changing 100 times in a row


def _check_out(out: Path) -> None:
    """Refuse an ``--out`` that is a file or an artifact folder itself (one line, exit 3)."""
    if out.exists() and not out.is_dir():
        raise OutputError(f"{out}: is a file; --out must be a folder (the cache root)")
    if (out / MANIFEST).is_file():
        try:
            fmt = json.loads((out / MANIFEST).read_bytes()).get("format")
        except (ValueError, AttributeError, OSError):
            fmt = None
        what = "a graph cache itself" if fmt == FORMAT_NAME else f"another artifact ({fmt})"
        hint = f"; give its parent {out.parent}" if fmt == FORMAT_NAME else ""
        raise OutputError(f"{out}: holds {what} ({MANIFEST}); --out must be the cache root{hint}")


def _header(
    cfg: GraphConfig, parquet_dir: str | os.PathLike[str], root: Path, sources: list[Source]
) -> dict[str, Any]:
    return {
        "format": FORMAT_NAME,
        "schema_version": SCHEMA_VERSION,
        "config": cfg.to_dict(),
        "config_hash": cfg.config_hash(),
        "source_input": str(Path(parquet_dir).resolve()),
        "source_root": str(root),
        "sources": [source_fingerprint(root, s) for s in sources],
        "shards": [f"shard-{k:05d}.arrow" for k in range(len(sources))],
    }


def _check_same_input(cache: Path, header: dict[str, Any]) -> None:
    try:
        old = read_sealed(cache / MANIFEST)
    except CacheError:
        return  # none yet, or broken or older: the manifest is a view, rewritten below
    if old.get("source_input") != header["source_input"]:
        raise OutputError(
            f"{cache}: holds the graph cache of {old.get('source_input')}, not of "
            f"{header['source_input']}; give another --out (or delete that cache)"
        )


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
) -> Path:
    """Build (or resume) the cache of ``parquet_dir`` for ``config``; returns its directory.

    ``parquet_dir``: a womd_io Parquet dataset, or TFRecord file(s). The cache goes to
    ``out_dir/<config_hash[:16]>``. This job builds the sources ``k`` with
    ``k % num_shards == shard_index`` (all when ``num_shards == 1``) with ``workers``
    processes; finished, intact, unchanged shards are skipped. Any number of jobs may build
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
    root, sources = discover_sources(parquet_dir, allow_partial)
    out = Path(out_dir)
    _check_out(out)
    cache = cache_dir_for(out, cfg)
    with _writing(cache):
        cache.mkdir(parents=True, exist_ok=True)
    remove_dead_temps([cache])
    header = _header(cfg, parquet_dir, root, sources)
    _check_same_input(cache, header)
    refresh_manifest(cache, header)
    todo = [
        k
        for k in range(len(sources))
        if k % num_shards == shard_index
        and not sidecar_ok(
            cache / f"shard-{k:05d}.json", header["config_hash"], root, sources[k], mode
        )
    ]
    jobs = [(str(root), sources[k], str(cache / f"shard-{k:05d}.arrow"), cfg.canonical_json(),
             mode.value) for k in todo]  # fmt: skip
    try:
        _run_jobs(jobs, workers, progress)
    except BaseException:
        with suppress(UserError, OSError):  # keep the first error, not a follow-up one
            refresh_manifest(cache, header)
        raise
    refresh_manifest(cache, header)
    return cache


def _run_jobs(
    jobs: list[tuple[str, Source, str, str, str]],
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
                scenes += build_one_shard(*job)["num_scenes"]
                tick(i + 1, scenes)
        else:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor, as_completed

            from womd_io.workers import exit_with_parent

            ctx = mp.get_context("spawn")
            # workers exit when this process is killed (kill -9 leaves no orphans), as in convert
            with ProcessPoolExecutor(
                max_workers=workers, mp_context=ctx, initializer=exit_with_parent,
                initargs=(os.getpid(),),
            ) as ex:  # fmt: skip
                futs = [ex.submit(build_one_shard, *job) for job in jobs]
                for i, fut in enumerate(as_completed(futs)):
                    scenes += fut.result()["num_scenes"]
                    tick(i + 1, scenes)
    finally:
        if bar is not None:
            bar.stop()


__all__ = [
    "OnError",
    "ShardWrite",
    "Source",
    "build_cache",
    "build_one_shard",
    "cache_dir_for",
    "discover_sources",
    "manifest_view",
    "refresh_manifest",
    "sidecar_ok",
    "write_shard",
]
