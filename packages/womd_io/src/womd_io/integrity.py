"""Artifact integrity: streaming CRC-32C, per-artifact sidecars, and temp files that name their writer.

Shared by ``womd-io convert`` (Parquet tables) and ``scenegraph build`` (Arrow cache shards):

- :func:`crc32c_file` / :class:`Crc32c`: the content checksum of a file, as 8 hex digits. CRC-32C is
  hardware-accelerated (about 0.1 ms per MB here) and detects rot and truncation; it is not a
  security measure.
- :func:`file_record` / :func:`check_file`: the ``{"file", "bytes", "crc32c"}`` entry a sidecar keeps
  for each artifact file, and its verification.
- :func:`source_fingerprint` / :func:`source_change`: the one fingerprint of a *source* file, an
  input that an artifact was derived from (a TFRecord shard converted to Parquet, a Parquet
  table built into a graph cache): ``{"size", "mtime_ns", "crc32c"}`` for a local file,
  ``{"size", "version", "crc32c"}`` for a remote one. Size and ``mtime_ns`` / ``version`` are
  the cheap test; the CRC-32C of every byte decides when they disagree (a copy, a touch). A
  configuration digest (``GraphConfig.config_hash``, ``SynthConfig.config_hash``: SHA-256 of
  canonical JSON) names a configuration, not a file, and is not a source fingerprint; an
  artifact's own ``{"file", "bytes", "crc32c"}`` record (:func:`file_record`) checks our
  outputs, not our inputs.
- :func:`read_json` / :func:`write_json`: sidecars and manifests, read with errors naming the path,
  written atomically.
- :func:`temp_name` / :func:`remove_dead_temps`: a temporary file's name carries the writer's host
  and pid, so cleanup removes only temps whose writer is provably dead (same host, pid gone) or
  that are older than ``max_age_s`` (another host's, which we cannot probe).
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import crc32c as _crc32c

from womd_io.atomic import temp_name
from womd_io.errors import IntegrityError
from womd_io.storage import (
    Location,
    location,
    name_of,
    open_read,
    read_bytes,
    size_of,
    version_of,
    write_bytes,
)

__all__ = [
    "Crc32c",
    "crc32c_file",
    "file_record",
    "check_file",
    "source_fingerprint",
    "source_change",
    "read_json",
    "write_json",
    "TempOwner",
    "temp_name",
    "temp_owner",
    "remove_dead_temps",
    "TEMP_MAX_AGE_S",
]

_CHUNK = 1 << 22
#: temps of another host (or of a live pid reused long after) older than this count as expired
TEMP_MAX_AGE_S = 24 * 3600.0
_TEMP_TAG = ".tmp-"


class Crc32c:
    """An incremental CRC-32C: ``update(bytes)`` as data streams by, ``hexdigest()`` at the end."""

    __slots__ = ("value", "nbytes")

    def __init__(self) -> None:
        self.value = 0
        self.nbytes = 0

    def update(self, data: bytes | bytearray | memoryview) -> None:
        self.value = _crc32c.crc32c(data, self.value)
        self.nbytes += len(data)

    def hexdigest(self) -> str:
        return f"{self.value:08x}"


def crc32c_file(path: str | os.PathLike[str]) -> str:
    """CRC-32C of a whole file (local path or URL) as 8 hex digits, read in 4 MiB chunks."""
    crc = Crc32c()
    with open_read(location(path)) as fh:
        for chunk in iter(lambda: fh.read(_CHUNK), b""):
            crc.update(chunk)
    return crc.hexdigest()


def file_record(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The sidecar entry of one artifact file: ``{"file": name, "bytes": size, "crc32c": hex}``."""
    p = location(path)
    return {"file": name_of(p), "bytes": size_of(p), "crc32c": crc32c_file(p)}


def check_file(path: str | os.PathLike[str], record: dict[str, Any], *, full: bool = True) -> None:
    """Raise :class:`IntegrityError` naming ``path`` unless it matches its sidecar ``record``.

    ``full=False`` checks existence and size only (cheap); ``full=True`` also the CRC-32C.
    """
    p = location(path)
    try:
        size = size_of(p)
    except FileNotFoundError:
        raise IntegrityError(f"{p}: missing (its sidecar lists it)") from None
    if size != record.get("bytes"):
        raise IntegrityError(f"{p}: {size} bytes, its sidecar records {record.get('bytes')}")
    if full:
        crc = crc32c_file(p)
        if crc != record.get("crc32c"):
            raise IntegrityError(
                f"{p}: CRC-32C {crc} differs from its sidecar's {record.get('crc32c')} (corrupt)"
            )


