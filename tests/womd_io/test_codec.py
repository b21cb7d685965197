"""Scenario proto <-> Scenario: the real sample, fast path == generic path, round trips."""

from __future__ import annotations

from collections import Counter
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from womd_helpers import (
    assert_features_equal,
    assert_scenarios_equal,
    f32,
    f64,
    ld,
    point,
    varint,
    vint,
)
from womd_io import codec
from womd_io.codec import (
    FULL_PRESENCE,
    SHORT_INVALID_PRESENCE,
    DecodeError,
    decode_scenario,
    decode_scenario_columns,
    decode_scenario_generic,
    default_presence,
    scenario_from_proto,
    scenario_to_proto,
)
from womd_io.columns import MapColumns
from womd_io.proto import scenario_pb2
from womd_io.scenario import (
    BoundarySegment,
    LaneNeighbor,
    MapFeature,
    MapFeatureKind,
    ObjectType,
    Scenario,
    SignalStates,
    Tracks,
)

# ---------------------------------------------------------------------------- real sample


@pytest.fixture(scope="module")
def sample(sample_payload: bytes) -> Scenario:
    return decode_scenario(sample_payload)


def test_real_sample_counts(sample: Scenario) -> None:
    s = sample
    assert s.scenario_id == "637f20cafde22ff8"
    assert s.num_steps == 91 and s.current_time_index == 10 and s.sdc_track_index == 82
    assert s.tracks.num_tracks == 83
    assert Counter(s.tracks.object_type.tolist()) == {
        ObjectType.VEHICLE: 70, ObjectType.PEDESTRIAN: 10, ObjectType.CYCLIST: 3
    }  # fmt: skip
    assert len(s.map_features) == 301
    assert Counter(f.kind.name for f in s.map_features) == {
        "LANE": 199, "ROAD_LINE": 59, "ROAD_EDGE": 28, "STOP_SIGN": 8, "CROSSWALK": 4, "SPEED_BUMP": 3
    }  # fmt: skip
    assert s.num_dynamic_map_states == 91
    assert len(s.signal_states) == 91 * 12
    assert s.tracks_to_predict.tolist() == [72, 43, 42]
    assert s.tracks_to_predict_difficulty.tolist() == [1, 1, 2]
    assert s.objects_of_interest.tolist() == []
    assert int(s.tracks.valid.sum()) == 7553 - 2877 - 80
    assert sum(f.points.shape[0] for f in s.map_features) == 10135 + 4182 + 5279 + 16 + 16 + 8


def test_real_sample_spot_values(sample: Scenario) -> None:
    tr = sample.tracks
    assert tr.center_x[0, 10] == -7792.00341796875
    assert tr.center_y[0, 10] == -6685.171875
    assert tr.center_z[0, 10] == pytest.approx(-184.5689706293688)
    assert tr.length[0, 10] == np.float32(4.776679039001465)
    assert tr.heading[0, 10] == np.float32(-1.5452821254730225)
    assert tr.valid[0, 10]
    assert sample.timestamps_seconds[:3].tolist() == [0.0, 0.10002, 0.20004]
    ss = sample.signal_states
    assert (ss.step[:12] == 0).all() and ss.lane_id[:3].tolist() == [431, 432, 443]
    assert ss.state[2] == 4  # LANE_STATE_STOP
    assert ss.stop_point[0].tolist() == [
        -7811.1817935320987,
        -6717.7573872755256,
        -185.15017390612329,
    ]
    stop = next(f for f in sample.map_features if f.id == 594)
    assert stop.kind == MapFeatureKind.STOP_SIGN and stop.controlled_lanes == (213, 212, 211, 210)
    assert stop.points.tolist() == [[-7884.1124340439, -6739.4958825923331, -182.66587433825791]]
    lane = next(
        f for f in sample.map_features if f.kind == MapFeatureKind.LANE and f.left_neighbors
    )
    nb = lane.left_neighbors[0]
    assert isinstance(nb, LaneNeighbor) and isinstance(nb.boundaries[0], BoundarySegment)


