"""The reference codec between the WOMD ``Scenario`` proto and :class:`womd_io.scenario.Scenario`.

* :func:`scenario_from_proto` - a parsed ``womd_io.proto.scenario_pb2.Scenario`` read field by
  field through the protobuf API (the reference every other reader is checked against).
* :func:`scenario_to_proto` / :func:`encode_scenario` - the inverse. The rebuilt message equals
  the original (``==``) except for the lidar (12) and camera-token (13) fields, which are not
  kept. Top-level fields outside the public schema are kept as raw bytes
  (:attr:`Scenario.extra_fields`) and written back after the known fields; unknown fields
  inside nested messages (tracks, map features, ...) are not kept.
  Presence follows the WOMD files: every scalar of a map feature, neighbour, boundary,
  signal state, track and required prediction is written even when zero (WOMD writes
  them so), ``LaneCenter.interpolating`` only when true, and ``ObjectState`` fields exactly
  as recorded in :attr:`Tracks.present` (or :func:`default_presence` when absent).
* :func:`decode_scenario` / :func:`decode_scenario_columns` - from serialized bytes: the fast
  wire decoder (:mod:`womd_io.wire_decode`) first; whatever it does not handle falls back to
  ``Scenario.FromString`` + :func:`scenario_from_proto` (:func:`decode_scenario_generic`),
  so both give identical results (tests check this field by field).

Field numbers and the constants both decoders share live in :mod:`womd_io.proto_fields`.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np
from google.protobuf.message import DecodeError as _PbDecodeError

from womd_io.columns import MapColumns
from womd_io.proto import map_pb2, scenario_pb2
from womd_io.proto_fields import (
    DROPPED_TOP_FIELDS,
    F32_STATE,
    F64_STATE,
    FULL_PRESENCE,
    KIND_FIELD,
    KNOWN_TOP_FIELDS,
    SHORT_INVALID_PRESENCE,
    STATE_FIELDS,
    DecodeError,
    NotAScenarioError,
    check_not_tf_example,
    extra_top_fields,
    tf_example_feature,
)
from womd_io.scenario import (
    BoundarySegment,
    LaneNeighbor,
    MapFeature,
    MapFeatureKind,
    Scenario,
    SignalStates,
    Tracks,
)
from womd_io.wire import Fallback as _Fallback
from womd_io.wire import message_fields as _fields  # noqa: F401 - used by the codec tests

__all__ = [
    "DecodeError",
    "NotAScenarioError",
    "KNOWN_TOP_FIELDS",
    "DROPPED_TOP_FIELDS",
    "tf_example_feature",
    "STATE_FIELDS",
    "FULL_PRESENCE",
    "SHORT_INVALID_PRESENCE",
    "default_presence",
    "tracks_presence",
    "scenario_from_proto",
    "scenario_to_proto",
    "decode_scenario",
    "decode_scenario_generic",
    "decode_scenario_columns",
    "encode_scenario",
    "extra_top_fields",
]

_NAME_KIND = {name: kind for kind, (name, _) in KIND_FIELD.items()}


# --------------------------------------------------------------------------------------
# reference path: the protobuf API
# --------------------------------------------------------------------------------------


def default_presence(valid: np.ndarray, *fields: np.ndarray) -> np.ndarray:
    """Canonical WOMD presence bitmask for ObjectStates, ``[N, T]`` uint16.

    Valid states carry every field; an invalid state whose fields other than ``center_z``
    are all zero carries (``center_z``, ``valid``); other invalid states carry every field.
    ``fields`` are the other nine state arrays, ``[N, T]`` each, in :data:`STATE_FIELDS` order
    without ``valid`` (``center_z`` third, which is ignored in the test).
    """
    others = [f for i, f in enumerate(fields) if i != 2]
    all_zero = np.ones(valid.shape, bool)
    for f in others:
        all_zero &= f == 0
    out = np.full(valid.shape, FULL_PRESENCE, np.uint16)
    out[~valid & all_zero] = SHORT_INVALID_PRESENCE
    return out


def tracks_presence(tr: Tracks) -> np.ndarray:
    """``tr.present``, or the canonical WOMD presence when it is None (``[N, T]`` uint16)."""
    if tr.present is not None:
        return tr.present
    return default_presence(tr.valid, *(getattr(tr, n) for n in STATE_FIELDS if n != "valid"))


def _boundary_from_proto(b: map_pb2.BoundarySegment) -> BoundarySegment:
    return BoundarySegment(
        lane_start_index=b.lane_start_index,
        lane_end_index=b.lane_end_index,
        boundary_feature_id=b.boundary_feature_id,
        boundary_type=b.boundary_type,
    )


def _neighbor_from_proto(n: map_pb2.LaneNeighbor) -> LaneNeighbor:
    return LaneNeighbor(
        feature_id=n.feature_id,
        self_start_index=n.self_start_index,
        self_end_index=n.self_end_index,
        neighbor_start_index=n.neighbor_start_index,
        neighbor_end_index=n.neighbor_end_index,
        boundaries=tuple(_boundary_from_proto(b) for b in n.boundaries),
    )


def _points_array(points: object) -> np.ndarray:
    pts = [(p.x, p.y, p.z) for p in points]  # type: ignore[attr-defined]
    return np.array(pts, np.float64).reshape(len(pts), 3)


def _feature_from_sub(
    fid: int, kind: MapFeatureKind, sub: object, points: np.ndarray
) -> MapFeature:
    """A MapFeature from its kind's sub-message (points given separately)."""
    if kind == MapFeatureKind.LANE:
        lane: map_pb2.LaneCenter = sub  # type: ignore[assignment]
        return MapFeature(
            id=fid,
            kind=kind,
            points=points,
            lane_type=lane.type,
            speed_limit_mph=lane.speed_limit_mph,
            interpolating=lane.interpolating,
            entry_lanes=tuple(lane.entry_lanes),
            exit_lanes=tuple(lane.exit_lanes),
            left_neighbors=tuple(_neighbor_from_proto(n) for n in lane.left_neighbors),
            right_neighbors=tuple(_neighbor_from_proto(n) for n in lane.right_neighbors),
            left_boundaries=tuple(_boundary_from_proto(b) for b in lane.left_boundaries),
            right_boundaries=tuple(_boundary_from_proto(b) for b in lane.right_boundaries),
        )
    if kind in (MapFeatureKind.ROAD_LINE, MapFeatureKind.ROAD_EDGE):
        return MapFeature(id=fid, kind=kind, points=points, line_type=sub.type)  # type: ignore[attr-defined]
    if kind == MapFeatureKind.STOP_SIGN:
        return MapFeature(
            id=fid,
            kind=kind,
            points=points,
            controlled_lanes=tuple(sub.lane),  # type: ignore[attr-defined]
        )
    return MapFeature(id=fid, kind=kind, points=points)


