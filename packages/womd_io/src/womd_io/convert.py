"""WOMD Scenario TFRecord shards -> Parquet tables (``womd-io convert``).

Output layout of ``out_dir`` (:mod:`womd_io.shards`)::

    scenarios/<shard name>.parquet     one file per input shard and table
    tracks/<shard name>.parquet
    map_features/<shard name>.parquet
    signal_states/<shard name>.parquet
    shards/<shard name>.json           the shard's sidecar, written last: its commit record
    manifest.json                      derived from the sidecars (a view, never the truth)

A shard is converted in one streaming pass over its source (records decoded and the source's
CRC-32C fingerprint computed from the same reads). Its four tables are written under temporary
names that carry host and pid (``womd_io.atomic``); when all four are complete their CRC-32C is
taken, the shard's old sidecar is removed, the tables are renamed into place and the new sidecar
is written. Readers serve a shard only when its sidecar says ``done`` and the files match it,
so a job killed at any instant leaves either the old shard, no shard, or the new one. A rerun
skips shards whose sidecar is ``done`` for the same source (size and mtime, or the source's
CRC-32C when the mtime changed) and whose table files still have their recorded CRC-32C;
it removes only temporary files whose writer is provably dead (this host, pid gone) or that are
older than a day, never a live job's. Any number of jobs may convert into one ``out_dir``:
the table bytes depend only on the source, so two jobs converting one shard write the same files.

Exit codes of :func:`convert` (``ConvertReport.exit_code``, see ``docs/errors.md``): 0 all
records converted, 1 a shard failed (bad input with ``on_error="fail"``, an unreadable source,
a tf.Example-variant file), 2 finished with skipped records (``on_error="skip"``; listed in the
sidecars). Output problems (``out_dir`` unusable, disk full) raise :class:`OutputError` (3).
"""

from __future__ import annotations

import errno
import os
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from contextlib import ExitStack
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import pyarrow as pa
import pyarrow.parquet as pq

# the compiled wire walkers (numba) load with the converter, as part of its start-up
import womd_io.wire_decode  # noqa: F401
from womd_io.atomic import atomic_path
from womd_io.codec import DecodeError, NotAScenarioError, decode_scenario_columns
from womd_io.engine import Engine, EngineKind, engine_for
from womd_io.engine import run as run_jobs
from womd_io.errors import InputError, OutputError, describe_os_error
from womd_io.integrity import (
    Crc32c,
    file_record,
    remove_dead_temps,
    source_change,
    source_fingerprint,
)
from womd_io.output import prepare_out, refuse_old_layout, select_shards, source_shard_names
from womd_io.progress import ProgressBar
from womd_io.shards import (
    MANIFEST_NAME,
    SIDECAR_DIR,
    build_manifest,
    shard_problem,
    sidecar_path,
    table_path,
    write_manifest,
    write_sidecar,
)
from womd_io.storage import (
    Location,
    canonical,
    is_remote,
    join,
    location,
    name_of,
    put_file,
    remove,
    version_of,
)
from womd_io.tables import SCHEMAS, TABLE_NAMES, TableBuilder
from womd_io.tfrecord import RecordError, iter_records

__all__ = [
    "OnError",
    "ShardResult",
    "ConvertReport",
    "fingerprint",
    "convert",
    "convert_shard",
    "convert_job",
    "ShardJob",
    "load_manifest",
    "parquet_options",
    "MANIFEST_NAME",
]

OnError = Literal["fail", "skip"]
EXIT_OK, EXIT_FAILED, EXIT_SKIPPED = 0, 1, 2
# LZ4 (Parquet's LZ4_RAW codec) with BYTE_STREAM_SPLIT for the float columns: 30 % less CPU
# per scene than zstd level 1 and 20 % fewer bytes (measured: docs/benchmarks.md, "Parquet
# writer settings"). Codec and encoding are per column chunk in the file, so readers read
# datasets written with either setting alike (no schema version change).
_PARQUET_OPTS: dict[str, Any] = {
    "compression": "lz4",
    "write_statistics": ["scenario_id"],
    # a CRC-32 per data page: a reader detects a flipped byte in the pages it decodes
    "write_page_checksum": True,
}
_DICT_COLUMNS = {"scenarios": ["scenario_id", "source_file"]}