def test_fast_path_taken_and_equal_to_generic(sample_payload: bytes, sample: Scenario) -> None:
    scn, cols = codec._fast_decode(sample_payload)  # raises _Fallback if the fast path bailed out
    assert isinstance(cols, MapColumns) and len(cols) == 301
    fast = replace(scn, map_features=cols.to_features())
    generic = decode_scenario_generic(sample_payload)
    assert_scenarios_equal(fast, generic)
    assert_scenarios_equal(sample, generic)
    assert generic.tracks.present is not None
    assert set(np.unique(generic.tracks.present).tolist()) == {
        FULL_PRESENCE,
        SHORT_INVALID_PRESENCE,
    }


def test_decode_scenario_columns_matches(sample_payload: bytes, sample: Scenario) -> None:
    scn, cols = decode_scenario_columns(sample_payload)
    assert scn.map_features == ()
    assert_scenarios_equal(replace(scn, map_features=cols.to_features()), sample)
    again = MapColumns.from_features(sample.map_features).to_features()
    for a, b in zip(again, sample.map_features, strict=True):
        assert_features_equal(a, b)


def test_round_trip_real_sample_bytes_identical(sample_payload: bytes, sample: Scenario) -> None:
    original = scenario_pb2.Scenario.FromString(sample_payload)
    rebuilt = scenario_to_proto(sample)
    assert rebuilt == original
    assert rebuilt.SerializeToString() == sample_payload


def test_lidar_and_camera_fields_are_ignored(sample_payload: bytes, sample: Scenario) -> None:
    # validation/training records may carry compressed lidar (12) and camera tokens (13)
    extra = ld(12, ld(1, b"\x00" * 300)) + ld(13, ld(1, b"token"))
    payload = ld(12, b"x" * 200) + sample_payload + extra  # unknown fields anywhere at top level
    assert_scenarios_equal(decode_scenario(payload), sample)
    codec._fast_decode(payload)  # still the fast path
    rebuilt = scenario_to_proto(decode_scenario(payload))
    with_lidar = scenario_pb2.Scenario.FromString(payload)
    with_lidar.DiscardUnknownFields()
    assert rebuilt == with_lidar


def test_test_split_like_eleven_steps(sample: Scenario) -> None:
    t = 11
    tr = sample.tracks
    short_tracks = Tracks(
        object_id=tr.object_id,
        object_type=tr.object_type,
        **{n: getattr(tr, n)[:, :t] for n in codec.STATE_FIELDS},
        present=tr.present[:, :t],  # type: ignore[index]
    )
    keep = sample.signal_states.step < t
    ss = sample.signal_states
    short = replace(
        sample,
        timestamps_seconds=sample.timestamps_seconds[:t],
        tracks=short_tracks,
        signal_states=SignalStates(
            ss.step[keep], ss.lane_id[keep], ss.state[keep], ss.stop_point[keep]
        ),
        num_dynamic_map_states=t,
    )
    payload = scenario_to_proto(short).SerializeToString()
    back = decode_scenario(payload)
    assert back.num_steps == 11 and back.tracks.center_x.shape == (83, 11)
    assert_scenarios_equal(back, short)
    assert_scenarios_equal(back, decode_scenario_generic(payload))


def test_undecodable_payload() -> None:
    for bad in (b"\xff\xff\xff\xff", b"\x12\x50abc", b"\x0b\x01"):
        with pytest.raises(DecodeError, match="undecodable Scenario proto"):
            decode_scenario(bad)


def test_track_state_count_mismatch_is_an_error() -> None:
    payload = f64(1, 0.0) + f64(1, 0.1) + ld(2, vint(1, 5) + ld(3, f64(2, 1.0)))
    with pytest.raises(DecodeError, match=r"track 0 \(id 5\) has 1 states but the scenario has 2"):
        decode_scenario(payload)


# ---------------------------------------------------------------------------- hand-made wire