def _map_feature_from_proto(f: map_pb2.MapFeature) -> MapFeature:
    which = f.WhichOneof("feature_data")
    if which is None:
        raise DecodeError(f"map feature {f.id}: no feature_data set")
    kind = _NAME_KIND[which]
    sub = getattr(f, which)
    if kind == MapFeatureKind.STOP_SIGN:
        pts = (
            np.array([[sub.position.x, sub.position.y, sub.position.z]], np.float64)
            if sub.HasField("position")
            else np.zeros((0, 3), np.float64)
        )
    else:
        pts = _points_array(getattr(sub, KIND_FIELD[kind][1]))
    return _feature_from_sub(f.id, kind, sub, pts)


def scenario_from_proto(msg: scenario_pb2.Scenario) -> Scenario:
    """Generic conversion of a parsed ``Scenario`` message (lidar/camera fields ignored;
    other unknown top-level fields kept as raw bytes in ``extra_fields``)."""
    return Scenario(
        scenario_id=msg.scenario_id,
        timestamps_seconds=np.array(msg.timestamps_seconds, np.float64),
        current_time_index=msg.current_time_index,
        sdc_track_index=msg.sdc_track_index,
        tracks=_tracks_from_proto(msg),
        map_features=tuple(_map_feature_from_proto(f) for f in msg.map_features),
        signal_states=_signals_from_proto(msg),
        num_dynamic_map_states=len(msg.dynamic_map_states),
        tracks_to_predict=np.array([r.track_index for r in msg.tracks_to_predict], np.int32),
        tracks_to_predict_difficulty=np.array(
            [r.difficulty for r in msg.tracks_to_predict], np.int8
        ),
        objects_of_interest=np.array(list(msg.objects_of_interest), np.int32),
        extra_fields=_message_extra_fields(msg),
    )


