"""womd_io: Waymo Open Motion Dataset Scenario TFRecords to typed Parquet, without TensorFlow.

Public API::

    from womd_io import read_scenarios, read_tfrecord_scenarios, convert, Scenario
"""

from womd_io.codec import (
    DecodeError,
    decode_scenario,
    encode_scenario,
    scenario_from_proto,
    scenario_to_proto,
)
from womd_io.convert import ConvertReport, ShardResult, convert
from womd_io.reader import read_scenarios, read_tfrecord_scenarios
from womd_io.scenario import (
    BoundarySegment,
    Difficulty,
    LaneNeighbor,
    LaneType,
    MapFeature,
    MapFeatureKind,
    ObjectType,
    RoadEdgeType,
    RoadLineType,
    Scenario,
    SignalState,
    SignalStates,
    Tracks,
)
from womd_io.tfrecord import Record, RecordError, iter_records, write_records

__all__ = [
    "BoundarySegment",
    "ConvertReport",
    "DecodeError",
    "Difficulty",
    "LaneNeighbor",
    "LaneType",
    "MapFeature",
    "MapFeatureKind",
    "ObjectType",
    "Record",
    "RecordError",
    "RoadEdgeType",
    "RoadLineType",
    "Scenario",
    "ShardResult",
    "SignalState",
    "SignalStates",
    "Tracks",
    "convert",
    "decode_scenario",
    "encode_scenario",
    "iter_records",
    "read_scenarios",
    "read_tfrecord_scenarios",
    "scenario_from_proto",
    "scenario_to_proto",
    "write_records",
]