def _float_columns(schema: pa.Schema) -> list[str]:
    """Parquet column paths of the float and double leaves of ``schema`` (flat columns and
    lists of floats: the coordinates, kinematics and timestamps)."""
    out = []
    for f in schema:
        typ, path = f.type, f.name
        if pa.types.is_list(typ):
            typ, path = typ.value_type, f"{path}.list.element"
        if pa.types.is_floating(typ):
            out.append(path)
    return out


def parquet_options(table: str) -> dict[str, Any]:
    """``pyarrow.parquet.ParquetWriter`` keyword arguments for ``table`` (all but the path
    and the schema): what every Parquet file of a converted dataset is written with."""
    floats = _float_columns(SCHEMAS[table])
    return {
        **_PARQUET_OPTS,
        "use_dictionary": _DICT_COLUMNS.get(table, ["scenario_id"]),
        # byte planes of the floats: sign/exponent bytes compress, mantissa bytes do not
        "use_byte_stream_split": floats or False,
    }


_MANIFEST_EVERY_S = 2.0


@dataclass
class ShardResult:
    """Outcome of one shard. ``status``: ``done`` (converted now), ``cached`` (already done
    by an earlier run), ``failed``."""

    name: str
    source: str
    status: str
    num_records: int = 0
    num_scenarios: int = 0
    skipped: list[dict[str, Any]] = field(default_factory=list)
    error: str | None = None
    seconds: float = 0.0
    fingerprint: dict[str, Any] = field(default_factory=dict)
    rows: dict[str, int] = field(default_factory=dict)
    on_error: str = "fail"
    files: dict[str, dict[str, Any]] = field(default_factory=dict)

    def sidecar(self) -> dict[str, Any]:
        """The sidecar content: everything but the timing (so reruns give the same bytes)."""
        body = asdict(self)
        del body["seconds"]
        body["status"] = "done" if self.status in ("done", "cached") else "failed"
        return body


@dataclass
class ConvertReport:
    out_dir: Location
    shards: list[ShardResult]

    @property
    def exit_code(self) -> int:
        if any(s.status == "failed" for s in self.shards):
            return EXIT_FAILED
        if any(s.skipped for s in self.shards):
            return EXIT_SKIPPED
        return EXIT_OK

    @property
    def num_scenarios(self) -> int:
        return sum(s.num_scenarios for s in self.shards)

    def raise_for_failure(self) -> ConvertReport:
        """``self`` when no shard failed, else :class:`womd_io.errors.InputError` (exit 1)
        naming the first failed shard and its error."""
        failed = [s for s in self.shards if s.status == "failed"]
        if failed:
            raise InputError(
                f"converting into {self.out_dir}: shard {failed[0].source} failed "
                f"({failed[0].error}); {len(failed)} of {len(self.shards)} shards failed"
            )
        return self


#: the source fingerprint recorded in each shard sidecar (:mod:`womd_io.integrity`)
fingerprint = source_fingerprint


def load_manifest(out_dir: str | os.PathLike[str]) -> dict[str, Any]:
    """The manifest of a converted dataset, derived from its sidecars (what ``manifest.json``
    holds once no job is writing); an empty one when nothing was converted yet."""
    root = location(out_dir)
    refuse_old_layout(root)
    return build_manifest(root)