def test_non_canonical_wire_falls_back_or_matches() -> None:
    """Orders, duplicates, missing fields, interleaving and long messages the serializers
    never write: the fast decoder must agree with upb on every one."""
    states_a = [
        # reversed field order
        vint(11, 1) + f32(10, 0.5) + f32(9, 1.5) + f32(8, 0.25) + f32(7, 1.0) + f32(6, 2.0)
        + f32(5, 4.0) + f64(4, 3.0) + f64(3, 2.0) + f64(2, 1.0),
        # duplicated center_x (last wins), no valid
        f64(2, 9.0) + f64(2, 7.0),
        # empty state
        b"",
    ]  # fmt: skip
    states_b = [f64(4, -0.5) + vint(11, 0), f64(2, 1.0) + vint(11, 1), f64(3, 2.0)]
    track_a = vint(1, 7) + vint(2, 1) + b"".join(ld(3, s) for s in states_a)
    track_b = b"".join(ld(3, s) for s in states_b) + vint(2, 2) + vint(1, 8)  # ids after states
    lane = (
        f64(1, 25.0) + vint(2, 2) + vint(3, 1)
        + ld(8, point(1, 2, 3)) + ld(9, varint(11) + varint(12))  # entry lanes between points
        + ld(8, point(4, 5))  # point without z
        + ld(11, vint(1, 13) + vint(2, 0) + vint(3, 4) + ld(6, vint(1, 0) + vint(2, 4) + vint(3, 99)))
        + ld(14, vint(1, 0) + vint(2, 3) + vint(3, 98) + vint(4, 1))
    )  # fmt: skip
    long_line = vint(1, 3) + b"".join(ld(2, point(i, i, i)) for i in range(10))
    crosswalk = b"".join(ld(1, point(i, -i, 0)) for i in range(4))
    stop = vint(1, 21) + vint(1, 22) + ld(2, point(7, 8, 9))
    feats = [
        ld(8, vint(1, 21) + ld(3, lane)),
        ld(8, vint(1, 30) + ld(4, long_line)),
        ld(8, vint(1, 31) + ld(8, crosswalk)),
        ld(8, vint(1, 32) + ld(7, stop)),
        ld(8, vint(1, 33) + ld(7, vint(1, 21))),  # stop sign without a position
        ld(8, vint(1, 34) + ld(10, b"")),  # empty driveway
    ]
    dms = [ld(7, ld(1, vint(1, 21) + vint(2, 6) + ld(3, point(1, 1, 1)))), ld(7, b""), ld(7, b"")]
    payload = (
        ld(5, b"abc") + f64(1, 0.0) + f64(1, 0.1) + f64(1, 0.2) + vint(10, 1) + vint(6, 1)
        + ld(2, track_a) + ld(2, track_b) + b"".join(feats) + b"".join(dms)
        + vint(4, 8) + ld(11, vint(1, 1) + vint(2, 2)) + vint(6, (1 << 64) - 1)  # sdc -1, last wins
    )  # fmt: skip
    fast = decode_scenario(payload)
    generic = decode_scenario_generic(payload)
    assert_scenarios_equal(fast, generic)
    assert generic.sdc_track_index == -1 and generic.objects_of_interest.tolist() == [8]
    assert generic.tracks.center_x[0].tolist() == [1.0, 7.0, 0.0]
    assert generic.tracks.object_id.tolist() == [7, 8]
    assert generic.map_features[0].entry_lanes == (11, 12)
    assert generic.map_features[0].points.tolist() == [[1, 2, 3], [4, 5, 0]]
    assert generic.map_features[4].points.shape == (0, 3)
    # a variant the fast path accepts (no interleaving, canonical points) is taken fast
    payload2 = payload.replace(feats[0], b"")
    codec._fast_decode(payload2)
    assert_scenarios_equal(decode_scenario(payload2), decode_scenario_generic(payload2))