def _tracks_from_proto(msg: scenario_pb2.Scenario) -> Tracks:
    """``[N, T]`` state arrays of all tracks, with the presence of every field as read."""
    sid = msg.scenario_id
    n = len(msg.tracks)
    t = len(msg.timestamps_seconds)
    for i, tr in enumerate(msg.tracks):
        if len(tr.states) != t:
            raise DecodeError(
                f"scenario {sid}: track {i} (id {tr.id}) has {len(tr.states)} states "
                f"but the scenario has {t} timestamps"
            )
    f64: dict[str, Any] = {k: np.zeros((n, t), np.float64) for k in F64_STATE}
    f32: dict[str, Any] = {k: np.zeros((n, t), np.float32) for k in F32_STATE}
    valid = np.zeros((n, t), bool)
    present = np.zeros((n, t), np.uint16)
    num = {fd.name: fd.number for fd in scenario_pb2.ObjectState.DESCRIPTOR.fields}
    for i, tr in enumerate(msg.tracks):
        for j, s in enumerate(tr.states):
            mask = 0
            for fd, value in s.ListFields():
                mask |= 1 << num[fd.name]
                name = fd.name
                if name in f64:
                    f64[name][i, j] = value
                elif name in f32:
                    f32[name][i, j] = value
                else:
                    valid[i, j] = value
            present[i, j] = mask
    return Tracks(
        object_id=np.array([tr.id for tr in msg.tracks], np.int64),
        object_type=np.array([tr.object_type for tr in msg.tracks], np.int8),
        **f64,
        **f32,
        valid=valid,
        present=present,
    )


def _signals_from_proto(msg: scenario_pb2.Scenario) -> SignalStates:
    """The lane states of all dynamic map states, one row each, in step order."""
    steps, lanes, states, stops = [], [], [], []
    for step, dms in enumerate(msg.dynamic_map_states):
        for ls in dms.lane_states:
            steps.append(step)
            lanes.append(ls.lane)
            states.append(ls.state)
            stops.append((ls.stop_point.x, ls.stop_point.y, ls.stop_point.z))
    return SignalStates(
        step=np.array(steps, np.int32),
        lane_id=np.array(lanes, np.int64),
        state=np.array(states, np.int8),
        stop_point=np.array(stops, np.float64).reshape(len(stops), 3),
    )


def decode_scenario_generic(payload: bytes) -> Scenario:
    """``Scenario.FromString`` + :func:`scenario_from_proto` (the reference for the fast path)."""
    check_not_tf_example(payload)
    try:
        msg = scenario_pb2.Scenario.FromString(payload)
    except _PbDecodeError as exc:
        raise DecodeError(f"undecodable Scenario proto ({len(payload)} bytes): {exc}") from None
    return scenario_from_proto(msg)


# --------------------------------------------------------------------------------------
# proto building
# --------------------------------------------------------------------------------------