def source_fingerprint(
    path: str | os.PathLike[str],
    with_hash: bool = True,
    *,
    version: dict[str, Any] | None = None,
    crc32c: str | None = None,
    recorded: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The fingerprint of a source file (local path or URL): ``{"size", "mtime_ns"}`` or
    ``{"size", "version"}`` (:func:`womd_io.storage.version_of`), with its ``crc32c`` when
    ``with_hash``.

    Nothing is read twice: ``version`` is a ``version_of(path)`` taken already (before a
    reading pass), ``crc32c`` the CRC-32C computed from that pass, and ``recorded`` the file's
    ``{"bytes", "crc32c"}`` artifact record (a womd_io shard sidecar), whose CRC-32C is taken
    when its size agrees.
    """
    p = location(path)
    out = dict(version) if version is not None else version_of(p)
    if not with_hash:
        return out
    if crc32c is None and recorded is not None and recorded.get("bytes") == out["size"]:
        crc32c = recorded["crc32c"]
    out["crc32c"] = crc32c if crc32c is not None else crc32c_file(p)
    return out


def source_change(
    path: str | os.PathLike[str],
    recorded: dict[str, Any],
    *,
    trust_stat: bool = True,
    artifact: str = "its artifact",
) -> str | None:
    """``None`` when ``path`` still has the content its :func:`source_fingerprint`
    ``recorded``, else one line saying how it changed.

    Same size and ``mtime_ns`` / ``version``: unchanged without reading it (unless
    ``trust_stat=False``, e.g. for a file at another path); same size only: the CRC-32C of
    its bytes decides. Raises ``OSError`` (``FileNotFoundError``) when it cannot be read.
    """
    p = location(path)
    cur = version_of(p)
    if "size" not in recorded:  # e.g. a cache that recorded {"bytes", "mtime_ns"} before
        return f"source file {p} has a fingerprint of an older format; rebuild {artifact}"
    if cur["size"] != recorded.get("size"):
        return f"source file {p} changed size ({recorded.get('size')} -> {cur['size']} bytes)"
    if trust_stat and all(recorded.get(k) == v for k, v in cur.items()):
        return None
    if recorded.get("crc32c") is not None and crc32c_file(p) == recorded["crc32c"]:
        return None
    return f"source file {p} was modified after {artifact} was built"


def read_json(path: str | os.PathLike[str]) -> Any:
    """Parse a JSON sidecar or manifest; a broken one raises :class:`IntegrityError` naming it."""
    p = location(path)
    try:
        return json.loads(read_bytes(p))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise IntegrityError(f"{p}: not valid JSON ({exc})") from None


def write_json(path: str | os.PathLike[str], obj: Any) -> Location:
    """Write ``obj`` as indented, key-sorted JSON atomically (stable bytes for equal content;
    a remote ``path`` is one object upload, see :mod:`womd_io.storage`)."""
    text = json.dumps(obj, indent=1, sort_keys=True) + "\n"
    return write_bytes(location(path), text.encode("utf-8"))


@dataclass(frozen=True)
class TempOwner:
    """Who wrote a temporary file: host name and process id (parsed from its name)."""

    host: str
    pid: int


def _host() -> str:
    return temp_name("x").rsplit(_TEMP_TAG, 1)[1].split("-")[0]


def temp_owner(name: str) -> TempOwner | None:
    """The writer recorded in a temp file's name, or ``None`` if it is not one of ours."""
    if not name.startswith(".") or _TEMP_TAG not in name:
        return None
    tail = name.rsplit(_TEMP_TAG, 1)[1].split("-")
    if len(tail) < 2 or not tail[1].isdigit():
        return None
    return TempOwner(host=tail[0], pid=int(tail[1]))


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return not _is_zombie(pid)


_PF_EXITING = 0x4  # Linux task flag: the process is in exit() and can write nothing more


def _is_zombie(pid: int) -> bool:
    """A process that exited but was not reaped yet, or is exiting (killed, its memory still
    being torn down: a parent such as Ray's raylet already sees its sockets closed); Linux
    ``/proc``, elsewhere: no."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    fields = stat.rsplit(")", 1)[-1].split()  # state, ppid, pgrp, session, tty, tpgid, flags
    if fields[:1] in (["Z"], ["X"]):
        return True
    return len(fields) > 6 and fields[6].isdigit() and bool(int(fields[6]) & _PF_EXITING)


def _is_dead(path: Path, owner: TempOwner, max_age_s: float, now: float) -> bool:
    if owner.host == _host() and not _pid_alive(owner.pid):
        return True
    try:
        age = now - path.stat().st_mtime
    except FileNotFoundError:
        return False
    return age > max_age_s


def remove_dead_temps(
    folders: Iterable[str | os.PathLike[str]], *, max_age_s: float = TEMP_MAX_AGE_S
) -> list[Path]:
    """Remove our temp files in ``folders`` whose writer is dead or that expired; return them.

    A temp of a live process on this host, or of another host younger than ``max_age_s``, is
    kept: it may belong to a job writing into the same output right now.
    """
    removed: list[Path] = []
    now = time.time()
    for folder in folders:
        d = Path(folder)
        if not d.is_dir():
            continue
        for p in d.iterdir():
            owner = temp_owner(p.name)
            if owner is not None and _is_dead(p, owner, max_age_s, now):
                p.unlink(missing_ok=True)
                removed.append(p)
    return removed