def test_long_sub_messages_fall_back() -> None:
    big_state = f64(2, 1.0) + b"".join(f32(5, float(i)) for i in range(30))  # > 127 bytes
    payload = f64(1, 0.0) + ld(2, vint(1, 1) + ld(3, big_state))
    assert len(big_state) > 127
    assert_scenarios_equal(decode_scenario(payload), decode_scenario_generic(payload))
    assert decode_scenario(payload).tracks.length[0, 0] == np.float32(29.0)


# ---------------------------------------------------------------------------- random scenes


@st.composite
def scenarios(draw: st.DrawFn) -> Scenario:
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    n = draw(st.integers(0, 5))
    t = draw(st.sampled_from([1, 11, 91]))
    valid = rng.random((n, t)) < 0.7
    big = rng.normal(0, 5000, (3, n, t)) * valid
    small = (rng.normal(0, 3, (6, n, t)) * valid).astype(np.float32)
    if n:
        small[:, 0, 0] = 0.0  # some zero-valued fields of valid states
    tracks = Tracks(
        object_id=rng.integers(-5, 2**31 - 1, n),
        object_type=rng.integers(0, 5, n).astype(np.int8),
        center_x=big[0], center_y=big[1], center_z=big[2],
        length=small[0], width=small[1], height=small[2],
        heading=small[3], velocity_x=small[4], velocity_y=small[5],
        valid=valid,
    )  # fmt: skip
    feats = []
    for _ in range(draw(st.integers(0, 6))):
        kind = MapFeatureKind(draw(st.sampled_from([int(k) for k in MapFeatureKind])))
        p = 1 if kind == MapFeatureKind.STOP_SIGN else int(rng.integers(0, 40))
        pts = rng.normal(0, 3000, (p, 3))
        extra: dict = {}
        if kind == MapFeatureKind.LANE:
            seg = BoundarySegment(0, int(rng.integers(0, 9)), int(rng.integers(0, 99)), 2)
            extra = dict(
                lane_type=int(rng.integers(0, 4)),
                speed_limit_mph=float(rng.integers(0, 70)),
                interpolating=bool(rng.random() < 0.5),
                entry_lanes=tuple(int(x) for x in rng.integers(0, 2**40, int(rng.integers(0, 3)))),
                exit_lanes=(1, 2),
                left_neighbors=(LaneNeighbor(5, 0, 3, 1, 4, (seg, seg)),),
                right_boundaries=(seg,),
            )
        elif kind in (MapFeatureKind.ROAD_LINE, MapFeatureKind.ROAD_EDGE):
            extra = dict(line_type=int(rng.integers(0, 3)))
        elif kind == MapFeatureKind.STOP_SIGN:
            extra = dict(controlled_lanes=(3, 4))
        feats.append(MapFeature(id=int(rng.integers(0, 2**40)), kind=kind, points=pts, **extra))
    s = int(rng.integers(0, 4))
    steps = np.sort(rng.integers(0, t, s)).astype(np.int32)
    k = min(n, 2)
    return Scenario(
        scenario_id=draw(st.text("0123456789abcdef", min_size=0, max_size=16)),
        timestamps_seconds=np.arange(t) * 0.1,
        current_time_index=min(10, t - 1),
        sdc_track_index=n - 1,
        tracks=tracks,
        map_features=tuple(feats),
        signal_states=SignalStates(
            step=steps,
            lane_id=rng.integers(0, 1000, s),
            state=rng.integers(0, 9, s).astype(np.int8),
            stop_point=rng.normal(0, 100, (s, 3)),
        ),
        num_dynamic_map_states=t,
        tracks_to_predict=np.arange(k, dtype=np.int32),
        tracks_to_predict_difficulty=np.full(k, 1, np.int8),
        objects_of_interest=tracks.object_id[:k].astype(np.int32),
    )


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(scn=scenarios())
def test_random_round_trip(scn: Scenario) -> None:
    payload = scenario_to_proto(scn).SerializeToString()
    fast = decode_scenario(payload)
    assert_scenarios_equal(fast, decode_scenario_generic(payload))
    assert_scenarios_equal(fast, scn, check_present=False)
    tr = scn.tracks
    expected = default_presence(
        tr.valid, *(getattr(tr, n) for n in codec.STATE_FIELDS if n != "valid")
    )
    np.testing.assert_array_equal(fast.tracks.present, expected)
    assert scenario_to_proto(fast) == scenario_pb2.Scenario.FromString(payload)
    assert scenario_from_proto(scenario_to_proto(fast)).scenario_id == scn.scenario_id