class _TableWriters:
    """The four Parquet writers of one shard, on temporary paths (created on first use).

    A failed write raises :class:`OutputError` naming the table file (``final``)."""

    def __init__(self, tmp: dict[str, Path], final: dict[str, Path]) -> None:
        self.tmp = tmp
        self.final = final
        self.writers: dict[str, pq.ParquetWriter] = {}
        self.rows = dict.fromkeys(TABLE_NAMES, 0)

    def write(self, tables: dict[str, Any]) -> None:
        for t, table in tables.items():
            try:
                if t not in self.writers:
                    self.writers[t] = pq.ParquetWriter(
                        self.tmp[t], SCHEMAS[t], **parquet_options(t)
                    )
                # one row group per batch in every table, so readers can go batch by batch
                self.writers[t].write_table(table, row_group_size=max(table.num_rows, 1))
            except OSError as exc:
                raise _output_error(exc, self.final[t]) from None
            self.rows[t] += table.num_rows

    def close(self) -> None:
        writers, self.writers = self.writers, {}
        for t in TABLE_NAMES:
            try:
                if t in writers:
                    writers[t].close()
                else:  # empty shards still get (empty) files, so every table has one
                    pq.write_table(SCHEMAS[t].empty_table(), self.tmp[t], **parquet_options(t))
            except OSError as exc:
                raise _output_error(exc, self.final[t]) from None

    def abort(self) -> None:
        for w in self.writers.values():
            try:
                w.close()
            except OSError:
                pass
        self.writers = {}


def _output_error(exc: OSError, path: Path) -> OutputError:
    """A write failure as one line naming ``path`` (pyarrow's errors carry no file name)."""
    if isinstance(exc, OutputError):
        return exc
    if exc.filename is None:
        exc.filename = str(path)
    if exc.errno is None and "File too large" in str(exc):  # pyarrow drops the errno
        exc.errno = errno.EFBIG
    elif exc.errno is None and "No space left" in str(exc):
        exc.errno = errno.ENOSPC
    return OutputError(f"cannot write {describe_os_error(exc)}")


def _read_records(
    src: Location, res: ShardResult, on_error: OnError, crc: Crc32c, builder: TableBuilder,
    writers: _TableWriters, batch_size: int, progress: Callable[[int], None] | None,
) -> None:  # fmt: skip
    """Decode every record of ``src`` into ``writers``; sets ``res.error`` when the shard fails."""

    def skip(err: RecordError) -> None:
        res.skipped.append({"index": err.index, "offset": err.offset, "error": str(err)})

    try:
        records = iter_records(src, on_corrupt=skip if on_error == "skip" else None, checksum=crc)
        for rec in records:
            res.num_records += 1
            try:
                scn, cols = decode_scenario_columns(rec.payload)
            except NotAScenarioError as exc:  # the whole file is another format: never skip
                res.error = str(RecordError(src, rec.index, rec.offset, str(exc)))
                return
            except (DecodeError, ValueError) as exc:  # ValueError: contract validation
                err = RecordError(src, rec.index, rec.offset, str(exc))
                if on_error == "fail":
                    raise err from None
                skip(err)
                continue
            builder.add(scn, name_of(src), rec.index, rec.offset, cols)
            res.num_scenarios += 1
            if progress is not None:
                progress(1)
            if len(builder) >= batch_size:
                writers.write(builder.flush())
    except RecordError as err:
        if on_error == "fail" or err.index == 0 and not res.num_records and not res.skipped:
            # fail mode, or nothing at all readable (empty / not a TFRecord): shard fails
            res.error = str(err)
            return
        skip(
            RecordError(err.path, err.index, err.offset, err.reason + "; rest of the file skipped")
        )
    except InputError as exc:  # a remote source that cannot be opened (womd_io.storage)
        res.error = str(exc)
        return
    except OutputError:
        raise
    except OSError as exc:  # reading the source (an I/O error, permissions)
        res.error = f"{src}: cannot read: {describe_os_error(exc)}"
        return
    except Exception as exc:  # a remote stream broken mid-read (the client's own errors)
        if not is_remote(src):
            raise
        res.error = f"{src}: cannot read: {' '.join(str(exc).split())[:300]} (rerun to retry)"
        return
    if len(builder):
        writers.write(builder.flush())


