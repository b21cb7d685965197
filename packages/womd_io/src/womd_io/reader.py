"""Reading scenarios back: from the Parquet dataset of ``womd-io convert`` or from TFRecords.

Only shards whose sidecar says ``done`` and whose table files match it are served
(:mod:`womd_io.shards`). By default every table file's size is checked when a shard is listed
(one ``stat`` each) and Parquet's per-page CRC-32 while its pages are decoded; ``check="crc"``
also reads every file once for its CRC-32C before use. A shard that fails, is unfinished or
unverifiable makes :class:`~womd_io.errors.IntegrityError` name it; with ``allow_partial=True``
such shards are skipped with one :class:`PartialDatasetWarning` listing them.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, overload

import pyarrow as pa
import pyarrow.parquet as pq

from womd_io.codec import DecodeError, decode_scenario
from womd_io.errors import InputError, IntegrityError
from womd_io.scenario import Scenario
from womd_io.shards import (
    MANIFEST_NAME,
    SIDECAR_DIR,
    Check,
    has_sidecar_layout,
    shard_names,
    shard_problem,
)
from womd_io.storage import (
    Location,
    is_dir,
    is_file,
    is_remote,
    join,
    location,
    name_of,
    open_random,
    parent_of,
    protocol,
)
from womd_io.tables import SCHEMAS, TABLE_NAMES, nullable, scenarios_from_tables
from womd_io.tfrecord import RecordError, iter_records

__all__ = [
    "PartialDatasetWarning",
    "DatasetShard",
    "read_scenarios",
    "read_tfrecord_scenarios",
    "dataset_shards",
    "usable_shards",
    "open_parquet",
    "read_columns",
]


class PartialDatasetWarning(UserWarning):
    """Some shards of a dataset were left out (``allow_partial=True``); the message lists them."""


@dataclass(frozen=True)
class DatasetShard:
    """One servable shard: its name, ``{table: parquet file}`` (local ``Path`` or URL) and its
    sidecar."""

    name: str
    files: dict[str, Location]
    sidecar: dict[str, Any]


def _root_and_names(p: Location) -> tuple[Location, list[str] | None]:
    if _is_http_dataset(p):
        return p, None
    if is_file(p):
        if name_of(parent_of(p)) not in TABLE_NAMES or not name_of(p).endswith(".parquet"):
            raise InputError(
                f"{p}: not a Parquet file inside a womd_io table folder ({', '.join(TABLE_NAMES)}/)"
            )
        return parent_of(parent_of(p)), [name_of(p)[: -len(".parquet")]]
    if is_dir(p):
        if not is_dir(join(p, "scenarios")):
            raise InputError(f"{p}: not a womd_io Parquet dataset (no scenarios/ folder)")
        return p, None
    raise FileNotFoundError(2, "no such file or folder", str(p))


def _is_http_dataset(p: Location) -> bool:
    """An HTTP URL has no folders to test (``womd_io.storage.is_dir``): a dataset root is
    recognised by its ``manifest.json`` (one HEAD request)."""
    if not is_remote(p) or protocol(str(p)) not in ("http", "https"):
        return False
    return not name_of(p).endswith(".parquet") and is_file(join(p, MANIFEST_NAME))


def usable_shards(
    path: str | os.PathLike[str], *, allow_partial: bool = False, check: Check = "size"
) -> list[DatasetShard]:
    """The servable shards of a converted dataset (folder, or one Parquet file of any of its
    tables; a local path or an fsspec URL), sorted by name. See the module doc for ``check``
    and ``allow_partial``."""
    root, names = _root_and_names(location(path))
    if not has_sidecar_layout(root):
        raise IntegrityError(
            f"{root}: no {SIDECAR_DIR}/ folder: converted by an older womd_io (schema version 1) "
            "or not converted yet; convert the sources into a new folder"
        )
    good: list[DatasetShard] = []
    bad: list[str] = []
    for name in names if names is not None else shard_names(root):
        side, problem = shard_problem(root, name, check=check)
        if problem is not None or side is None:
            bad.append(problem or name)
            continue
        files = {t: join(root, *side["files"][t]["file"].split("/")) for t in TABLE_NAMES}
        good.append(DatasetShard(name=name, files=files, sidecar=side))
    if bad:
        what = f"{root}: {len(bad)} shard(s) not usable: " + "; ".join(bad)
        if not allow_partial:
            raise IntegrityError(what + " (reconvert them, or allow a partial read)")
        warnings.warn(
            what + f"; reading the other {len(good)}", PartialDatasetWarning, stacklevel=2
        )
    return good


@overload
def dataset_shards(
    path: os.PathLike[str], *, allow_partial: bool = ..., check: Check = ...
) -> list[dict[str, Path]]: ...
@overload
def dataset_shards(
    path: str, *, allow_partial: bool = ..., check: Check = ...
) -> list[dict[str, Location]]: ...
def dataset_shards(
    path: str | os.PathLike[str], *, allow_partial: bool = False, check: Check = "size"
) -> list[dict[str, Path]] | list[dict[str, Location]]:
    """The shards of a converted dataset as ``{table: parquet file}`` dicts, sorted by name.

    ``path`` is the dataset folder (holding ``scenarios/``, ``tracks/``, ..., ``shards/``) or
    one Parquet file of any of its tables (its shard is used), a local path (``Path`` values
    then) or an fsspec URL (URL strings then). Only shards whose sidecar says
    ``done`` and whose files match it are returned; see the module doc.
    """
    return [s.files for s in usable_shards(path, allow_partial=allow_partial, check=check)]


# what a damaged Parquet file can raise from pyarrow (ArrowInvalid is a ValueError, a bad
# UTF-8 string a UnicodeDecodeError, a garbled footer an OSError) or from our table reader
_DAMAGE = (OSError, ValueError, KeyError, IndexError, TypeError, pa.ArrowException)


def open_parquet(path: Location, read_dictionary: Sequence[str] = ()) -> pq.ParquetFile:
    """Open one table file of a dataset (local or URL), verifying page checksums as pages are
    read; a damaged footer raises :class:`IntegrityError` naming the file. The string columns
    ``read_dictionary`` are read as dictionary arrays (no Python or Arrow string per row)."""
    source: Any = open_random(path) if is_remote(path) else path
    try:
        return pq.ParquetFile(
            source, page_checksum_verification=True, read_dictionary=list(read_dictionary) or None
        )
    except _DAMAGE as exc:
        raise IntegrityError(f"{path}: unreadable Parquet ({_short(exc)}); reconvert it") from None


def _short(exc: BaseException) -> str:
    return " ".join(str(exc).split())[:200]


def _open_checked(
    shard: DatasetShard, t: str, read_dictionary: Sequence[str] = ()
) -> pq.ParquetFile:
    """Open table ``t`` and check its footer against the schema and the sidecar's row count
    (``read_dictionary``: as :func:`open_parquet`)."""
    path = shard.files[t]
    pf = open_parquet(path, read_dictionary)
    want = SCHEMAS[t]
    for name in read_dictionary:
        k = want.get_field_index(name)
        want = want.set(k, want.field(k).with_type(pa.dictionary(pa.int32(), pa.string())))
    try:
        found = pf.schema_arrow.remove_metadata()
        schema_ok = found.equals(want) or found.equals(nullable(want))  # see tables.nullable
        rows = pf.metadata.num_rows
    except _DAMAGE as exc:
        raise IntegrityError(
            f"{path}: unreadable Parquet footer ({_short(exc)}); reconvert it"
        ) from None
    if not schema_ok:
        raise IntegrityError(f"{path}: columns differ from the {t} schema (corrupt); reconvert it")
    if rows != shard.sidecar.get("rows", {}).get(t):
        raise IntegrityError(
            f"{path}: {rows} rows, its sidecar records {shard.sidecar.get('rows', {}).get(t)} "
            "(corrupt); reconvert it"
        )
    return pf


def read_columns(path: Location, columns: list[str]) -> pa.Table:
    """Some columns of one table file (page checksums verified); damage names the file."""
    return _read(open_parquet(path), path, None, columns)


def _read(
    pf: pq.ParquetFile, path: Location, group: int | None, columns: list[str] | None = None
) -> pa.Table:
    """Row group ``group`` (or everything) of one table file; damage names the file."""
    try:
        return pf.read(columns) if group is None else pf.read_row_group(group, columns)
    except _DAMAGE as exc:
        raise IntegrityError(f"{path}: unreadable ({_short(exc)}); reconvert it") from None


def _shard_scenarios(shard: DatasetShard) -> Iterator[Scenario]:
    pfs = {t: _open_checked(shard, t) for t in TABLE_NAMES}
    groups = {pf.metadata.num_row_groups for pf in pfs.values()}
    # files written by convert: row group i of every table holds the same batch
    batches: list[int | None] = list(range(groups.pop())) if len(groups) == 1 else [None]
    for i in batches:
        tables = {t: _read(pf, shard.files[t], i) for t, pf in pfs.items()}
        try:
            yield from scenarios_from_tables(tables)
        except _DAMAGE as exc:
            raise IntegrityError(
                f"{shard.files['scenarios']}: the tables of shard {shard.name} disagree "
                f"({_short(exc)}); reconvert it"
            ) from None


def read_scenarios(
    path: str | os.PathLike[str], *, allow_partial: bool = False, check: Check = "size"
) -> Iterator[Scenario]:
    """Yield every :class:`Scenario` of a converted Parquet dataset (folder or one file),
    shard by shard in name order, scenarios in their TFRecord order. Only verified shards are
    read (see the module doc for ``check`` and ``allow_partial``)."""
    for shard in usable_shards(path, allow_partial=allow_partial, check=check):
        yield from _shard_scenarios(shard)


def read_tfrecord_scenarios(path: str | os.PathLike[str]) -> Iterator[Scenario]:
    """Yield the scenarios of a WOMD TFRecord file (plain or gzip), decoded with the fast path.

    Raises :class:`~womd_io.tfrecord.RecordError` (file, record index, byte offset) for bad
    framing or an undecodable record.
    """
    for rec in iter_records(path):
        try:
            yield decode_scenario(rec.payload)
        except DecodeError as exc:
            raise RecordError(path, rec.index, rec.offset, str(exc)) from None
