"""Road network of a synthetic scene: a bent grid of two-way roads with intersections.

The map is built in a local metric frame (the global offset and rotation are applied when
the scenario is assembled). Every road carries 1-3 lanes per direction (right-hand traffic).
Lanes between two intersections are cut into pieces (their length is chosen per scene so that
the lane count meets a target drawn from ``lanes_per_scene``) at staggered
stations, so that consecutive pieces are exit/entry lanes of each other and pieces of adjacent
lanes are left/right neighbours with partial index ranges, as in WOMD maps. At every crossing,
connector lanes join each approach lane to the lanes it may continue on: straight (lane k to
lane k), left (from the leftmost lane) and right (from the rightmost lane). An intersection is
either signalised (4 protected phases, see :mod:`.signals`) or an all-way stop with a stop sign
per approach. Crosswalks lie across every leg, between the box and the stop line. Road lines
(centre double yellow, white lane separators) and road edges (kerbs with corner arcs) complete
the map. A smooth sinusoidal warp bends the whole grid so that no road is perfectly straight;
all polylines are resampled afterwards at ``point_spacing`` (0.5 m), as WOMD polylines are.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from ..scenario import BoundarySegment, LaneNeighbor, LaneType, RoadEdgeType, RoadLineType
from .config import SynthConfig
from .geometry import arc, line, turn_curve

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]
B = npt.NDArray[np.bool_]

# legs of an intersection, clockwise; E_LEG[l] points from the centre out along leg l
N_LEG, E_LEG_, S_LEG, W_LEG = 0, 1, 2, 3
E_LEG = np.array([[0.0, 1.0], [1.0, 0.0], [0.0, -1.0], [-1.0, 0.0]])


class Turn:
    """Turn codes of connector lanes (0 for ordinary road lanes)."""

    NONE = 0
    STRAIGHT = 1
    LEFT = 2
    RIGHT = 3


class Control:
    """How an intersection is controlled."""

    SIGNAL = 0
    ALL_WAY_STOP = 1


def _right(u: F64) -> F64:
    """Right-hand normal of a travel direction."""
    return np.array([u[1], -u[0]])


@dataclass
class LanePlan:
    """One lane centre before it becomes a :class:`womd_io.scenario.MapFeature`."""

    xy: F64  # [n, 2] local frame, resampled
    station: F64  # [n] position along its lane line (NaN for connectors)
    line_id: int  # lane line (road segment, direction, lane position) or -1 for connectors
    speed_mph: float
    lane_type: int = int(LaneType.SURFACE_STREET)
    entry: list[int] = field(default_factory=list)
    exit: list[int] = field(default_factory=list)
    left_neighbors: list[LaneNeighbor] = field(default_factory=list)
    right_neighbors: list[LaneNeighbor] = field(default_factory=list)
    left_boundaries: list[BoundarySegment] = field(default_factory=list)
    right_boundaries: list[BoundarySegment] = field(default_factory=list)
    intersection: int = -1
    turn: int = Turn.NONE
    approach_leg: int = -1  # connectors: the leg the vehicle comes from
    arterial: bool = False
    position: int = 0  # lane position on its road, 0 = next to the centre line
    num_positions: int = 1  # lanes per direction on its road
    width: float = 3.5


@dataclass
class LinePlan:
    """A road line or road edge polyline."""

    xy: F64
    type_code: int
    is_edge: bool


@dataclass
class CrosswalkPlan:
    polygon: F64  # [4, 2]
    a: F64  # [2] one end of the centre line (kerb to kerb)
    b: F64  # [2]
    intersection: int
    leg: int


@dataclass
class StopSignPlan:
    position: F64  # [2]
    lanes: list[int]  # controlled connector lanes (start at the stop line)


@dataclass
class IntersectionPlan:
    center: F64
    control: int
    legs: tuple[bool, bool, bool, bool]
    connectors: list[int] = field(default_factory=list)


@dataclass
class LaneTable:
    """Flat arrays of all lanes for the vectorized simulation (``L`` lanes, ``P`` points).

    ``offset``/``count`` ``[L]`` index ``xy``/``heading`` ``[P]``; points of lane ``l`` are
    uniformly ``spacing[l]`` apart, so arc position ``s`` falls in segment
    ``floor(s / spacing[l])``. ``exits`` is ``[L, D]`` padded with -1 and ``exit_cum`` the
    cumulative turn probabilities ``[L, D]`` used to pick routes.
    """

    offset: I64
    count: I64
    spacing: F64
    length: F64
    xy: F64
    heading: F64
    speed_limit: F64  # [L] m/s
    exits: I64
    exit_cum: F64
    is_connector: B
    intersection: I64
    turn: I64
    line_id: I64
    station0: F64  # [L] station of the first point (NaN for connectors)
    station1: F64
    left_line: I64  # [L] lane line to the left (-1 none); same for right
    right_line: I64
    is_entry: B  # lanes that start at the map boundary
    rightmost: B
    width: F64
    arterial: B

    @property
    def num_lanes(self) -> int:
        return int(self.offset.shape[0])

    def locate(self, lane: I64, s: F64) -> tuple[F64, F64]:
        """Positions ``[N, 2]`` and headings ``[N]`` at arc position ``s`` on ``lane``."""
        sp = self.spacing[lane]
        seg = np.clip(np.floor(s / sp).astype(np.int64), 0, self.count[lane] - 2)
        frac = np.clip(s / sp - seg, 0.0, 1.0)[:, None]
        i = self.offset[lane] + seg
        p = self.xy[i] + frac * (self.xy[i + 1] - self.xy[i])
        return p, self.heading[i]


@dataclass
class RoadNetwork:
    lanes: list[LanePlan]
    lines: list[LinePlan]
    crosswalks: list[CrosswalkPlan]
    stop_signs: list[StopSignPlan]
    intersections: list[IntersectionPlan]
    table: LaneTable
    # crosswalk conflicts on lanes: rows (lane, s where the lane crosses it, crosswalk)
    conflict_lane: I64
    conflict_s: F64  # arc position on the lane where it crosses the crosswalk centre line
    conflict_crosswalk: I64
    conflict_xy: F64  # [C, 2] where the lane centre crosses the crosswalk centre line
    crosswalk_width: float
    kerbs: list[tuple[F64, F64, float]]  # (start, end, side) of local-road kerbs for parking
    sidewalks: list[tuple[F64, F64]]  # straight sidewalk stretches (local frame)

    @property
    def num_lanes(self) -> int:
        return len(self.lanes)


class _Warp:
    """Smooth bend of the plane: ``p + A (sin(2 pi y / lam + f1), sin(2 pi x / lam + f2))``."""

    def __init__(self, rng: np.random.Generator, cfg: SynthConfig) -> None:
        self.amp = rng.uniform(*cfg.warp_amplitude)
        self.k = 2.0 * np.pi / rng.uniform(*cfg.warp_wavelength)
        self.ph = rng.uniform(0.0, 2.0 * np.pi, size=2)

    def __call__(self, p: F64) -> F64:
        out = np.array(p, dtype=np.float64, copy=True)
        out[..., 0] += self.amp * np.sin(self.k * p[..., 1] + self.ph[0])
        out[..., 1] += self.amp * np.sin(self.k * p[..., 0] + self.ph[1])
        return out


@dataclass
class _Road:
    vertical: bool
    coord: float  # x of a vertical road, y of a horizontal one
    lanes: int
    width: float
    speed: float
    arterial: bool
    stub_lo: float  # stub lengths (0 = the road ends at its first/last intersection)
    stub_hi: float

    @property
    def half(self) -> float:
        return self.lanes * self.width


def _sample_roads(
    rng: np.random.Generator, cfg: SynthConfig
) -> tuple[list[_Road], list[_Road], F64, F64]:
    rows = int(rng.integers(cfg.grid_rows[0], cfg.grid_rows[1] + 1))
    cols = int(rng.integers(cfg.grid_cols[0], cfg.grid_cols[1] + 1))
    ys = np.concatenate([[0.0], np.cumsum(rng.uniform(*cfg.block_length, size=rows - 1))])
    xs = np.concatenate([[0.0], np.cumsum(rng.uniform(*cfg.block_length, size=cols - 1))])

    def road(vertical: bool, coord: float) -> _Road:
        arterial = bool(rng.random() < cfg.arterial_probability)
        lo, hi = cfg.arterial_lanes if arterial else cfg.local_lanes
        speeds = cfg.arterial_speed_mph if arterial else cfg.local_speed_mph
        return _Road(
            vertical=vertical,
            coord=float(coord),
            lanes=int(rng.integers(lo, hi + 1)),
            width=float(rng.uniform(*cfg.lane_width)),
            speed=float(speeds[int(rng.integers(len(speeds)))]),
            arterial=arterial,
            stub_lo=float(rng.uniform(*cfg.stub_length)),
            stub_hi=float(rng.uniform(*cfg.stub_length)),
        )

    hroads = [road(False, y) for y in ys]
    vroads = [road(True, x) for x in xs]
    # drop some outer stubs (T-junctions); every intersection keeps at least three legs
    missing = np.zeros((rows, cols, 4), dtype=bool)
    cands = [(h, "lo") for h in range(rows)] + [(h, "hi") for h in range(rows)]
    cands += [(rows + v, "lo") for v in range(cols)] + [(rows + v, "hi") for v in range(cols)]
    for idx in rng.permutation(len(cands)):
        ri, end = cands[int(idx)]
        if rng.random() >= cfg.stub_drop_probability:
            continue
        if ri < rows:
            r, c, leg = ri, (0 if end == "lo" else cols - 1), (W_LEG if end == "lo" else E_LEG_)
            if cols == 1 and (missing[r, c, W_LEG] or missing[r, c, E_LEG_]):
                continue
        else:
            c = ri - rows
            r, leg = (0 if end == "lo" else rows - 1), (S_LEG if end == "lo" else N_LEG)
            if rows == 1 and (missing[r, c, S_LEG] or missing[r, c, N_LEG]):
                continue
        if missing[r, c].any():
            continue
        missing[r, c, leg] = True
        rd = hroads[ri] if ri < rows else vroads[ri - rows]
        if end == "lo":
            rd.stub_lo = 0.0
        else:
            rd.stub_hi = 0.0
    return hroads, vroads, xs, ys


class _Builder:
    def __init__(self, rng: np.random.Generator, cfg: SynthConfig) -> None:
        self.rng = rng
        self.cfg = cfg
        self.warp = _Warp(rng, cfg)
        self.lanes: list[LanePlan] = []
        self.lines: list[LinePlan] = []
        self.crosswalks: list[CrosswalkPlan] = []
        self.stop_signs: list[StopSignPlan] = []
        self.intersections: list[IntersectionPlan] = []
        self.kerbs: list[tuple[F64, F64, float]] = []
        self.sidewalks: list[tuple[F64, F64]] = []
        # (intersection, leg) -> lane indices by position, incoming (ending at the stop line)
        # and outgoing (starting at the stop line)
        self.incoming: dict[tuple[int, int], list[int]] = {}
        self.outgoing: dict[tuple[int, int], list[int]] = {}
        self.line_ids = 0
        self._lane_pts: list[F64] = []
        self._lane_st: list[F64] = []
        self._line_pts: list[F64] = []
        self._nb_pairs: list[tuple[list[int], list[int], int]] = []
        self._joins: list[tuple[int, int, int]] = []  # (connector, incoming, outgoing)

    # -- helpers -------------------------------------------------------------------------
    def _add_line(self, pts: F64, code: int, is_edge: bool) -> int:  # noqa: D401
        self._line_pts.append(pts)
        self.lines.append(LinePlan(_EMPTY, code, is_edge))
        return len(self.lines) - 1

    def _add_lane(self, pts: F64, station: F64 | None, **kw: object) -> int:
        self._lane_pts.append(pts)
        self._lane_st.append(np.full(pts.shape[0], np.nan) if station is None else station)
        self.lanes.append(LanePlan(xy=_EMPTY, station=_EMPTY, **kw))  # type: ignore[arg-type]
        return len(self.lanes) - 1

    # -- the grid ------------------------------------------------------------------------
    def build(self) -> None:
        cfg, rng = self.cfg, self.rng
        hroads, vroads, xs, ys = _sample_roads(rng, cfg)
        rows, cols = len(hroads), len(vroads)
        self.corner_radius = float(rng.uniform(3.0, 6.0))
        self.cw_width = float(rng.uniform(3.0, 4.5))
        inter_index = np.full((rows, cols), -1, dtype=np.int64)
        for r in range(rows):
            for c in range(cols):
                hr, vr = hroads[r], vroads[c]
                legs = (
                    r < rows - 1 or vr.stub_hi > 0,
                    c < cols - 1 or hr.stub_hi > 0,
                    r > 0 or vr.stub_lo > 0,
                    c > 0 or hr.stub_lo > 0,
                )
                local = not (hr.arterial or vr.arterial)
                stop = local and rng.random() < cfg.stop_sign_probability
                control = Control.ALL_WAY_STOP if stop else Control.SIGNAL
                inter_index[r, c] = len(self.intersections)
                self.intersections.append(IntersectionPlan(np.array([xs[c], ys[r]]), control, legs))
        # road segments: each road's nodes along its axis (stub ends and intersections)
        road_nodes = []
        for r, hr in enumerate(hroads):
            nodes = [(xs[0] - hr.stub_lo, -1)] if hr.stub_lo > 0 else []
            nodes += [(xs[c], int(inter_index[r, c])) for c in range(cols)]
            if hr.stub_hi > 0:
                nodes.append((xs[-1] + hr.stub_hi, -1))
            road_nodes.append((hr, nodes, [vroads[c].half for c in range(cols)]))
        for c, vr in enumerate(vroads):
            nodes = [(ys[0] - vr.stub_lo, -1)] if vr.stub_lo > 0 else []
            nodes += [(ys[r], int(inter_index[r, c])) for r in range(rows)]
            if vr.stub_hi > 0:
                nodes.append((ys[-1] + vr.stub_hi, -1))
            road_nodes.append((vr, nodes, [hroads[r].half for r in range(rows)]))
        self.piece_len = self._plan_piece_length(road_nodes, hroads, vroads)
        for rd, nodes, crossing in road_nodes:
            self._road_segments(rd, nodes, crossing)
        for i, it in enumerate(self.intersections):
            r, c = divmod(i, cols)
            self._intersection(i, it, hroads[r], vroads[c])

    def _plan_piece_length(self, road_nodes, hroads: list[_Road], vroads: list[_Road]) -> float:  # type: ignore[no-untyped-def]
        """Piece length that brings the lane count closest to a target drawn from
        ``cfg.lanes_per_scene`` (clipped to ``cfg.piece_length``).

        Connectors are fixed by the layout; every lane line of length ``L`` becomes
        ``max(1, round(L / piece))`` pieces, so the count falls as ``piece`` grows (bisection).
        """
        cfg = self.cfg
        cols = len(vroads)
        connectors = 0
        for i, it in enumerate(self.intersections):
            r, c = divmod(i, cols)
            n_leg = [vroads[c].lanes, hroads[r].lanes] * 2
            for leg in range(4):
                if not it.legs[leg]:
                    continue
                connectors += n_leg[leg] if it.legs[(leg + 2) % 4] else 0
                connectors += int(it.legs[(leg + 1) % 4]) + int(it.legs[(leg + 3) % 4])
        seg_len, seg_lines = [], []
        for rd, nodes, crossing in road_nodes:
            inter_pos = 0
            stops = []
            for _, it in nodes:
                if it < 0:
                    stops.append(0.0)
                else:
                    stops.append(self._leg_box(crossing[inter_pos])[1])
                    inter_pos += 1
            for a in range(len(nodes) - 1):
                seg_len.append(nodes[a + 1][0] - stops[a + 1] - nodes[a][0] - stops[a])
                seg_lines.append(2 * rd.lanes)
        length = np.array(seg_len)
        lines = np.array(seg_lines)
        target = self.rng.uniform(*cfg.lanes_per_scene) - connectors

        def count(piece: float) -> float:
            return float((lines * np.maximum(1, np.round(length / piece))).sum())

        lo, hi = cfg.piece_length
        if count(lo) <= target:
            return lo
        if count(hi) >= target:
            return hi
        for _ in range(30):
            mid = 0.5 * (lo + hi)
            if count(mid) > target:
                lo = mid
            else:
                hi = mid
        return 0.5 * (lo + hi)

    def _leg_box(self, cross_half: float) -> tuple[float, float]:
        """(distance from the centre to the box edge, to the stop line) along a leg."""
        box = cross_half + self.corner_radius
        return box, box + self.cw_width + 1.0

    def _road_segments(self, rd: _Road, nodes: list[tuple[float, int]], crossing: list[float]):
        _cfg, rng = self.cfg, self.rng
        axis = np.array([0.0, 1.0]) if rd.vertical else np.array([1.0, 0.0])

        def point(station: float) -> F64:
            return np.array([rd.coord, station]) if rd.vertical else np.array([station, rd.coord])

        inter_pos = 0
        offsets: list[tuple[float, float]] = []  # (box, stop line) per node
        for _, it in nodes:
            if it < 0:
                offsets.append((0.0, 0.0))
            else:
                offsets.append(self._leg_box(crossing[inter_pos]))
                inter_pos += 1
        w, n = rd.width, rd.lanes
        for a in range(len(nodes) - 1):
            (sa, ia), (sb, ib) = nodes[a], nodes[a + 1]
            (box_a, stop_a), (box_b, stop_b) = offsets[a], offsets[a + 1]
            lo, hi = sa + stop_a, sb - stop_b
            seg_len = hi - lo
            # lines: centre double yellow from stop line to stop line, edges from box to box
            self._add_line(line(point(lo), point(hi)), int(RoadLineType.SOLID_DOUBLE_YELLOW), False)
            centre_id = len(self.lines) - 1
            nrm = np.array([-axis[1], axis[0]])  # left of +axis
            edges = {}
            for side in (+1, -1):
                e0 = point(sa + box_a) + side * nrm * rd.half
                e1 = point(sb - box_b) + side * nrm * rd.half
                edges[side] = self._add_line(
                    line(e0, e1), int(RoadEdgeType.ROAD_EDGE_BOUNDARY), True
                )
                if not rd.arterial:
                    k0 = point(lo) + side * nrm * (rd.half + 1.0)
                    k1 = point(hi) + side * nrm * (rd.half + 1.0)
                    self.kerbs.append((k0, k1, side * 1.0))
                s0 = point(sa + box_a) + side * nrm * (rd.half + 3.5)
                s1 = point(sb - box_b) + side * nrm * (rd.half + 3.5)
                self.sidewalks.append((s0, s1))
            for direction in (+1, -1):
                u = axis * direction
                right = _right(u)
                start = point(lo) if direction > 0 else point(hi)
                start_node, end_node = (ia, ib) if direction > 0 else (ib, ia)
                start_leg = self._leg_of(u) if start_node >= 0 else -1
                end_leg = self._leg_of(-u) if end_node >= 0 else -1
                # separators between lanes k and k+1 (index k), broken white
                seps = []
                for k in range(n - 1):
                    off = right * (k + 1) * w
                    seps.append(
                        self._add_line(
                            line(start + off, start + off + u * seg_len),
                            int(RoadLineType.BROKEN_SINGLE_WHITE),
                            False,
                        )
                    )
                # the right edge of this direction is on side -direction relative to nrm
                right_edge = edges[-1 if direction > 0 else +1]
                pieces_by_k: list[list[int]] = []
                npieces = max(1, int(round(seg_len / self.piece_len)))
                for k in range(n):
                    self.line_ids += 1
                    line_id = self.line_ids
                    base = np.linspace(0.0, seg_len, npieces + 1)
                    if npieces > 1:
                        jit = rng.uniform(-0.3, 0.3, size=npieces - 1) * seg_len / npieces
                        base[1:-1] = np.sort(base[1:-1] + jit)
                    cuts = base
                    lane_ids: list[int] = []
                    # plan points of the whole lane line every 4 m plus the cut stations; the
                    # pieces are slices of it (sharing their end points)
                    st_all = np.unique(np.concatenate([np.arange(0.0, seg_len, 4.0), cuts]))
                    cut_at = np.searchsorted(st_all, cuts)
                    pts_all = (start + right * (k + 0.5) * w)[None, :] + st_all[:, None] * u[
                        None, :
                    ]
                    lb = BoundarySegment(0, 0, self._lid(centre_id if k == 0 else seps[k - 1]),
                                         int(RoadLineType.SOLID_DOUBLE_YELLOW if k == 0 else RoadLineType.BROKEN_SINGLE_WHITE))  # fmt: skip
                    rb = BoundarySegment(0, 0, self._lid(seps[k] if k < n - 1 else right_edge),
                                         int(RoadLineType.BROKEN_SINGLE_WHITE if k < n - 1 else RoadLineType.UNKNOWN))  # fmt: skip
                    for p in range(npieces):
                        i0, i1 = int(cut_at[p]), int(cut_at[p + 1]) + 1
                        pts, st = pts_all[i0:i1], st_all[i0:i1]
                        li = self._add_lane(
                            pts, st, line_id=line_id, speed_mph=rd.speed, position=k,
                            arterial=rd.arterial,
                            num_positions=n, width=w,
                        )  # fmt: skip
                        lane = self.lanes[li]
                        lane.left_boundaries = [lb]  # end index set once resampled
                        lane.right_boundaries = [rb]
                        if lane_ids:
                            self.lanes[lane_ids[-1]].exit.append(li)
                            lane.entry.append(lane_ids[-1])
                        lane_ids.append(li)
                    pieces_by_k.append(lane_ids)
                    if start_node >= 0:
                        self.outgoing.setdefault((start_node, start_leg), []).append(lane_ids[0])
                    if end_node >= 0:
                        self.incoming.setdefault((end_node, end_leg), []).append(lane_ids[-1])
                for k in range(n - 1):
                    self._nb_pairs.append((pieces_by_k[k], pieces_by_k[k + 1], seps[k]))

    def _lid(self, line_index: int) -> int:
        """Placeholder id of a line: its index, shifted to a feature id later."""
        return -1 - line_index

    @staticmethod
    def _leg_of(u: F64) -> int:
        """The leg whose outward direction is ``u`` (one of the four axis directions)."""
        return int(np.argmax(E_LEG @ u))

    def _neighbours(self, left: list[int], right: list[int], sep: int) -> None:
        """Mark overlapping pieces of two adjacent lane lines as neighbours.

        Stations (positions along the lane line) rise along every piece, so the index ranges
        of an overlap ``[lo, hi]`` come from ``searchsorted``.
        """
        a0 = np.array([self.lanes[a].station[0] for a in left])
        a1 = np.array([self.lanes[a].station[-1] for a in left])
        b0 = np.array([self.lanes[b].station[0] for b in right])
        b1 = np.array([self.lanes[b].station[-1] for b in right])
        lo = np.maximum(a0[:, None], b0[None, :])
        hi = np.minimum(a1[:, None], b1[None, :])
        code = int(RoadLineType.BROKEN_SINGLE_WHITE)
        for i, j in zip(*np.nonzero(hi - lo >= 1.0), strict=True):
            la, lb = self.lanes[left[i]], self.lanes[right[j]]
            l_, h_ = lo[i, j] - 1e-6, hi[i, j] + 1e-6
            sa0 = int(np.searchsorted(la.station, l_, "left"))
            sa1 = int(np.searchsorted(la.station, h_, "right")) - 1
            sb0 = int(np.searchsorted(lb.station, l_, "left"))
            sb1 = int(np.searchsorted(lb.station, h_, "right")) - 1
            if sa1 - sa0 < 1 or sb1 - sb0 < 1:
                continue
            la.right_neighbors.append(
                LaneNeighbor(right[j], sa0, sa1, sb0, sb1, (BoundarySegment(sa0, sa1, self._lid(sep), code),))
            )  # fmt: skip
            lb.left_neighbors.append(
                LaneNeighbor(left[i], sb0, sb1, sa0, sa1, (BoundarySegment(sb0, sb1, self._lid(sep), code),))
            )  # fmt: skip

    def _intersection(self, idx: int, it: IntersectionPlan, hr: _Road, vr: _Road) -> None:
        rng = self.rng
        c = it.center
        half = [vr.half, hr.half, vr.half, hr.half]  # half width of the road of each leg
        box = [hr.half + self.corner_radius, vr.half + self.corner_radius] * 2
        stop = [b + self.cw_width + 1.0 for b in box]
        speed = [vr.speed, hr.speed, vr.speed, hr.speed]
        # connectors
        for leg in range(4):
            inc = self.incoming.get((idx, leg), [])
            if not inc:
                continue
            u_in = -E_LEG[leg]
            targets = [((leg + 2) % 4, Turn.STRAIGHT), ((leg + 1) % 4, Turn.LEFT), ((leg + 3) % 4, Turn.RIGHT)]  # fmt: skip
            stop_lanes: list[int] = []
            for out_leg, turn in targets:
                out = self.outgoing.get((idx, out_leg), [])
                if not out:
                    continue
                if turn == Turn.STRAIGHT:
                    pairs = [(k, k) for k in range(min(len(inc), len(out)))]
                elif turn == Turn.LEFT:
                    pairs = [(0, 0)]
                else:
                    pairs = [(len(inc) - 1, len(out) - 1)]
                u_out = E_LEG[out_leg]
                for ki, ko in pairs:
                    a, b = self.lanes[inc[ki]], self.lanes[out[ko]]
                    # plan-frame endpoints: recompute from the leg geometry (unwarped)
                    p0 = c + E_LEG[leg] * stop[leg] + _right(u_in) * (ki + 0.5) * a.width
                    p1 = c + E_LEG[out_leg] * stop[out_leg] + _right(u_out) * (ko + 0.5) * b.width
                    pts = turn_curve(p0, u_in, p1, u_out)
                    spd = speed[leg] if turn == Turn.STRAIGHT else min(speed[leg], 15.0)
                    li = self._add_lane(
                        pts, None, line_id=-1, speed_mph=spd, intersection=idx, turn=turn,
                        approach_leg=leg, width=a.width,
                    )  # fmt: skip
                    lane = self.lanes[li]
                    self._joins.append((li, inc[ki], out[ko]))
                    lane.entry.append(inc[ki])
                    lane.exit.append(out[ko])
                    a.exit.append(li)
                    b.entry.append(li)
                    it.connectors.append(li)
                    stop_lanes.append(li)
            if it.control == Control.ALL_WAY_STOP and stop_lanes:
                pos = c + E_LEG[leg] * stop[leg] + _right(u_in) * (half[leg] + 1.5)
                self.stop_signs.append(StopSignPlan(self.warp(pos), stop_lanes))
        # crosswalks across every leg (all-way stops: each with probability 0.7)
        for leg in range(4):
            if not it.legs[leg]:
                continue
            if it.control == Control.ALL_WAY_STOP and rng.random() > 0.7:
                continue
            e = E_LEG[leg]
            f = np.array([-e[1], e[0]])
            ext = half[leg] + 0.6
            d0, d1 = box[leg], box[leg] + self.cw_width
            poly = np.stack([c + e * d0 - f * ext, c + e * d0 + f * ext, c + e * d1 + f * ext, c + e * d1 - f * ext])  # fmt: skip
            dm = 0.5 * (d0 + d1)
            self.crosswalks.append(
                CrosswalkPlan(self.warp(poly), self.warp(c + e * dm - f * (ext + 2.9)),
                              self.warp(c + e * dm + f * (ext + 2.9)), idx, leg)
            )  # fmt: skip
        # road edges around the box: corner arcs between present neighbouring legs, a straight
        # kerb across a missing leg
        rc = self.corner_radius
        for leg in range(4):
            nxt = (leg + 1) % 4
            e1, e2 = E_LEG[leg], E_LEG[nxt]
            if it.legs[leg] and it.legs[nxt]:
                centre = c + e1 * (half[nxt] + rc) + e2 * (half[leg] + rc)
                a0 = np.arctan2(*(-e2)[::-1])
                a1 = np.arctan2(*(-e1)[::-1])
                if (a1 - a0) % (2 * np.pi) > np.pi:
                    a1 = a0 - (a0 - a1) % (2 * np.pi)
                else:
                    a1 = a0 + (a1 - a0) % (2 * np.pi)
                pts = arc(centre, rc, a0, a1)
                self._add_line(pts, int(RoadEdgeType.ROAD_EDGE_BOUNDARY), True)
            elif not it.legs[leg]:
                prv = (leg + 3) % 4
                p0 = c + e1 * half[nxt] + E_LEG[prv] * (half[leg] + rc)
                p1 = c + e1 * half[nxt] + e2 * (half[leg] + rc)
                self._add_line(line(p0, p1), int(RoadEdgeType.ROAD_EDGE_BOUNDARY), True)

    # -- finish --------------------------------------------------------------------------
    def finish(self) -> RoadNetwork:
        nl = len(self.lanes)
        sp = self.cfg.point_spacing
        lane_xy, lane_st = _batch_resample(self._lane_pts, self._lane_st, sp, self.warp)
        for lane, xy, st in zip(self.lanes, lane_xy, lane_st, strict=True):
            lane.xy, lane.station = xy, st
            last = xy.shape[0] - 1
            lane.left_boundaries = [BoundarySegment(0, last, b.boundary_feature_id, b.boundary_type) for b in lane.left_boundaries]  # fmt: skip
            lane.right_boundaries = [BoundarySegment(0, last, b.boundary_feature_id, b.boundary_type) for b in lane.right_boundaries]  # fmt: skip
        for c, a, b in self._joins:
            self.lanes[c].xy[0] = self.lanes[a].xy[-1]
            self.lanes[c].xy[-1] = self.lanes[b].xy[0]
        line_xy, _ = _batch_resample(self._line_pts, None, sp, self.warp)
        for lp, xy in zip(self.lines, line_xy, strict=True):
            lp.xy = xy
        for left, right, sep in self._nb_pairs:
            self._neighbours(left, right, sep)
        # line placeholders (-1 - line index) -> feature ids after the lanes: nl + line index
        for lane in self.lanes:
            lane.left_boundaries = [_fix(b, nl) for b in lane.left_boundaries]
            lane.right_boundaries = [_fix(b, nl) for b in lane.right_boundaries]
            for attr in ("left_neighbors", "right_neighbors"):
                nbs = getattr(lane, attr)
                setattr(lane, attr, [
                    LaneNeighbor(n.feature_id, n.self_start_index, n.self_end_index,
                                 n.neighbor_start_index, n.neighbor_end_index,
                                 tuple(_fix(b, nl) for b in n.boundaries))
                    for n in nbs
                ])  # fmt: skip
        table = _lane_table(self.lanes, self.rng)
        cl, cs, cc, cxy = self._conflicts(table)
        return RoadNetwork(
            lanes=self.lanes, lines=self.lines, crosswalks=self.crosswalks,
            stop_signs=self.stop_signs, intersections=self.intersections, table=table,
            conflict_lane=cl, conflict_s=cs, conflict_crosswalk=cc, conflict_xy=cxy,
            crosswalk_width=self.cw_width,
            kerbs=[(self.warp(a), self.warp(b), s) for a, b, s in self.kerbs],
            sidewalks=[(self.warp(a), self.warp(b)) for a, b in self.sidewalks],
        )  # fmt: skip

    def _conflicts(self, tab: LaneTable) -> tuple[I64, F64, I64, F64]:
        """Where connector lanes cross crosswalk centre lines (the points where vehicles yield).

        Vectorized per crosswalk over all points of its intersection's connectors: a crossing
        is a sign change of the side of the crosswalk line between consecutive lane points,
        within the kerb-to-kerb extent; the first crossing of each lane counts.
        """
        owner = np.repeat(np.arange(tab.num_lanes), tab.count)
        cum = (np.arange(owner.shape[0]) - tab.offset[owner]) * tab.spacing[owner]
        lanes_l, s_l, cw_l, xy_l = [], [], [], []
        for ci, cw in enumerate(self.crosswalks):
            conn = np.array(self.intersections[cw.intersection].connectors, dtype=np.int64)
            if conn.size == 0:
                continue
            sel = np.flatnonzero(np.isin(owner, conn))
            p = tab.xy[sel]
            d = cw.b - cw.a
            side = d[0] * (p[:, 1] - cw.a[1]) - d[1] * (p[:, 0] - cw.a[0])
            i = np.flatnonzero((side[:-1] * side[1:] < 0) & (owner[sel[:-1]] == owner[sel[1:]]))
            if i.size == 0:
                continue
            w = side[i] / (side[i] - side[i + 1])
            x = p[i] + w[:, None] * (p[i + 1] - p[i])
            along = ((x - cw.a) @ d) / (d @ d)
            ok = (along >= 0.0) & (along <= 1.0)
            i, w, x = i[ok], w[ok], x[ok]
            ln = owner[sel[i]]
            _, first = np.unique(ln, return_index=True)
            i, w, x, ln = i[first], w[first], x[first], ln[first]
            s_c = cum[sel[i]] + w * tab.spacing[ln]
            lanes_l.append(ln)
            s_l.append(s_c)
            cw_l.append(np.full(ln.shape[0], ci, dtype=np.int64))
            xy_l.append(x)
        if not lanes_l:
            return (np.zeros(0, np.int64), np.zeros(0), np.zeros(0, np.int64), np.zeros((0, 2)))
        order_lane = np.concatenate(lanes_l)
        order = np.argsort(order_lane, kind="stable")
        return (
            order_lane[order],
            np.concatenate(s_l)[order],
            np.concatenate(cw_l)[order],
            np.concatenate(xy_l)[order],
        )


_EMPTY = np.zeros((0, 2))


def _batch_resample(
    polys: list[F64], extras: list[F64] | None, spacing: float, warp: _Warp
) -> tuple[list[F64], list[F64]]:
    """Warp and resample many plan polylines at once (one ``np.interp`` per channel).

    Polyline ``i`` of arc length ``L_i`` gets ``max(2, round(L_i / spacing) + 1)`` points,
    uniformly spaced by arc length of the warped curve, first and last points kept.
    """
    if not polys:
        return [], []
    counts = np.array([p.shape[0] for p in polys])
    pts = warp(np.concatenate(polys))
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    seg = np.hypot(np.diff(pts[:, 0]), np.diff(pts[:, 1]))
    seg = np.concatenate([[0.0], seg])
    seg[starts] = 0.0
    cum = np.cumsum(seg)
    cum -= np.repeat(cum[starts], counts)
    ends = starts + counts - 1
    length = cum[ends]
    n_out = np.maximum(2, np.round(length / spacing).astype(np.int64) + 1)
    owner = np.repeat(np.arange(len(polys)), n_out)
    o_start = np.concatenate([[0], np.cumsum(n_out)[:-1]])
    j = np.arange(owner.shape[0]) - np.repeat(o_start, n_out)
    q = length[owner] * j / (n_out[owner] - 1)
    big = float(length.max()) + 10.0
    key_in = np.repeat(np.arange(len(polys)), counts) * big + cum
    key_out = owner * big + q
    out = np.empty((owner.shape[0], 2))
    out[:, 0] = np.interp(key_out, key_in, pts[:, 0])
    out[:, 1] = np.interp(key_out, key_in, pts[:, 1])
    first, last = o_start, o_start + n_out - 1
    out[first], out[last] = pts[starts], pts[ends]
    split = np.cumsum(n_out)[:-1]
    xys = np.split(out, split)
    ex: list[F64] = []
    if extras is not None:
        fe = np.concatenate(extras)
        nan_in = np.isnan(fe)
        e = np.interp(key_out, key_in, np.where(nan_in, 0.0, fe))
        # a polyline whose channel is NaN (connectors) stays NaN
        e[np.repeat(nan_in[starts], n_out)] = np.nan
        ex = np.split(e, split)
    return xys, ex


def _fix(b: BoundarySegment, nl: int) -> BoundarySegment:
    fid = b.boundary_feature_id
    if fid < 0:
        fid = nl + (-1 - fid)
    return BoundarySegment(b.lane_start_index, b.lane_end_index, fid, b.boundary_type)


def _lane_table(lanes: list[LanePlan], rng: np.random.Generator) -> LaneTable:
    nl = len(lanes)
    count = np.array([ln.xy.shape[0] for ln in lanes], dtype=np.int64)
    offset = np.concatenate([[0], np.cumsum(count)[:-1]]).astype(np.int64)
    xy = np.concatenate([ln.xy for ln in lanes])
    seg = np.hypot(np.diff(xy[:, 0]), np.diff(xy[:, 1]))
    heading = np.arctan2(np.diff(xy[:, 1]), np.diff(xy[:, 0]))
    heading = np.concatenate([heading, [0.0]])
    last = offset + count - 1
    heading[last] = heading[last - 1]  # the last point of a lane repeats its last segment
    # uniform spacing per lane (resampled) -> length / (count - 1)
    seg_lane = np.repeat(np.arange(nl), count)[:-1]
    inner = np.ones(seg.shape[0], dtype=bool)
    inner[(offset + count - 1)[:-1]] = False  # the joins between consecutive lanes
    length = np.bincount(seg_lane[inner], weights=seg[inner], minlength=nl).astype(np.float64)
    spacing = length / (count - 1)
    deg = max(1, max(len(ln.exit) for ln in lanes))
    exits = np.full((nl, deg), -1, dtype=np.int64)
    weights = np.zeros((nl, deg))
    turn = np.array([ln.turn for ln in lanes], dtype=np.int64)
    turn_w = {Turn.NONE: 1.0, Turn.STRAIGHT: 0.6, Turn.LEFT: 0.2, Turn.RIGHT: 0.2}
    for i, ln in enumerate(lanes):
        for j, e in enumerate(ln.exit):
            exits[i, j] = e
            weights[i, j] = turn_w[int(lanes[e].turn)]
    tot = weights.sum(1, keepdims=True)
    exit_cum = np.cumsum(np.where(tot > 0, weights / np.maximum(tot, 1e-12), 0.0), axis=1)
    exit_cum[:, -1] = np.where(tot[:, 0] > 0, 1.0 + 1e-9, 0.0)
    line_id = np.array([ln.line_id for ln in lanes], dtype=np.int64)
    # lane lines to the left/right: same road direction, position -1 / +1
    left_line = np.full(nl, -1, dtype=np.int64)
    right_line = np.full(nl, -1, dtype=np.int64)
    for i, ln in enumerate(lanes):
        if ln.left_neighbors:
            left_line[i] = lanes[ln.left_neighbors[0].feature_id].line_id
        if ln.right_neighbors:
            right_line[i] = lanes[ln.right_neighbors[0].feature_id].line_id
    return LaneTable(
        offset=offset, count=count, spacing=spacing, length=length, xy=xy, heading=heading,
        speed_limit=np.array([ln.speed_mph for ln in lanes]) * 0.44704,
        exits=exits, exit_cum=exit_cum,
        is_connector=line_id < 0,
        intersection=np.array([ln.intersection for ln in lanes], dtype=np.int64),
        turn=turn, line_id=line_id,
        station0=np.array([ln.station[0] for ln in lanes]),
        station1=np.array([ln.station[-1] for ln in lanes]),
        left_line=left_line, right_line=right_line,
        is_entry=np.array([not ln.entry for ln in lanes]),
        rightmost=np.array([ln.position == ln.num_positions - 1 for ln in lanes]),
        width=np.array([ln.width for ln in lanes]),
        arterial=np.array([ln.arterial for ln in lanes]),
    )  # fmt: skip


def build_road_network(
    rng: np.random.Generator, cfg: SynthConfig, max_tries: int = 20
) -> RoadNetwork:
    """Sample a road network whose lane count lies in ``[cfg.min_lanes, cfg.max_lanes]``.

    Networks outside the range are resampled (up to ``max_tries`` times; the last one is kept).
    """
    net: RoadNetwork | None = None
    for _ in range(max_tries):
        b = _Builder(rng, cfg)
        b.build()
        net = b.finish()
        if cfg.min_lanes <= net.num_lanes <= cfg.max_lanes:
            return net
    assert net is not None
    return net
