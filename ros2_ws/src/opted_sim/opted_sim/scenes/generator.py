"""Procedural scene generator: road layouts, named scene distributions (domains), corpora.

A scene is drawn in five steps, every random draw from one numpy Generator seeded by
(seed, index, attempt): a layout builds the road graph and the lane network (multi-lane straight
and curved two-way roads, lane drops, on-ramps, signalised or all-way-stop four-way and T
intersections with turn lanes); a signal plan cycles the lights (protected phases, then an
all-red pedestrian phase); pedestrians walk the sidewalks and cross during the pedestrian phase;
parked cars fill parking strips at the kerb; vehicles are spawned on the lanes and driven by the
driver model (driver_model.py), which writes their logs. One vehicle that stays on the map, moves
and has traffic around it becomes the ego; a scene whose logs overlap (never seen, but checked)
or that has no such vehicle is redrawn with the next attempt.

Conventions: metres in the scene frame (origin 0), right-hand traffic, lanes 3.5 m apart, road
edges (kerbs) traced with the drivable surface on their left. Ending lanes (lane drops, on-ramp
acceleration lanes) are the rightmost and merge left.
"""
from __future__ import annotations

import argparse
import dataclasses
import hashlib
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from enum import IntEnum
from pathlib import Path

import numba
import numpy as np

from opted_sim.dynamics import VehicleParams
from opted_sim.geometry import box_corners, boxes_overlap
from opted_sim.scenes import store
from opted_sim.scenes.driver_model import (
    DriverModelConfig, Drivers, LaneNetwork, Routes, compile_routes, draw_drivers, polyline_arc,
    resample_polyline, simulate,
)
from opted_sim.scenes.model import (
    AgentLogs, AgentType, LightState, LineColour, LineStyle, RoadGraph, RoadType, Scene,
    TrafficLights,
)

# Part of every corpus cache key: bump it whenever the same config and seed would give other scenes.
GENERATOR_VERSION = 2


class Layout(IntEnum):
    STRAIGHT = 0
    CURVED = 1
    FOUR_WAY = 2
    T_JUNCTION = 3
    LANE_DROP = 4
    ON_RAMP = 5


_INTERSECTIONS = (Layout.FOUR_WAY, Layout.T_JUNCTION)


@dataclass(frozen=True)
class GeneratorConfig:
    """One scene distribution (a domain). Distances m, speeds m/s, times s, curvature 1/m.

    A scene is a highway scene with probability `highway_fraction`, else urban. Its layout is
    drawn from the weights of its class, given in Layout order (straight, curved, four-way,
    T junction, lane drop, on-ramp); intersections are urban only.
    """

    name: str = field(default='custom', metadata={'doc': 'domain name, part of every scene id'})
    num_steps: int = field(default=91, metadata={'doc': 'log steps per scene (WOMD: 91 = 9.1 s)'})
    dt: float = field(default=0.1, metadata={'doc': 's, log step'})
    warmup_steps: int = field(default=20, metadata={
        'doc': 'steps driven before the log starts, so gaps and queues settle'})
    highway_fraction: float = field(default=0.2, metadata={
        'doc': 'probability that a scene is a highway scene'})
    highway_layout_weights: tuple[float, ...] = field(default=(0.3, 0.35, 0.0, 0.0, 0.15, 0.2),
                                                      metadata={'doc': 'layout weights, highway'})
    urban_layout_weights: tuple[float, ...] = field(default=(0.25, 0.2, 0.25, 0.2, 0.1, 0.0),
                                                    metadata={'doc': 'layout weights, urban'})
    highway_speed_limit: tuple[float, float] = field(default=(22.0, 32.0), metadata={
        'doc': 'm/s, range of a highway scene speed limit'})
    urban_speed_limit: tuple[float, float] = field(default=(7.0, 14.0), metadata={
        'doc': 'm/s, range of an urban scene speed limit'})
    highway_speed_range: tuple[float, float] = field(default=(20.0, 35.0), metadata={
        'doc': 'm/s, desired speeds of highway drivers stay in this range'})
    urban_speed_range: tuple[float, float] = field(default=(5.0, 15.0), metadata={
        'doc': 'm/s, desired speeds of urban drivers stay in this range'})
    highway_lanes: tuple[int, int] = field(default=(1, 4), metadata={
        'doc': 'lanes per direction on highways (a one-lane highway is an undivided rural road)'})
    urban_lanes: tuple[int, int] = field(default=(1, 3), metadata={
        'doc': 'lanes per direction on urban roads (intersection legs: at most 2 through lanes)'})
    highway_curvature: tuple[float, float] = field(default=(0.0015, 0.004), metadata={
        'doc': '1/m, |curvature| of the bends of curved highways'})
    urban_curvature: tuple[float, float] = field(default=(0.006, 0.025), metadata={
        'doc': '1/m, |curvature| of the bends of curved urban roads'})
    highway_density: float = field(default=18.0, metadata={
        'doc': 'vehicles per km and lane at the start, highways'})
    urban_density: float = field(default=35.0, metadata={
        'doc': 'vehicles per km and lane at the start, urban'})
    truck_fraction: float = field(default=0.08, metadata={
        'doc': 'fraction of highway vehicles that are trucks (8-12 m); urban scenes have none, '
               'as their tight turns would need the off-tracking of long vehicles'})
    parking_probability: float = field(default=0.6, metadata={
        'doc': 'probability that an urban kerb has a 2.4 m parking strip'})
    parked_per_100m: float = field(default=8.0, metadata={
        'doc': 'parked cars per 100 m of parking strip (at most about 15)'})
    pedestrians_per_100m: float = field(default=3.0, metadata={
        'doc': 'pedestrians per 100 m of urban sidewalk'})
    crossing_pedestrians: float = field(default=2.0, metadata={
        'doc': 'mean pedestrians per crosswalk waiting to cross at a signalised intersection'})
    left_turn_lane_probability: float = field(default=0.5, metadata={
        'doc': 'probability that an intersection approach has a dedicated left-turn lane'})
    stop_sign_fraction: float = field(default=0.25, metadata={
        'doc': 'fraction of intersections that are all-way stops instead of signalised'})
    lane_width: float = field(default=3.5, metadata={'doc': 'm, lane width'})
    min_ego_travel: float = field(default=5.0, metadata={'doc': 'm, the ego moves at least this'})
    ego_map_margin: float = field(default=40.0, metadata={
        'doc': 'm of mapped route the ego still has ahead at the end of the log'})
    max_agents: int = field(default=128, metadata={
        'doc': 'agents kept per scene (the nearest to the ego at the first step)'})
    map_spacing: float = field(default=1.0, metadata={'doc': 'm, road polyline point spacing'})
    max_attempts: int = field(default=20, metadata={
        'doc': 'redraws before giving up on a (seed, index)'})
    drivers: DriverModelConfig = field(default=DriverModelConfig(), metadata={
        'doc': 'driver style ranges and limits of the driver model'})

    def __post_init__(self):
        for name in ('highway_layout_weights', 'urban_layout_weights'):
            weights = np.asarray(getattr(self, name), np.float64)
            if weights.shape != (len(Layout),) or np.any(weights < 0):
                raise ValueError(f'GeneratorConfig.{name}: expected {len(Layout)} non-negative '
                                 f'weights in Layout order, got {getattr(self, name)}')
        if any(self.highway_layout_weights[k] for k in _INTERSECTIONS):
            raise ValueError('GeneratorConfig.highway_layout_weights: intersections are urban only')
        if self.highway_fraction > 0 and sum(self.highway_layout_weights) <= 0:
            raise ValueError('GeneratorConfig.highway_layout_weights: all zero')
        if self.highway_fraction < 1 and sum(self.urban_layout_weights) <= 0:
            raise ValueError('GeneratorConfig.urban_layout_weights: all zero')
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.name.endswith(('_limit', '_range', '_lanes', '_curvature')) and not (
                    len(value) == 2 and 0 <= value[0] <= value[1]):
                raise ValueError(f'GeneratorConfig.{f.name}: expected (low, high), got {value}')
        if self.urban_lanes[0] < 1 or self.highway_lanes[0] < 1:
            raise ValueError('GeneratorConfig: at least one lane per direction')
        for name in ('highway_fraction', 'parking_probability', 'left_turn_lane_probability',
                     'stop_sign_fraction', 'truck_fraction'):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f'GeneratorConfig.{name}: must lie in [0, 1]')
        if self.num_steps < 2 or self.warmup_steps < 0 or self.dt <= 0:
            raise ValueError('GeneratorConfig: num_steps >= 2, warmup_steps >= 0, dt > 0')

    def digest(self) -> str:
        """Short hash of every value, so a cache never serves scenes of an edited config."""
        return hashlib.sha256(repr(self).encode()).hexdigest()[:12]