def _commit_failed(out: Location, res: ShardResult) -> None:
    """A failed shard: its sidecar says so first (readers stop serving it), then the table
    files of an earlier conversion go (they no longer match the source)."""
    res.files = {}
    write_sidecar(out, res.name, res.sidecar())
    for t in TABLE_NAMES:
        remove(table_path(out, t, res.name))


def convert_shard(
    source: str | os.PathLike[str],
    out_dir: str | os.PathLike[str],
    name: str | None = None,
    on_error: OnError = "fail",
    batch_size: int = 64,
    progress: Callable[[int], None] | None = None,
) -> ShardResult:
    """Convert one TFRecord shard into the four Parquet files and the sidecar of ``out_dir``.

    ``source`` and ``out_dir`` are local paths or fsspec URLs (:mod:`womd_io.storage`). Never
    raises for bad input: the result's ``status`` is ``failed`` with a one-line ``error``
    (file, record index, byte offset), or ``done`` with ``skipped`` records. Raises
    :class:`OutputError` when the output cannot be written (disk full, permissions).
    """
    src, out = location(source), location(out_dir)
    name = name or name_of(src)
    if isinstance(out, Path):
        return _convert_shard_local(src, out, name, on_error, batch_size, progress)
    # a remote output: the shard is written locally (the same code and bytes), then uploaded
    with tempfile.TemporaryDirectory(prefix="womd-io-stage-") as stage:
        res = _convert_shard_local(src, Path(stage), name, on_error, batch_size, progress)
        _publish(Path(stage), out, res)
    return res


def _publish(stage: Path, out: str, res: ShardResult) -> None:
    """Upload a shard converted into ``stage``: old sidecar removed, the four tables uploaded
    (each upload is atomic on object stores), the sidecar last, as the commit record."""
    if res.status != "done":
        _commit_failed(out, res)
        return
    remove(sidecar_path(out, res.name))
    for t in TABLE_NAMES:
        put_file(Path(table_path(stage, t, res.name)), table_path(out, t, res.name))
    write_sidecar(out, res.name, res.sidecar())


def _convert_shard_local(
    src: Location, out: Path, name: str, on_error: OnError, batch_size: int,
    progress: Callable[[int], None] | None,
) -> ShardResult:  # fmt: skip
    t0 = time.perf_counter()
    res = ShardResult(name=name, source=canonical(src), status="failed", on_error=on_error)
    try:
        st = version_of(src)
    except (OSError, InputError) as exc:  # a missing source leaves what was converted before
        res.error = (
            str(exc)
            if isinstance(exc, InputError)
            else f"{src}: cannot read: {exc.strerror or exc}"
        )
        if isinstance(exc, FileNotFoundError):  # e.g. deleted after the run listed it
            res.error += "; restore it and rerun (shards already converted are kept)"
        res.seconds = time.perf_counter() - t0
        return res
    final = {t: Path(table_path(out, t, name)) for t in TABLE_NAMES}
    crc = Crc32c()
    try:
        with ExitStack() as stack:
            tmp = {t: stack.enter_context(atomic_path(final[t])) for t in TABLE_NAMES}
            writers = _TableWriters(tmp, final)
            stack.callback(writers.abort)
            _read_records(src, res, on_error, crc, TableBuilder(), writers, batch_size, progress)
            if res.error is None and _changed(src, st):
                res.error = f"{src}: changed while it was being converted; convert it again"
            if res.error is not None:
                raise _ShardFailed
            writers.close()
            res.files = {t: {**file_record(tmp[t]), "file": f"{t}/{final[t].name}"} for t in tmp}
            res.rows = dict(writers.rows)
            res.fingerprint = source_fingerprint(src, version=st, crc32c=crc.hexdigest())
            # readers must not pair the old sidecar with the new files while they are renamed
            remove(sidecar_path(out, name))
        # leaving the ExitStack renamed the four tables into place; the sidecar commits them
        res.status = "done"
        write_sidecar(out, name, res.sidecar())
    except _ShardFailed:
        try:
            _commit_failed(out, res)
        except OSError as exc:
            raise _output_error(exc, Path(sidecar_path(out, name))) from None
    except OSError as exc:  # os and atomic_path errors name their file; pyarrow's are named above
        raise _output_error(exc, out) from None
    finally:
        res.seconds = time.perf_counter() - t0
    return res


