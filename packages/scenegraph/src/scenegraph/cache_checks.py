"""Integrity of the graph cache: sealed JSON records and the structural check of one scene.

* :func:`seal` / :func:`read_sealed`: a sidecar or manifest carries the CRC-32C of its own
  canonical JSON (``"seal"``), so a flipped byte that still parses as JSON (a digit of a count,
  a letter of a scenario id) is caught as surely as broken JSON.
* :func:`check_scene` and :func:`check_graph`: the cheap structural check every scene read runs
  before its arrays are used: Arrow validation of the single-row batch, the sidecar's id and
  node and edge counts, every column's length (from the schema), then, on the converted graph,
  :meth:`~scenegraph.graph.SceneGraph.validate` at ``Check.CSR``: per relation ``indptr``
  (over receivers) starting at 0, non-decreasing, ending at the edge count, and ``indices``
  inside the sender node set (dtypes and shapes hold by construction: the reader makes every
  array with the schema's). A corrupt shard therefore raises
  :class:`CacheError` naming the file and scene, never an out-of-range index deep inside a
  model. Float payloads are covered only by the CRC-32C (``open_cache(..., verify=True)``,
  ``scenegraph verify``).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pyarrow as pa
from womd_io.errors import ExitCode, IntegrityError
from womd_io.integrity import Crc32c, read_json, write_json

from scenegraph.config import GraphConfig
from scenegraph.graph import Check, GraphInvariantError, SceneGraph
from scenegraph.schema import SCHEMA, GraphSchema, Lead

SEAL = "seal"


class CacheError(IntegrityError):
    """A cache that cannot be used as asked: corrupt or incomplete (exit code 4), or not there,
    built with another config, ambiguous (exit code 1). The message names the file."""


def _canonical(obj: dict[str, Any]) -> bytes:
    body = {k: v for k, v in obj.items() if k != SEAL}
    return json.dumps(body, sort_keys=True, separators=(",", ":")).encode("utf-8")


def seal(obj: dict[str, Any]) -> dict[str, Any]:
    """``obj`` with ``"seal"``: the CRC-32C of its canonical JSON (without the seal)."""
    crc = Crc32c()
    crc.update(_canonical(obj))
    return {**obj, SEAL: crc.hexdigest()}


def write_sealed(path: Path | str, obj: dict[str, Any]) -> None:
    """Write ``seal(obj)`` atomically as stable JSON (equal content gives equal bytes)."""
    write_json(path, seal(obj))


def read_sealed(path: Path | str) -> dict[str, Any]:
    """A sealed JSON record (a local path or a URL); :class:`CacheError` naming ``path`` when
    broken or tampered."""
    try:
        obj = read_json(path)
    except IntegrityError as exc:
        raise CacheError(str(exc)) from None
    except FileNotFoundError:
        raise CacheError(f"{path}: missing", ExitCode.INPUT) from None
    if not isinstance(obj, dict):
        raise CacheError(f"{path}: not a JSON object")
    if SEAL not in obj:
        raise CacheError(
            f"{path}: no seal (written by an older scenegraph?); rebuild with `scenegraph build`"
        )
    if seal(obj)[SEAL] != obj[SEAL]:
        raise CacheError(f"{path}: content does not match its seal (corrupt)")
    return obj


@dataclass(frozen=True)
class SceneCounts:
    """What the sidecar records of one scene: id, node counts, edges per relation."""

    scenario_id: str
    num_agents: int
    num_lanes: int
    num_edges: dict[str, int]


def _fail(where: str, what: str) -> CacheError:
    return CacheError(f"{where}: {what} (corrupt; rebuild with `scenegraph build`)")


def _check_lengths(
    cols: dict[str, pa.Array],
    shapes: dict[str, tuple[int, ...]],
    counts: SceneCounts,
    where: str,
    schema: GraphSchema,
) -> None:
    nodes = {schema.agents.name: counts.num_agents, schema.lanes.name: counts.num_lanes}
    for name, _, f, count in schema.columns():
        if f.lead is Lead.EDGES:
            lead = counts.num_edges[count]
        else:  # nodes, or the CSR over receivers: indptr [N_dst + 1]
            lead = nodes[count] + (f.lead is Lead.ROW_POINTERS)
        want = lead * math.prod(shapes[name])
        got = len(cols[name].values)
        if got != want:
            raise _fail(where, f"column {name} holds {got} values, expected {want}")


def check_scene(
    batch: pa.RecordBatch,
    shapes: dict[str, tuple[int, ...]],
    counts: SceneCounts,
    where: str,
    schema: GraphSchema = SCHEMA,
) -> None:
    """Raise :class:`CacheError` (naming ``where``) unless ``batch`` can be read as a scene.

    ``shapes``: trailing shape of every column (``scenegraph.cache_schema.cache_shapes``);
    ``counts``: the sidecar's record of this scene. Arrow validity, id, node counts and every
    column's length (so the arrays reshape); the graph itself is checked by
    :func:`check_graph` after the conversion.
    """
    try:
        batch.validate(full=True)
    except (pa.ArrowException, ValueError) as exc:
        raise _fail(where, f"invalid Arrow data ({exc})") from None
    if batch.num_rows != 1:
        raise _fail(where, f"record batch holds {batch.num_rows} rows, expected 1")
    cols = dict(zip(batch.schema.names, batch.columns, strict=True))
    sid = cols["scenario_id"][0].as_py()
    if sid != counts.scenario_id:
        raise _fail(where, f"scenario id {sid!r}, its sidecar says {counts.scenario_id!r}")
    for key, want in (("num_agents", counts.num_agents), ("num_lanes", counts.num_lanes)):
        got = cols[key][0].as_py()
        if got != want:
            raise _fail(where, f"{key} {got}, its sidecar says {want}")
    _check_lengths(cols, shapes, counts, where, schema)


def check_graph(
    g: SceneGraph, where: str, config: GraphConfig, schema: GraphSchema = SCHEMA
) -> None:
    """:meth:`SceneGraph.validate` at ``Check.CSR`` (row pointers, sender ranges) as a
    :class:`CacheError` naming ``where``, so a corrupt shard never reaches a model as an
    out-of-range index. Cost: O(edges), vectorised."""
    try:
        g.validate(config, schema, level=Check.CSR)
    except GraphInvariantError as exc:
        raise _fail(where, exc.detail) from None


__all__ = [
    "CacheError",
    "SceneCounts",
    "check_graph",
    "check_scene",
    "read_sealed",
    "seal",
    "write_sealed",
]
