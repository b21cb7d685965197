"""Helpers of the build tests on remote storage and on Ray: the graph config they use and
the bytes of a cache, local or at a URL."""

from __future__ import annotations

from pathlib import Path

import fsspec
from scenegraph.config import GraphConfig

#: the graph config of the remote and Ray build tests (and of the ``local_cache`` fixture)
BUILD_CFG = GraphConfig(radius=8.0, strategy="OF")


def arrow_bytes(cache: str | Path) -> dict[str, bytes]:
    """``{shard file: bytes}`` of a cache directory, local or a URL."""
    fs, base = fsspec.core.url_to_fs(str(cache))
    return {
        p.rsplit("/", 1)[-1]: fs.cat_file(p)
        for p in sorted(fs.ls(base, detail=False))
        if p.endswith(".arrow")
    }


def tree(root: Path) -> dict[str, bytes]:
    """Every file under a local ``root`` (temporary files included) with its bytes."""
    return {
        str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()
    }
