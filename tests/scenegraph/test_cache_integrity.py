"""Graph-cache integrity (issue 10): seeded corruption of every cache file, rebuilds that give
the bytes of a clean run, dead-temp cleanup, structural checks on every read, --allow-partial."""

from __future__ import annotations

import logging
import random
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from proc_helpers import tree_bytes
from scenegraph.build import build_scene_graph
from scenegraph.cache import (
    SCHEMA_VERSION,
    CacheError,
    GraphCache,
    build_cache,
    open_cache,
    read_manifest,
)
from scenegraph.config import GraphConfig
from scenegraph.verify import verify_caches
from sg_checks import assert_graphs_equal
from sg_scenes import random_scenario
from womd_io.atomic import temp_name
from womd_io.codec import encode_scenario
from womd_io.tfrecord import write_records

CFG = GraphConfig(radius=8.0, strategy="OF")
SEEDS = range(12)


def temps(root: Path) -> list[Path]:
    return [p for p in root.rglob("*") if p.name.startswith(".") and ".tmp" in p.name]


@pytest.fixture(scope="module")
def source(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list]:
    d = tmp_path_factory.mktemp("src")
    scenes = [random_scenario(s, num_lanes=10, num_agents=6) for s in range(6)]
    for k in range(3):
        write_records(d / f"{k}.tfrecord", [encode_scenario(s) for s in scenes[2 * k : 2 * k + 2]])
    return d, scenes


@pytest.fixture(scope="module")
def clean(source, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, bytes]]:  # type: ignore[no-untyped-def]
    out = tmp_path_factory.mktemp("clean")
    build_cache(source[0], out, CFG)
    return out, tree_bytes(out)


def _copy(clean_root: Path, dst: Path) -> Path:
    shutil.copytree(clean_root, dst)
    return dst / CFG.config_hash()[:16]


def _flip(path: Path, seed: int, n: int = 8) -> None:
    data = bytearray(path.read_bytes())
    rng = random.Random(seed)
    for off in rng.sample(range(len(data)), n):
        data[off] ^= rng.randrange(1, 256)
    path.write_bytes(bytes(data))


def _truncate(path: Path, seed: int) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: random.Random(seed).randrange(len(data))])


def _read_all_checked(cache: GraphCache, name: str) -> int:
    """Read every scene; a failure must be a one-line CacheError naming ``name``. Returns how
    many scenes were served; every served graph is structurally sound."""
    served = 0
    for i in range(len(cache)):
        try:
            g = cache[i]
        except CacheError as exc:
            assert name in str(exc) and "\n" not in str(exc)
            continue
        for r in g.relations.values():
            src = g.agents if r.src == "agent" else g.lanes
            dst = g.agents if r.dst == "agent" else g.lanes
            assert r.indptr.shape == (dst.num_nodes + 1,) and r.indptr[-1] == r.indices.shape[0]
            assert np.all(np.diff(r.indptr) >= 0)
            assert r.indices.size == 0 or (r.indices.min() >= 0 and r.indices.max() < src.num_nodes)
        served += 1
    return served


@pytest.mark.parametrize("seed", SEEDS)
def test_flipped_shard_bytes_are_caught_and_rebuilt(source, clean, tmp_path, seed) -> None:  # type: ignore[no-untyped-def]
    root, want = clean
    cache = _copy(root, tmp_path / "out")
    shard = cache / "shard-00001.arrow"
    _flip(shard, seed)
    with pytest.raises(CacheError, match=r"shard-00001\.arrow: CRC-32C .* differs") as info:
        open_cache(cache, verify=True)
    assert "\n" not in str(info.value)
    # without the CRC pass: a CacheError naming the file, at open or at read, or sound graphs
    try:
        opened = open_cache(cache)
    except CacheError as exc:
        assert "shard-00001.arrow" in str(exc) and "\n" not in str(exc)
    else:
        _read_all_checked(opened, "shard-00001.arrow")
    assert not verify_caches(tmp_path / "out").ok
    build_cache(source[0], tmp_path / "out", CFG)  # the rebuild notices (CRC) and rewrites it
    assert tree_bytes(tmp_path / "out") == want