# The students are pre-trained on nuPlan-like driving (urban, slow, dense: < 1 % of the scenes
# faster than 50 km/h) and fine-tuned on a NuRec-like target (22 % above 50 km/h, highways, fewer
# intersections, sparser traffic); the paper's domain gap is this difference.
DOMAINS: dict[str, GeneratorConfig] = {
    'pretrain': GeneratorConfig(
        name='pretrain', highway_fraction=0.005,
        urban_layout_weights=(0.2, 0.1, 0.35, 0.25, 0.1, 0.0),
        urban_speed_limit=(6.0, 12.0), urban_density=45.0, highway_density=26.0,
        parked_per_100m=10.0, pedestrians_per_100m=3.0, crossing_pedestrians=3.0,
        left_turn_lane_probability=0.6, stop_sign_fraction=0.3),
    'target': GeneratorConfig(
        name='target', highway_fraction=0.22,
        highway_layout_weights=(0.3, 0.35, 0.0, 0.0, 0.15, 0.2),
        urban_layout_weights=(0.3, 0.3, 0.2, 0.15, 0.05, 0.0),
        urban_speed_limit=(8.0, 14.0), urban_density=28.0, highway_density=16.0,
        parked_per_100m=5.0, pedestrians_per_100m=2.0, crossing_pedestrians=1.5,
        left_turn_lane_probability=0.4, stop_sign_fraction=0.2),
}


class SceneGenerationError(RuntimeError):
    """No valid scene within max_attempts draws (names the config and seed)."""


# ---------------------------------------------------------------------------------------------
# Geometry
_STEP = 0.5          # m, vertex spacing of the geometry before map resampling
_CAR_AXLE = VehicleParams().rear_axle_offset   # the ego must match the simulator's bicycle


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


# ---------------------------------------------------------------------------------------------
# Layouts
@dataclass(frozen=True)
class _Class:
    """What the speed class (highway or urban) of a scene fixes."""

    highway: bool
    speed_limit: float
    speed_range: tuple[float, float]
    density: float
    truck_fraction: float


