"""The WOMD ``Scenario`` message as both decoders see it: field numbers, presence, errors.

Shared by the reference codec (:mod:`womd_io.codec`, through the protobuf API) and the fast
wire decoder (:mod:`womd_io.wire_decode`, :mod:`womd_io.wire_map`), so the two read one
declaration of the layout. Also what is decided from the top-level bytes alone: which
top-level fields are kept raw (:func:`extra_top_fields`) and whether a record is of the
``tf.Example`` variant rather than a ``Scenario`` (:func:`tf_example_feature`).

Field numbers are those of ``womd_io/proto/scenario.proto`` and ``map.proto`` (the public
WOMD wire format, ``waymo_open_dataset/protos/{scenario,map}.proto``).
"""

from __future__ import annotations

from womd_io.errors import InputError
from womd_io.scenario import MapFeatureKind
from womd_io.wire import Fallback, field_spans, read_varint

__all__ = [
    "DecodeError",
    "NotAScenarioError",
    "KNOWN_TOP_FIELDS",
    "DROPPED_TOP_FIELDS",
    "STATE_FIELDS",
    "F64_STATE",
    "F32_STATE",
    "FULL_PRESENCE",
    "SHORT_INVALID_PRESENCE",
    "KIND_FIELD",
    "POINTS_FIELD",
    "extra_top_fields",
    "tf_example_feature",
    "check_not_tf_example",
]


class DecodeError(InputError):
    """The payload is not a decodable WOMD ``Scenario`` message (a ``ValueError``)."""


class NotAScenarioError(DecodeError):
    """The payload is another message altogether (the WOMD ``tf.Example`` variant): every
    record of such a file is, so a converter stops the file instead of skipping records."""


#: top-level Scenario field numbers decoded into :class:`Scenario` (scenario.proto)
KNOWN_TOP_FIELDS = frozenset({1, 2, 4, 5, 6, 7, 8, 10, 11})
#: top-level fields dropped on purpose: 12 ``compressed_frame_laser_data`` (lidar, megabytes per
#: scene) and 13 ``frame_camera_tokens`` (public scenario.proto since WOMD v1.2 / v1.3)
DROPPED_TOP_FIELDS = frozenset({12, 13})
# features of the WOMD tf.Example variant (waymo-open-dataset tutorial
# tutorial_motion.ipynb / docs "tf.Example proto format": roadgraph_samples/*, state/*, ...)
_TF_EXAMPLE_PREFIXES = ("roadgraph_samples/", "state/", "traffic_light_state/", "scenario/")


# ObjectState field name -> field number (scenario.proto).
STATE_FIELDS: dict[str, int] = {
    "center_x": 2,
    "center_y": 3,
    "center_z": 4,
    "length": 5,
    "width": 6,
    "height": 7,
    "heading": 8,
    "velocity_x": 9,
    "velocity_y": 10,
    "valid": 11,
}
F64_STATE = ("center_x", "center_y", "center_z")
F32_STATE = ("length", "width", "height", "heading", "velocity_x", "velocity_y")
FULL_PRESENCE = sum(1 << f for f in STATE_FIELDS.values())
# WOMD writes most invalid states as just (center_z, valid=False).
SHORT_INVALID_PRESENCE = (1 << STATE_FIELDS["center_z"]) | (1 << STATE_FIELDS["valid"])

# MapFeature kind -> (name of its feature_data one-of member, name of its points field).
KIND_FIELD: dict[MapFeatureKind, tuple[str, str]] = {
    MapFeatureKind.LANE: ("lane", "polyline"),
    MapFeatureKind.ROAD_LINE: ("road_line", "polyline"),
    MapFeatureKind.ROAD_EDGE: ("road_edge", "polyline"),
    MapFeatureKind.STOP_SIGN: ("stop_sign", "position"),
    MapFeatureKind.CROSSWALK: ("crosswalk", "polygon"),
    MapFeatureKind.SPEED_BUMP: ("speed_bump", "polygon"),
    MapFeatureKind.DRIVEWAY: ("driveway", "polygon"),
}
# field number of the repeated points field inside each kind's sub-message
POINTS_FIELD = {
    MapFeatureKind.LANE: 8,
    MapFeatureKind.ROAD_LINE: 2,
    MapFeatureKind.ROAD_EDGE: 2,
    MapFeatureKind.STOP_SIGN: 2,
    MapFeatureKind.CROSSWALK: 1,
    MapFeatureKind.SPEED_BUMP: 1,
    MapFeatureKind.DRIVEWAY: 1,
}


def extra_top_fields(b: bytes) -> bytes:
    """The raw bytes (tags included, file order) of the top-level fields of a serialized
    Scenario that are neither decoded (:data:`KNOWN_TOP_FIELDS`) nor dropped on purpose."""
    skip = KNOWN_TOP_FIELDS | DROPPED_TOP_FIELDS
    try:
        spans = [(a, z) for f, a, z in field_spans(b) if f not in skip]
    except (Fallback, IndexError) as exc:
        raise DecodeError(f"undecodable Scenario proto ({len(b)} bytes): {exc}") from None
    return b"".join(b[a:z] for a, z in spans)


def tf_example_feature(b: bytes) -> str | None:
    """The first feature name when ``b`` is a ``tf.train.Example`` of the WOMD tf.Example
    variant (``Example{features=1{feature=1 map<string, Feature>}}``, feature names
    ``roadgraph_samples/*``, ``state/*``, ...), else ``None``. Reads a few bytes only."""
    try:
        p = 0
        for _ in range(2):  # Example.features (1), then Features.feature (1): both LEN fields
            key, p = read_varint(b, p)
            if key != 0x0A:
                return None
            _n, p = read_varint(b, p)
        key, p = read_varint(b, p)  # map entry: key (1) string
        if key != 0x0A:
            return None
        n, p = read_varint(b, p)
        name = b[p : p + min(n, 200)].decode("utf-8")
    except (Fallback, IndexError, UnicodeDecodeError):
        return None
    return name if name.startswith(_TF_EXAMPLE_PREFIXES) else None


def check_not_tf_example(b: bytes) -> None:
    """Raise :class:`NotAScenarioError` when ``b`` is a record of the tf.Example variant."""
    name = tf_example_feature(b)
    if name is not None:
        raise NotAScenarioError(
            f"a tf.train.Example of the WOMD tf.Example variant (feature {name!r}), not a "
            "Scenario proto: convert the Scenario files instead (WOMD folder "
            "uncompressed/scenario/, e.g. training/training.tfrecord-00000-of-01000, not "
            "uncompressed/tf_example/)"
        )