@pytest.mark.parametrize("seed", SEEDS)
def test_truncated_shard_is_caught_and_rebuilt(source, clean, tmp_path, seed) -> None:  # type: ignore[no-untyped-def]
    root, want = clean
    cache = _copy(root, tmp_path / "out")
    _truncate(cache / "shard-00002.arrow", seed)
    with pytest.raises(CacheError, match=r"shard-00002\.arrow: \d+ bytes, its sidecar records"):
        open_cache(cache)
    build_cache(source[0], tmp_path / "out", CFG)
    assert tree_bytes(tmp_path / "out") == want


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("damage", [_flip, _truncate])
@pytest.mark.parametrize("name", ["shard-00000.json", "manifest.json"])
def test_damaged_json_is_one_named_error_and_rebuilt(
    source, clean, tmp_path, seed, damage, name
) -> None:  # type: ignore[no-untyped-def]  # noqa: E501
    root, want = clean
    cache = _copy(root, tmp_path / "out")
    damage(cache / name, seed)
    try:
        opened = open_cache(cache)
    except CacheError as exc:
        assert name in str(exc) or str(cache) in str(exc)
        assert "\n" not in str(exc)
    else:  # the damage left valid JSON with a matching seal: impossible for a flip of a byte
        pytest.fail(f"damaged {name} opened as {len(opened)} scenes")
    build_cache(source[0], tmp_path / "out", CFG)
    assert tree_bytes(tmp_path / "out") == want


def test_corrupt_index_never_reaches_the_model(source, clean, tmp_path) -> None:  # type: ignore[no-untyped-def]
    """A2L indices rewritten in place (sizes and offsets intact): the read names the scene."""
    import pyarrow as pa
    import pyarrow.ipc as ipc

    root, _ = clean
    cache = _copy(root, tmp_path / "out")
    shard = cache / "shard-00000.arrow"
    reader = ipc.open_file(pa.memory_map(str(shard)))
    col = reader.get_batch(1).column("A2L.indices").values
    raw = shard.read_bytes()
    pos = raw.find(np.asarray(col).tobytes())
    assert pos > 0
    bad = bytearray(raw)
    bad[pos : pos + 4] = np.int32(-7).tobytes()
    shard.write_bytes(bytes(bad))
    opened = open_cache(cache)  # sizes match: the cheap open passes
    opened[0]
    with pytest.raises(CacheError, match=r"shard-00000\.arrow, scene 1: A2L\.indices outside"):
        opened[1]


def test_dead_temps_are_removed_live_ones_kept(source, clean, tmp_path) -> None:  # type: ignore[no-untyped-def]
    root, want = clean
    cache = _copy(root, tmp_path / "out")
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True)  # fmt: skip
    dead_tmp = cache / (temp_name("shard-00001.arrow").replace(
        f"-{__import__('os').getpid()}-", f"-{int(dead.stdout)}-") + "abc")  # fmt: skip
    live_tmp = cache / (temp_name("shard-00002.arrow") + "xyz")  # this (live) process
    dead_tmp.write_bytes(b"partial")
    live_tmp.write_bytes(b"being written")
    old_style = cache / ".shard-00000.arrow.tmp-1234"  # schema-1 name: not ours to judge
    old_style.write_bytes(b"?")
    build_cache(source[0], tmp_path / "out", CFG)
    assert not dead_tmp.exists() and live_tmp.exists() and old_style.exists()
    for p in (live_tmp, old_style):
        p.unlink()
    assert tree_bytes(tmp_path / "out") == want


def test_allow_partial_serves_the_intact_shards(source, clean, tmp_path, caplog) -> None:  # type: ignore[no-untyped-def]
    root, _ = clean
    cache = _copy(root, tmp_path / "out")
    (cache / "shard-00001.json").unlink()
    _flip(cache / "shard-00002.arrow", 5)
    with pytest.raises(CacheError, match=r"incomplete, shard shard-00001\.arrow"):
        open_cache(cache)
    with caplog.at_level(logging.WARNING, logger="scenegraph.cache"):
        part = open_cache(cache, verify=True, allow_partial=True)
    assert part.scenario_ids == ("random-0", "random-1")
    assert [f for f, _ in part.skipped] == ["shard-00001.arrow", "shard-00002.arrow"]
    assert "serving 1 of 3 shards" in caplog.text and "shard-00002.arrow: " in caplog.text
    for i, scn in enumerate(source[1][:2]):
        assert_graphs_equal(part[i], build_scene_graph(scn, CFG))