def _build_road(m: _Map, rng, config: GeneratorConfig, cls: _Class, layout: Layout):
    """A two-way road: straight, curved, with a lane drop or an on-ramp on the forward side.

    Lateral offsets y are measured from the reference line (+ left of the forward direction);
    forward lanes lie right of it (y < 0), lanes counted from the centre outwards.
    """
    w = config.lane_width
    lanes = config.highway_lanes if cls.highway else config.urban_lanes
    n_fwd, n_bwd = (int(n) for n in rng.integers(lanes[0], lanes[1] + 1, 2))
    if layout == Layout.LANE_DROP:
        n_fwd = max(n_fwd, 2)
    length = rng.uniform(520.0, 700.0) if cls.highway else rng.uniform(240.0, 330.0)
    divided = cls.highway and max(n_fwd, n_bwd) >= 2
    median = rng.uniform(1.0, 4.0) if divided else 0.0
    base = median + (1.0 if divided else 0.0)         # inner shoulder of a divided road
    if cls.highway:
        side_fwd = side_bwd = rng.uniform(2.5, 3.2)   # shoulders
    else:
        strips = rng.random(2) < config.parking_probability
        if layout == Layout.LANE_DROP:
            strips[0] = False     # the taper needs the kerb; nobody parks there
        side_fwd, side_bwd = (2.4 if s else 0.6 for s in strips)
    curvature = None
    if layout == Layout.CURVED:
        k_range = config.highway_curvature if cls.highway else config.urban_curvature
        # offset curves (lanes, kerbs, sidewalks) stay smooth while |kappa * y| < 1
        k_max = 0.5 / (base + max(n_fwd, n_bwd) * w + max(side_fwd, side_bwd) + 3.5)
        curvature = (min(k_range[0], k_max), min(k_range[1], k_max))
    ref = _reference(rng, length, curvature)
    white, yellow = LineColour.WHITE, LineColour.YELLOW
    sigma = ref.sigma

    def on_grid(station):
        """Breakpoints on reference vertices, so consecutive lane segments share an end point."""
        return float(sigma[np.argmin(np.abs(sigma - station))])

    # topology of the forward side: which lanes exist between breakpoints
    drop = ramp = None
    breaks = [0.0, length]
    if layout == Layout.LANE_DROP:
        drop = on_grid(rng.uniform(0.45, 0.6) * length)
        taper = 90.0 if cls.highway else 45.0
        breaks = [0.0, drop, length]
    if layout == Layout.ON_RAMP:
        merge = on_grid(rng.uniform(0.3, 0.4) * length)     # aux lane begins
        aux_end = on_grid(merge + rng.uniform(150.0, 250.0) * (1.0 if cls.highway else 0.5))
        taper = 90.0 if cls.highway else 45.0
        ramp_start = on_grid(max(0.0, merge - rng.uniform(120.0, 170.0)))
        ramp_offset = rng.uniform(18.0, 28.0)
        y_aux = -(base + (n_fwd + 0.5) * w)
        y_ramp = y_aux - ramp_offset * (1.0 - _smoothstep((sigma - ramp_start)
                                                           / (merge - ramp_start)))
        ramp = (merge, aux_end)
        breaks = [0.0, merge, aux_end, length]

    def present(i, lo):
        if drop is not None and i == n_fwd - 1:
            return lo < drop
        if ramp is not None and i == n_fwd:
            return ramp[0] <= lo < ramp[1]
        return i < n_fwd

    previous, aux_lane = {}, -1
    for lo, hi in zip(breaks[:-1], breaks[1:]):
        current = {}
        for i in range(n_fwd + 1):
            if not present(i, lo):
                continue
            ending = (drop is not None and i == n_fwd - 1) or (ramp is not None and i == n_fwd)
            current[i] = m.lane(ref.offset(-(base + (i + 0.5) * w), lo, hi),
                                ref.stations(lo, hi), dead_end=ending)
            if i in previous:
                m.connect(previous[i], current[i])
            if ramp is not None and i == n_fwd:
                aux_lane = current[i]
        for i in current:
            if i + 1 in current:
                m.beside(current[i], current[i + 1], change=True)
        previous = current
    if ramp is not None:
        ramp_lane = m.lane(ref.offset(y_ramp, ramp_start, ramp[0]), ref.stations(ramp_start,
                                                                                 ramp[0]))
        m.connect(ramp_lane, aux_lane)
    backward = [m.lane(ref.offset(base + (i + 0.5) * w, 0.0, length, True),
                       ref.stations(0.0, length, True)) for i in range(n_bwd)]
    for i in range(n_bwd - 1):
        m.beside(backward[i], backward[i + 1], change=True)

    # painted lines between lanes
    for i in range(n_fwd):
        if i + 1 < n_fwd:
            hi = drop if (drop is not None and i + 1 == n_fwd - 1) else length
            m.line(ref.offset(-(base + (i + 1) * w), 0.0, hi), LineStyle.BROKEN, white)
        elif ramp is not None:
            m.line(ref.offset(-(base + (i + 1) * w), *ramp), LineStyle.BROKEN, white)
    for i in range(n_bwd - 1):
        m.line(ref.offset(base + (i + 1) * w, 0.0, length, True), LineStyle.BROKEN, white)
    if divided:
        m.line(ref.offset(-base, 0.0, length), LineStyle.SOLID, yellow)
        m.line(ref.offset(base, 0.0, length, True), LineStyle.SOLID, yellow)
        m.edge(ref.offset(-median, 0.0, length, True))
        m.edge(ref.offset(median, 0.0, length))
    else:
        m.line(ref.offset(0.0, 0.0, length), LineStyle.DOUBLE_SOLID, yellow)
    if cls.highway:
        m.line(ref.offset(base + n_bwd * w, 0.0, length, True), LineStyle.SOLID, white)
        if layout in (Layout.STRAIGHT, Layout.CURVED):
            m.line(ref.offset(-(base + n_fwd * w), 0.0, length), LineStyle.SOLID, white)

    # kerbs
    kerb_bwd = np.full_like(sigma, base + n_bwd * w + side_bwd)
    m.edge(ref.offset(kerb_bwd, 0.0, length, True))
    kerb_fwd = np.full_like(sigma, -(base + n_fwd * w + side_fwd))
    if drop is not None:
        kerb_fwd += w * _smoothstep((sigma - drop - 5.0) / taper)
    if ramp is not None:
        kerb_fwd -= w * (1.0 - _smoothstep((sigma - ramp[1] - 5.0) / taper)) * (sigma >= ramp[0])
        # before the merge the outer kerb follows the ramp; the mainline kerb and the ramp's
        # left kerb meet at the gore
        kerb_fwd = np.where(sigma < ramp[0], y_ramp - 0.5 * w - side_fwd, kerb_fwd)
        mainline_kerb = -(base + n_fwd * w + side_fwd)
        ramp_left = y_ramp + 0.5 * w + side_fwd
        gore = sigma[np.argmax((ramp_left >= mainline_kerb) & (sigma >= ramp_start))]
        m.edge(ref.offset(mainline_kerb, 0.0, gore))
        m.edge(ref.offset(ramp_left, ramp_start, gore, True))
        m.edge(ref.offset(kerb_fwd, ramp_start, length))
    else:
        m.edge(ref.offset(kerb_fwd, 0.0, length))

    # parked cars, sidewalks (urban only)
    if not cls.highway:
        for y_kerb, strip, sign, rev in ((kerb_fwd, side_fwd, -1.0, False),
                                         (kerb_bwd, side_bwd, 1.0, True)):
            if ramp is not None and not rev:
                continue
            if strip > 2.0:
                path = ref.offset(y_kerb - sign * 1.2, 0.0, length, rev)
                heading = ref.heading + (np.pi if rev else 0.0)
                m.parking.append(_Strip(path, heading[::-1] if rev else heading))
            m.sidewalks.append(ref.offset(y_kerb + sign * rng.uniform(1.5, 3.0), 0.0, length))


