"""``scenegraph verify``: check every byte and every scene of graph caches.

Per shard: the sealed sidecar, the Arrow file's size and streaming CRC-32C against it, the
footer, the schema, and the structural check of every scene (:func:`scenegraph.cache_checks.
check_scene`). Sources are not read. The cost per GB is measured in ``docs/formats.md``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

from womd_io.storage import Location, is_dir, is_file, join, list_names, location

from scenegraph.cache_checks import CacheError
from scenegraph.cache_schema import MANIFEST


@dataclass
class VerifyReport:
    """Outcome of :func:`verify_caches`: shards checked, bytes read, problems (one line each)."""

    caches: list[Location] = field(default_factory=list)
    shards: int = 0
    scenes: int = 0
    bytes: int = 0
    seconds: float = 0.0
    problems: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems

    def summary(self) -> str:
        gb = self.bytes / 1e9
        rate = f", {gb / self.seconds:.3f} GB/s" if self.seconds > 0 else ""
        state = "all intact" if self.ok else f"{len(self.problems)} problem(s)"
        return (
            f"verified {len(self.caches)} cache(s), {self.shards} shard(s), {self.scenes} scenes, "
            f"{self.bytes / 1e6:.1f} MB in {self.seconds:.2f} s{rate}: {state}"
        )


def cache_dirs(path: Location) -> list[Location]:
    """``path`` when it is a cache, else the caches directly under it (one per config)."""
    if is_file(join(path, MANIFEST)):
        return [path]
    if not is_dir(path):
        raise CacheError(f"{path}: no such folder")
    subs = [join(path, n) for n in sorted(list_names(path)) if is_file(join(path, n, MANIFEST))]
    if not subs:
        raise CacheError(f"{path}: no graph cache here (no {MANIFEST})")
    return subs


def _verify_shard(cache: Location, k: int, manifest: dict, report: VerifyReport) -> None:
    from scenegraph.cache import GraphCache, load_shard

    fname = manifest["shards"][k]
    side = load_shard(cache, fname, manifest, k, verify=True)
    graphs = GraphCache(cache, manifest, [side])
    for i in range(len(graphs)):
        graphs[i]  # noqa: B018 - reading runs the structural check
    report.scenes += len(graphs)
    report.bytes += int(side["file"]["bytes"])


def verify_caches(path: str | Path) -> VerifyReport:
    """Check every shard of the cache(s) at ``path`` (a local path or a URL); problems are
    collected, not raised."""
    from scenegraph.cache import read_manifest

    report = VerifyReport()
    t0 = time.perf_counter()
    for cache in cache_dirs(location(path)):
        report.caches.append(cache)
        try:
            manifest = read_manifest(cache)
        except CacheError as exc:
            report.problems.append(str(exc))
            continue
        for k in range(len(manifest["shards"])):
            report.shards += 1
            try:
                _verify_shard(cache, k, manifest, report)
            except CacheError as exc:
                report.problems.append(str(exc))
    report.seconds = time.perf_counter() - t0
    return report


__all__ = ["VerifyReport", "cache_dirs", "verify_caches"]
