"""Where inputs and outputs live: a local path, or an fsspec URL (``gs://``, ``s3://``, ``https://``, ``memory://``).

A location is a :class:`~pathlib.Path` for local files (``file://`` URLs become one, so they
take the same fast code path as plain paths) and a ``str`` for every other URL, kept as a
string end to end (``pathlib`` would turn ``gs://b/x`` into ``gs:/b/x``). The functions here
do one file-system operation on either kind; local paths use :mod:`os` and
:mod:`womd_io.atomic` exactly as before, URLs go through :mod:`fsspec`.

Failures of a remote operation are one line naming the URL: a missing object is a
:class:`FileNotFoundError`, an unreachable host or refused credentials an :class:`InputError`
when reading and an :class:`OutputError` when writing, a protocol whose package is not
installed an :class:`InputError` naming the womd-io extra that brings it.

What is atomic where (``docs/formats.md``, "Remote storage"): a local write goes to a temp
file that is renamed into place; a remote write is one object upload (``pipe``/``put``), which
object stores (GCS, S3) and ``memory://`` make visible whole or not at all.
"""

from __future__ import annotations

import os
import re
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any, TypeVar

from womd_io.atomic import atomic_copy, atomic_write_bytes
from womd_io.errors import InputError, OutputError, UserError

__all__ = [
    "Location",
    "location",
    "is_remote",
    "join",
    "name_of",
    "parent_of",
    "canonical",
    "filesystem",
    "read_bytes",
    "write_bytes",
    "put_file",
    "remove",
    "size_of",
    "version_of",
    "exists",
    "is_dir",
    "is_file",
    "list_names",
    "open_read",
    "shares_memory",
    "EXTRAS",
    "glob",
    "has_magic",
    "make_dirs",
    "open_random",
    "protocol",
]

#: a local path, or a URL string of another file system
Location = Path | str
_URL = re.compile(r"^([a-zA-Z][a-zA-Z0-9+.-]*)://")
#: protocol -> (package that implements it, womd-io extra that installs the package)
EXTRAS: dict[str, tuple[str, str]] = {
    "gs": ("gcsfs", "gcs"),
    "gcs": ("gcsfs", "gcs"),
    "s3": ("s3fs", "s3"),
    "s3a": ("s3fs", "s3"),
    "http": ("aiohttp", "http"),
    "https": ("aiohttp", "http"),
}
_T = TypeVar("_T")


def location(x: str | os.PathLike[str]) -> Location:
    """``x`` as a location: a ``Path`` for local paths and ``file://`` URLs, else the URL."""
    if isinstance(x, os.PathLike):
        return Path(x)
    m = _URL.match(x)
    if m is None:
        return Path(x)
    if m.group(1).lower() == "file":
        return Path(x[len(m.group(0)) :] or "/")
    return x


def is_remote(loc: Location) -> bool:
    return isinstance(loc, str)


def protocol(url: str) -> str:
    m = _URL.match(url)
    return m.group(1).lower() if m else "file"


def join(loc: Location, *parts: str) -> Location:
    if isinstance(loc, Path):
        return loc.joinpath(*parts)
    return "/".join([loc.rstrip("/"), *parts])


def name_of(loc: Location) -> str:
    return loc.name if isinstance(loc, Path) else loc.rstrip("/").rsplit("/", 1)[-1]


def parent_of(loc: Location) -> Location:
    return loc.parent if isinstance(loc, Path) else loc.rstrip("/").rsplit("/", 1)[0]


def canonical(loc: Location) -> str:
    """The identity of a source recorded in sidecars: the resolved path, or the URL."""
    return str(loc.resolve()) if isinstance(loc, Path) else loc.rstrip("/")


def shares_memory(loc: Location) -> bool:
    """``memory://`` lives in one process: worker processes would not see it."""
    return isinstance(loc, str) and protocol(loc) == "memory"


