"""Synthetic WOMD-schema scenes: configuration, determinism, schema and map invariants,
behaviour (lane following, signals, stop signs, pedestrians) and the proto round trip."""

from __future__ import annotations

import dataclasses
from functools import cache

import numpy as np
import pytest
from scipy.spatial import cKDTree
from womd_io.scenario import (
    Difficulty,
    MapFeatureKind,
    ObjectType,
    Scenario,
    SignalState,
)
from womd_io.synthetic import SynthConfig, generate_scenario, generate_scene
from womd_io.synthetic.scene import AgentKind, SyntheticScene

WOMD = SynthConfig.preset("womd")
SMALL = SynthConfig.preset("small")


@cache
def womd_scene(index: int) -> SyntheticScene:
    return generate_scene(2024, WOMD, index=index)


@cache
def small_scene(index: int) -> SyntheticScene:
    return generate_scene(7, SMALL, index=index)


def _arrays(s: Scenario) -> list[np.ndarray]:
    tr = s.tracks
    # ``present`` (the wire presence mask kept by the codec) is not part of the comparison
    out = [getattr(tr, f.name) for f in dataclasses.fields(tr) if f.name != "present"]
    out += [f.points for f in s.map_features]
    out += [s.signal_states.state, s.signal_states.stop_point, s.tracks_to_predict]
    return out


# ---- configuration --------------------------------------------------------------------------


def test_presets_and_validation() -> None:
    assert SynthConfig() == WOMD
    assert set(SynthConfig.preset_names()) >= {"womd", "small"}
    assert WOMD.num_steps == 91 and WOMD.current_time_index == 10 and WOMD.dt == 0.1
    assert WOMD.config_hash() != SMALL.config_hash()
    with pytest.raises(ValueError, match="unknown SynthConfig preset 'nope'"):
        SynthConfig.preset("nope")
    with pytest.raises(ValueError, match="current_time_index"):
        SynthConfig(current_time_index=91)
    with pytest.raises(ValueError, match="SynthConfig.sensor_range"):
        SynthConfig(sensor_range=(90.0, 10.0))
    with pytest.raises(ValueError, match="dropout_probability must be a probability"):
        SynthConfig(dropout_probability=1.5)
    with pytest.raises(ValueError, match="speed_dip_rate must be >= 0"):
        SynthConfig(speed_dip_rate=-0.1)
    with pytest.raises(ValueError, match="min_lanes"):
        SynthConfig(min_lanes=400, max_lanes=300)
    with pytest.raises(dataclasses.FrozenInstanceError):
        WOMD.num_steps = 11  # type: ignore[misc]
    with pytest.raises(ValueError, match="non-negative"):
        generate_scenario(-1, SMALL)


# ---- determinism ------------------------------------------------------------------------------


def test_same_seed_same_scene_different_seed_different() -> None:
    a = generate_scenario(5, SMALL, index=3)
    b = generate_scenario(5, SMALL, index=3)
    assert a.scenario_id == b.scenario_id
    for x, y in zip(_arrays(a), _arrays(b), strict=True):
        assert x.dtype == y.dtype and np.array_equal(x, y)
    c = generate_scenario(6, SMALL, index=3)
    d = generate_scenario(5, SMALL, index=4)
    for other in (c, d):
        assert other.scenario_id != a.scenario_id
        assert other.tracks.center_x.shape != a.tracks.center_x.shape or not np.array_equal(
            other.tracks.center_x, a.tracks.center_x
        )
    # index 0 is the default scene of a seed
    assert generate_scenario(5, SMALL).scenario_id == generate_scenario(5, SMALL, 0).scenario_id


# ---- schema and sizes -------------------------------------------------------------------------