def _set_boundary(dst: map_pb2.BoundarySegment, b: BoundarySegment) -> None:
    dst.lane_start_index = b.lane_start_index
    dst.lane_end_index = b.lane_end_index
    dst.boundary_feature_id = b.boundary_feature_id
    dst.boundary_type = b.boundary_type  # type: ignore[assignment]


def _set_points(dst: object, pts: np.ndarray) -> None:
    for x, y, z in pts.tolist():
        dst.add(x=x, y=y, z=z)  # type: ignore[attr-defined]


def _fill_map_feature(dst: map_pb2.MapFeature, f: MapFeature) -> None:
    dst.id = f.id
    name, _ = KIND_FIELD[f.kind]
    sub = getattr(dst, name)
    sub.SetInParent()
    if f.kind == MapFeatureKind.LANE:
        _fill_lane(sub, f)
    elif f.kind in (MapFeatureKind.ROAD_LINE, MapFeatureKind.ROAD_EDGE):
        sub.type = f.line_type
        _set_points(sub.polyline, f.points)
    elif f.kind == MapFeatureKind.STOP_SIGN:
        sub.lane.extend(f.controlled_lanes)
        if f.points.shape[0] > 1:
            raise ValueError(f"stop sign {f.id}: points must have at most one row")
        if f.points.shape[0] == 1:
            x, y, z = f.points[0].tolist()
            sub.position.x, sub.position.y, sub.position.z = x, y, z
    else:
        _set_points(sub.polygon, f.points)


def _fill_lane(sub: map_pb2.LaneCenter, f: MapFeature) -> None:
    """A lane's scalars (``interpolating`` only when true, as WOMD writes it), points and links."""
    sub.speed_limit_mph = f.speed_limit_mph
    sub.type = f.lane_type  # type: ignore[assignment]
    if f.interpolating:
        sub.interpolating = True
    _set_points(sub.polyline, f.points)
    sub.entry_lanes.extend(f.entry_lanes)
    sub.exit_lanes.extend(f.exit_lanes)
    for src, tgt in (
        (f.left_neighbors, sub.left_neighbors),
        (f.right_neighbors, sub.right_neighbors),
    ):
        for nb in src:
            d = tgt.add()
            d.feature_id = nb.feature_id
            d.self_start_index = nb.self_start_index
            d.self_end_index = nb.self_end_index
            d.neighbor_start_index = nb.neighbor_start_index
            d.neighbor_end_index = nb.neighbor_end_index
            for b in nb.boundaries:
                _set_boundary(d.boundaries.add(), b)
    for bsrc, btgt in (
        (f.left_boundaries, sub.left_boundaries),
        (f.right_boundaries, sub.right_boundaries),
    ):
        for b in bsrc:
            _set_boundary(btgt.add(), b)


def scenario_to_proto(scn: Scenario) -> scenario_pb2.Scenario:
    """Rebuild the ``Scenario`` message (everything but lidar 12 / camera 13; the
    ``extra_fields`` bytes come back as unknown fields after the known ones)."""
    msg = scenario_pb2.Scenario()
    msg.scenario_id = scn.scenario_id
    msg.timestamps_seconds.extend(scn.timestamps_seconds.tolist())
    msg.current_time_index = scn.current_time_index
    msg.sdc_track_index = scn.sdc_track_index
    _add_tracks(msg, scn.tracks)
    _add_signals(msg, scn.signal_states, scn.num_dynamic_map_states)
    for f in scn.map_features:
        _fill_map_feature(msg.map_features.add(), f)
    msg.objects_of_interest.extend(scn.objects_of_interest.tolist())
    for k, d in zip(
        scn.tracks_to_predict.tolist(), scn.tracks_to_predict_difficulty.tolist(), strict=True
    ):
        msg.tracks_to_predict.add(track_index=k, difficulty=d)  # type: ignore[arg-type]
    if scn.extra_fields:
        # unknown to our schema, so upb keeps them as unknown fields, serialized last
        msg.MergeFromString(scn.extra_fields)
    return msg