def filesystem(url: str) -> tuple[Any, str]:
    """``(fsspec file system, path inside it)`` of ``url``; a missing package is one line
    naming the extra to install."""
    import fsspec.core

    try:
        return fsspec.core.url_to_fs(url)
    except ImportError:
        pkg, extra = EXTRAS.get(protocol(url), ("a package for this protocol", ""))
        how = f"pip install 'womd-io[{extra}]'" if extra else "see fsspec's list of implementations"
        raise InputError(f"{url}: the {protocol(url)}:// protocol needs {pkg} ({how})") from None
    except ValueError as exc:  # an unknown protocol
        raise InputError(f"{url}: {exc}") from None


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text[:300]


def _remote(url: str, write: bool, op: Callable[[Any, str], _T]) -> _T:
    """Run ``op(fs, path)``; its failures become one line naming ``url``."""
    fs, path = filesystem(url)
    try:
        return op(fs, path)
    except UserError:
        raise
    except FileNotFoundError:
        raise FileNotFoundError(2, "not found (or not reachable)", url) from None
    except Exception as exc:  # network, credentials, the service: all name the URL
        what = "cannot write" if write else "cannot read"
        line = f"{url}: {what}: {_one_line(exc)} ({_what_to_do(url, exc)})"
        raise (OutputError(line) if write else InputError(line)) from None


#: exception class names of missing or refused credentials (botocore, google-auth)
_AUTH_ERRORS = {
    "NoCredentialsError",
    "PartialCredentialsError",
    "CredentialRetrievalError",
    "DefaultCredentialsError",
    "RefreshError",
}
_AUTH_HINTS = {
    "s3": "set AWS_ACCESS_KEY_ID and AWS_SECRET_ACCESS_KEY, or AWS_PROFILE, for this bucket",
    "gs": "run `gcloud auth application-default login` or set GOOGLE_APPLICATION_CREDENTIALS "
    "(the WOMD bucket also needs the dataset license accepted by that account)",
}


def _what_to_do(url: str, exc: BaseException) -> str:
    """The hint of a failed remote operation: credentials when they were missing or refused."""
    text = str(exc)
    auth = type(exc).__name__ in _AUTH_ERRORS or isinstance(exc, PermissionError)
    if auth or any(k in text for k in ("AccessDenied", "Forbidden", "403")):
        proto = {"s3a": "s3", "gcs": "gs"}.get(protocol(url), protocol(url))
        how = _AUTH_HINTS.get(proto, "check the credentials for this URL")
        return f"credentials missing or refused: {how}"
    return "check the URL, the network and credentials"


def read_bytes(loc: Location) -> bytes:
    if isinstance(loc, Path):
        return loc.read_bytes()
    return _remote(loc, False, lambda fs, p: fs.cat_file(p))


def write_bytes(loc: Location, data: bytes) -> Location:
    """Write a whole file: atomically renamed locally, one object upload remotely."""
    if isinstance(loc, Path):
        return atomic_write_bytes(loc, data)
    _remote(loc, True, lambda fs, p: fs.pipe_file(p, data))
    return loc


def put_file(local: Path, loc: Location) -> None:
    """Upload (or, locally, copy atomically) a finished local file to ``loc``."""
    if isinstance(loc, Path):
        atomic_copy(local, loc)
        return
    _remote(loc, True, lambda fs, p: fs.put_file(str(local), p))


def remove(loc: Location) -> None:
    """Remove a file if it exists."""
    if isinstance(loc, Path):
        loc.unlink(missing_ok=True)
        return

    def rm(fs: Any, p: str) -> None:
        if fs.exists(p):
            fs.rm_file(p)

    _remote(loc, True, rm)


def size_of(loc: Location) -> int:
    if isinstance(loc, Path):
        return loc.stat().st_size
    return _remote(loc, False, lambda fs, p: _known_size(loc, fs.size(p)))


def _known_size(url: str, size: int | None) -> int:
    if size is None:  # an HTTP server that sends no Content-Length
        raise InputError(f"{url}: the server reports no size; download the file and use the copy")
    return int(size)