def test_signals_enums_and_ints_edge_cases() -> None:
    canonical = ld(1, vint(1, 2**40) + vint(2, 6) + ld(3, point(1, 2, 3)))
    negative = ld(1, vint(1, -5) + vint(2, 8) + ld(3, point(4, 5, 6)))
    base = f64(1, 0.0) + ld(2, vint(1, -3) + vint(2, 3) + ld(3, f64(2, 1.0)))
    payload = base + ld(7, canonical + negative)
    codec._fast_decode(payload)  # canonical lane states (10-byte negative varint too): fast path
    fast, generic = decode_scenario(payload), decode_scenario_generic(payload)
    assert_scenarios_equal(fast, generic)
    assert fast.signal_states.lane_id.tolist() == [2**40, -5]
    assert fast.signal_states.state.tolist() == [6, 8]
    assert fast.tracks.object_id.tolist() == [-3]
    # out-of-range enum values (closed proto2 enums: upb reads the default) and a lane state
    # without a stop point: the fast path must agree with upb
    odd = ld(1, vint(1, 7) + vint(2, 9)) + ld(1, vint(2, 1) + vint(1, 8))
    for p in (base + ld(7, odd), f64(1, 0.0) + ld(2, vint(1, 1) + vint(2, 9) + ld(3, b""))):
        assert_scenarios_equal(decode_scenario(p), decode_scenario_generic(p))
    assert decode_scenario(base + ld(7, odd)).signal_states.state.tolist() == [0, 1]


def test_lane_fields_negative_and_large_values() -> None:
    seg = BoundarySegment(-1, 2**31 - 1, -(2**40), 8)
    nb = LaneNeighbor(-(2**50), -2, 3, -(2**31), 5, (seg, BoundarySegment(0, 0, 0, 0)))
    lane = MapFeature(
        id=-7,
        kind=MapFeatureKind.LANE,
        points=np.zeros((2, 3)),
        lane_type=3,
        speed_limit_mph=-0.0,
        interpolating=True,
        entry_lanes=(-1, 2**62, 0),
        exit_lanes=(),
        left_neighbors=(nb,),
        right_neighbors=(nb, nb),
        left_boundaries=(seg,),
        right_boundaries=(),
    )
    bare = MapFeature(id=8, kind=MapFeatureKind.LANE, points=np.zeros((0, 3)))
    scn = Scenario(
        scenario_id="x",
        timestamps_seconds=np.zeros(0),
        current_time_index=0,
        sdc_track_index=0,
        tracks=Tracks(
            object_id=np.zeros(0, np.int64),
            object_type=np.zeros(0, np.int8),
            **{n: np.zeros((0, 0)) for n in codec.STATE_FIELDS if n != "valid"},
            valid=np.zeros((0, 0), bool),
        ),
        map_features=(lane, bare, lane),
        signal_states=SignalStates.empty(),
        num_dynamic_map_states=0,
    )
    payload = scenario_to_proto(scn).SerializeToString()
    codec._fast_decode(payload)  # no fallback
    fast = decode_scenario(payload)
    assert_scenarios_equal(fast, decode_scenario_generic(payload))
    assert fast.map_features[0].left_neighbors == (nb,)
    assert fast.map_features[0].left_boundaries == (seg,) and fast.map_features[0].interpolating
    assert fast.map_features[2].entry_lanes == (-1, 2**62, 0)
    assert fast.map_features[2].right_neighbors == (nb, nb)
    assert fast.map_features[1].left_neighbors == () and fast.map_features[1].speed_limit_mph == 0.0