def _add_tracks(msg: scenario_pb2.Scenario, tr: Tracks) -> None:
    """Append every track, each state with exactly the fields its presence mask names."""
    present = tracks_presence(tr)
    cols = {name: getattr(tr, name).tolist() for name in STATE_FIELDS}
    pres = present.tolist()
    bits = [(name, 1 << num) for name, num in STATE_FIELDS.items()]
    for i in range(tr.num_tracks):
        t = msg.tracks.add()
        t.id = int(tr.object_id[i])
        t.object_type = int(tr.object_type[i])  # type: ignore[assignment]
        for j in range(tr.num_steps):
            mask = pres[i][j]
            kwargs = {name: cols[name][i][j] for name, bit in bits if mask & bit}
            t.states.add(**kwargs)


def _add_signals(msg: scenario_pb2.Scenario, ss: SignalStates, num_steps: int) -> None:
    """``num_steps`` dynamic map states, each with its rows of ``ss``."""
    for _ in range(num_steps):
        msg.dynamic_map_states.add()
    for step, lane, state, (x, y, z) in zip(
        ss.step.tolist(),
        ss.lane_id.tolist(),
        ss.state.tolist(),
        ss.stop_point.tolist(),
        strict=True,
    ):
        ls = msg.dynamic_map_states[step].lane_states.add()
        ls.lane = lane
        ls.state = state  # type: ignore[assignment]
        ls.stop_point.x, ls.stop_point.y, ls.stop_point.z = x, y, z


def _message_extra_fields(msg: scenario_pb2.Scenario) -> bytes:
    """Unknown top-level fields of a parsed message (what upb kept), without 12/13."""
    rest = scenario_pb2.Scenario()
    rest.CopyFrom(msg)
    for fd in scenario_pb2.Scenario.DESCRIPTOR.fields:
        rest.ClearField(fd.name)
    raw = rest.SerializeToString()
    return extra_top_fields(raw) if raw else b""


# --------------------------------------------------------------------------------------
# entry points: the fast path, with the reference path as its fallback
# --------------------------------------------------------------------------------------


def _fast_decode(b: bytes) -> tuple[Scenario, MapColumns]:
    """:func:`womd_io.wire_decode.fast_decode`, imported on first use: it loads the compiled
    walkers (numba), which readers of Parquet never need."""
    from womd_io.wire_decode import fast_decode

    return fast_decode(b)


# what the fast path may raise on a layout it does not handle (or on truncated bytes)
_FAST_ERRORS = (_Fallback, IndexError, ValueError, UnicodeDecodeError, _PbDecodeError)


def decode_scenario(payload: bytes) -> Scenario:
    """Decode a serialized ``Scenario`` (fast path; identical to :func:`decode_scenario_generic`).

    Raises :class:`DecodeError` when the bytes are not a decodable ``Scenario``.
    """
    b = bytes(payload)
    check_not_tf_example(b)
    try:
        scn, cols = _fast_decode(b)
    except _FAST_ERRORS:
        return decode_scenario_generic(b)
    return replace(scn, map_features=cols.to_features())


def decode_scenario_columns(payload: bytes) -> tuple[Scenario, MapColumns]:
    """Like :func:`decode_scenario` but the map features come as :class:`MapColumns` (the
    returned scenario's ``map_features`` is empty): what the Parquet writer needs, without
    creating a Python object per neighbour and boundary."""
    b = bytes(payload)
    check_not_tf_example(b)
    try:
        return _fast_decode(b)
    except _FAST_ERRORS:
        scn = decode_scenario_generic(b)
        return replace(scn, map_features=()), MapColumns.from_features(scn.map_features)


def encode_scenario(scn: Scenario) -> bytes:
    """Serialize ``scn`` as a ``Scenario`` message (the bytes of :func:`scenario_to_proto`)."""
    return scenario_to_proto(scn).SerializeToString()