def _build_intersection(m: _Map, rng, config: GeneratorConfig, layout: Layout):
    """A four-way or T intersection of straight legs at right angles.

    Leg k points outward along u_k = (cos, sin)(phi + k pi/2), n_k = u_k turned left; incoming
    lanes lie on the +n side (lane 0 next to the centre line), outgoing lanes on the -n side.
    The T lacks leg 3. A leg may have a dedicated left-turn lane (innermost incoming lane); the
    opposite leg then keeps the same width free on its outgoing side so through lanes line up.
    """
    w = config.lane_width
    legs = [0, 1, 2, 3] if layout == Layout.FOUR_WAY else [0, 1, 2]
    exists = [k in legs for k in range(4)]
    phi = rng.uniform(-np.pi, np.pi)
    u = [np.array([np.cos(phi + k * np.pi / 2), np.sin(phi + k * np.pi / 2)]) for k in range(4)]
    n = [np.array([-d[1], d[0]]) for d in u]
    fewest, most = min(config.urban_lanes[0], 2), min(config.urban_lanes[1], 2)
    lanes_main, lanes_cross = (int(k) for k in rng.integers(fewest, most + 1, 2))
    through = [lanes_main, lanes_cross, lanes_main, lanes_cross]
    left_of = [(k - 1) % 4 for k in range(4)]        # exit leg of a left turn from leg k
    right_of = [(k + 1) % 4 for k in range(4)]
    opposite = [(k + 2) % 4 for k in range(4)]
    turn_lane = [exists[k] and exists[left_of[k]] and exists[opposite[k]]
                 and rng.random() < config.left_turn_lane_probability for k in range(4)]
    shift = [int(turn_lane[opposite[k]]) for k in range(4)]
    strip = 2.4 if rng.random() < config.parking_probability else 0.6
    h_in = [(int(turn_lane[k]) + through[k]) * w + strip for k in range(4)]
    h_out = [(shift[k] + through[k]) * w + strip for k in range(4)]
    corner_radius = rng.uniform(5.0, 9.0)
    crosswalk_width = rng.uniform(3.0, 4.0)
    signalised = rng.random() >= config.stop_sign_fraction

    # distances from the centre: kerb corners end at r_box, then crosswalk, then the stop line
    r_box = [0.0] * 4
    for k in legs:
        sides = []
        if exists[right_of[k]]:
            sides.append(h_out[right_of[k]] + corner_radius)
        if exists[left_of[k]]:
            sides.append(h_in[left_of[k]] + corner_radius)
        r_box[k] = max(sides)
    r_walk = [r + 0.5 + 0.5 * crosswalk_width for r in r_box]
    r_stop = [r + 0.5 + crosswalk_width + 1.5 for r in r_box]
    far = [r + rng.uniform(70.0, 110.0) for r in r_stop]

    def at(k, r, lateral):
        return r * u[k] + lateral * n[k]

    incoming, outgoing = {}, {}
    for k in legs:
        count_in = int(turn_lane[k]) + through[k]
        ids = [m.lane(_line(at(k, far[k], (i + 0.5) * w), at(k, r_stop[k], (i + 0.5) * w)))
               for i in range(count_in)]
        incoming[k] = ids
        outgoing[k] = [m.lane(_line(at(k, r_stop[k], -(shift[k] + j + 0.5) * w),
                                    at(k, far[k], -(shift[k] + j + 0.5) * w)))
                       for j in range(through[k])]
        for a, b in zip(ids[:-1], ids[1:]):
            m.beside(a, b, change=False)      # lane 0, next to the centre line, is the leftmost
        for a, b in zip(outgoing[k][:-1], outgoing[k][1:]):
            m.beside(a, b, change=False)

    # connectors: lane 0 turns left (shared with through traffic unless a turn lane exists),
    # through lanes go straight, the outermost lane also turns right
    for k in legs:
        ids = incoming[k]
        signals = [m.signal(lane) for lane in ids] if signalised else None
        moves = []
        first_through = int(turn_lane[k])
        if exists[left_of[k]]:
            moves.append((0, left_of[k], 0))
        if exists[opposite[k]]:
            moves += [(first_through + j, opposite[k], j) for j in range(through[k])]
        if exists[right_of[k]]:
            moves.append((len(ids) - 1, right_of[k], through[right_of[k]] - 1))
        for lane_index, exit_leg, exit_index in moves:
            start = m.centrelines[ids[lane_index]][-1]
            target_lane = outgoing[exit_leg][exit_index]
            end = m.centrelines[target_lane][0]
            if exit_leg == opposite[k]:
                path = _line(start, end)
            elif exit_leg == right_of[k]:
                path = _turn(start, -u[k], end, u[exit_leg], corner_radius + 0.5 * w + strip)
            else:
                path = _turn(start, -u[k], end, u[exit_leg])
            c = m.lane(path, spawn=False)
            m.connect(ids[lane_index], c)
            m.connect(c, target_lane)
            if signalised:
                m.entry_signal[c] = signals[lane_index]
            else:
                m.entry_stop[c] = 0
        if not signalised:
            m.stop_sign(at(k, r_stop[k], h_in[k] + 0.6))

    # signal phases: opposite left turns together, then opposite through traffic, per axis,
    # where every approach of an axis has a turn lane; otherwise each approach on its own
    if signalised:
        first_signal = {}
        count = 0
        for k in legs:
            first_signal[k] = count
            count += len(incoming[k])

        def lanes_of(k, which):
            ids = list(range(first_signal[k], first_signal[k] + len(incoming[k])))
            return ids[:1] if which == 'left' else ids[1:] if which == 'through' else ids

        for axis in (0, 1):
            pair = [k for k in (axis, axis + 2) if exists[k]]
            if len(pair) == 2 and all(turn_lane[k] for k in pair):
                m.phases.append(lanes_of(pair[0], 'left') + lanes_of(pair[1], 'left'))
                m.phases.append(lanes_of(pair[0], 'through') + lanes_of(pair[1], 'through'))
            else:
                m.phases += [lanes_of(k, 'all') for k in pair]

    # kerbs: one per block between neighbouring legs (rounded corner), the T's far side straight
    for k in legs:
        k2 = right_of[k]
        p0 = at(k, far[k], h_in[k])
        if exists[k2]:
            m.edge(_turn(p0, -u[k], at(k2, far[k2], -h_out[k2]), u[k2], corner_radius))
        else:
            k3 = opposite[k]
            m.edge(_line(p0, at(k3, far[k3], -h_out[k3])))

    # painted lines, crosswalks, pedestrians, parking
    white, yellow = LineColour.WHITE, LineColour.YELLOW
    for k in legs:
        m.line(_line(at(k, r_stop[k], 0.0), at(k, far[k], 0.0)), LineStyle.DOUBLE_SOLID, yellow)
        if shift[k]:
            m.line(_line(at(k, r_stop[k], -shift[k] * w), at(k, far[k], -shift[k] * w)),
                   LineStyle.SOLID, yellow)
        solid_end = min(r_stop[k] + 30.0, far[k])
        for i in range(1, len(incoming[k])):
            m.line(_line(at(k, r_stop[k], i * w), at(k, solid_end, i * w)), LineStyle.SOLID, white)
            m.line(_line(at(k, solid_end, i * w), at(k, far[k], i * w)), LineStyle.BROKEN, white)
        for j in range(1, through[k]):
            y = -(shift[k] + j) * w
            m.line(_line(at(k, r_stop[k], y), at(k, far[k], y)), LineStyle.BROKEN, white)
        lo, hi = r_box[k] + 0.5, r_box[k] + 0.5 + crosswalk_width
        walk = m.crosswalk(np.array([at(k, lo, -h_out[k]), at(k, hi, -h_out[k]),
                                     at(k, hi, h_in[k]), at(k, lo, h_in[k])]))
        if signalised:
            # crossing paths start and end on the sidewalk 1.2 m beyond the kerbs
            path = np.array([at(k, r_walk[k], -h_out[k] - 1.2), at(k, r_walk[k], 0.0),
                             at(k, r_walk[k], h_in[k] + 1.2)])
            m.crossings.append(_Crossing(path, walk, 1.2, 1.2 + h_out[k] + h_in[k]))
        for side, h in ((1.0, h_in[k]), (-1.0, h_out[k])):
            off = h + rng.uniform(1.5, 3.0)
            m.sidewalks.append(_line(at(k, hi + 1.0, side * off), at(k, far[k], side * off)))
            if strip > 2.0 and far[k] - 5.0 > r_stop[k] + 20.0:
                path = _line(at(k, r_stop[k] + 15.0, side * (h - 1.2)),
                             at(k, far[k] - 5.0, side * (h - 1.2)))
                heading = np.arctan2(*(-side * u[k])[::-1])
                m.parking.append(_Strip(path, np.full(len(path), heading)))