# ---------------------------------------------------------------------------- vectorized wire


def _lane_scene(*lanes: bytes, extra_feats: tuple[bytes, ...] = ()) -> bytes:
    """A scene with one timestamp, no tracks and the given LaneCenter bodies as features."""
    feats = [ld(8, vint(1, 100 + i) + ld(3, body)) for i, body in enumerate(lanes)]
    return ld(5, b"s") + f64(1, 0.0) + b"".join(feats) + b"".join(extra_feats)


def test_wire_packed_varints() -> None:
    from womd_io import wire

    vals = [0, 1, 127, 128, 300, 2**31 - 1, 2**40, (1 << 64) - 1, (1 << 64) - 5]
    raw = b"".join(varint(v) for v in vals)
    buf = np.frombuffer(raw + b"\x00" * 4, np.uint8)
    assert wire.as_int32(np.array(vals, np.uint64)).tolist()[-1] == -5
    # packed, in three ranges (one empty)
    pv, pc = wire.packed_varints(buf, np.array([0, 3, 3]), np.array([3, 3, len(raw)]))
    assert pv.tolist() == vals and pc.tolist() == [3, 0, len(vals) - 3]
    with pytest.raises(wire.Fallback):  # packed range ending inside a varint
        wire.packed_varints(buf, np.array([3]), np.array([4]))


def test_lane_tail_variants_fast_and_exact() -> None:
    """Lane sub-messages the serializers may write differently: unpacked and packed lists
    mixed, repeated scalars (last wins), unknown fields, messages over 127 bytes (2-byte
    lengths), a long head, points interleaved with other fields. All taken by the fast path."""
    seg = lambda a, b, fid, t: vint(1, a) + vint(2, b) + vint(3, fid) + vint(4, t)  # noqa: E731
    nb = lambda fid, k: (  # noqa: E731
        vint(1, fid) + vint(2, 0) + vint(3, 300) + vint(4, 1) + vint(5, 2**20)
        + b"".join(ld(6, seg(i, i + 200, 5000 + i, i % 9)) for i in range(k))
    )  # fmt: skip
    pts = b"".join(ld(8, point(i, -i, 0.5)) for i in range(5))
    lanes = [
        # unpacked + packed entry lanes (order kept), lane type twice (last wins)
        f64(1, 35.0) + vint(2, 1) + vint(2, 2) + pts
        + vint(9, 7) + ld(9, varint(8) + varint(2**35)) + vint(9, 9) + ld(10, b"")
        + ld(11, nb(44, 12)) + ld(12, nb(45, 0) + vint(15, 3)) + ld(13, seg(0, 4, 9, 2))
        + ld(14, seg(1, 2, 3, 8) + vint(2, 5)),  # boundary with lane_end_index twice
        # unknown fields in the head, longer than the head window
        vint(15, 1) + ld(7, b"x" * 40) + f64(1, 15.0) + pts + vint(10, 3),
        # no head at all, interpolating written as 2 (any non-zero is true)
        pts + vint(3, 2),
        b"",  # empty lane
        # points interleaved with another field (upb appends them in wire order)
        ld(8, point(1, 2, 3)) + vint(2, 1) + ld(8, point(4, 5, 6)),
    ]  # fmt: skip
    payload = _lane_scene(*lanes)
    codec._fast_decode(payload)  # no fallback
    fast, generic = decode_scenario(payload), decode_scenario_generic(payload)
    assert_scenarios_equal(fast, generic)
    f0 = fast.map_features[0]
    assert f0.entry_lanes == (7, 8, 2**35, 9) and f0.lane_type == 2
    assert len(f0.left_neighbors[0].boundaries) == 12 and f0.left_neighbors[0].self_end_index == 300
    assert f0.right_boundaries == (BoundarySegment(1, 5, 3, 8),)
    assert fast.map_features[1].exit_lanes == (3,) and fast.map_features[2].interpolating
    assert fast.map_features[3].points.shape == (0, 3)
    assert fast.map_features[4].points.tolist() == [[1, 2, 3], [4, 5, 6]]


