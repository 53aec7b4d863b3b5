"""Geometry and the map builder of the procedural generator: polyline primitives (straight
lines, arcs tangent to two lines, the possibly curved reference line a road is laid along) and
`_Map`, into which a layout (generator_layouts.py) writes its road polylines, lanes and their
topology, signals and phases, crosswalks, stop signs, sidewalks, parking strips and pedestrian
crossings, and which then gives the scene's RoadGraph and the drivers' LaneNetwork. Conventions
as in generator.py.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from opted_sim.scenes.driver_routes import LaneNetwork, resample_polyline
from opted_sim.scenes.model import LineColour, LineStyle, RoadGraph, RoadType


# ---------------------------------------------------------------------------------------------
# Geometry
_STEP = 0.5          # m, vertex spacing of the geometry before map resampling


def _smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def _line(p0: np.ndarray, p1: np.ndarray) -> np.ndarray:
    count = max(int(np.ceil(np.hypot(*(p1 - p0)) / _STEP)), 1) + 1
    return p0 + np.linspace(0.0, 1.0, count)[:, None] * (p1 - p0)


def _turn(p0, d0, p1, d1, radius=None) -> np.ndarray:
    """Polyline from p0 (heading d0) to p1 (heading d1): straight, a circular arc tangent to both
    lines, straight. radius None: the largest arc that fits (no straight part on one side)."""
    a, b = np.linalg.solve(np.column_stack([d0, d1]), p1 - p0)   # p0 + a d0 = p1 - b d1
    corner = p0 + a * d0
    turn = np.arctan2(d0[0] * d1[1] - d0[1] * d1[0], d0 @ d1)
    half_tan = np.tan(0.5 * abs(turn))
    if radius is None:
        radius = min(a, b) / half_tan
    tangent = radius * half_tan
    t1, t2 = corner - tangent * d0, corner + tangent * d1
    left = np.array([-d0[1], d0[0]]) * np.sign(turn)
    centre = t1 + radius * left
    start = np.arctan2(*(t1 - centre)[::-1])
    count = max(int(np.ceil(radius * abs(turn) / _STEP)), 2) + 1
    angles = start + np.linspace(0.0, turn, count)
    arc = centre + radius * np.stack([np.cos(angles), np.sin(angles)], 1)
    parts = [_line(p0, t1)[:-1] if a - tangent > 1e-6 else np.zeros((0, 2)), arc,
             _line(t2, p1)[1:] if b - tangent > 1e-6 else np.zeros((0, 2))]
    return np.concatenate(parts)


@dataclass(frozen=True, eq=False)
class _Reference:
    """A road's reference line sampled every _STEP m: sigma (n,), xy (n, 2), heading (n,)."""

    sigma: np.ndarray
    xy: np.ndarray
    heading: np.ndarray

    def offset(self, y, lo: float, hi: float, reverse: bool = False) -> np.ndarray:
        """Points at lateral offset y (scalar or (n,), + left) for sigma in [lo, hi]."""
        y = np.broadcast_to(np.asarray(y, np.float64), self.sigma.shape)
        keep = (self.sigma >= lo - 1e-9) & (self.sigma <= hi + 1e-9)
        normal = np.stack([-np.sin(self.heading), np.cos(self.heading)], 1)
        pts = (self.xy + y[:, None] * normal)[keep]
        return pts[::-1] if reverse else pts

    def stations(self, lo: float, hi: float, reverse: bool = False) -> np.ndarray:
        keep = (self.sigma >= lo - 1e-9) & (self.sigma <= hi + 1e-9)
        return -self.sigma[keep][::-1] if reverse else self.sigma[keep]


