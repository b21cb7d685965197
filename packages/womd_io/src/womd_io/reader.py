"""Reading scenarios back: from the Parquet dataset of ``womd-io convert`` or from TFRecords."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import pyarrow.parquet as pq

from womd_io.codec import DecodeError, decode_scenario
from womd_io.scenario import Scenario
from womd_io.tables import TABLE_NAMES, scenarios_from_tables
from womd_io.tfrecord import RecordError, iter_records

__all__ = ["read_scenarios", "read_tfrecord_scenarios", "dataset_shards"]


def dataset_shards(path: str | os.PathLike[str]) -> list[dict[str, Path]]:
    """The shards of a converted dataset as ``{table: parquet file}`` dicts, sorted by name.

    ``path`` is the dataset folder (holding ``scenarios/``, ``tracks/``, ...) or one Parquet
    file of any of its tables (its sibling files of the other tables are used).
    """
    p = Path(path)
    if p.is_file():
        if p.parent.name not in TABLE_NAMES:
            raise ValueError(f"{p}: not inside a womd_io table folder ({', '.join(TABLE_NAMES)}/)")
        root, names = p.parent.parent, [p.name]
    elif p.is_dir():
        root = p
        if not (root / "scenarios").is_dir():
            raise ValueError(f"{p}: not a womd_io Parquet dataset (no scenarios/ folder)")
        names = sorted(
            q.name for q in (root / "scenarios").glob("*.parquet") if not q.name.startswith(".")
        )
    else:
        raise FileNotFoundError(f"{p}: no such file or folder")
    out = []
    for n in names:
        files = {t: root / t / n for t in TABLE_NAMES}
        missing = [str(f) for f in files.values() if not f.is_file()]
        if missing:
            raise ValueError(f"{root}: shard {n} lacks {', '.join(missing)}")
        out.append(files)
    return out


def read_scenarios(path: str | os.PathLike[str]) -> Iterator[Scenario]:
    """Yield every :class:`Scenario` of a converted Parquet dataset (folder or one file),
    shard by shard in name order, scenarios in their TFRecord order."""
    for files in dataset_shards(path):
        pfs = {t: pq.ParquetFile(f) for t, f in files.items()}
        groups = {pf.metadata.num_row_groups for pf in pfs.values()}
        try:
            if len(groups) == 1:
                # files written by convert: row group i of every table holds the same batch
                for i in range(groups.pop()):
                    yield from scenarios_from_tables(
                        {t: pf.read_row_group(i) for t, pf in pfs.items()}
                    )
            else:
                yield from scenarios_from_tables({t: pf.read() for t, pf in pfs.items()})
        except ValueError as exc:
            raise ValueError(f"{files['scenarios']}: {exc}") from None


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