# ---------------------------------------------------------------------------------------------
# Signals and pedestrians
@dataclass(frozen=True, eq=False)
class _SignalPlan:
    """states: (S, T) int8 LightState; time_to_stop: (S, T) s until STOP; walk: list of
    (start, end) s of the pedestrian phases that overlap the simulated time."""

    states: np.ndarray
    time_to_stop: np.ndarray
    walk: list


_CAUTION_S, _ALL_RED_S = 4.0, 2.0   # yellow covers the dilemma zone up to ~16 m/s


def _signal_plan(rng, phases: list[list[int]], num_signals: int, steps: int, dt: float,
                 crossing: float) -> _SignalPlan:
    """Phases in order (GO, CAUTION, all-red each), then an all-red pedestrian phase long enough
    to walk the widest crossing (`crossing` m) at 1.1 m/s; a random offset into the cycle."""
    go = rng.uniform(6.0, 12.0, len(phases))
    pedestrian = crossing / 1.1 + rng.uniform(4.0, 7.0)
    cycle = float(np.sum(go + _CAUTION_S + _ALL_RED_S) + pedestrian)
    offset = rng.uniform(0.0, cycle)
    clock = (np.arange(steps) * dt + offset) % cycle
    states = np.full((num_signals, steps), LightState.STOP, np.int8)
    time_to_stop = np.zeros((num_signals, steps))
    start = 0.0
    for signals, green in zip(phases, go):
        yellow_end = start + green + _CAUTION_S
        for lo, hi, state in ((start, start + green, LightState.GO),
                              (start + green, yellow_end, LightState.CAUTION)):
            during = (clock >= lo) & (clock < hi)
            states[np.ix_(signals, during)] = state
            time_to_stop[np.ix_(signals, during)] = yellow_end - clock[during]
        start = yellow_end + _ALL_RED_S
    walk = []
    first = np.floor((offset - cycle) / cycle)
    for j in np.arange(first, first + steps * dt / cycle + 3):
        lo = j * cycle + start - offset
        hi = (j + 1) * cycle - offset
        if hi > 0.0 and lo < steps * dt:
            walk.append((lo, hi))
    return _SignalPlan(states, time_to_stop, walk)


def _walk(path: np.ndarray, speed: float, start_time: float, times: np.ndarray):
    """Walk along path (n, 2) at `speed` from start_time (standing before and after).

    Returns xy (T, 2), yaw (T,), velocity (T, 2) at `times` (T,)."""
    arc = polyline_arc(path)
    s = np.clip(speed * (times - start_time), 0.0, arc[-1])
    xy = np.stack([np.interp(s, arc, path[:, 0]), np.interp(s, arc, path[:, 1])], 1)
    seg = np.clip(np.searchsorted(arc, s, side='right') - 1, 0, len(path) - 2)
    direction = path[seg + 1] - path[seg]
    yaw = np.arctan2(direction[:, 1], direction[:, 0])
    moving = (times >= start_time) & (s < arc[-1])
    velocity = speed * np.stack([np.cos(yaw), np.sin(yaw)], 1) * moving[:, None]
    return xy, yaw, velocity


@dataclass(frozen=True, eq=False)
class _Pedestrians:
    """xy (P, T, 2), yaw (P, T), velocity (P, T, 2), size (P, 3) length/width/height m,
    busy (C, T) bool: a pedestrian is on the carriageway part of each crosswalk."""

    xy: np.ndarray
    yaw: np.ndarray
    velocity: np.ndarray
    size: np.ndarray
    busy: np.ndarray


def _pedestrians(m: _Map, rng, config: GeneratorConfig, plan: _SignalPlan | None,
                 times: np.ndarray) -> _Pedestrians:
    tracks, busy = [], np.zeros((len(m.crosswalk_polygons), len(times)), bool)
    for walkway in m.sidewalks:
        length = polyline_arc(walkway)[-1]
        for _ in range(rng.poisson(config.pedestrians_per_100m * length / 100.0)):
            path = walkway if rng.random() < 0.5 else walkway[::-1]
            arc = polyline_arc(path)
            s0 = rng.uniform(0.0, length)
            rest = path[np.searchsorted(arc, s0, side='right'):]
            path = np.concatenate([[np.array([np.interp(s0, arc, path[:, 0]),
                                              np.interp(s0, arc, path[:, 1])])], rest])
            speed = 0.0 if rng.random() < 0.2 else rng.uniform(1.0, 1.6)
            tracks.append(_walk(path if len(path) > 1 else np.repeat(path, 2, 0), speed,
                                times[0], times))
    for crossing in (m.crossings if plan is not None else []):
        for _ in range(rng.poisson(config.crossing_pedestrians)):
            path = crossing.path if rng.random() < 0.5 else crossing.path[::-1]
            speed = rng.uniform(1.1, 1.6)
            path = path + rng.uniform(-0.4, 0.4) * _unit_normal(path[0], path[-1])
            delay = rng.uniform(0.5, 3.0)
            start = np.inf
            for lo, hi in plan.walk:
                # start only if the carriageway is cleared a second before the phase ends
                if lo + delay + crossing.road_hi / speed <= hi - 1.0:
                    start = lo + delay
                    break
            xy, yaw, velocity = (_walk(path, speed, start, times) if np.isfinite(start)
                                 else _walk(path, 0.0, 0.0, times))
            if np.isfinite(start):
                s = np.clip(speed * (times - start), 0.0, None)
                # the body (0.4 m either way) is on the carriageway
                busy[crossing.crosswalk] |= (s > crossing.road_lo - 0.4) & (
                    s < crossing.road_hi + 0.4)
            tracks.append((xy, yaw, velocity))
    count = len(tracks)
    size = np.stack([rng.uniform(0.5, 0.8, count), rng.uniform(0.5, 0.8, count),
                     rng.uniform(1.5, 1.9, count)], 1)
    if not count:
        empty = np.zeros((0, len(times)))
        return _Pedestrians(np.zeros((0, len(times), 2)), empty, np.zeros((0, len(times), 2)),
                            size, busy)
    return _Pedestrians(np.stack([t[0] for t in tracks]), np.stack([t[1] for t in tracks]),
                        np.stack([t[2] for t in tracks]), size, busy)


def _unit_normal(a, b):
    d = (b - a) / np.hypot(*(b - a))
    return np.array([-d[1], d[0]])