def test_sidecar_records_crc_and_manifest_is_a_view(clean) -> None:  # type: ignore[no-untyped-def]
    from womd_io.integrity import crc32c_file

    root, _ = clean
    cache = root / CFG.config_hash()[:16]
    manifest = read_manifest(cache)
    assert manifest["status"] == {f"shard-{k:05d}.arrow": "done" for k in range(3)}
    assert manifest["skipped"] == []
    from scenegraph.cache_checks import read_sealed

    side = read_sealed(cache / "shard-00001.json")
    assert side["file"] == {
        "file": "shard-00001.arrow",
        "bytes": (cache / "shard-00001.arrow").stat().st_size,
        "crc32c": crc32c_file(cache / "shard-00001.arrow"),
    }
    assert (
        side["status"] == "done"
        and side["num_edges"]["A2L"]
        == [g.relations["A2L"].num_edges for g in open_cache(cache)][2:4]
    )


@pytest.mark.parametrize("old", [1, 2])
def test_old_schema_cache_is_one_line_error(source, clean, tmp_path, old) -> None:  # type: ignore[no-untyped-def]
    """An older layout (1: no seals; 2: the columns before scenegraph.schema) is one line
    naming the cache and the exact command that rebuilds it; that command does."""
    import json
    import shlex

    from scenegraph.cli import app
    from typer.testing import CliRunner

    root, want = clean
    cache = _copy(root, tmp_path / "out")
    m = json.loads((cache / "manifest.json").read_text())
    m["schema_version"] = old
    del m["seal"]
    (cache / "manifest.json").write_text(json.dumps(m))
    command = (f"scenegraph build {source[0].resolve()} --out {tmp_path / 'out'} "
               "--radius 8 --strategy OF")  # fmt: skip
    with pytest.raises(CacheError) as info:
        open_cache(cache)
    assert str(info.value) == (
        f"{cache}: schema version {old} but this scenegraph reads version {SCHEMA_VERSION}; "
        f"rebuild the cache with `{command}`"
    )
    assert info.value.exit_code == 4
    for side in cache.glob("shard-*.json"):  # sidecars of the old layout: no seal, no CRC
        old_side = json.loads(side.read_text())
        old_side["schema_version"] = old
        del old_side["seal"]
        side.write_text(json.dumps(old_side))
    result = CliRunner().invoke(app, [*shlex.split(command)[1:], "--no-progress"])
    assert result.exit_code == 0, result.output  # rebuilds every shard in the new layout
    assert tree_bytes(tmp_path / "out") == want


def test_on_error_skip_lists_scenes(tmp_path: Path) -> None:
    from sg_scenes import Agent, Lane, make_scenario, straight

    good = random_scenario(1, num_lanes=6, num_agents=4)
    bad = make_scenario([Lane(1, straight(0, 0, 9, 0))], [Agent(0, 0)], scenario_id="bad")
    bad.tracks.center_x[0, 3] = np.inf
    write_records(tmp_path / "x.tfrecord", [encode_scenario(good), encode_scenario(bad)])
    with pytest.raises(ValueError, match=r"x\.tfrecord, scene 1: scenario bad"):
        build_cache(tmp_path / "x.tfrecord", tmp_path / "out", CFG)
    path = build_cache(tmp_path / "x.tfrecord", tmp_path / "out", CFG, on_error="skip")
    assert open_cache(path).scenario_ids == (good.scenario_id,)
    skipped = read_manifest(path)["skipped"]
    assert [(s["shard"], s["source"], s["index"], s["scenario_id"]) for s in skipped] == [
        ("shard-00000.arrow", "x.tfrecord", 1, "bad")
    ]
    assert "track 100" in skipped[0]["error"]
    # a later fail-mode run does not accept the shard that skipped scenes: it rebuilds and fails
    with pytest.raises(ValueError, match=r"scene 1: scenario bad"):
        build_cache(tmp_path / "x.tfrecord", tmp_path / "out", CFG)