def _reference(rng, length: float, curvature: tuple[float, float] | None) -> _Reference:
    """A reference line centred on the origin; curved roads get one or two bends."""
    sigma = np.linspace(0.0, length, int(round(length / _STEP)) + 1)
    step = sigma[1] - sigma[0]
    kappa = np.zeros_like(sigma)
    if curvature is not None:
        bends = rng.integers(1, 3)
        for centre in np.linspace(0.0, length, bends + 2)[1:-1]:
            span = rng.uniform(0.25, 0.45) * length / bends
            ramp = 0.3 * span
            k = rng.uniform(*curvature) * rng.choice([-1.0, 1.0])
            x = np.abs(sigma - centre - rng.uniform(-0.1, 0.1) * span)
            kappa += k * (1.0 - _smoothstep((x - 0.5 * span + ramp) / ramp))
    heading = rng.uniform(-np.pi, np.pi) + np.concatenate(
        [[0.0], np.cumsum(0.5 * (kappa[1:] + kappa[:-1]) * step)])
    tangent = np.stack([np.cos(heading), np.sin(heading)], 1)
    xy = np.concatenate([[[0.0, 0.0]], np.cumsum(0.5 * (tangent[1:] + tangent[:-1]) * step, 0)])
    return _Reference(sigma, xy - xy[len(xy) // 2], heading)


# ---------------------------------------------------------------------------------------------
# The map a layout writes
@dataclass
class _Strip:
    """A line along which agents are placed: path (n, 2), the heading to give them (n,)."""

    path: np.ndarray
    heading: np.ndarray


@dataclass
class _Crossing:
    """A pedestrian crossing path across crosswalk `crosswalk`: (3, 2) sidewalk - kerb ... kerb -
    sidewalk; arc range [road_lo, road_hi] of the path lies on the carriageway."""

    path: np.ndarray
    crosswalk: int
    road_lo: float
    road_hi: float


class _Map:
    """Road polylines and the lane network as a layout accumulates them."""

    def __init__(self):
        self.polylines, self.types, self.styles, self.colours = [], [], [], []
        self.lane_polyline = []            # road-graph index of each lane
        self.centrelines, self.stations, self.successors = [], [], []
        self.left, self.right, self.change_left, self.change_right = [], [], [], []
        self.dead_end, self.entry_signal, self.entry_stop, self.spawn = [], [], [], []
        self.crosswalk_polygons = []
        self.signal_lanes = []             # the approach lane of each signal
        self.parking: list[_Strip] = []
        self.sidewalks: list[np.ndarray] = []
        self.crossings: list[_Crossing] = []
        self.phases: list[list[int]] = []  # signals showing GO together, in cycle order

    def _add(self, points, kind, style=LineStyle.UNKNOWN, colour=LineColour.UNKNOWN) -> int:
        self.polylines.append(np.asarray(points, np.float64))
        self.types.append(kind)
        self.styles.append(style)
        self.colours.append(colour)
        return len(self.polylines) - 1

    def lane(self, points, stations=None, spawn=True, dead_end=False) -> int:
        self.lane_polyline.append(self._add(points, RoadType.LANE))
        self.centrelines.append(np.asarray(points, np.float64))
        self.stations.append(stations)
        self.successors.append([])
        for column, value in ((self.left, -1), (self.right, -1), (self.change_left, -1),
                              (self.change_right, -1), (self.dead_end, dead_end),
                              (self.entry_signal, -1), (self.entry_stop, -1),
                              (self.spawn, spawn)):
            column.append(value)
        return len(self.centrelines) - 1

    def connect(self, lane: int, successor: int):
        self.successors[lane].append(successor)

    def beside(self, left: int, right: int, change: bool):
        """`left` runs beside `right` on its left, same direction; change: lane changes allowed."""
        self.left[right], self.right[left] = left, right
        if change:
            self.change_left[right], self.change_right[left] = left, right

    def line(self, points, style: LineStyle, colour: LineColour):
        self._add(points, RoadType.ROAD_LINE, style, colour)

    def edge(self, points):
        self._add(points, RoadType.ROAD_EDGE)

    def crosswalk(self, polygon) -> int:
        self._add(polygon, RoadType.CROSSWALK)
        self.crosswalk_polygons.append(np.asarray(polygon, np.float64))
        return len(self.crosswalk_polygons) - 1

    def stop_sign(self, point):
        self._add(np.asarray(point, np.float64)[None], RoadType.STOP_SIGN)

    def signal(self, lane: int) -> int:
        self.signal_lanes.append(lane)
        return len(self.signal_lanes) - 1

    def road_graph(self, spacing: float) -> RoadGraph:
        polylines = [resample_polyline(p, spacing)[0] if t in (RoadType.LANE, RoadType.ROAD_LINE,
                                                     RoadType.ROAD_EDGE) else p
                     for p, t in zip(self.polylines, self.types)]
        count = len(polylines)
        index = self.lane_polyline
        successors = [[] for _ in range(count)]
        left, right = np.full(count, -1), np.full(count, -1)
        for lane, poly in enumerate(index):
            successors[poly] = [index[s] for s in self.successors[lane]]
            left[poly] = index[self.left[lane]] if self.left[lane] >= 0 else -1
            right[poly] = index[self.right[lane]] if self.right[lane] >= 0 else -1
        return RoadGraph.from_polylines(
            polylines, np.array(self.types, np.int8), np.array(self.styles, np.int8),
            np.array(self.colours, np.int8), np.arange(count), successors, left, right)

    def network(self) -> LaneNetwork:
        return LaneNetwork(
            centrelines=tuple(self.centrelines), stations=tuple(self.stations),
            successors=tuple(tuple(s) for s in self.successors),
            change_left=np.array(self.change_left, np.int64),
            change_right=np.array(self.change_right, np.int64),
            dead_end=np.array(self.dead_end, bool),
            entry_signal=np.array(self.entry_signal, np.int64),
            entry_stop=np.array(self.entry_stop, np.int64), spawn=np.array(self.spawn, bool),
            crosswalks=(np.array(self.crosswalk_polygons) if self.crosswalk_polygons
                        else np.zeros((0, 4, 2))))