def _parked_cars(m: _Map, rng, config: GeneratorConfig):
    """Cars along the parking strips: (Q, 3) x/y/yaw and (Q, 3) length/width/height."""
    poses, sizes = [], []
    for strip in m.parking:
        arc = polyline_arc(strip.path)
        s = rng.uniform(0.0, 3.0)
        while True:
            length = rng.uniform(4.2, 5.0)
            if s + length > arc[-1]:
                break
            # slots are a car length plus 1.5 m; the rate sets how many are taken
            if rng.random() < min(config.parked_per_100m * (length + 1.5) / 100.0, 1.0):
                centre = s + 0.5 * length
                heading = np.interp(centre, arc, strip.heading) + rng.uniform(-0.03, 0.03)
                poses.append([np.interp(centre, arc, strip.path[:, 0]),
                              np.interp(centre, arc, strip.path[:, 1]), heading])
                sizes.append([length, rng.uniform(1.8, 1.95), rng.uniform(1.4, 1.8)])
            s += length + rng.uniform(0.8, 2.5)
    return np.array(poses).reshape(-1, 3), np.array(sizes).reshape(-1, 3)


# ---------------------------------------------------------------------------------------------
# Traffic
@dataclass(frozen=True, eq=False)
class _Spawn:
    """Initial vehicles: route (N,), rear-axle arc (N,), speed (N,), is_truck (N,), height (N,)."""

    route: np.ndarray
    arc: np.ndarray
    speed: np.ndarray
    is_truck: np.ndarray
    height: np.ndarray


def _corridors(network: LaneNetwork) -> list[list[int]]:
    """Chains of spawn lanes that continue one another without a junction (road segments)."""
    preds = [0] * network.num_lanes
    for nexts in network.successors:
        for b in nexts:
            preds[b] += 1

    def next_of(a):
        nexts = network.successors[a]
        if len(nexts) == 1 and network.spawn[nexts[0]] and preds[nexts[0]] == 1:
            return nexts[0]
        return -1

    continued = {next_of(a) for a in range(network.num_lanes) if network.spawn[a]}
    chains = []
    for a in range(network.num_lanes):
        if network.spawn[a] and a not in continued:
            chain = [a]
            while next_of(chain[-1]) >= 0:
                chain.append(next_of(chain[-1]))
            chains.append(chain)
    return chains


def _spawn(network: LaneNetwork, routes: Routes, rng, config: GeneratorConfig, cls: _Class,
           light_at_start: np.ndarray) -> tuple[_Spawn, Drivers] | None:
    """Place vehicles along every corridor from its downstream end at the class density, each at
    a speed it can keep behind the one ahead (or stop from, before a red light or a lane end).

    Gaps follow the speed the density allows for a typical driver (IDM equilibrium gap
    s0 + v T at the flow speed) plus an exponential surplus, so traffic starts near steady flow.
    """
    spacing = 1000.0 / cls.density
    s0 = float(np.mean(config.drivers.min_gap))
    headway = float(np.mean(config.drivers.time_headway))
    flow_speed = float(np.clip((spacing - 4.6 - s0) / headway, 0.0, cls.speed_limit))
    steady_gap = s0 + flow_speed * headway
    rows = []   # lane, rear-axle arc on it, length, width, axle, truck, height, ahead, gap, stop
    for chain in _corridors(network):
        starts = np.concatenate([[0.0], np.cumsum([routes.lane_length[k] for k in chain])])
        end, last = starts[-1], chain[-1]
        blocked = any(network.entry_stop[q] >= 0 or (
            network.entry_signal[q] >= 0 and light_at_start[network.entry_signal[q]]
            != LightState.GO) for q in network.successors[last])
        stop_at_end = bool(network.dead_end[last]) or blocked
        front = end - rng.exponential(0.5 * spacing)
        ahead, gap = -1, end - front
        while True:
            truck = rng.random() < cls.truck_fraction
            length = rng.uniform(8.0, 12.0) if truck else rng.uniform(4.2, 5.0)
            width = rng.uniform(2.4, 2.55) if truck else rng.uniform(1.8, 2.0)
            axle = 0.3 * length if truck else _CAR_AXLE
            rear_axle = front - 0.5 * length - axle
            if front - length < 0.0 or rear_axle < 0.0:
                break
            j = int(np.searchsorted(starts, rear_axle, side='right') - 1)
            height = rng.uniform(3.2, 4.0) if truck else rng.uniform(1.4, 1.8)
            rows.append((chain[j], rear_axle - starts[j], length, width, axle, truck, height,
                         ahead, gap, stop_at_end and ahead < 0))
            ahead = len(rows) - 1
            gap = steady_gap * rng.uniform(0.8, 1.2) + rng.exponential(
                max(spacing - 4.6 - steady_gap, 1.0))
            front -= length + gap
    if not rows:
        return None
    lane, arc, length, width, axle, truck, height, ahead, gap, stop = (
        np.array(c) for c in zip(*rows))
    lane, ahead, truck, stop = lane.astype(np.int64), ahead.astype(np.int64), truck.astype(bool), \
        stop.astype(bool)
    drivers = draw_drivers(config.drivers, rng, length, width, axle, truck, cls.speed_limit,
                           cls.speed_range)
    route = np.array([rng.choice(routes.starting_on(k)) for k in lane], np.int64)
    cap = routes.speed_cap[route, np.minimum((arc / routes.spacing).astype(np.int64),
                                             routes.speed_cap.shape[1] - 1)]
    speed = np.minimum(drivers.desired_speed * rng.uniform(0.8, 1.0, len(rows)),
                       drivers.cap_factor * cap)
    room = np.maximum(gap - drivers.min_gap, 0.0)
    for i in range(len(rows)):      # the vehicle ahead was placed (and bounded) first
        if ahead[i] >= 0:
            speed[i] = min(speed[i], room[i] / drivers.time_headway[i],
                           np.sqrt(speed[ahead[i]] ** 2 + 2.0 * drivers.comfort_decel[i] * room[i]))
        elif stop[i]:
            speed[i] = min(speed[i], np.sqrt(2.0 * drivers.comfort_decel[i] * room[i]))
    return _Spawn(route, arc, speed, truck, height), drivers


@numba.njit(cache=True)
def _overlaps(xy, yaw, valid, length, width, checked, out):
    radius = 0.5 * np.sqrt(length * length + width * width)
    box_i = np.empty((4, 2))
    box_j = np.empty((4, 2))
    found = 0
    for i in range(xy.shape[0]):
        for j in range(i + 1, xy.shape[0]):
            if not checked[i, j]:
                continue
            reach = (radius[i] + radius[j]) ** 2
            for t in range(xy.shape[1]):
                if not (valid[i, t] and valid[j, t]):
                    continue
                dx, dy = xy[i, t, 0] - xy[j, t, 0], xy[i, t, 1] - xy[j, t, 1]
                if dx * dx + dy * dy >= reach:
                    continue
                box_corners(xy[i, t, 0], xy[i, t, 1], yaw[i, t], length[i], width[i], box_i)
                box_corners(xy[j, t, 0], xy[j, t, 1], yaw[j, t], length[j], width[j], box_j)
                if boxes_overlap(box_i, box_j):
                    if found < out.shape[0]:
                        out[found, 0], out[found, 1], out[found, 2] = i, j, t
                    found += 1
                    break
    return found