@pytest.mark.parametrize("index", [0, 1])
def test_schema_invariants(index: int) -> None:
    s = womd_scene(index).scenario
    tr = s.tracks
    n = tr.num_tracks
    assert s.num_steps == 91 and tr.valid.shape == (n, 91)
    assert np.allclose(s.timestamps_seconds, np.arange(91) * 0.1)
    assert s.timestamps_seconds[0] == 0.0 and s.timestamps_seconds[-1] == pytest.approx(9.0)
    assert s.current_time_index == 10
    assert len(s.scenario_id) == 16 and int(s.scenario_id, 16) >= 0
    assert tr.object_id.dtype == np.int64 and np.unique(tr.object_id).size == n
    assert set(np.unique(tr.object_type)) <= {1, 2, 3}
    assert tr.valid.any(axis=1).all()  # no empty tracks
    # the SDC is a vehicle valid at every step
    assert 0 <= s.sdc_track_index < n
    assert tr.object_type[s.sdc_track_index] == ObjectType.VEHICLE
    assert tr.valid[s.sdc_track_index].all()
    # invalid states are zero, valid ones have a size
    assert np.all(tr.center_x[~tr.valid] == 0) and np.all(tr.length[tr.valid] > 0.3)
    # coordinates are offset by thousands of metres
    x = tr.center_x[tr.valid]
    y = tr.center_y[tr.valid]
    assert max(abs(x.mean()), abs(y.mean())) > 700.0
    # tracks to predict: up to 8 distinct, valid now and at the end, not the SDC, with difficulty
    k = s.tracks_to_predict
    assert 1 <= k.size <= 8 and np.unique(k).size == k.size
    assert tr.valid[k, 10].all() and tr.valid[k, 90].all()
    assert s.sdc_track_index not in k
    assert set(s.tracks_to_predict_difficulty.tolist()) <= {Difficulty.LEVEL_1, Difficulty.LEVEL_2}
    assert set(s.objects_of_interest.tolist()) <= set(tr.object_id.tolist())
    assert s.num_dynamic_map_states == 91


def test_scene_sizes_match_womd() -> None:
    rows = []
    for i in range(6):
        s = womd_scene(i).scenario
        v = s.tracks.valid
        lanes = s.lanes
        assert 120 <= len(lanes) <= 300
        rows.append((s.tracks.num_tracks, v[:, :11].any(axis=1).sum(), v[:, 10].sum(), len(lanes)))
    tracks, hist, visible, lanes = np.array(rows, dtype=float).mean(axis=0)
    assert 50 <= tracks <= 260
    assert 45 <= hist <= 110
    assert 40 <= visible <= 100
    assert 150 <= lanes <= 280
    kinds = {f.kind for f in womd_scene(0).scenario.map_features}
    assert {MapFeatureKind.LANE, MapFeatureKind.ROAD_LINE, MapFeatureKind.ROAD_EDGE} <= kinds
    all_kinds = set().union(
        *({f.kind for f in womd_scene(i).scenario.map_features} for i in range(6))
    )
    assert {MapFeatureKind.CROSSWALK, MapFeatureKind.STOP_SIGN} <= all_kinds


# ---- map topology -----------------------------------------------------------------------------


