"""Columnar form of a scene's map features (flat numpy arrays with offsets).

The fast decoder fills a :class:`MapColumns` straight from the wire bytes and the Parquet
writer turns it into Arrow list/struct columns without creating one Python object per
neighbour or boundary; :meth:`MapColumns.to_features` / :meth:`MapColumns.from_features`
convert to and from the :class:`~womd_io.scenario.MapFeature` objects of the shared contract.

Offsets arrays have one more entry than their owners: the items of owner ``i`` are
``values[off[i]:off[i + 1]]``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from womd_io.scenario import BoundarySegment, LaneNeighbor, MapFeature, MapFeatureKind

__all__ = ["MapColumns", "NeighborColumns", "offsets_of"]


def offsets_of(counts: Sequence[int] | np.ndarray) -> np.ndarray:
    """``[len(counts) + 1]`` int64 exclusive prefix sums."""
    out = np.zeros(len(counts) + 1, np.int64)
    if len(counts):
        np.cumsum(np.asarray(counts, np.int64), out=out[1:])
    return out


def _boundaries(rows: np.ndarray, a: int, z: int) -> tuple[BoundarySegment, ...]:
    return tuple(BoundarySegment(*r) for r in rows[a:z].tolist())


@dataclass(frozen=True)
class NeighborColumns:
    """One side's lane neighbours of all features.

    ``offsets`` ``[F + 1]``; ``rows`` ``[K, 5]`` int64 (feature_id, self_start_index,
    self_end_index, neighbor_start_index, neighbor_end_index); ``boundary_offsets``
    ``[K + 1]``; ``boundary_rows`` ``[M, 4]`` int64 (lane_start_index, lane_end_index,
    boundary_feature_id, boundary_type).
    """

    offsets: np.ndarray
    rows: np.ndarray
    boundary_offsets: np.ndarray
    boundary_rows: np.ndarray

    @staticmethod
    def build(
        counts: Sequence[int] | np.ndarray,
        rows: list[tuple[int, ...]],
        bcounts: Sequence[int] | np.ndarray,
        brows: list[tuple[int, ...]],
    ) -> NeighborColumns:
        return NeighborColumns(
            offsets=offsets_of(counts),
            rows=np.array(rows, np.int64).reshape(len(rows), 5),
            boundary_offsets=offsets_of(bcounts),
            boundary_rows=np.array(brows, np.int64).reshape(len(brows), 4),
        )

    def of(self, i: int) -> tuple[LaneNeighbor, ...]:
        a, z = int(self.offsets[i]), int(self.offsets[i + 1])
        if a == z:
            return ()
        bo = self.boundary_offsets
        return tuple(
            LaneNeighbor(
                r[0],
                r[1],
                r[2],
                r[3],
                r[4],
                _boundaries(self.boundary_rows, int(bo[k]), int(bo[k + 1])),
            )
            for k, r in zip(range(a, z), self.rows[a:z].tolist(), strict=True)
        )


@dataclass(frozen=True)
class MapColumns:
    """All map features of one scene, column by column (``F`` features, ``P`` points)."""

    ids: np.ndarray  # [F] int64
    kinds: np.ndarray  # [F] int8 MapFeatureKind codes
    point_offsets: np.ndarray  # [F + 1]
    points: np.ndarray  # [P, 3] float64 (may be column-major)
    lane_type: np.ndarray  # [F] int8
    speed_limit_mph: np.ndarray  # [F] float64
    interpolating: np.ndarray  # [F] bool
    line_type: np.ndarray  # [F] int8
    entry_offsets: np.ndarray
    entry_lanes: np.ndarray  # int64
    exit_offsets: np.ndarray
    exit_lanes: np.ndarray
    controlled_offsets: np.ndarray
    controlled_lanes: np.ndarray
    left_neighbors: NeighborColumns
    right_neighbors: NeighborColumns
    left_boundary_offsets: np.ndarray
    left_boundaries: np.ndarray  # [M, 4] int64
    right_boundary_offsets: np.ndarray
    right_boundaries: np.ndarray

    def __len__(self) -> int:
        return int(self.ids.shape[0])

    @staticmethod
    def assemble(
        heads: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
        scalars: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
        lists: Sequence[tuple[np.ndarray, ...]],
        neighbors: Sequence[NeighborColumns],
        boundaries: Sequence[tuple[np.ndarray, ...]],
    ) -> MapColumns:
        """From grouped columns: ``heads`` (ids, kinds, point offsets, points), ``scalars``
        (lane type, speed limit, interpolating, line type), ``lists`` (offsets, values) of
        entry, exit and controlled lanes, left / right ``neighbors`` and ``boundaries``."""
        (ids, kinds, point_offsets, points), (lane_type, speed, interp, line_type) = heads, scalars
        return MapColumns(
            ids=ids,
            kinds=kinds,
            point_offsets=point_offsets,
            points=points,
            lane_type=lane_type,
            speed_limit_mph=speed,
            interpolating=interp,
            line_type=line_type,
            entry_offsets=lists[0][0],
            entry_lanes=lists[0][1],
            exit_offsets=lists[1][0],
            exit_lanes=lists[1][1],
            controlled_offsets=lists[2][0],
            controlled_lanes=lists[2][1],
            left_neighbors=neighbors[0],
            right_neighbors=neighbors[1],
            left_boundary_offsets=boundaries[0][0],
            left_boundaries=boundaries[0][1],
            right_boundary_offsets=boundaries[1][0],
            right_boundaries=boundaries[1][1],
        )

    def to_features(self) -> tuple[MapFeature, ...]:
        """The :class:`MapFeature` objects."""
        out = []
        points = np.ascontiguousarray(self.points)
        po = self.point_offsets.tolist()
        ids = self.ids.tolist()
        kinds = self.kinds.tolist()
        lt = self.lane_type.tolist()
        sp = self.speed_limit_mph.tolist()
        it = self.interpolating.tolist()
        lnt = self.line_type.tolist()
        eo, xo, co = (
            self.entry_offsets.tolist(),
            self.exit_offsets.tolist(),
            self.controlled_offsets.tolist(),
        )
        ev, xv, cv = (
            self.entry_lanes.tolist(),
            self.exit_lanes.tolist(),
            self.controlled_lanes.tolist(),
        )
        lbo, rbo = self.left_boundary_offsets.tolist(), self.right_boundary_offsets.tolist()
        for i in range(len(ids)):
            kind = MapFeatureKind(kinds[i])
            pts = points[po[i] : po[i + 1]]
            if kind == MapFeatureKind.LANE:
                f = MapFeature(
                    id=ids[i],
                    kind=kind,
                    points=pts,
                    lane_type=lt[i],
                    speed_limit_mph=sp[i],
                    interpolating=it[i],
                    entry_lanes=tuple(ev[eo[i] : eo[i + 1]]),
                    exit_lanes=tuple(xv[xo[i] : xo[i + 1]]),
                    left_neighbors=self.left_neighbors.of(i),
                    right_neighbors=self.right_neighbors.of(i),
                    left_boundaries=_boundaries(self.left_boundaries, lbo[i], lbo[i + 1]),
                    right_boundaries=_boundaries(self.right_boundaries, rbo[i], rbo[i + 1]),
                )
            else:
                f = MapFeature(
                    id=ids[i],
                    kind=kind,
                    points=pts,
                    line_type=lnt[i],
                    controlled_lanes=tuple(cv[co[i] : co[i + 1]]),
                )
            out.append(f)
        return tuple(out)

    @staticmethod
    def from_features(features: Sequence[MapFeature]) -> MapColumns:
        """Columns of ``features`` (fields that do not apply to a kind are stored as given,
        normally their defaults)."""
        nf = len(features)
        b = _Builder(nf)
        for i, f in enumerate(features):
            b.lane_type[i] = f.lane_type
            b.speed[i] = f.speed_limit_mph
            b.interp[i] = f.interpolating
            b.line_type[i] = f.line_type
            b.add_lists(i, f.entry_lanes, f.exit_lanes, f.controlled_lanes)
            for side, nbs in ((0, f.left_neighbors), (1, f.right_neighbors)):
                b.nb_count[side][i] = len(nbs)
                for n in nbs:
                    b.nb_rows[side].append(
                        (
                            n.feature_id,
                            n.self_start_index,
                            n.self_end_index,
                            n.neighbor_start_index,
                            n.neighbor_end_index,
                        )
                    )
                    b.nb_bcount[side].append(len(n.boundaries))
                    b.nb_brows[side].extend(
                        (
                            s.lane_start_index,
                            s.lane_end_index,
                            s.boundary_feature_id,
                            s.boundary_type,
                        )
                        for s in n.boundaries
                    )
            for side, segs in ((0, f.left_boundaries), (1, f.right_boundaries)):
                b.b_count[side][i] = len(segs)
                b.b_rows[side].extend(
                    (s.lane_start_index, s.lane_end_index, s.boundary_feature_id, s.boundary_type)
                    for s in segs
                )
        npts = [f.points.shape[0] for f in features]
        pts = np.concatenate([f.points for f in features]) if nf else np.zeros((0, 3), np.float64)
        return b.finish(
            np.array([f.id for f in features], np.int64),
            np.array([int(f.kind) for f in features], np.int8),
            offsets_of(npts),
            pts,
        )


class _Builder:
    """Accumulates the per-feature Python values of a :class:`MapColumns`."""

    def __init__(self, nf: int) -> None:
        self.nf = nf
        self.lane_type = np.zeros(nf, np.int8)
        self.speed = np.zeros(nf, np.float64)
        self.interp = np.zeros(nf, bool)
        self.line_type = np.zeros(nf, np.int8)
        self.list_vals: list[list[int]] = [[], [], []]
        self.list_count = np.zeros((3, nf), np.int64)
        self.nb_count = [np.zeros(nf, np.int64), np.zeros(nf, np.int64)]
        self.nb_rows: list[list[tuple[int, ...]]] = [[], []]
        self.nb_bcount: list[list[int]] = [[], []]
        self.nb_brows: list[list[tuple[int, ...]]] = [[], []]
        self.b_count = [np.zeros(nf, np.int64), np.zeros(nf, np.int64)]
        self.b_rows: list[list[tuple[int, ...]]] = [[], []]

    def add_lists(self, i: int, *lists: Sequence[int]) -> None:
        for k, vals in enumerate(lists):
            if vals:
                self.list_vals[k].extend(vals)
                self.list_count[k, i] = len(vals)

    def finish(
        self, ids: np.ndarray, kinds: np.ndarray, point_offsets: np.ndarray, points: np.ndarray
    ) -> MapColumns:
        lists = [
            (offsets_of(self.list_count[k]), np.array(self.list_vals[k], np.int64))
            for k in range(3)
        ]
        nbs = [
            NeighborColumns.build(
                self.nb_count[s], self.nb_rows[s], self.nb_bcount[s], self.nb_brows[s]
            )
            for s in (0, 1)
        ]
        brs = [
            (
                offsets_of(self.b_count[s]),
                np.array(self.b_rows[s], np.int64).reshape(len(self.b_rows[s]), 4),
            )
            for s in (0, 1)
        ]
        return MapColumns.assemble(
            (ids, kinds, point_offsets, points),
            (self.lane_type, self.speed, self.interp, self.line_type),
            lists,
            nbs,
            brs,
        )