@pytest.mark.parametrize(
    "lane",
    [
        vint(2, 9) + ld(8, point(1, 2, 3)),  # lane type out of range (closed enum)
        ld(8, point(1, 2, 3)) + ld(11, vint(2, 1) + ld(6, vint(4, 12))),  # boundary type 12
        ld(8, point(1, 2, 3)) + f64(9, 1.0),  # entry lanes with a wrong wire type
        ld(8, point(1, 2, 3)) + ld(11, f32(2, 1.0)),  # neighbour index with a wrong wire type
        ld(8, point(1, 2, 3)) + ld(9, b"\x80"),  # packed list ending inside a varint
    ],
)
def test_lane_variants_outside_the_fast_path_fall_back(lane: bytes) -> None:
    payload = _lane_scene(lane)
    with pytest.raises(codec._Fallback):
        codec._fast_decode(payload)
    try:
        generic = decode_scenario_generic(payload)
    except DecodeError:
        with pytest.raises(DecodeError):
            decode_scenario(payload)
        return
    assert_scenarios_equal(decode_scenario(payload), generic)


def test_line_types_and_stop_sign_lanes() -> None:
    feats = (
        ld(8, vint(1, 1) + ld(4, vint(1, 8) + ld(2, point(0, 0, 0)))),  # road line type 8
        ld(8, vint(1, 2) + ld(5, vint(1, 2) + vint(1, 1) + ld(2, point(1, 1, 1)))),  # twice
        ld(
            8, vint(1, 3) + ld(7, ld(1, varint(5) + varint(6)) + vint(1, 7) + ld(2, point(2, 2, 2)))
        ),
        ld(8, vint(1, 4) + ld(7, ld(2, point(3, 3, 3)) + vint(1, 9))),  # lanes after position
    )
    payload = _lane_scene(extra_feats=feats)
    codec._fast_decode(payload)
    fast = decode_scenario(payload)
    assert_scenarios_equal(fast, decode_scenario_generic(payload))
    assert [f.line_type for f in fast.map_features[:2]] == [8, 1]
    assert fast.map_features[2].controlled_lanes == (5, 6, 7)
    assert fast.map_features[3].controlled_lanes == (9,)
    bad = _lane_scene(extra_feats=(ld(8, vint(1, 1) + ld(5, vint(1, 3))),))  # edge type 3
    with pytest.raises(codec._Fallback):
        codec._fast_decode(bad)
    assert_scenarios_equal(decode_scenario(bad), decode_scenario_generic(bad))


def test_non_canonical_points_and_states_stay_on_the_fast_path() -> None:
    """Records outside the copied layouts (a point without z, fields in another order, an
    invalid state with every field) are decoded field by field, still without upb."""
    line = vint(1, 2) + ld(2, point(1, 2)) + ld(2, f64(3, 9.0) + f64(1, 7.0) + f64(2, 8.0))
    line += ld(2, point(4, 5, 6))
    full_invalid = (
        b"".join(f64(f, 0.5) for f in (2, 3, 4))
        + b"".join(f32(f, 0.25) for f in range(5, 11))
        + vint(11, 0)
    )
    track = vint(1, 3) + vint(2, 1) + ld(3, full_invalid) + ld(3, f64(4, 1.0) + vint(11, 0))
    payload = f64(1, 0.0) + f64(1, 0.1) + ld(2, track) + ld(8, vint(1, 5) + ld(4, line))
    codec._fast_decode(payload)
    fast = decode_scenario(payload)
    assert_scenarios_equal(fast, decode_scenario_generic(payload))
    assert fast.map_features[0].points.tolist() == [[1, 2, 0], [7, 8, 9], [4, 5, 6]]
    assert fast.tracks.center_x[0].tolist() == [0.5, 0.0] and not fast.tracks.valid.any()
    assert fast.tracks.present[0].tolist() == [FULL_PRESENCE, SHORT_INVALID_PRESENCE]
