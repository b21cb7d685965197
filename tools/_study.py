"""Helpers shared by the accuracy studies (tools/ablation_study.py, tools/interaction_study.py):
their results JSON, written atomically and resumable, and the cells of their Markdown tables."""

from __future__ import annotations

import fcntl
import json
import math
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
from womd_io import atomic_write_text


def _json_default(v: Any) -> Any:
    if isinstance(v, np.generic):
        return v.item()
    raise TypeError(f"not JSON serialisable: {type(v)}")


@contextmanager
def _folder_lock(folder: Path) -> Iterator[None]:
    """An exclusive ``flock`` on ``folder`` itself (no lock file to leave behind)."""
    fd = os.open(folder, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # closing releases the lock


def save_json(path: Path, data: dict[str, Any], merge: tuple[str, ...] = ()) -> None:
    """``data`` as sorted, indented JSON (numpy scalars as numbers), replacing ``path`` whole.

    ``merge`` names keyed collections (e.g. ``("runs",)``) that several studies may fill in one
    file at once: under a lock on the folder, the entries another writer saved since ``data``
    was read are added to ``data`` (in place; ``data``'s own entries win) before the write, so
    no finished run is lost. Only when both have the same ``setup``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with _folder_lock(path.parent):
        if merge and path.exists():
            disk = json.loads(path.read_text())
            if disk.get("setup") == data.get("setup"):
                for key in merge:
                    data[key] = {**disk.get(key, {}), **data.get(key, {})}
        text = json.dumps(data, indent=1, sort_keys=True, default=_json_default) + "\n"
        atomic_write_text(path, text, fsync=False)


def read_json(path: Path, what: str) -> dict[str, Any]:
    """A results JSON as a dict; a file that cannot be read or is not a JSON object is one line
    (``SystemExit``) naming ``what`` (the option) and the file."""
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise SystemExit(f"{what}: cannot read {path} as a study JSON: {exc}") from None
    if not isinstance(data, dict):
        raise SystemExit(f"{what}: {path} is not a study JSON (not a JSON object)")
    return data


def mean_std(values: list[float | None]) -> str:
    """A table cell: ``mean ± sample std`` of the finite ``values`` (``-`` when none, the value
    alone when one), three decimals."""
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], dtype=np.float64)
    if v.size == 0:
        return "-"
    if v.size == 1:
        return f"{v[0]:.3f}"
    return f"{v.mean():.3f} ± {v.std(ddof=1):.3f}"


def setup_lines(data: dict[str, Any]) -> list[str]:
    """The closing ``Setup: key value, ...`` line of a study's tables (none without a setup)."""
    setup = data.get("setup", {})
    return ["Setup: " + ", ".join(f"{k} {v}" for k, v in setup.items())] if setup else []
