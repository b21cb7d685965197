"""Fixtures shared by the scenegraph build tests on remote storage and on Ray."""

from __future__ import annotations

from pathlib import Path

import pytest
from scenegraph.cache import build_cache
from sg_build import BUILD_CFG
from sg_scenes import random_scenario
from womd_io.codec import encode_scenario
from womd_io.tfrecord import write_records


@pytest.fixture(scope="session")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A womd_io Parquet dataset of two shards (3 + 2 random scenes)."""
    from womd_io.convert import convert

    d = tmp_path_factory.mktemp("sg_dataset")
    scenes = [random_scenario(s, num_lanes=15, num_agents=10) for s in range(5)]
    write_records(d / "a.tfrecord", [encode_scenario(s) for s in scenes[:3]])
    write_records(d / "b.tfrecord", [encode_scenario(s) for s in scenes[3:]])
    assert convert([d / "a.tfrecord", d / "b.tfrecord"], d / "pq", progress=False).exit_code == 0
    return d / "pq"


@pytest.fixture(scope="session")
def local_cache(dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The cache of :func:`dataset` built by the local engine in this process."""
    return build_cache(dataset, tmp_path_factory.mktemp("sg_local_cache") / "graphs", BUILD_CFG)
