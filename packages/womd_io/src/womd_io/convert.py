"""WOMD Scenario TFRecord shards -> Parquet tables (``womd-io convert``).

Output layout of ``out_dir``::

    manifest.json                      sources, fingerprints, status, skipped records
    scenarios/<shard name>.parquet     one file per input shard and table
    tracks/<shard name>.parquet
    map_features/<shard name>.parquet
    signal_states/<shard name>.parquet

Every file is written under a temporary name (``.<name>.tmp-<pid>``) and renamed when the
shard is complete; the manifest, rewritten atomically after each shard, is the commit
record. A rerun skips shards whose manifest entry is ``done`` with a matching source
fingerprint (size and mtime, or the content CRC-32C when the mtime differs) and whose files exist, and
removes temporary files a killed run left behind.

Exit codes of :func:`convert` (``ConvertReport.exit_code``): 0 all records converted,
1 a shard failed (bad input with ``on_error="fail"``, or an unreadable source),
2 finished with skipped records (``on_error="skip"``; they are listed in the manifest).
"""

from __future__ import annotations

import concurrent.futures as cf
import json
import multiprocessing as mp
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import crc32c
import pyarrow.parquet as pq

from womd_io.atomic import atomic_write_text
from womd_io.codec import DecodeError, decode_scenario_columns
from womd_io.tables import SCHEMA_VERSION, SCHEMAS, TABLE_NAMES, TableBuilder
from womd_io.tfrecord import RecordError, iter_records

__all__ = [
    "OnError",
    "ShardResult",
    "ConvertReport",
    "fingerprint",
    "convert",
    "convert_shard",
    "load_manifest",
    "MANIFEST_NAME",
]

OnError = Literal["fail", "skip"]
MANIFEST_NAME = "manifest.json"
MANIFEST_FORMAT = "womd_io.parquet"
EXIT_OK, EXIT_FAILED, EXIT_SKIPPED = 0, 1, 2
_PARQUET_OPTS: dict[str, Any] = {
    "compression": "zstd",
    "compression_level": 1,
    "write_statistics": ["scenario_id"],
}
_DICT_COLUMNS = {"scenarios": ["scenario_id", "source_file"]}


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


@dataclass
class ConvertReport:
    out_dir: Path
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