def _changed(src: Location, before: dict[str, Any]) -> bool:
    try:
        return version_of(src) != before
    except (OSError, InputError):
        return True


class _ShardFailed(Exception):
    """Raised inside :func:`convert_shard` to discard the temporary files of a failed shard."""


def _is_done(src: Location, out: Location, name: str, on_error: str) -> dict[str, Any] | None:
    """The sidecar of ``name`` when a rerun may keep the shard as it is, else ``None``.

    Raises :class:`OutputError` when the shard was converted from another file of the same name.
    """
    side, problem = shard_problem(out, name, check="size")
    if side is None or side.get("status") != "done":
        return None
    same_path = side.get("source") == canonical(src)
    try:  # a file at another path is compared by content
        same = source_change(src, side.get("fingerprint", {}), trust_stat=same_path) is None
    except (OSError, InputError):
        return None
    if not same and not same_path:
        raise OutputError(
            f"{sidecar_path(out, name)}: shard {name!r} was converted from {side.get('source')}, "
            f"a different file than {src}; convert {src} into another folder or rename it"
        )
    if not same or problem is not None:
        return None  # source changed, or a table file lost its size: reconvert
    if on_error == "fail" and side.get("skipped"):
        return None  # converted leniently before; a strict run must see the errors
    if shard_problem(out, name, check="crc")[1] is not None:
        return None  # a table file no longer has its recorded CRC-32C: reconvert
    return side


def _cached(src: Location, name: str, side: dict[str, Any], on_error: str) -> ShardResult:
    return ShardResult(
        name=name,
        source=canonical(src),
        status="cached",
        num_records=side.get("num_records", 0),
        num_scenarios=side.get("num_scenarios", 0),
        skipped=side.get("skipped", []),
        fingerprint=side.get("fingerprint", {}),
        rows=side.get("rows", {}),
        on_error=side.get("on_error", on_error),
        files=side.get("files", {}),
    )


#: one shard for an engine: (source, out_dir, shard name, on_error, batch size), plain strings
ShardJob = tuple[str, str, str, str, int]


def convert_job(job: ShardJob, progress: Callable[[int], None]) -> ShardResult:
    """:func:`convert_shard` of one :data:`ShardJob` (what engines run, in any process)."""
    src, out, name, on_error, batch = job
    return convert_shard(src, out, name, on_error, batch, progress)  # type: ignore[arg-type]


def _engine_for(
    kind: EngineKind | str, workers: int, ray_address: str | None, where: Sequence[Location]
) -> Engine:
    """The engine to run on; ``memory://`` exists in this process only, so it runs here."""
    return engine_for(kind, workers, ray_address, where)


