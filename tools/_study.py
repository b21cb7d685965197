"""Helpers shared by the accuracy studies (tools/ablation_study.py, tools/interaction_study.py):
their results JSON, written atomically and resumable, and the cells of their Markdown tables."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
from womd_io import atomic_write_text


def _json_default(v: Any) -> Any:
    if isinstance(v, np.generic):
        return v.item()
    raise TypeError(f"not JSON serialisable: {type(v)}")


def save_json(path: Path, data: dict[str, Any]) -> None:
    """``data`` as sorted, indented JSON (numpy scalars as numbers), replacing ``path`` whole."""
    text = json.dumps(data, indent=1, sort_keys=True, default=_json_default) + "\n"
    atomic_write_text(path, text, fsync=False)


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