def overlapping_boxes(xy: np.ndarray, yaw: np.ndarray, valid: np.ndarray, length: np.ndarray,
                      width: np.ndarray, checked: np.ndarray) -> np.ndarray:
    """Pairs of agents whose oriented boxes overlap (touching counts) at some step.

    xy (A, T, 2), yaw (A, T), valid (A, T), length/width (A,); checked (A, A) bool: the pairs to
    test. Returns (P, 3) int64 rows (agent i, agent j, first step), i < j.
    """
    args = (np.ascontiguousarray(xy, np.float64), np.ascontiguousarray(yaw, np.float64),
            np.ascontiguousarray(valid, np.bool_), np.asarray(length, np.float64),
            np.asarray(width, np.float64), np.ascontiguousarray(checked, np.bool_))
    out = np.zeros((16, 3), np.int64)
    found = _overlaps(*args, out)
    if found > len(out):
        out = np.zeros((found, 3), np.int64)
        _overlaps(*args, out)
    return out[:found]


# ---------------------------------------------------------------------------------------------
# Scenes
def _draw_class(rng, config: GeneratorConfig) -> tuple[_Class, Layout]:
    highway = rng.random() < config.highway_fraction
    weights = np.asarray(config.highway_layout_weights if highway
                         else config.urban_layout_weights, np.float64)
    layout = Layout(int(rng.choice(len(Layout), p=weights / weights.sum())))
    limit = config.highway_speed_limit if highway else config.urban_speed_limit
    return _Class(
        highway=highway, speed_limit=rng.uniform(*limit),
        speed_range=config.highway_speed_range if highway else config.urban_speed_range,
        density=(config.highway_density if highway else config.urban_density) * rng.uniform(0.6,
                                                                                             1.4),
        truck_fraction=config.truck_fraction if highway else 0.0,
    ), layout


_EGO_MAP_BEHIND = 20.0   # m of route the ego has behind it at the first step
_TRAFFIC_RADIUS = 40.0   # m, other vehicles this close at the first step count as traffic around


@dataclass(frozen=True, eq=False)
class _VehicleLogs:
    """The recorded window of the V vehicles still on the map in it: kept (V,) kernel indices;
    centre (V, T, 2) box centres; yaw (V, T); velocity (V, T, 2) of the box centre; valid (V, T)."""

    kept: np.ndarray
    centre: np.ndarray
    yaw: np.ndarray
    velocity: np.ndarray
    valid: np.ndarray


def _vehicle_logs(log, drivers: Drivers, config: GeneratorConfig) -> _VehicleLogs:
    rec = slice(config.warmup_steps, config.warmup_steps + config.num_steps)
    kept = np.nonzero(log.valid[:, rec].any(1))[0]
    valid = log.valid[kept, rec]
    yaw = log.yaw[kept, rec]
    axle = drivers.axle[kept]
    heading = np.stack([np.cos(yaw), np.sin(yaw)], -1)
    centre = log.rear_xy[kept, rec] + axle[:, None, None] * heading
    # box-centre velocity: rear-axle speed along the heading plus the turn of the axle lever
    unwrapped = np.unwrap(yaw, axis=1)      # a vehicle's invalid steps all follow its valid ones
    last = np.maximum(valid.sum(1) - 1, 0)[:, None]
    yaw_rate = np.gradient(np.where(valid, unwrapped, np.take_along_axis(unwrapped, last, 1)),
                           config.dt, axis=1)
    lever = np.stack([-np.sin(yaw), np.cos(yaw)], -1)
    velocity = (log.speed[kept, rec][..., None] * heading
                + (yaw_rate * axle[:, None])[..., None] * lever)
    return _VehicleLogs(kept, centre, yaw, velocity, valid)


def _choose_ego(rng, config: GeneratorConfig, log, routes: Routes, vehicles: _VehicleLogs,
                is_truck: np.ndarray) -> int | None:
    """Index (into the kept vehicles) of a car valid throughout that moves, has map ahead and
    behind and traffic around, drawn with weight 1 + its neighbour count; None if there is none."""
    first, last = config.warmup_steps, config.warmup_steps + config.num_steps - 1
    kept = vehicles.kept
    start = vehicles.centre[:, 0]
    travel = np.hypot(*(vehicles.centre[:, -1] - start).T)
    behind = routes.length[log.route[kept, first]] - log.remaining[kept, first]
    neighbours = (np.hypot(*(start[:, None] - start[None]).transpose(2, 0, 1))
                  < _TRAFFIC_RADIUS).sum(1) - 1
    eligible = (vehicles.valid.all(1) & ~is_truck[kept] & (travel >= config.min_ego_travel)
                & (log.remaining[kept, last] >= config.ego_map_margin)
                & (behind >= _EGO_MAP_BEHIND) & (neighbours >= 1))
    if not eligible.any():
        return None
    weights = np.where(eligible, 1.0 + neighbours, 0.0)
    return int(rng.choice(len(kept), p=weights / weights.sum()))


