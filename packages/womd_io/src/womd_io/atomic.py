"""Atomic file output: write under a temporary name beside the target, then rename.

Every artifact of the project (Parquet shards, manifests, graph caches, predictions,
submissions, figures, metric logs, benchmark results) is written through these helpers:
:func:`atomic_path` for a writer that wants a path (pyarrow, numpy, matplotlib, torch),
:func:`atomic_write_bytes` / :func:`atomic_write_text` for whole contents,
:func:`atomic_append_text` for a line added to a small log and :func:`atomic_copy` for a file
finished elsewhere. A crash or an error never leaves a half-written file under the final
name: either the old file (or none) or the complete new one.
"""

from __future__ import annotations

import os
import shutil
import socket
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

__all__ = [
    "temp_name",
    "atomic_path",
    "atomic_write_bytes",
    "atomic_write_text",
    "atomic_append_text",
    "atomic_copy",
]


def temp_name(final_name: str) -> str:
    """``.<final_name>.tmp-<host>-<pid>-``: the prefix of a temp file for ``final_name``."""
    host = socket.gethostname().replace("-", "_").replace(".", "_") or "host"
    return f".{final_name}.tmp-{host}-{os.getpid()}-"


def _usual_mode() -> int:
    # mkstemp creates files 0600; published files get 0666 less the umask like open() would.
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


@contextmanager
def atomic_path(path: str | os.PathLike[str], suffix: str = ".tmp") -> Iterator[Path]:
    """Yield a temporary path next to ``path``; on success rename it onto ``path``.

    The caller writes the complete file to the yielded path (by any library: pyarrow, numpy,
    matplotlib, torch). When the block raises, the temporary file is removed and ``path`` is
    left as it was. ``suffix`` keeps the extension some writers insist on (``".png"``).
    """
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    # the temp name carries host and pid, so cleanup can tell a dead writer's leftovers
    # (womd_io.integrity.remove_dead_temps) from a live job's file in the same folder
    fd, name = tempfile.mkstemp(prefix=temp_name(target.name), suffix=suffix, dir=target.parent)
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        os.chmod(tmp, _usual_mode())
        os.replace(tmp, target)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes, *, fsync: bool = True) -> Path:
    """Write ``data`` to ``path`` atomically; ``fsync`` flushes it to disk before the rename."""
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        fh.write(data)
        if fsync:
            fh.flush()
            os.fsync(fh.fileno())
    return Path(path)


def atomic_write_text(path: str | os.PathLike[str], text: str, *, fsync: bool = True) -> Path:
    """Write UTF-8 ``text`` to ``path`` atomically."""
    return atomic_write_bytes(path, text.encode("utf-8"), fsync=fsync)


def atomic_append_text(path: str | os.PathLike[str], text: str, *, fsync: bool = True) -> Path:
    """Append ``text`` to ``path`` atomically: the old content plus ``text`` is written under a
    temporary name and renamed, so a reader sees the file with or without the new line, never
    half of it. Meant for small logs (one JSON line per epoch); one writer at a time."""
    target = Path(path)
    old = target.read_bytes() if target.exists() else b""
    return atomic_write_bytes(target, old + text.encode("utf-8"), fsync=fsync)


def atomic_copy(source: str | os.PathLike[str], path: str | os.PathLike[str]) -> Path:
    """Copy the complete file ``source`` to ``path`` atomically (also across file systems,
    where a plain rename cannot)."""
    with atomic_path(path) as tmp:
        shutil.copyfile(source, tmp)
    return Path(path)