@pytest.mark.parametrize("index", [0, 1, 2])
def test_lane_topology(index: int) -> None:
    s = womd_scene(index).scenario
    feats = {f.id: f for f in s.map_features}
    assert len(feats) == len(s.map_features)  # unique ids
    lanes = {f.id: f for f in s.lanes}
    lines = {f.id for f in s.map_features if f.kind in (MapFeatureKind.ROAD_LINE, MapFeatureKind.ROAD_EDGE)}  # fmt: skip
    for lane in lanes.values():
        p = lane.points
        assert p.shape[0] >= 2
        d = np.hypot(*np.diff(p[:, :2], axis=0).T)
        assert d.min() > 0.33 and d.max() < 0.67, (lane.id, d.min(), d.max())
        assert lane.speed_limit_mph > 0
        for e in lane.exit_lanes:
            assert e in lanes and lane.id in lanes[e].entry_lanes
            # exits continue where the lane ends
            assert np.hypot(*(lanes[e].points[0, :2] - p[-1, :2])) < 1e-6
        for e in lane.entry_lanes:
            assert e in lanes and lane.id in lanes[e].exit_lanes
        for side, other_side in (("left_neighbors", "right_neighbors"), ("right_neighbors", "left_neighbors")):  # fmt: skip
            for nb in getattr(lane, side):
                other = lanes[nb.feature_id]
                assert 0 <= nb.self_start_index <= nb.self_end_index < p.shape[0]
                q = other.points.shape[0]
                assert 0 <= nb.neighbor_start_index <= nb.neighbor_end_index < q
                back = [m for m in getattr(other, other_side) if m.feature_id == lane.id]
                assert len(back) == 1
                assert (back[0].self_start_index, back[0].self_end_index) == (
                    nb.neighbor_start_index, nb.neighbor_end_index
                )  # fmt: skip
                # neighbours run side by side about one lane width apart
                mid_self = p[(nb.self_start_index + nb.self_end_index) // 2, :2]
                gap = np.hypot(*(other.points[:, :2] - mid_self).T).min()
                assert 2.5 < gap < 4.5
                for b in nb.boundaries:
                    assert b.boundary_feature_id in lines
        for b in lane.left_boundaries + lane.right_boundaries:
            assert b.boundary_feature_id in lines
            assert 0 <= b.lane_start_index <= b.lane_end_index < p.shape[0]
    # right-hand traffic: a left neighbour lies to the left of the lane's direction
    for lane in lanes.values():
        for nb in lane.left_neighbors:
            i = (nb.self_start_index + nb.self_end_index) // 2
            t = (
                lane.points[min(i + 1, lane.points.shape[0] - 1), :2]
                - lane.points[max(i - 1, 0), :2]
            )
            j = (nb.neighbor_start_index + nb.neighbor_end_index) // 2
            r = lanes[nb.feature_id].points[j, :2] - lane.points[i, :2]
            assert t[0] * r[1] - t[1] * r[0] > 0
    assert sum(len(f.left_neighbors) for f in lanes.values()) > 0
    for f in s.features_of(MapFeatureKind.STOP_SIGN):
        assert f.points.shape == (1, 3) and f.controlled_lanes
        assert all(c in lanes for c in f.controlled_lanes)
    for f in s.features_of(MapFeatureKind.CROSSWALK):
        assert f.points.shape == (4, 3)


def test_turns_from_topology() -> None:
    s = womd_scene(0).scenario
    lanes = {f.id: f for f in s.lanes}
    turns = []
    for f in lanes.values():
        if len(f.exit_lanes) > 1:  # an approach lane with several connectors
            for e in f.exit_lanes:
                c = lanes[e].points[:, :2]
                h0 = np.arctan2(*(c[1] - c[0])[::-1])
                h1 = np.arctan2(*(c[-1] - c[-2])[::-1])
                turns.append((h1 - h0 + np.pi) % (2 * np.pi) - np.pi)
    turns = np.degrees(np.array(turns))
    assert np.any(np.abs(turns) < 10)  # straight
    assert np.any((turns > 70) & (turns < 110))  # left
    assert np.any((turns < -70) & (turns > -110))  # right


# ---- signals ------------------------------------------------------------------------------------


def test_signal_states_per_step_and_phase_changes() -> None:
    changed = 0
    for i in range(4):
        s = womd_scene(i).scenario
        sig = s.signal_states
        if len(sig) == 0:
            continue
        lanes = {f.id: f for f in s.lanes}
        assert np.all(np.diff(sig.step) >= 0) and sig.step.max() == 90 and sig.step.min() == 0
        assert set(np.unique(sig.state)) <= {int(x) for x in SignalState}
        for lid, sp in zip(sig.lane_id[:50], sig.stop_point[:50], strict=True):
            assert np.allclose(lanes[int(lid)].points[0], sp)  # stop point = start of the lane
        per_lane = sig.state.reshape(91, -1)
        changed += int(np.any(per_lane[1:] != per_lane[:-1]))
    assert changed >= 2  # phases change within the 9 s


# ---- behaviour -----------------------------------------------------------------------------------


def _lane_tree(s: Scenario) -> tuple[cKDTree, np.ndarray]:
    pts, hdg = [], []
    for f in s.lanes:
        p = f.points[:, :2]
        d = np.diff(p, axis=0)
        h = np.arctan2(d[:, 1], d[:, 0])
        pts.append(p[:-1])
        hdg.append(h)
    return cKDTree(np.concatenate(pts)), np.concatenate(hdg)


def test_vehicle_headings_follow_lanes() -> None:
    errs = []
    for i in range(3):
        sc = womd_scene(i)
        s, tr = sc.scenario, sc.scenario.tracks
        tree, hdg = _lane_tree(s)
        mov = (sc.truth.kind == AgentKind.MOVING_VEHICLE)[:, None] & tr.valid
        spd = np.hypot(tr.velocity_x, tr.velocity_y)
        m = mov & (spd > 2.0)
        xy = np.stack([tr.center_x[m], tr.center_y[m]], axis=1)
        _, idx = tree.query(xy, k=4)
        dh = np.abs((tr.heading[m][:, None] - hdg[idx] + np.pi) % (2 * np.pi) - np.pi)
        errs.append(dh.min(axis=1))
        # and velocity points where the heading does
        vh = np.arctan2(tr.velocity_y[m], tr.velocity_x[m])
        assert np.allclose(np.cos(vh - tr.heading[m]), 1.0, atol=1e-3)
    e = np.degrees(np.concatenate(errs))
    assert e.size > 500
    assert np.mean(e < 15.0) > 0.97, np.percentile(e, [50, 95, 99])


def test_vehicles_stop_at_red_lights() -> None:
    crossings_on_red = crossings = queued = 0
    for i in range(4):
        s = womd_scene(i).scenario
        tr = s.tracks
        sig = s.signal_states
        if len(sig) == 0:
            continue
        lanes = {f.id: f for f in s.lanes}
        veh = np.flatnonzero(tr.object_type == ObjectType.VEHICLE)
        xy = tr.xy()
        red = (sig.state == SignalState.STOP) | (sig.state == SignalState.ARROW_STOP)
        nsig = len(sig) // 91
        red = red.reshape(91, nsig)
        # connectors of one approach lane share a stop point: the approach is closed when all
        # of them show red
        pts = np.round(sig.stop_point[:nsig, :2], 3)
        _, group = np.unique(pts, axis=0, return_inverse=True)
        group = group.reshape(-1)
        closed = np.stack([red[:, group == g].all(axis=1) for g in group], axis=1)  # [91, nsig]
        spd = np.hypot(tr.velocity_x[veh], tr.velocity_y[veh])
        for j in range(nsig):
            lid = int(sig.lane_id[j])
            p = lanes[lid].points[:, :2]
            o, t_dir = p[0], (p[1] - p[0]) / np.hypot(*(p[1] - p[0]))
            rel = xy[veh] - o  # [V, T, 2]
            lon = rel @ t_dir
            lat = rel[..., 0] * t_dir[1] - rel[..., 1] * t_dir[0]
            head_ok = np.cos(tr.heading[veh] - np.arctan2(t_dir[1], t_dir[0])) > 0.9
            near = (np.abs(lat) < 1.0) & head_ok & tr.valid[veh]
            cross = near[:, :-1] & near[:, 1:] & (lon[:, :-1] < 0) & (lon[:, 1:] >= 0)
            crossings += int(cross.sum())
            crossings_on_red += int((cross & closed[:-1, j][None, :]).sum())
            queued += int((near & (lon > -25) & (lon < 0) & (spd < 0.5) & closed[None, :, j]).sum())
    assert crossings > 10
    # nobody crosses a stop line while every connector behind it is red
    assert crossings_on_red == 0, (crossings_on_red, crossings)
    assert queued > 50  # vehicles wait at red lights


def test_all_way_stops_and_lane_changes() -> None:
    from womd_io.synthetic.road_network import build_road_network
    from womd_io.synthetic.scene import _rng
    from womd_io.synthetic.signals import build_signal_plan
    from womd_io.synthetic.traffic import simulate_traffic
    from womd_io.synthetic.vulnerable_users import plan_pedestrians

    # a town of local roads only: every intersection is an all-way stop
    cfg = dataclasses.replace(SMALL, arterial_probability=0.0, stop_sign_probability=1.0)
    stopped_before = entered = lane_changes = 0
    for i in range(4):
        rng = _rng(11, i)
        net = build_road_network(rng, cfg)
        sig = build_signal_plan(net, rng, cfg)
        assert sig.lanes.size == 0 and not sig.red.any()
        tr, _ = simulate_traffic(net, sig, plan_pedestrians(net, rng, cfg), rng, cfg)
        controlled = np.array(sorted({c for sg in net.stop_signs for c in sg.lanes}))
        assert controlled.size > 0
        on = np.isin(tr.lane, controlled)  # [T, N]
        enter = on[1:] & ~on[:-1] & (tr.lane[:-1] >= 0)
        for t, a in zip(*np.nonzero(enter), strict=True):
            if t + 1 >= 40:
                entered += 1
                stopped_before += bool(tr.speed[t + 1 - 40 : t + 1, a].min() < 0.3)
    assert entered >= 10
    assert stopped_before == entered  # every vehicle stopped before entering an all-way stop
    lane_changes = sum(womd_scene(i).truth.lane_changes for i in range(6))
    assert lane_changes > 10


def test_pedestrians_use_crosswalks_and_vehicles_yield() -> None:
    on_crosswalk = overlaps_moving = 0
    for i in range(10):
        s = small_scene(i).scenario
        tr = s.tracks
        xy = tr.xy()
        ped = np.flatnonzero(tr.object_type == ObjectType.PEDESTRIAN)
        veh = np.flatnonzero(tr.object_type == ObjectType.VEHICLE)
        for f in s.features_of(MapFeatureKind.CROSSWALK):
            q = f.points[:, :2]
            e = np.roll(q, -1, axis=0) - q
            rel = xy[ped][:, :, None, :] - q[None, None]
            cr = e[None, None, :, 0] * rel[..., 1] - e[None, None, :, 1] * rel[..., 0]
            inside = (np.all(cr > 0, axis=2) | np.all(cr < 0, axis=2)) & tr.valid[ped]
            on_crosswalk += int(inside.sum())
        spd = np.hypot(tr.velocity_x, tr.velocity_y)
        for t in range(91):
            vv = veh[tr.valid[veh, t] & (spd[veh, t] > 0.5)]
            pp = ped[tr.valid[ped, t]]
            if not (vv.size and pp.size):
                continue
            d = xy[pp, t][None] - xy[vv, t][:, None]
            h = tr.heading[vv, t][:, None]
            lx = d[..., 0] * np.cos(h) + d[..., 1] * np.sin(h)
            ly = -d[..., 0] * np.sin(h) + d[..., 1] * np.cos(h)
            hit = (np.abs(lx) < tr.length[vv, t][:, None] / 2 + 0.3) & (
                np.abs(ly) < tr.width[vv, t][:, None] / 2 + 0.3
            )
            overlaps_moving += int(hit.sum())
    assert on_crosswalk > 100
    assert overlaps_moving == 0


def test_cyclists_and_occlusion_gaps() -> None:
    cyclists = gaps = 0
    for i in range(6):
        s = womd_scene(i).scenario
        v = s.tracks.valid
        cyclists += int((s.tracks.object_type == ObjectType.CYCLIST).sum())
        # a gap: invalid steps between two valid ones
        first = np.argmax(v, axis=1)
        last = v.shape[1] - 1 - np.argmax(v[:, ::-1], axis=1)
        t = np.arange(v.shape[1])[None, :]
        inner = (t > first[:, None]) & (t < last[:, None])
        gaps += int((inner & ~v).any(axis=1).sum())
    assert cyclists > 0
    assert gaps > 10


# ---- protos and shards -------------------------------------------------------------------------


def test_proto_round_trip() -> None:
    codec = pytest.importorskip("womd_io.codec")
    s = small_scene(0).scenario
    msg = codec.scenario_to_proto(s)
    for back in (codec.scenario_from_proto(msg), codec.decode_scenario(msg.SerializeToString())):
        assert back.scenario_id == s.scenario_id
        assert back.sdc_track_index == s.sdc_track_index
        for x, y in zip(_arrays(s), _arrays(back), strict=True):
            assert np.array_equal(x, y)
        assert back.map_features == tuple(back.map_features)
        for a, b in zip(s.map_features, back.map_features, strict=True):
            assert (a.id, a.kind, a.entry_lanes, a.exit_lanes) == (b.id, b.kind, b.entry_lanes, b.exit_lanes)  # fmt: skip
            assert (a.left_neighbors, a.right_neighbors) == (b.left_neighbors, b.right_neighbors)
            assert (a.left_boundaries, a.right_boundaries) == (
                b.left_boundaries,
                b.right_boundaries,
            )
            assert (a.controlled_lanes, a.line_type, a.speed_limit_mph) == (b.controlled_lanes, b.line_type, b.speed_limit_mph)  # fmt: skip
        assert np.array_equal(back.tracks_to_predict_difficulty, s.tracks_to_predict_difficulty)
        assert np.array_equal(back.objects_of_interest, s.objects_of_interest)
        assert back.num_dynamic_map_states == 91


def test_write_synthetic_shards(tmp_path) -> None:  # type: ignore[no-untyped-def]
    pytest.importorskip("womd_io.codec")
    from womd_io.codec import decode_scenario
    from womd_io.synthetic import write_synthetic_shards
    from womd_io.tfrecord import iter_records

    paths = write_synthetic_shards(tmp_path / "a", num_scenes=5, num_shards=2, seed=3, config=SMALL)
    assert [p.name for p in paths] == [
        "synthetic.tfrecord-00000-of-00002",
        "synthetic.tfrecord-00001-of-00002",
    ]
    ids = [decode_scenario(r.payload).scenario_id for p in paths for r in iter_records(p)]
    assert ids == [generate_scenario(3, SMALL, index=i).scenario_id for i in range(5)]
    # same seed, same bytes; the shard count does not change the scenes
    again = write_synthetic_shards(tmp_path / "b", num_scenes=5, num_shards=2, seed=3, config=SMALL)
    assert [p.read_bytes() for p in paths] == [p.read_bytes() for p in again]
    one = write_synthetic_shards(tmp_path / "c", num_scenes=5, num_shards=1, seed=3, config=SMALL)
    assert [r.payload for r in iter_records(one[0])] == [
        r.payload for p in paths for r in iter_records(p)
    ]
    assert not list((tmp_path / "a").glob("*.tmp"))
    with pytest.raises(ValueError, match="num_shards must be >= 1"):
        write_synthetic_shards(tmp_path / "d", num_scenes=1, num_shards=0, seed=0)


def test_shards_on_scene_callback_and_split(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """``on_scene`` changes no byte; the split's held-out set comes from another seed stream."""
    pytest.importorskip("womd_io.codec")
    from womd_io.codec import decode_scenario
    from womd_io.synthetic import write_synthetic_shards
    from womd_io.synthetic.shards import HELDOUT_SEED_OFFSET, write_synthetic_split
    from womd_io.tfrecord import iter_records

    ref = write_synthetic_shards(tmp_path / "ref", 3, 2, seed=5, config=SMALL)
    calls: list[int] = []
    ours = write_synthetic_shards(tmp_path / "ours", 3, 2, 5, SMALL, lambda: calls.append(1))
    assert [p.name for p in ours] == [p.name for p in ref]
    assert [p.read_bytes() for p in ours] == [p.read_bytes() for p in ref]
    assert len(calls) == 3
    seen: list[int] = []
    train, held = write_synthetic_split(
        tmp_path / "split", 3, 2, 7, SMALL, 4, lambda: seen.append(1)
    )
    assert (len(train), len(held), len(seen)) == (3, 1, 5)  # shards capped by the scene count
    assert [p.parent.name for p in (*train, *held)] == ["train"] * 3 + ["heldout"]
    held_ids = [decode_scenario(r.payload).scenario_id for r in iter_records(held[0])]
    assert held_ids == [
        generate_scenario(7 + HELDOUT_SEED_OFFSET, SMALL, index=i).scenario_id for i in range(2)
    ]
    train_ids = {decode_scenario(r.payload).scenario_id for p in train for r in iter_records(p)}
    assert not train_ids & set(held_ids)
