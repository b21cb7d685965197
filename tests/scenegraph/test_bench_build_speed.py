"""tools/bench_build_speed.py runs the code it names: the exported ref's sources, not this
checkout's, and both write the same cache bytes."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "tools"))

import bench_build_speed as bbs  # noqa: E402
from sg_scenes import random_scenario  # noqa: E402
from womd_io.codec import encode_scenario  # noqa: E402
from womd_io.convert import convert  # noqa: E402
from womd_io.tfrecord import write_records  # noqa: E402


@pytest.mark.slow
def test_child_runs_the_exported_sources(tmp_path: Path) -> None:
    try:
        head = bbs.export_ref("HEAD", tmp_path / "head")
    except subprocess.CalledProcessError as exc:  # not a git checkout (e.g. an sdist)
        pytest.skip(f"git archive failed: {exc.stderr!r}")
    write_records(tmp_path / "s.tfrecord", [encode_scenario(random_scenario(0, 12, 6))])
    convert([tmp_path / "s.tfrecord"], tmp_path / "pq", progress=False)
    exported = bbs.child_run(head, tmp_path / "pq", tmp_path / "a")
    here = bbs.child_run(bbs.REPO, tmp_path / "pq", tmp_path / "b")
    assert exported["module"].startswith(str(head / "packages" / "scenegraph" / "src"))
    assert here["module"].startswith(str(bbs.REPO / "packages" / "scenegraph" / "src"))
    assert exported["sha256"] == here["sha256"] and len(here["sha256"]) == 1
    assert 0 < here["cpu_s"] < here["whole_cpu_s"] + here["cpu_s"]


@pytest.mark.slow
def test_own_parquet_is_written_by_each_versions_womd_io(tmp_path: Path) -> None:
    """``--own-parquet``: ``convert_with`` converts with the named sources (zstd files at
    9b7989a, before the LZ4 writer; LZ4 files from this checkout)."""
    import pyarrow.parquet as pq

    try:
        old = bbs.export_ref("9b7989a", tmp_path / "old")
    except subprocess.CalledProcessError as exc:  # shallow clone or not a git checkout
        pytest.skip(f"git archive 9b7989a failed: {exc.stderr!r}")
    shard = tmp_path / "s.tfrecord"
    write_records(shard, [encode_scenario(random_scenario(0, 12, 6))])
    codecs = {}
    for name, root in (("old", old), ("here", bbs.REPO)):
        out = bbs.convert_with(root, shard, tmp_path / f"pq-{name}")
        tracks = next((out / "tracks").glob("*.parquet"))
        codecs[name] = pq.ParquetFile(tracks).metadata.row_group(0).column(9).compression
    assert codecs == {"old": "ZSTD", "here": "LZ4"}