def convert(
    sources: Sequence[str | os.PathLike[str]],
    out_dir: str | os.PathLike[str],
    workers: int = 1,
    on_error: OnError = "fail",
    batch_size: int = 64,
    progress: bool | None = None,
    *,
    shard_index: int = 0,
    num_shards: int = 1,
    engine: EngineKind | str = EngineKind.LOCAL,
    ray_address: str | None = None,
) -> ConvertReport:
    """Convert TFRecord shards to Parquet in ``out_dir`` (see module doc), ``workers``
    processes in parallel over shards. Resumes: shards already done are not redone.

    Sources and ``out_dir`` are local paths or fsspec URLs. ``shard_index``/``num_shards``:
    of the sources sorted by name, only those at positions ``k`` with
    ``k % num_shards == shard_index`` (one task of a job array). ``engine``: ``local`` (a
    process pool) or ``ray`` (``womd_io.engine``). ``progress`` shows a rich progress bar
    (default: when stderr is a terminal). With ``on_error="fail"`` the first failing shard
    stops the run (shards finished so far stay).
    """
    if on_error not in ("fail", "skip"):
        raise ValueError(f"on_error must be 'fail' or 'skip', got {on_error!r}")
    srcs = select_shards([location(s) for s in sources], shard_index, num_shards)
    names = source_shard_names(srcs)
    out = location(out_dir)
    eng = _engine_for(engine, workers, ray_address, [out, *srcs])
    prepare_out(out)
    _remove_dead_temps(out)
    results: list[ShardResult] = []
    todo: list[ShardJob] = []
    for src, name in zip(srcs, names, strict=True):
        side = _is_done(src, out, name, on_error)
        if side is not None:
            results.append(_cached(src, name, side, on_error))
        else:
            todo.append((str(src), str(out), name, on_error, batch_size))

    last = [time.monotonic()]
    show = sys.stderr.isatty() if progress is None else progress
    bar = _Progress(len(todo), show)

    def record(res: ShardResult) -> bool:
        results.append(res)
        bar.shard_done(res)
        if time.monotonic() - last[0] >= _MANIFEST_EVERY_S:
            _write_manifest(out)
            last[0] = time.monotonic()
        return not (res.status == "failed" and on_error == "fail")

    try:
        run_jobs(todo, convert_job, eng, on_progress=bar.scenes, on_result=record,
                 describe=lambda job: job[0])  # fmt: skip
    finally:
        bar.close()
    _remove_dead_temps(out)  # a worker killed mid-shard (its job rerun) left its temps
    _write_manifest(out)
    order = {n: i for i, n in enumerate(names)}
    results.sort(key=lambda r: order.get(r.name, len(order)))
    return ConvertReport(out_dir=out, shards=results)


def _remove_dead_temps(out: Location) -> None:
    """Local outputs only: remote ones get no temporary files (shards are staged locally)."""
    if isinstance(out, Path):
        remove_dead_temps([out, out / SIDECAR_DIR, *(out / t for t in TABLE_NAMES)])


def _write_manifest(out: Location) -> None:
    try:
        write_manifest(out)
    except OSError as exc:
        raise _output_error(exc, Path(join(out, MANIFEST_NAME))) from None


class _Progress:
    """A progress bar over shards that also counts scenes (:class:`womd_io.progress.ProgressBar`,
    no-op when hidden)."""

    def __init__(self, total: int, show: bool) -> None:
        self.n_scenes = 0
        self.t0 = time.perf_counter()
        columns = ("[bold]convert[/bold]", "bar", "count", "shards",
                   "{task.fields[scenes]} scenes, {task.fields[rate]:.1f}/s", "elapsed")  # fmt: skip
        self.bar = ProgressBar(columns, enabled=show)
        self.task = self.bar.add_task("convert", total=total, scenes=0, rate=0.0)
        self.bar.start()

    def _refresh(self, advance: int = 0) -> None:
        if self.bar.shown:
            rate = self.n_scenes / max(time.perf_counter() - self.t0, 1e-9)
            self.bar.update(self.task, advance=advance, scenes=self.n_scenes, rate=rate)

    def scenes(self, n: int) -> None:
        """``n`` more scenes: one at a time in this process, in batches from workers."""
        self.n_scenes += n
        if n != 1 or self.n_scenes % 16 == 0:
            self._refresh()

    def shard_done(self, res: ShardResult) -> None:
        self._refresh(advance=1)
        if res.status == "failed":
            self.bar.print(f"[red]failed[/red] {res.error}")  # one line

    def close(self) -> None:
        self._refresh()
        self.bar.stop()
