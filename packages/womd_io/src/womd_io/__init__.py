"""womd_io: Waymo Open Motion Dataset Scenario TFRecords to typed Parquet, without TensorFlow.

The public API is the names in ``__all__``, imported from the package itself::

    from womd_io import convert, read_scenarios, verify_dataset, Scenario
    from womd_io import SynthConfig, generate_scenario, write_synthetic_shards

- converting and reading: :func:`convert` (TFRecord shards to Parquet, resumable),
  :func:`read_scenarios` (Parquet or TFRecord back to :class:`Scenario`),
  :func:`read_tfrecord_scenarios`, :func:`dataset_shards`, :func:`verify_dataset`;
- the scene: :class:`Scenario` and its parts (:class:`Tracks`, :class:`MapFeature`,
  :class:`SignalStates`, the WOMD enums);
- bytes: :func:`decode_scenario` / :func:`encode_scenario` (a serialized ``Scenario`` proto),
  :func:`iter_records` / :func:`write_records` (TFRecord framing), :func:`crc32c_file` and
  :func:`source_fingerprint`;
- synthetic scenes: :class:`SynthConfig`, :func:`generate_scenario`, :func:`generate_scene`,
  :func:`write_synthetic_shards`, and the interaction probes (:func:`generate_probe`, ...);
- errors: :class:`ExitCode` and the error kinds every command reports;
- artifacts: :func:`atomic_path`, :func:`atomic_write_bytes`, :func:`atomic_write_text` (every
  file the project writes appears complete under its name or not at all);
- worker processes: :func:`exit_with_parent` (a process-pool ``initializer``: a worker ends
  with its parent, ``kill -9`` included).

The modules (``womd_io.codec``, ``womd_io.wire_decode``, ``womd_io.tables``, ...) are the
implementation: importable by path for the other packages of the project, but not part of
the public API. ``womd_io.proto`` holds the generated classes of the WOMD protos (the wire
schema, ``scenario_pb2``/``map_pb2``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from womd_io.lazy import export_lazily

if TYPE_CHECKING:
    from womd_io.atomic import atomic_path, atomic_write_bytes, atomic_write_text
    from womd_io.codec import decode_scenario, encode_scenario
    from womd_io.convert import ConvertReport, ShardResult, convert
    from womd_io.engine import EngineKind, import_ray
    from womd_io.errors import ExitCode, InputError, IntegrityError, OutputError, UserError
    from womd_io.integrity import crc32c_file, source_fingerprint
    from womd_io.proto_fields import DecodeError, NotAScenarioError
    from womd_io.reader import (
        PartialDatasetWarning,
        dataset_shards,
        read_scenarios,
        read_tfrecord_scenarios,
    )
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
    from womd_io.shards import DatasetCheck, verify_dataset
    from womd_io.synthetic import (
        ProbeConfig,
        ProbeFamily,
        ProbeScene,
        SynthConfig,
        SyntheticScene,
        generate_probe,
        generate_scenario,
        generate_scene,
        points_along,
        probe_ego_path,
        probe_oracle,
        write_synthetic_shards,
        write_synthetic_split,
    )
    from womd_io.tfrecord import Record, RecordError, iter_records, write_records
    from womd_io.workers import exit_with_parent

# public name -> defining module; imported on first use (PEP 562) so that ``import womd_io``
# (and the CLI's --help) does not load numpy, pyarrow and protobuf
_LAZY = {
    **dict.fromkeys(("atomic_path", "atomic_write_bytes", "atomic_write_text"), "womd_io.atomic"),
    **dict.fromkeys(("ConvertReport", "ShardResult", "convert"), "womd_io.convert"),
    **dict.fromkeys(("EngineKind", "import_ray"), "womd_io.engine"),
    **dict.fromkeys(
        ("ExitCode", "InputError", "IntegrityError", "OutputError", "UserError"), "womd_io.errors"
    ),
    **dict.fromkeys(("crc32c_file", "source_fingerprint"), "womd_io.integrity"),
    **dict.fromkeys(("DecodeError", "NotAScenarioError"), "womd_io.proto_fields"),
    **dict.fromkeys(("decode_scenario", "encode_scenario"), "womd_io.codec"),
    **dict.fromkeys(
        ("PartialDatasetWarning", "dataset_shards", "read_scenarios", "read_tfrecord_scenarios"),
        "womd_io.reader",
    ),
    **dict.fromkeys(
        ("BoundarySegment", "Difficulty", "LaneNeighbor", "LaneType", "MapFeature",
         "MapFeatureKind", "ObjectType", "RoadEdgeType", "RoadLineType", "Scenario",
         "SignalState", "SignalStates", "Tracks"),
        "womd_io.scenario",
    ),
    **dict.fromkeys(("DatasetCheck", "verify_dataset"), "womd_io.shards"),
    **dict.fromkeys(
        ("ProbeConfig", "ProbeFamily", "ProbeScene", "SynthConfig", "SyntheticScene",
         "generate_probe", "generate_scenario", "generate_scene", "points_along",
         "probe_ego_path", "probe_oracle",
         "write_synthetic_shards", "write_synthetic_split"),
        "womd_io.synthetic",
    ),
    **dict.fromkeys(("Record", "RecordError", "iter_records", "write_records"), "womd_io.tfrecord"),
    "exit_with_parent": "womd_io.workers",
}  # fmt: skip


export_lazily(__name__, _LAZY)


__all__ = [
    "BoundarySegment",
    "ConvertReport",
    "DatasetCheck",
    "DecodeError",
    "Difficulty",
    "EngineKind",
    "ExitCode",
    "InputError",
    "IntegrityError",
    "LaneNeighbor",
    "LaneType",
    "MapFeature",
    "MapFeatureKind",
    "NotAScenarioError",
    "ObjectType",
    "OutputError",
    "PartialDatasetWarning",
    "ProbeConfig",
    "ProbeFamily",
    "ProbeScene",
    "Record",
    "RecordError",
    "RoadEdgeType",
    "RoadLineType",
    "Scenario",
    "ShardResult",
    "SignalState",
    "SignalStates",
    "SynthConfig",
    "SyntheticScene",
    "Tracks",
    "UserError",
    "atomic_path",
    "atomic_write_bytes",
    "atomic_write_text",
    "convert",
    "crc32c_file",
    "dataset_shards",
    "decode_scenario",
    "encode_scenario",
    "exit_with_parent",
    "generate_probe",
    "generate_scenario",
    "generate_scene",
    "import_ray",
    "iter_records",
    "points_along",
    "probe_ego_path",
    "probe_oracle",
    "read_scenarios",
    "read_tfrecord_scenarios",
    "source_fingerprint",
    "verify_dataset",
    "write_records",
    "write_synthetic_shards",
    "write_synthetic_split",
]