def fingerprint(path: str | os.PathLike[str], with_hash: bool = True) -> dict[str, Any]:
    """``{"size", "mtime_ns", "crc32c"}`` of a source file (the hash only with ``with_hash``).

    The content hash is the CRC-32C of the whole file as 8 hex digits: hardware-accelerated
    (about 0.1 ms per MB here, against 0.85 ms for SHA-256), and a fingerprint for
    detecting changed sources, not a security measure.
    """
    p = Path(path)
    st = p.stat()
    out: dict[str, Any] = {"size": st.st_size, "mtime_ns": st.st_mtime_ns}
    if with_hash:
        crc = 0
        with open(p, "rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 22), b""):
                crc = crc32c.crc32c(chunk, crc)
        out["crc32c"] = f"{crc:08x}"
    return out


def load_manifest(out_dir: str | os.PathLike[str]) -> dict[str, Any]:
    """The manifest of a converted dataset (an empty one when there is none yet)."""
    p = Path(out_dir) / MANIFEST_NAME
    if not p.exists():
        return {
            "format": MANIFEST_FORMAT,
            "schema_version": SCHEMA_VERSION,
            "tables": list(TABLE_NAMES),
            "shards": {},
        }
    try:
        m = json.loads(p.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{p}: not a valid manifest ({exc})") from None
    if m.get("format") != MANIFEST_FORMAT:
        raise ValueError(f"{p}: not a womd_io manifest (format {m.get('format')!r})")
    if m.get("schema_version") != SCHEMA_VERSION:
        raise ValueError(
            f"{p}: schema version {m.get('schema_version')} differs from {SCHEMA_VERSION}; "
            "convert into a new folder"
        )
    return m


def _table_path(out_dir: Path, table: str, name: str) -> Path:
    return out_dir / table / f"{name}.parquet"


def convert_shard(
    source: str | os.PathLike[str],
    out_dir: str | os.PathLike[str],
    name: str | None = None,
    on_error: OnError = "fail",
    batch_size: int = 64,
    progress: Callable[[int], None] | None = None,
) -> ShardResult:
    """Convert one TFRecord shard into the four Parquet files of ``out_dir`` (atomically).

    Never raises for bad input: the result's ``status`` is ``failed`` with a one-line
    ``error`` (file, record index, byte offset), or ``done`` with ``skipped`` records.
    """
    src = Path(source)
    out = Path(out_dir)
    name = name or src.name
    t0 = time.perf_counter()
    res = ShardResult(name=name, source=str(src.resolve()), status="failed", on_error=on_error)
    try:
        res.fingerprint = fingerprint(src)
    except OSError as exc:
        res.error = f"{src}: cannot read: {exc.strerror or exc}"
        return res
    tmp = {t: _table_path(out, t, f".{name}.tmp-{os.getpid()}") for t in TABLE_NAMES}
    writers: dict[str, pq.ParquetWriter] = {}
    rows = dict.fromkeys(TABLE_NAMES, 0)
    builder = TableBuilder()

    def skip(err: RecordError) -> None:
        res.skipped.append({"index": err.index, "offset": err.offset, "error": str(err)})

    def flush() -> None:
        if not len(builder):
            return
        for t, table in builder.flush().items():
            if t not in writers:
                tmp[t].parent.mkdir(parents=True, exist_ok=True)
                writers[t] = pq.ParquetWriter(
                    tmp[t],
                    SCHEMAS[t],
                    use_dictionary=_DICT_COLUMNS.get(t, ["scenario_id"]),
                    **_PARQUET_OPTS,
                )
            # one row group per batch in every table, so readers can go batch by batch
            writers[t].write_table(table, row_group_size=max(table.num_rows, 1))
            rows[t] += table.num_rows

    try:
        try:
            records = iter_records(src, on_corrupt=skip if on_error == "skip" else None)
            for rec in records:
                res.num_records += 1
                try:
                    scn, cols = decode_scenario_columns(rec.payload)
                except (DecodeError, ValueError) as exc:  # ValueError: contract validation
                    err = RecordError(src, rec.index, rec.offset, str(exc))
                    if on_error == "fail":
                        raise err from None
                    skip(err)
                    continue
                builder.add(scn, str(src.name), rec.index, rec.offset, cols)
                res.num_scenarios += 1
                if progress is not None:
                    progress(1)
                if len(builder) >= batch_size:
                    flush()
        except RecordError as err:
            if on_error == "fail" or err.index == 0 and not res.num_records and not res.skipped:
                # fail mode, or nothing at all readable (empty / not a TFRecord): shard fails
                res.error = str(err)
                return res
            skip(
                RecordError(
                    err.path, err.index, err.offset, err.reason + "; rest of the file skipped"
                )
            )
        flush()
        for w in writers.values():
            w.close()
        writers.clear()
        for t in TABLE_NAMES:  # empty shards still get (empty) files, so every table has one
            if not tmp[t].exists():
                tmp[t].parent.mkdir(parents=True, exist_ok=True)
                pq.write_table(SCHEMAS[t].empty_table(), tmp[t], **_PARQUET_OPTS)
        for t in TABLE_NAMES:
            os.replace(tmp[t], _table_path(out, t, name))
        res.rows = rows
        res.status = "done"
        return res
    finally:
        for w in writers.values():
            w.close()
        for p in tmp.values():
            p.unlink(missing_ok=True)
        res.seconds = time.perf_counter() - t0


def _shard_names(sources: Sequence[Path]) -> list[str]:
    names = [p.name for p in sources]
    seen: dict[str, Path] = {}
    for n, p in zip(names, sources, strict=True):
        if n in seen and seen[n].resolve() != p.resolve():
            raise ValueError(f"two sources share the file name {n!r}: {seen[n]} and {p}")
        seen[n] = p
    return names


def _is_done(entry: dict[str, Any] | None, src: Path, out: Path, name: str, on_error: str) -> bool:
    if not entry or entry.get("status") != "done":
        return False
    if on_error == "fail" and entry.get("skipped"):
        return False  # converted leniently before; a strict run must see the errors
    if not all(_table_path(out, t, name).is_file() for t in TABLE_NAMES):
        return False
    old = entry.get("fingerprint", {})
    try:
        cur = fingerprint(src, with_hash=False)
    except OSError:
        return False
    if cur["size"] != old.get("size"):
        return False
    if cur["mtime_ns"] == old.get("mtime_ns"):
        return True
    return bool(fingerprint(src)["crc32c"] == old.get("crc32c"))


def _clean_temp(out: Path) -> None:
    """Remove temporary files a killed run left (table files and manifest)."""
    for p in out.glob(f".{MANIFEST_NAME}.*.tmp"):
        p.unlink(missing_ok=True)
    for t in TABLE_NAMES:
        d = out / t
        if d.is_dir():
            for p in d.glob(".*.tmp-*"):
                p.unlink(missing_ok=True)


def _worker(args: tuple[str, str, str, str, int, Any]) -> ShardResult:
    src, out, name, on_error, batch, queue = args
    pending = [0]

    def prog(n: int) -> None:
        pending[0] += n
        if pending[0] >= 16:
            queue.put(pending[0])
            pending[0] = 0

    try:
        return convert_shard(src, out, name, on_error, batch, prog)  # type: ignore[arg-type]
    finally:
        if pending[0]:
            queue.put(pending[0])


def convert(
    sources: Sequence[str | os.PathLike[str]],
    out_dir: str | os.PathLike[str],
    workers: int = 1,
    on_error: OnError = "fail",
    batch_size: int = 64,
    progress: bool | None = None,
) -> ConvertReport:
    """Convert TFRecord shards to Parquet in ``out_dir`` (see module doc), ``workers``
    processes in parallel over shards. Resumes: shards already done are not redone.

    ``progress`` shows a rich progress bar (default: when stderr is a terminal). With
    ``on_error="fail"`` the first failing shard stops the run (shards finished so far stay).
    """
    if on_error not in ("fail", "skip"):
        raise ValueError(f"on_error must be 'fail' or 'skip', got {on_error!r}")
    srcs = [Path(s) for s in sources]
    names = _shard_names(srcs)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for t in TABLE_NAMES:
        (out / t).mkdir(exist_ok=True)
    _clean_temp(out)
    manifest = load_manifest(out)
    results: list[ShardResult] = []
    todo: list[tuple[Path, str]] = []
    for src, name in zip(srcs, names, strict=True):
        entry = manifest["shards"].get(name)
        if _is_done(entry, src, out, name, on_error):
            assert entry is not None
            results.append(
                ShardResult(
                    name=name,
                    source=str(src.resolve()),
                    status="cached",
                    num_records=entry.get("num_records", 0),
                    num_scenarios=entry.get("num_scenarios", 0),
                    skipped=entry.get("skipped", []),
                    fingerprint=entry.get("fingerprint", {}),
                    rows=entry.get("rows", {}),
                    on_error=entry.get("on_error", on_error),
                )
            )
        else:
            todo.append((src, name))

    def record(res: ShardResult) -> None:
        results.append(res)
        entry = asdict(res)
        entry["status"] = "done" if res.status in ("done", "cached") else "failed"
        entry["files"] = {
            t: str(_table_path(out, t, res.name).relative_to(out)) for t in TABLE_NAMES
        }
        entry["converted_at"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
        manifest["shards"][res.name] = entry
        atomic_write_text(out / MANIFEST_NAME, json.dumps(manifest, indent=1, sort_keys=True))

    show = sys.stderr.isatty() if progress is None else progress
    bar = _Progress(len(todo), show)
    try:
        if workers <= 1 or len(todo) <= 1:
            for src, name in todo:
                res = convert_shard(src, out, name, on_error, batch_size, bar.scenes)
                record(res)
                bar.shard_done(res)
                if res.status == "failed" and on_error == "fail":
                    break
        else:
            ctx = mp.get_context("spawn")
            with ctx.Manager() as mgr:
                queue = mgr.Queue()
                with cf.ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
                    futs = {
                        pool.submit(_worker, (str(s), str(out), n, on_error, batch_size, queue)): n
                        for s, n in todo
                    }
                    pending = set(futs)
                    stop = False
                    while pending:
                        done, pending = cf.wait(
                            pending, timeout=0.2, return_when=cf.FIRST_COMPLETED
                        )
                        bar.drain(queue)
                        for f in done:
                            res = f.result()
                            record(res)
                            bar.shard_done(res)
                            if res.status == "failed" and on_error == "fail" and not stop:
                                stop = True
                                for p in pending:
                                    p.cancel()
                        if stop:
                            pending = {p for p in pending if not p.cancelled()}
                    bar.drain(queue)
    finally:
        bar.close()
    manifest["updated_at"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    atomic_write_text(out / MANIFEST_NAME, json.dumps(manifest, indent=1, sort_keys=True))
    order = {n: i for i, n in enumerate(names)}
    results.sort(key=lambda r: order.get(r.name, len(order)))
    return ConvertReport(out_dir=out, shards=results)


class _Progress:
    """A rich progress bar over shards that also counts scenes (no-op when hidden)."""

    def __init__(self, total: int, show: bool) -> None:
        self.show = show
        self.n_scenes = 0
        self.t0 = time.perf_counter()
        if not show:
            return
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
        )

        self.prog = Progress(
            TextColumn("[bold]convert[/bold]"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("shards"),
            TextColumn("{task.fields[scenes]} scenes, {task.fields[rate]:.1f}/s"),
            TimeElapsedColumn(),
            transient=False,
        )
        self.task = self.prog.add_task("convert", total=total, scenes=0, rate=0.0)
        self.prog.start()

    def _refresh(self, advance: int = 0) -> None:
        if self.show:
            rate = self.n_scenes / max(time.perf_counter() - self.t0, 1e-9)
            self.prog.update(self.task, advance=advance, scenes=self.n_scenes, rate=rate)

    def scenes(self, n: int) -> None:
        self.n_scenes += n
        if self.n_scenes % 16 == 0:
            self._refresh()

    def drain(self, queue: Any) -> None:
        got = 0
        while True:
            try:
                got += queue.get_nowait()
            except Exception:
                break
        self.n_scenes += got
        self._refresh()

    def shard_done(self, res: ShardResult) -> None:
        self._refresh(advance=1)
        if self.show and res.status == "failed":
            self.prog.console.print(f"[red]failed[/red] {res.error}")

    def close(self) -> None:
        if self.show:
            self._refresh()
            self.prog.stop()
