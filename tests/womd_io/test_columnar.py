"""womd_io.columnar: per-scene numpy views give the scenarios read_scenarios gives."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
from womd_helpers import assert_scenarios_equal
from womd_io import read_scenarios
from womd_io.codec import encode_scenario
from womd_io.columnar import iter_scene_columns, read_scene_columns
from womd_io.convert import convert
from womd_io.synthetic import generate_scenario
from womd_io.tables import scenarios_to_tables
from womd_io.tfrecord import write_records


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One shard of 3 synthetic WOMD-sized scenes, in row groups of 2 (so 2 row groups)."""
    d = tmp_path_factory.mktemp("columnar")
    write_records(
        d / "s.tfrecord", [encode_scenario(generate_scenario(0, index=i)) for i in range(3)]
    )
    convert([d / "s.tfrecord"], d / "pq", batch_size=2, progress=False)
    return d / "pq"


def test_scene_columns_match_read_scenarios(dataset: Path) -> None:
    want = list(read_scenarios(dataset))
    got = list(read_scene_columns(dataset))
    assert [c.scenario_id for c in got] == [s.scenario_id for s in want]
    assert len(got) == 3
    for c, s in zip(got, want, strict=True):
        assert_scenarios_equal(c.to_scenario(), s)


def test_real_scene_columns_match(womd_sample_path: Path, tmp_path: Path) -> None:
    convert([womd_sample_path], tmp_path / "pq", progress=False)
    (want,) = list(read_scenarios(tmp_path / "pq"))
    (got,) = list(read_scene_columns(tmp_path / "pq"))
    assert_scenarios_equal(got.to_scenario(), want)


def test_inconsistent_tables_name_the_table() -> None:
    scenes = [generate_scenario(1, index=i) for i in range(2)]
    tables = scenarios_to_tables(scenes)
    tr = tables["tracks"]
    bad = dict(tables, tracks=tr.slice(0, tr.num_rows - 1))
    with pytest.raises(ValueError, match=r"tracks: \d+ rows, the scenarios table accounts for"):
        list(iter_scene_columns(bad))
    sg = tables["map_features"]
    ids = sg.column("scenario_id").to_pylist()
    swapped = pa.array(ids[::-1], pa.string())
    wrong = dict(tables, map_features=sg.set_column(0, "scenario_id", swapped))
    with pytest.raises(ValueError, match="map_features: row 0 does not belong to scenario"):
        list(iter_scene_columns(wrong))
    # read_scene_columns reads the ids of these tables as dictionary arrays: checked alike
    as_dict = sg.set_column(0, "scenario_id", swapped.dictionary_encode())
    with pytest.raises(ValueError, match="map_features: row 0 does not belong to scenario"):
        list(iter_scene_columns(dict(tables, map_features=as_dict)))
    good = sg.set_column(0, "scenario_id", sg.column("scenario_id").dictionary_encode())
    assert len(list(iter_scene_columns(dict(tables, map_features=good)))) == 2


def test_incomplete_read_skips_optional_columns_only(dataset: Path) -> None:
    """``complete=False``: what a graph build reads is equal, the rest is zeros / empty, and
    no Scenario can be rebuilt from it."""
    for full, part in zip(
        read_scene_columns(dataset), read_scene_columns(dataset, complete=False), strict=True
    ):
        assert full.complete and not part.complete
        for name in ("object_id", "object_type", "center_x", "center_y", "heading", "valid",
                     "length", "width", "height", "velocity_x", "velocity_y"):  # fmt: skip
            assert np.array_equal(getattr(full.tracks, name), getattr(part.tracks, name)), name
        assert not part.tracks.center_z.any() and part.tracks.present is None
        fm, pm = full.map, part.map
        assert np.array_equal(fm.points[:, :2], pm.points[:, :2]) and not pm.points[:, 2].any()
        for name in ("ids", "kinds", "point_offsets", "lane_type", "speed_limit_mph",
                     "entry_lanes", "exit_lanes", "controlled_lanes", "controlled_offsets"):  # fmt: skip
            assert np.array_equal(getattr(fm, name), getattr(pm, name)), name
        assert np.array_equal(fm.left_neighbors.rows, pm.left_neighbors.rows)
        assert pm.left_boundaries.shape == (0, 4) and not pm.left_boundary_offsets.any()
        assert np.array_equal(full.signal_states.lane_id, part.signal_states.lane_id)
        with pytest.raises(ValueError, match="read without its optional columns"):
            part.to_scenario()