def _attempt(config: GeneratorConfig, rng) -> tuple | None:
    """One draw of a scene: (roads, agents, lights, ego id), or None when it has no eligible ego
    or its logs overlap."""
    cls, layout = _draw_class(rng, config)
    m = _Map()
    if layout in _INTERSECTIONS:
        _build_intersection(m, rng, config, layout)
    else:
        _build_road(m, rng, config, cls, layout)
    network = m.network()
    routes = compile_routes(network, config.drivers)
    total = config.warmup_steps + config.num_steps
    times = np.arange(total) * config.dt
    plan = (_signal_plan(rng, m.phases, len(m.signal_lanes), total, config.dt,
                         max([c.road_hi for c in m.crossings], default=0.0))
            if m.signal_lanes else None)
    peds = _pedestrians(m, rng, config, plan, times)
    spawned = _spawn(network, routes, rng, config, cls,
                     plan.states[:, 0] if plan else np.zeros(0, np.int8))
    if spawned is None:
        return None
    spawn, drivers = spawned
    log = simulate(routes, drivers, spawn.route, spawn.arc, spawn.speed,
                   plan.states if plan else np.zeros((0, total), np.int8),
                   plan.time_to_stop if plan else np.zeros((0, total)), peds.busy, config.dt,
                   total, config.drivers)
    vehicles = _vehicle_logs(log, drivers, config)
    ego = _choose_ego(rng, config, log, routes, vehicles, spawn.is_truck)
    if ego is None:
        return None

    # all agents: vehicles, parked cars, pedestrians
    parked_pose, parked_size = _parked_cars(m, rng, config)
    steps, rec = config.num_steps, slice(config.warmup_steps, total)
    n_v, n_p, n_w = len(vehicles.kept), len(parked_pose), len(peds.xy)
    kept = vehicles.kept
    xy = np.concatenate([vehicles.centre, np.repeat(parked_pose[:, None, :2], steps, 1),
                         peds.xy[:, rec]])
    yaw = np.concatenate([vehicles.yaw, np.repeat(parked_pose[:, None, 2], steps, 1),
                          peds.yaw[:, rec]])
    velocity = np.concatenate([vehicles.velocity, np.zeros((n_p, steps, 2)),
                               peds.velocity[:, rec]])
    valid = np.concatenate([vehicles.valid, np.ones((n_p + n_w, steps), bool)])
    length = np.concatenate([drivers.length[kept], parked_size[:, 0], peds.size[:, 0]])
    width = np.concatenate([drivers.width[kept], parked_size[:, 1], peds.size[:, 1]])
    height = np.concatenate([spawn.height[kept], parked_size[:, 2], peds.size[:, 2]])
    types = np.concatenate([np.full(n_v + n_p, AgentType.VEHICLE),
                            np.full(n_w, AgentType.PEDESTRIAN)]).astype(np.int8)

    # a pedestrian may pass another pedestrian; every other pair must stay apart
    is_vehicle = types == AgentType.VEHICLE
    checked = is_vehicle[:, None] | is_vehicle[None]
    checked[n_v:n_v + n_p, n_v:n_v + n_p] = False     # parked cars were placed apart
    if len(overlapping_boxes(xy, yaw, valid, length, width, checked)):
        return None

    # ego first, the rest by distance to the ego at the first step, cut at max_agents
    distance = np.hypot(*(xy[:, 0] - xy[ego, 0]).T)
    distance[ego] = -1.0
    order = np.argsort(distance, kind='stable')[:config.max_agents]
    shown = valid[order]
    agents = AgentLogs(
        xy=np.where(shown[..., None], xy[order], 0.0).astype(np.float32),
        yaw=np.where(shown, np.pi - np.mod(np.pi - yaw[order], 2 * np.pi), 0.0).astype(np.float32),
        velocity=np.where(shown[..., None], velocity[order], 0.0).astype(np.float32),
        valid=shown, length=length[order].astype(np.float32),
        width=width[order].astype(np.float32), height=height[order].astype(np.float32),
        types=types[order], ids=order.astype(np.int64))
    roads = m.road_graph(config.map_spacing)
    if plan is not None:
        lanes = np.array([m.lane_polyline[k] for k in m.signal_lanes], np.int64)
        stops = np.array([m.centrelines[k][-1] for k in m.signal_lanes], np.float32)
        lights = TrafficLights(lanes, plan.states[:, rec].copy(), stops)
    else:
        lights = TrafficLights.none(steps)
    return roads, agents, lights, int(order[0])


def generate_scene(config: GeneratorConfig, seed: int, index: int = 0) -> Scene:
    """Scene `index` of the corpus drawn with `seed`: the same arguments give the same arrays.

    scene_id is "gen-<config.name>-<seed>-<index>#<ego id>", source "generated:<config.name>".
    """
    for attempt in range(config.max_attempts):
        rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence([seed, index, attempt])))
        drawn = _attempt(config, rng)
        if drawn is not None:
            roads, agents, lights, ego_id = drawn
            scene = Scene(scene_id=f'gen-{config.name}-{seed}-{index}#{ego_id}',
                          source=f'generated:{config.name}', origin=np.zeros(2), roads=roads,
                          agents=agents, lights=lights, ego_index=0, dt=config.dt)
            return scene.validate()
    raise SceneGenerationError(f'{config.name}: no valid scene for seed {seed}, index {index} '
                               f'in {config.max_attempts} attempts')


def iter_corpus(config: GeneratorConfig, count: int, seed: int) -> Iterator[Scene]:
    """Scenes 0 .. count - 1 of the corpus drawn with `seed`, one at a time."""
    for index in range(count):
        yield generate_scene(config, seed, index)


def corpus_key(domain: str, count: int, seed: int) -> store.CorpusKey:
    return store.CorpusKey(domain=domain, seed=seed, count=count, version=GENERATOR_VERSION,
                           config_digest=DOMAINS[domain].digest())


def _domain(domain: str) -> GeneratorConfig:
    if domain not in DOMAINS:
        raise KeyError(f'unknown scene domain {domain!r}; known: {", ".join(sorted(DOMAINS))}')
    return DOMAINS[domain]


def generate_corpus(domain: str, count: int, seed: int, cache_dir: str | Path | None = None,
                    progress: bool = False) -> list[Scene]:
    """`count` scenes of a named domain. With cache_dir, a corpus generated before with the same
    (domain, seed, count, generator version, config) is loaded from there, else written there."""
    config = _domain(domain)
    if cache_dir is None:
        return list(_progress(iter_corpus(config, count, seed), count, progress))
    folder = store.corpus_folder(cache_dir, corpus_key(domain, count, seed))
    if not store.corpus_complete(folder):
        store.write_corpus(folder, _progress(iter_corpus(config, count, seed), count, progress),
                           corpus_key(domain, count, seed))
    return store.read_corpus(folder)


def _progress(scenes: Iterator[Scene], count: int, enabled: bool) -> Iterator[Scene]:
    if not enabled:
        return scenes
    from tqdm import tqdm
    return iter(tqdm(scenes, total=count, unit='scene', desc='generating'))


# ---------------------------------------------------------------------------------------------
# Command line (registered as `scripts/opted generate`)
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('--domain', default='target', choices=sorted(DOMAINS),
                        help='scene distribution (default: target)')
    parser.add_argument('--count', type=int, default=1000, help='scenes to generate')
    parser.add_argument('--seed', type=int, default=0, help='corpus seed (held-out split: another)')
    parser.add_argument('--out', type=Path, default=None,
                        help='scene cache folder (default: $OPTED_CACHE_DIR/scenes, else '
                             '<repo>/cache/scenes)')


def run(args: argparse.Namespace) -> int:
    if args.count < 1:
        print('generate: --count must be at least 1', file=sys.stderr)
        return 2
    cache_dir = args.out if args.out is not None else store.default_cache_dir()
    key = corpus_key(args.domain, args.count, args.seed)
    folder = store.corpus_folder(cache_dir, key)
    began = time.perf_counter()
    if store.corpus_complete(folder):
        scenes = len(store.read_corpus(folder))
        what = 'loaded from cache'
    else:
        config = _domain(args.domain)
        store.write_corpus(folder, _progress(iter_corpus(config, args.count, args.seed),
                                             args.count, True), key)
        scenes, what = args.count, 'generated'
    wall = time.perf_counter() - began
    print(f'{scenes} {args.domain} scenes (seed {args.seed}) {what} in {wall:.1f} s '
          f'({scenes / max(wall, 1e-9):.1f} scenes/s)\ncache: {folder}')
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog='opted generate', description=(
        'Generate a corpus of procedural driving scenes into the scene cache.'))
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == '__main__':
    sys.exit(main())
