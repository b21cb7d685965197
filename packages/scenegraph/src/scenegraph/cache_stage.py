"""Remote sources and outputs of ``scenegraph build`` (fsspec URLs through :mod:`womd_io.storage`).

A build reads and writes local files only; URLs are handled at the two ends of a shard:

* **Sources**: each file of a remote source shard is downloaded once, in one sequential pass
  (``womd_io.storage.open_read``), into a local staging folder, its CRC-32C taken from the same
  bytes. A Parquet shard's files must then have the size and CRC-32C that womd_io's shard
  sidecar recorded when the build listed the sources (the sidecar comes along, so the staged
  copy is a womd_io dataset of one shard); a TFRecord's CRC-32C goes into the fingerprint. The
  graphs are built from the copy by the same code as for local files, so they have the same
  bytes. A file that disappeared, changed or cannot be reached is one line naming it.
* **Outputs**: a shard of a remote cache is written into a staging folder and uploaded as
  ``womd-io convert`` does: the old sidecar removed, the Arrow file uploaded, the sidecar last
  (the shard's commit record: each upload is whole or absent on object stores and
  ``memory://``, so a reader sees the old shard, no shard, or the new one).

Staging needs local disk for one source shard and one cache shard per worker (about 0.6 GB for
a 487-scene WOMD shard); it goes to the system's temporary folder (``TMPDIR``).
"""

from __future__ import annotations

import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from womd_io.errors import InputError, UserError
from womd_io.integrity import Crc32c
from womd_io.storage import (
    Location,
    join,
    open_read,
    parent_of,
    put_file,
    read_bytes,
    remove,
)

__all__ = [
    "rel_name",
    "gone",
    "download",
    "stage_sidecar",
    "stage_dir",
    "publish_shard",
]

_CHUNK = 1 << 22


def rel_name(f: Location, root: Location) -> str:
    """``f`` relative to ``root`` (both local paths or both URLs), ``/``-separated for URLs."""
    if isinstance(f, Path) and isinstance(root, Path):
        return str(f.relative_to(root))
    base = str(root).rstrip("/") + "/"
    if not str(f).startswith(base):
        raise ValueError(f"{f} is not under {root}")
    return str(f)[len(base) :]


def gone(f: Location, shard: str) -> InputError:
    """The error of a source file that disappeared after the build listed it."""
    return InputError(
        f"{f}: source shard {shard} is gone (deleted or moved while the build ran); restore it, "
        "or rerun `scenegraph build` to list the sources again"
    )


def download(url: str, dest: Path, shard: str) -> str:
    """Copy ``url`` to ``dest`` in one pass; returns the CRC-32C of the bytes. Any failure is
    an :class:`InputError` naming the file and the shard."""
    crc = Crc32c()
    dest.parent.mkdir(parents=True, exist_ok=True)
    try:
        with open_read(url) as src, open(dest, "wb") as out:
            for chunk in iter(lambda: src.read(_CHUNK), b""):
                crc.update(chunk)
                out.write(chunk)
    except FileNotFoundError:
        raise gone(url, shard) from None
    except UserError:
        raise
    except Exception as exc:  # the client's errors while streaming (a reset connection)
        line = " ".join(str(exc).split())[:300] or type(exc).__name__
        raise InputError(
            f"{url}: cannot read source shard {shard}: {line} (rerun to retry)"
        ) from None
    return crc.hexdigest()


def stage_sidecar(url: str, dest: Path, shard: str) -> None:
    """Copy a small file (a womd_io shard sidecar) next to the staged tables."""
    try:
        data = read_bytes(url)
    except FileNotFoundError:
        raise InputError(
            f"{url}: the sidecar of source shard {shard} is gone (reconverted or deleted while "
            "the build ran); rerun `scenegraph build`"
        ) from None
    dest.parent.mkdir(parents=True, exist_ok=True)
    dest.write_bytes(data)


@contextmanager
def stage_dir(prefix: str) -> Iterator[Path]:
    """A local staging folder, removed afterwards (whatever happens)."""
    with tempfile.TemporaryDirectory(prefix=prefix) as d:
        yield Path(d)


def publish_shard(staged_arrow: Path, staged_sidecar: Path, dest_arrow: Location) -> None:
    """Upload a staged cache shard: old sidecar removed, Arrow file, then the sidecar (commit)."""
    dest_sidecar = join(parent_of(dest_arrow), staged_sidecar.name)
    remove(dest_sidecar)  # readers must not pair the old sidecar with the new Arrow file
    put_file(staged_arrow, dest_arrow)
    put_file(staged_sidecar, dest_sidecar)
