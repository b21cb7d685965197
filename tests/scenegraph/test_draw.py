"""draw_scene on a hand-built scene and on the real WOMD sample: files, sizes, errors."""

from __future__ import annotations

import math
import struct
from pathlib import Path

import numpy as np
import pytest
from scenegraph.baselines import build_dense_graph, build_distance_graph
from scenegraph.build import build_scene_graph
from scenegraph.config import GraphConfig
from scenegraph.draw import agent_boxes, agent_edges, default_agent, draw_scene
from sg_scenes import Agent, Lane, make_scenario, straight
from test_baselines_helpers import edge_set, make_graph
from womd_io.scenario import MapFeature, MapFeatureKind, RoadLineType


def png_size(path: Path) -> tuple[int, int]:
    """(width, height) from the PNG header's IHDR chunk."""
    head = path.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR"
    w, h = struct.unpack(">II", head[16:24])
    return int(w), int(h)


def feature(fid: int, kind: MapFeatureKind, pts, **kw) -> MapFeature:
    p = np.asarray(pts, np.float64)
    return MapFeature(id=fid, kind=kind, points=np.column_stack([p, np.zeros(len(p))]), **kw)


def street_scene():
    """A 3-lane chain along y = 0, an opposite lane at y = 8 (no connection), road edges,
    a centre line, a crosswalk, a speed bump, a stop sign, and an agent that left the view."""
    lanes = [
        Lane(1, straight(0.0, 0.0, 20.0, 0.0), exits=[2]),
        Lane(2, straight(20.0, 0.0, 40.0, 0.0), entries=[1], exits=[3]),
        Lane(3, straight(40.0, 0.0, 60.0, 0.0), entries=[2]),
        Lane(4, straight(60.0, 8.0, 0.0, 8.0)),
    ]
    extra = [
        feature(10, MapFeatureKind.ROAD_EDGE, [(0, -2.5), (60, -2.5)]),
        feature(11, MapFeatureKind.ROAD_EDGE, [(0, 10.5), (60, 10.5)]),
        feature(
            12,
            MapFeatureKind.ROAD_LINE,
            [(0, 4), (60, 4)],
            line_type=int(RoadLineType.SOLID_DOUBLE_YELLOW),
        ),  # fmt: skip
        feature(
            13,
            MapFeatureKind.ROAD_LINE,
            [(0, 1.7), (60, 1.7)],
            line_type=int(RoadLineType.BROKEN_SINGLE_WHITE),
        ),  # fmt: skip
        feature(14, MapFeatureKind.CROSSWALK, [(30, -2.5), (33, -2.5), (33, 10.5), (30, 10.5)]),
        feature(15, MapFeatureKind.SPEED_BUMP, [(50, -2), (51, -2), (51, 2), (50, 2)]),
        # a self-intersecting (bow-tie) polygon: drawn after shapely.make_valid
        feature(16, MapFeatureKind.DRIVEWAY, [(5, -3), (10, -8), (10, -3), (5, -8)]),
        feature(17, MapFeatureKind.STOP_SIGN, [(59, -1)], controlled_lanes=(3,)),
    ]
    agents = [
        Agent(5.0, 0.0, speed=5.0),
        Agent(45.0, 0.0, speed=5.0),
        Agent(30.0, 8.0, math.pi, speed=5.0),
        Agent(12.0, 3.0, visible=False),
    ]
    return make_scenario(lanes, agents, scenario_id="street", extra_features=extra)


@pytest.fixture(scope="module")
def street():
    scn = street_scene()
    # radius 2 m: each agent aligns to the lane it is on only; OFF reaches lane 3 from lane 1
    return scn, build_scene_graph(scn, GraphConfig(radius=2.0, strategy="OFF"))