def version_of(loc: Location) -> dict[str, Any]:
    """``{"size", "mtime_ns"}`` of a local file, ``{"size", "version"}`` of a remote one
    (``version``: fsspec's ``ukey``, the ETag or generation where the store has one)."""
    if isinstance(loc, Path):
        st = loc.stat()
        return {"size": st.st_size, "mtime_ns": st.st_mtime_ns}

    def info(fs: Any, p: str) -> dict[str, Any]:
        return {"size": _known_size(loc, fs.size(p)), "version": str(fs.ukey(p))}

    return _remote(loc, False, info)


def _is_http(url: str) -> bool:
    return protocol(url) in ("http", "https")


def exists(loc: Location) -> bool:
    """Whether ``loc`` is a file or a folder."""
    if isinstance(loc, Path):
        return loc.exists()
    return is_file(loc) or is_dir(loc)


def is_dir(loc: Location) -> bool:
    """Whether ``loc`` is a folder. HTTP has none: a URL ending in ``/`` is taken for a
    listing page (fsspec's test would download the URL to look for links)."""
    if isinstance(loc, Path):
        return loc.is_dir()
    if _is_http(loc):
        return loc.endswith("/")
    return bool(_remote(loc, False, lambda fs, p: fs.isdir(p)))


def is_file(loc: Location) -> bool:
    """Whether ``loc`` is a file (over HTTP: a HEAD request, never a GET)."""
    if isinstance(loc, Path):
        return loc.is_file()
    if _is_http(loc):
        try:
            return _remote(loc, False, lambda fs, p: fs.info(p).get("type") == "file")
        except (FileNotFoundError, InputError):
            return False
    return bool(_remote(loc, False, lambda fs, p: fs.isfile(p)))


def list_names(loc: Location) -> list[str]:
    """Names of the entries of folder ``loc`` (empty when it does not exist)."""
    if isinstance(loc, Path):
        return [p.name for p in loc.iterdir()] if loc.is_dir() else []

    def ls(fs: Any, p: str) -> list[str]:
        if not fs.isdir(p):
            return []
        return [e.rstrip("/").rsplit("/", 1)[-1] for e in fs.ls(p, detail=False)]

    return _remote(loc, False, ls)


def open_read(loc: Location) -> IO[bytes]:
    """A binary file object for one sequential pass (remote: streamed, read ahead in 4 MiB
    blocks; HTTP without range requests)."""
    if isinstance(loc, Path):
        return open(loc, "rb")  # noqa: SIM115 - the caller closes it
    kw: dict[str, Any] = {"block_size": 0} if protocol(loc) in ("http", "https") else {}
    if protocol(loc) in ("gs", "gcs", "s3", "s3a"):
        kw = {"block_size": 1 << 22, "cache_type": "readahead"}
    return _remote(loc, False, lambda fs, p: fs.open(p, "rb", **kw))


def open_random(loc: Location) -> IO[bytes]:
    """A seekable binary file object (for Parquet footers and row groups)."""
    if isinstance(loc, Path):
        return open(loc, "rb")  # noqa: SIM115 - the caller closes it
    return _remote(loc, False, lambda fs, p: fs.open(p, "rb"))


def make_dirs(loc: Location) -> None:
    """Create folder ``loc`` and its parents (object stores have no folders: nothing to do)."""
    if isinstance(loc, Path):
        loc.mkdir(parents=True, exist_ok=True)
        return
    _remote(loc, True, lambda fs, p: fs.makedirs(p, exist_ok=True))


def glob(pattern: str) -> list[Location]:
    """The files matching a remote ``pattern`` (``gs://b/training.tfrecord-*``), sorted, as URLs."""
    return _remote(
        pattern, False, lambda fs, p: [fs.unstrip_protocol(m) for m in sorted(fs.glob(p))]
    )


def has_magic(url: str) -> bool:
    """Whether ``url`` is a glob pattern (``*``, ``?`` or ``[``)."""
    return any(c in url for c in "*?[")