def test_agent_edges_of_agent_0(street) -> None:
    _, g = street
    e = agent_edges(g, 0)
    assert e["A2L"].tolist() == [0]  # its own lane
    assert e["L2A"].tolist() == [0, 1, 2]  # lane 1, then F, F along the chain
    assert e["A2A"].tolist() == [1]  # the agent ahead, not the opposite one
    d = agent_edges(build_distance_graph(g, 10.0, 10.0), 0)
    # 10 m: the opposite lane 8 m away, not lane 2 (starts 15 m ahead); agents 25+ m away
    assert d["A2A"].tolist() == [] and d["L2A"].tolist() == [0, 3]
    assert edge_set(build_distance_graph(g, 30.0, 50.0).relations["A2A"]) >= {(1, 0), (2, 0)}


def test_agent_boxes_corners() -> None:
    g = make_graph(agent_pose=[(10.0, 20.0, math.pi / 2)], lane_pose=np.zeros((0, 3)))
    # length 4.5 along +y, width 2 along x
    box = agent_boxes(g)[0]
    np.testing.assert_allclose(box.min(axis=0), [9.0, 17.75], atol=1e-9)
    np.testing.assert_allclose(box.max(axis=0), [11.0, 22.25], atol=1e-9)
    np.testing.assert_allclose(box[0], [9.0, 22.25], atol=1e-9)  # front-left


def test_default_agent_prefers_sdc_then_to_predict() -> None:
    g = make_graph(agent_pose=np.zeros((3, 3)), lane_pose=np.zeros((0, 3)))
    assert default_agent(g) == 0
    g.agents.to_predict[2] = True
    assert default_agent(g) == 2
    g.agents.is_sdc[1] = True
    assert default_agent(g) == 1
    g.agents.visible[:] = False
    with pytest.raises(ValueError, match="no agent is visible"):
        default_agent(g)


def test_draw_writes_png_of_the_asked_size(street, tmp_path) -> None:
    scn, g = street
    out = draw_scene(scn, g, agent=0, out=tmp_path / "sub" / "street.png", size=(900, 450), dpi=90)
    assert out == tmp_path / "sub" / "street.png"
    assert png_size(out) == (900, 450)
    assert out.stat().st_size > 20_000
    assert [p.name for p in out.parent.iterdir()] == ["street.png"]  # no temp file left
    import matplotlib.image as mpimg

    img = mpimg.imread(out)
    # the target is drawn in its magenta; the edges in their colours
    rgb = (img[..., :3] * 255).astype(int)
    assert np.any(np.all(np.abs(rgb - [0xE6, 0x00, 0x73]) < 8, axis=-1))
    assert np.any(np.all(np.abs(rgb - [0xD6, 0x27, 0x28]) < 30, axis=-1))
    # dense baseline, default agent, default size
    out2 = draw_scene(scn, g, out=tmp_path / "dense.png", baseline=build_dense_graph(g),
                      baseline_label="dense")  # fmt: skip
    assert png_size(out2) == (1800, 900)


def test_draw_errors(street, tmp_path) -> None:
    scn, g = street
    with pytest.raises(ValueError, match=r"agent 7 out of range: the graph has 4 agents \(0..3\)"):
        draw_scene(scn, g, agent=7, out=tmp_path / "x.png")
    other = make_scenario([Lane(1, straight(0, 0, 10, 0))], [Agent(0, 0)], scenario_id="other")
    with pytest.raises(ValueError, match="graph is of scenario 'street', not 'other'"):
        draw_scene(other, g, out=tmp_path / "x.png")
    small = build_scene_graph(other, GraphConfig(radius=2.0))
    with pytest.raises(ValueError, match="baseline must have the same nodes"):
        draw_scene(scn, g, out=tmp_path / "x.png", baseline=small)
    assert not (tmp_path / "x.png").exists()


def test_draw_real_scene(womd_sample_path, tmp_path) -> None:
    from womd_io.codec import decode_scenario
    from womd_io.tfrecord import iter_records

    scn = decode_scenario(next(iter(iter_records(womd_sample_path))).payload)
    g = build_scene_graph(scn, GraphConfig.preset("ablation"))
    k = int(np.flatnonzero(g.agents.to_predict)[0])
    out = draw_scene(scn, g, agent=k, out=tmp_path / "real.png", size=(1200, 600), dpi=100)
    assert png_size(out) == (1200, 600) and out.stat().st_size > 50_000
