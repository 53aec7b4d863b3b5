"""The "human" driver model that writes every generated vehicle's log.

Each vehicle follows a route (a chain of lanes) with its rear axle exactly on the lane centreline,
heading along the tangent, so every log is a kinematic-bicycle trajectory (dynamics.py) and the
inverse recovers its actions. On top of the centreline a driver adds a slow lateral wander and,
during a lane change, a minimum-jerk lateral offset. Longitudinally every driver runs the ACC
model (Kesting, Treiber, Helbing 2010; the Intelligent Driver Model with a bounded reaction to
late-noticed obstacles) against each of: the leading vehicle on its route, a stop line it may not
pass (red light, not-yet-granted stop sign, busy junction), an occupied crosswalk and the end of
a lane that ends; the strongest braking wins. Lane changes follow MOBIL
(Kesting, Treiber, Helbing 2007): a change is made when the new follower need not brake harder
than a safe deceleration and the driver's own gain, plus a politeness-weighted gain of the two
followers concerned, beats a threshold (a forced change where the own lane ends).

Who is ahead of whom is decided on lanes, not in the plane: every vehicle occupies its current
lane and, near lane junctions, the lanes its body overhangs (the one before, the one after, the
sibling lanes that diverge from the same point) and, during a lane change, the lane it leaves.
Junctions are kept conflict-free by entry rights: a vehicle may enter a signal- or stop-controlled
connector lane only when its signal allows it (GO, or CAUTION when it can neither stop comfortably
nor fail to clear before STOP), no other vehicle holds or occupies a connector whose centreline
comes within `conflict_distance` of its own, and (all-way stop) it has stopped and is first in
arrival order; it then holds that connector until its rear has passed the connector's last
conflict point.

Shapes: K lanes, R routes, M route samples, N vehicles, T simulated steps, S signals, C crosswalks.
"""
from __future__ import annotations

from collections import namedtuple
from dataclasses import dataclass, field

import numba
import numpy as np
from scipy.spatial import cKDTree

from opted_sim.scenes.model import LightState


@dataclass(frozen=True)
class DriverModelConfig:
    """Per-driver style ranges (each driver draws uniformly within them) and shared model limits.

    Speeds m/s, accelerations m/s^2, distances m, times s.
    """

    speed_factor: tuple[float, float] = field(default=(0.88, 1.12), metadata={
        'doc': 'desired speed as a multiple of the scene speed limit'})
    truck_speed_factor: tuple[float, float] = field(default=(0.8, 0.95), metadata={
        'doc': 'desired speed of trucks as a multiple of the scene speed limit'})
    time_headway: tuple[float, float] = field(default=(1.0, 1.9), metadata={
        'doc': 's, IDM desired time headway T'})
    min_gap: tuple[float, float] = field(default=(1.5, 3.0), metadata={
        'doc': 'm, IDM standstill gap s0 (also the distance kept to stop lines)'})
    max_accel: tuple[float, float] = field(default=(1.0, 2.2), metadata={
        'doc': 'm/s^2, IDM maximum acceleration a'})
    truck_max_accel: tuple[float, float] = field(default=(0.5, 0.9), metadata={
        'doc': 'm/s^2, IDM maximum acceleration of trucks'})
    comfort_decel: tuple[float, float] = field(default=(1.5, 2.5), metadata={
        'doc': 'm/s^2, IDM comfortable deceleration b'})
    stop_decel: tuple[float, float] = field(default=(2.5, 3.5), metadata={
        'doc': 'm/s^2, the hardest braking a driver accepts to stop for a CAUTION light'})
    politeness: tuple[float, float] = field(default=(0.1, 0.5), metadata={
        'doc': 'MOBIL politeness p (weight of the followers\' gains)'})
    change_threshold: tuple[float, float] = field(default=(0.15, 0.4), metadata={
        'doc': 'm/s^2, MOBIL gain threshold for a discretionary lane change'})
    safe_decel: tuple[float, float] = field(default=(1.5, 3.0), metadata={
        'doc': 'm/s^2, MOBIL safety: the new follower never has to brake harder'})
    lateral_accel: tuple[float, float] = field(default=(1.5, 2.8), metadata={
        'doc': 'm/s^2, comfortable lateral acceleration (sets curve speeds)'})
    change_duration: tuple[float, float] = field(default=(3.5, 5.5), metadata={
        'doc': 's, time a lane change takes at the speed it starts with'})
    stop_wait: tuple[float, float] = field(default=(0.8, 2.0), metadata={
        'doc': 's, standstill at an all-way stop before claiming the junction'})
    wander_amplitude: tuple[float, float] = field(default=(0.0, 0.2), metadata={
        'doc': 'm, amplitude of the slow sideways wander around the centreline'})
    wander_wavelength: tuple[float, float] = field(default=(60.0, 160.0), metadata={
        'doc': 'm, distance travelled per wander period'})
    keep_right_bias: float = field(default=0.2, metadata={
        'doc': 'm/s^2, MOBIL bias towards the right lane (keep-right rule)'})
    max_decel: float = field(default=8.0, metadata={
        'doc': 'm/s^2, physical braking limit; IDM output is clipped to it'})
    reference_lateral_accel: float = field(default=2.0, metadata={
        'doc': 'm/s^2, lateral acceleration of the route speed caps (scaled per driver)'})
    reference_brake: float = field(default=1.5, metadata={
        'doc': 'm/s^2, braking assumed ahead of curves in the route speed caps'})
    route_spacing: float = field(default=0.5, metadata={'doc': 'm, route sample spacing'})
    diverge_zone: float = field(default=15.0, metadata={
        'doc': 'm, a vehicle within this distance past a lane split also blocks the sibling lanes'})
    commit_time: float = field(default=1.5, metadata={
        'doc': 's, a vehicle allowed into a junction claims it this long before the stop line'})
    commit_distance: float = field(default=4.0, metadata={
        'doc': 'm, ... or this close to the stop line, whichever is farther'})
    conflict_distance: float = field(default=3.0, metadata={
        'doc': 'm, connector lanes whose centrelines come this close conflict'})
    mandatory_distance: float = field(default=250.0, metadata={
        'doc': 'm, within this distance of the end of an ending lane a change is forced'})
    change_min_speed: float = field(default=3.0, metadata={
        'doc': 'm/s, no lane change is started below this speed'})
    change_cooldown: float = field(default=3.0, metadata={
        'doc': 's, pause after a lane change before the next one'})
    lookahead: float = field(default=200.0, metadata={
        'doc': 'm, farthest stop line or crosswalk a driver reacts to'})

    def __post_init__(self):
        for f in self.__dataclass_fields__:
            value = getattr(self, f)
            if isinstance(value, tuple) and not (len(value) == 2 and value[0] <= value[1]):
                raise ValueError(f'DriverModelConfig.{f}: expected (low, high), got {value}')


@dataclass(frozen=True, eq=False)
class LaneNetwork:
    """The lanes as drivers see them (K lanes, C crosswalks), written by a layout.

    centrelines: K arrays (n_k >= 2, 2) float64, driving direction.
    stations: K arrays (n_k,) float64 or None: position along a reference line shared by the
        parallel lanes of one carriageway, increasing in driving direction; lane changes map a
        vehicle to the lane beside it at the same station, so only lanes with stations allow them.
    successors: K tuples of the lanes that continue each lane.
    change_left, change_right: (K,) int64, the lane a driver may change into (-1: none/forbidden).
    dead_end: (K,) bool, the lane ends inside the map (its traffic must change lanes).
    entry_signal: (K,) int64, the signal that controls entering the lane (-1: none).
    entry_stop: (K,) int64, the all-way stop that controls entering the lane (-1: none).
    spawn: (K,) bool, vehicles may start on the lane.
    crosswalks: (C, 4, 2) float64 convex polygons.
    """

    centrelines: tuple
    stations: tuple
    successors: tuple
    change_left: np.ndarray
    change_right: np.ndarray
    dead_end: np.ndarray
    entry_signal: np.ndarray
    entry_stop: np.ndarray
    spawn: np.ndarray
    crosswalks: np.ndarray

    @property
    def num_lanes(self) -> int:
        return len(self.centrelines)


# Kernel-facing bundles (numba takes namedtuples of arrays, not dataclasses).
_RouteArrays = namedtuple('_RouteArrays', [
    'xy', 'yaw', 'cap', 'station', 'length', 'lanes', 'lane_start', 'lane_count', 'lane_position',
    'dead_end', 'crosswalk_entry', 'crosswalk_id', 'lane_length', 'change_left', 'change_right',
    'sibling_offsets', 'siblings', 'entry_signal', 'entry_stop', 'conflict', 'clear_arc'])
_Limits = namedtuple('_Limits', [
    'max_decel', 'diverge_zone', 'commit_time', 'commit_distance', 'mandatory_distance',
    'change_min_speed', 'change_cooldown', 'lookahead', 'keep_right_bias'])
_DriverArrays = namedtuple('_DriverArrays', [
    'length', 'width', 'axle', 'desired_speed', 'time_headway', 'min_gap', 'max_accel',
    'comfort_decel', 'stop_decel', 'politeness', 'change_threshold', 'safe_decel', 'cap_factor',
    'change_duration', 'stop_wait', 'wander_amplitude', 'wander_wavelength', 'wander_phase'])


@dataclass(frozen=True, eq=False)
class Routes:
    """Every lane chain a vehicle can follow, resampled at a uniform arc spacing.

    xy: (R, M, 2) float64, the path at arc m * spacing (padded with the last point);
    yaw: (R, M) float64, unwrapped tangent heading; speed_cap: (R, M) m/s, the curve speed limit of
    the reference driver with braking preview; station: (R, M) (NaN without stations);
    length: (R,) m. lanes: (R, L) int64 lane indices in order (-1 pad), lane_start: (R, L) arc at
    which each begins, lane_count: (R,); lane_position: (R, K) arc at which lane k begins on
    route r (NaN: not on it). dead_end: (R,) bool. crosswalk_entry: (R, X) arc where the route
    enters each crosswalk it crosses (NaN pad), crosswalk_id: (R, X) int64.
    starts_offsets (K + 1,), starts (R,): CSR of the routes starting on each lane.
    change_left, change_right: (K,) int64 route a driver switches to when changing lanes (-1).
    conflict: (K, K) bool, connector lanes that no two vehicles may hold at once;
    clear_arc: (K,) arc along a connector after which it comes near no conflicting connector.
    """

    spacing: float
    xy: np.ndarray
    yaw: np.ndarray
    speed_cap: np.ndarray
    station: np.ndarray
    length: np.ndarray
    lanes: np.ndarray
    lane_start: np.ndarray
    lane_count: np.ndarray
    lane_position: np.ndarray
    dead_end: np.ndarray
    crosswalk_entry: np.ndarray
    crosswalk_id: np.ndarray
    starts_offsets: np.ndarray
    starts: np.ndarray
    lane_length: np.ndarray
    change_left: np.ndarray
    change_right: np.ndarray
    sibling_offsets: np.ndarray
    siblings: np.ndarray
    entry_signal: np.ndarray
    entry_stop: np.ndarray
    conflict: np.ndarray
    clear_arc: np.ndarray

    def starting_on(self, lane: int) -> np.ndarray:
        return self.starts[self.starts_offsets[lane]:self.starts_offsets[lane + 1]]

    def kernel_arrays(self) -> _RouteArrays:
        return _RouteArrays(
            self.xy, self.yaw, self.speed_cap, self.station, self.length, self.lanes,
            self.lane_start, self.lane_count, self.lane_position, self.dead_end,
            self.crosswalk_entry, self.crosswalk_id, self.lane_length, self.change_left,
            self.change_right, self.sibling_offsets, self.siblings, self.entry_signal,
            self.entry_stop, self.conflict, self.clear_arc)


def polyline_arc(points: np.ndarray) -> np.ndarray:
    """(n,) arc length at each vertex of an (n, 2) polyline."""
    return np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(points, axis=0).T))])


def resample_polyline(points: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Uniformly spaced vertices at most `spacing` apart along an (n, 2) polyline (ends kept),
    and their arcs."""
    arc = polyline_arc(points)
    grid = np.linspace(0.0, arc[-1], max(int(np.ceil(arc[-1] / spacing)), 1) + 1)
    return np.stack([np.interp(grid, arc, points[:, 0]), np.interp(grid, arc, points[:, 1])],
                    1), grid


def _chains(network: LaneNetwork, start: int) -> list[list[int]]:
    """All maximal lane chains that begin with `start` (successor graphs here are acyclic)."""
    chains, stack = [], [[start]]
    while stack:
        chain = stack.pop()
        nexts = network.successors[chain[-1]]
        if not nexts:
            chains.append(chain)
        for lane in reversed(nexts):
            stack.append(chain + [lane])
    return chains


def _inside_convex(points: np.ndarray, polygons: np.ndarray) -> np.ndarray:
    """(n, 2) points, (C, V, 2) convex polygons of either winding -> (n, C) bool inside."""
    edge = np.roll(polygons, -1, axis=1) - polygons                   # (C, V, 2)
    rel = points[:, None, None, :] - polygons[None]                  # (n, C, V, 2)
    cross = edge[..., 0] * rel[..., 1] - edge[..., 1] * rel[..., 0]
    return np.all(cross >= 0.0, axis=-1) | np.all(cross <= 0.0, axis=-1)


def _conflicts(network: LaneNetwork, siblings: list, distance: float):
    """Which entry-controlled lanes (connectors) come within `distance` of each other, and the
    arc along each after which it is clear of all it conflicts with: (K, K) bool, (K,) m.
    Siblings (same start) are ordered by car following instead."""
    k_lanes = network.num_lanes
    conflict = np.zeros((k_lanes, k_lanes), bool)
    clear_arc = np.zeros(k_lanes)
    controlled = np.nonzero((network.entry_signal >= 0) | (network.entry_stop >= 0))[0]
    if len(controlled) < 2:
        return conflict, clear_arc
    # every controlled lane resampled at ~1 m, stacked, each point knowing its lane and arc
    samples = [resample_polyline(network.centrelines[k], 1.0) for k in controlled]
    points = np.concatenate([p for p, _ in samples])
    arc = np.concatenate([a for _, a in samples])
    owner = controlled[np.repeat(np.arange(len(controlled)), [len(a) for _, a in samples])]
    close = cKDTree(points).query_pairs(distance, output_type='ndarray')
    a, b = owner[close[:, 0]], owner[close[:, 1]]
    sibling = np.zeros((k_lanes, k_lanes), bool)
    for x, others in enumerate(siblings):
        sibling[x, others] = True
    keep = (a != b) & ~sibling[a, b]
    conflict[a[keep], b[keep]] = conflict[b[keep], a[keep]] = True
    np.maximum.at(clear_arc, a[keep], arc[close[keep, 0]])
    np.maximum.at(clear_arc, b[keep], arc[close[keep, 1]])
    return conflict, clear_arc


def compile_routes(network: LaneNetwork, config: DriverModelConfig) -> Routes:
    """Enumerate every route a vehicle can start on (spawn lanes, lane-change targets) and
    precompute what the kernel looks up per step."""
    k_lanes = network.num_lanes
    spacing = config.route_spacing
    lane_length = np.array([polyline_arc(c)[-1] for c in network.centrelines])
    starts_on = [k for k in range(k_lanes) if network.spawn[k] or k in network.change_left
                 or k in network.change_right]
    chains, first = [], []
    for k in starts_on:
        for chain in _chains(network, k):
            chains.append(chain)
            first.append(k)
    count = len(chains)
    paths, stations, lane_starts = [], [], []
    for chain in chains:
        pts, sta, starts, arc0 = [], [], [], 0.0
        for lane in chain:
            c = network.centrelines[lane]
            st = network.stations[lane]
            st = np.full(len(c), np.nan) if st is None else st
            if pts and np.hypot(*(c[0] - pts[-1][-1])) < 1e-6:
                c, st = c[1:], st[1:]
            starts.append(arc0)
            arc0 += lane_length[lane]
            pts.append(c)
            sta.append(st)
        paths.append(np.concatenate(pts))
        stations.append(np.concatenate(sta))
        lane_starts.append(starts)
    lengths = np.array([polyline_arc(p)[-1] for p in paths])
    samples = int(np.floor(lengths.max() / spacing)) + 2
    xy = np.empty((count, samples, 2))
    yaw = np.empty((count, samples))
    cap = np.empty((count, samples))
    station = np.empty((count, samples))
    arc_grid = np.arange(samples) * spacing
    smooth = np.ones(int(round(5.0 / spacing))) / round(5.0 / spacing)
    for r, (path, sta) in enumerate(zip(paths, stations)):
        arc = polyline_arc(path)
        grid = np.minimum(arc_grid, arc[-1])
        xy[r, :, 0] = np.interp(grid, arc, path[:, 0])
        xy[r, :, 1] = np.interp(grid, arc, path[:, 1])
        station[r] = np.interp(grid, arc, sta)
        n = int(np.floor(arc[-1] / spacing)) + 1
        tangent = np.gradient(xy[r, :n], axis=0)
        heading = np.unwrap(np.arctan2(tangent[:, 1], tangent[:, 0]))
        yaw[r, :n], yaw[r, n:] = heading, heading[-1]
        # Curvature from sampled headings is noisy at vertices: average it over 5 m first.
        kappa = np.abs(np.convolve(np.gradient(heading) / spacing, smooth, mode='same'))
        v_curve_sq = config.reference_lateral_accel / np.maximum(kappa, 1e-5)
        # cap^2(s) = min over s' >= s of v_curve^2(s') + 2 b (s' - s): brake in time for curves.
        ahead = np.minimum.accumulate((v_curve_sq + 2.0 * config.reference_brake * grid[:n])[::-1])
        cap[r, :n] = np.sqrt(np.minimum(ahead[::-1] - 2.0 * config.reference_brake * grid[:n],
                                        60.0 ** 2))
        cap[r, n:] = cap[r, n - 1]
    max_len = max(len(c) for c in chains)
    lanes = np.full((count, max_len), -1, np.int64)
    lane_start = np.full((count, max_len), np.nan)
    lane_position = np.full((count, k_lanes), np.nan)
    for r, (chain, starts) in enumerate(zip(chains, lane_starts)):
        lanes[r, :len(chain)] = chain
        lane_start[r, :len(chain)] = starts
        lane_position[r, chain] = starts
    lane_count = np.array([len(c) for c in chains], np.int64)
    dead_end = np.array([bool(network.dead_end[c[-1]]) for c in chains])
    first = np.array(first, np.int64)
    order = np.argsort(first, kind='stable')
    starts_offsets = np.searchsorted(first[order], np.arange(k_lanes + 1)).astype(np.int64)

    predecessors = [[] for _ in range(k_lanes)]
    for a, nexts in enumerate(network.successors):
        for b in nexts:
            predecessors[b].append(a)

    def through(lane):
        """A route through `lane` that starts as far upstream as its lane chain goes, so a lane
        changer sees the followers still on the segments before it."""
        if lane < 0:
            return -1
        start = lane
        while len(predecessors[start]) == 1 and starts_offsets[predecessors[start][0]] < \
                starts_offsets[predecessors[start][0] + 1]:
            start = predecessors[start][0]
        for r in order[starts_offsets[start]:starts_offsets[start + 1]]:
            if lane in chains[r]:
                return int(r)
        return int(order[starts_offsets[lane]])

    change_left = np.array([through(k) for k in network.change_left], np.int64)
    change_right = np.array([through(k) for k in network.change_right], np.int64)

    # where each route enters each crosswalk: found per lane, then placed along the routes
    lane_entry = np.full((k_lanes, len(network.crosswalks)), np.nan)
    for k, line in enumerate(network.centrelines):
        inside = _inside_convex(line, network.crosswalks)            # (n_k, C)
        hit = inside.any(0)
        lane_entry[k, hit] = polyline_arc(line)[np.argmax(inside[:, hit], 0)]
    entries = []
    for chain, starts in zip(chains, lane_starts):
        seen = {}
        for lane, start in zip(chain, starts):
            for c in np.nonzero(~np.isnan(lane_entry[lane]))[0]:
                seen.setdefault(int(c), start + lane_entry[lane, c])
        entries.append(sorted((a, c) for c, a in seen.items()))
    width = max([1] + [len(e) for e in entries])
    crosswalk_entry = np.full((count, width), np.nan)
    crosswalk_id = np.full((count, width), -1, np.int64)
    for r, e in enumerate(entries):
        for j, (a, c) in enumerate(e):
            crosswalk_entry[r, j], crosswalk_id[r, j] = a, c

    siblings = [[] for _ in range(k_lanes)]
    for nexts in network.successors:
        for a in nexts:
            siblings[a].extend(b for b in nexts if b != a)
    sibling_offsets = np.zeros(k_lanes + 1, np.int64)
    np.cumsum([len(s) for s in siblings], out=sibling_offsets[1:])
    flat_siblings = np.array([b for s in siblings for b in s], np.int64)
    conflict, clear_arc = _conflicts(network, siblings, config.conflict_distance)

    return Routes(
        spacing=spacing, xy=xy, yaw=yaw, speed_cap=cap, station=station, length=lengths,
        lanes=lanes, lane_start=lane_start, lane_count=lane_count, lane_position=lane_position,
        dead_end=dead_end, crosswalk_entry=crosswalk_entry, crosswalk_id=crosswalk_id,
        starts_offsets=starts_offsets, starts=order.astype(np.int64), lane_length=lane_length,
        change_left=change_left, change_right=change_right, sibling_offsets=sibling_offsets,
        siblings=flat_siblings, entry_signal=np.asarray(network.entry_signal, np.int64),
        entry_stop=np.asarray(network.entry_stop, np.int64), conflict=conflict,
        clear_arc=clear_arc)


@dataclass(frozen=True, eq=False)
class Drivers:
    """Body and style of N vehicles (arrays (N,) float64; units as in DriverModelConfig).

    length, width: m, box; axle: m, box centre ahead of the rear axle (the point on the lane);
    desired_speed: m/s; cap_factor: the driver's curve speeds relative to the route speed caps;
    wander_phase: rad.
    """

    length: np.ndarray
    width: np.ndarray
    axle: np.ndarray
    desired_speed: np.ndarray
    time_headway: np.ndarray
    min_gap: np.ndarray
    max_accel: np.ndarray
    comfort_decel: np.ndarray
    stop_decel: np.ndarray
    politeness: np.ndarray
    change_threshold: np.ndarray
    safe_decel: np.ndarray
    cap_factor: np.ndarray
    change_duration: np.ndarray
    stop_wait: np.ndarray
    wander_amplitude: np.ndarray
    wander_wavelength: np.ndarray
    wander_phase: np.ndarray

    @property
    def count(self) -> int:
        return len(self.length)

    def kernel_arrays(self) -> _DriverArrays:
        return _DriverArrays(*(getattr(self, f) for f in _DriverArrays._fields))


def draw_drivers(config: DriverModelConfig, rng: np.random.Generator, length: np.ndarray,
                 width: np.ndarray, axle: np.ndarray, is_truck: np.ndarray, speed_limit: float,
                 speed_range: tuple[float, float]) -> Drivers:
    """Draw a style for each of the N vehicles whose bodies are given ((N,) arrays, m).

    Desired speeds are the scene's speed limit times a personal factor, kept in `speed_range`.
    """
    n = len(length)

    def draw(bounds):
        return rng.uniform(bounds[0], bounds[1], n)

    factor = np.where(is_truck, draw(config.truck_speed_factor), draw(config.speed_factor))
    comfort = draw(config.comfort_decel)
    return Drivers(
        length=np.asarray(length, np.float64), width=np.asarray(width, np.float64),
        axle=np.asarray(axle, np.float64),
        desired_speed=np.clip(speed_limit * factor, *speed_range),
        time_headway=draw(config.time_headway) + np.where(is_truck, 0.4, 0.0),
        min_gap=draw(config.min_gap),
        max_accel=np.where(is_truck, draw(config.truck_max_accel), draw(config.max_accel)),
        comfort_decel=comfort,
        stop_decel=np.maximum(draw(config.stop_decel), comfort),
        politeness=draw(config.politeness), change_threshold=draw(config.change_threshold),
        safe_decel=draw(config.safe_decel),
        cap_factor=np.sqrt(draw(config.lateral_accel) / config.reference_lateral_accel),
        change_duration=draw(config.change_duration), stop_wait=draw(config.stop_wait),
        wander_amplitude=draw(config.wander_amplitude),
        wander_wavelength=draw(config.wander_wavelength),
        wander_phase=rng.uniform(0.0, 2.0 * np.pi, n))


@dataclass(frozen=True, eq=False)
class TrafficLog:
    """What the kernel recorded for N vehicles over T steps.

    rear_xy: (N, T, 2) float64, rear-axle position; yaw: (N, T) float64, heading (wrapped);
    speed: (N, T) float64, m/s along the path; valid: (N, T) bool, the whole body is still on its
    route (a vehicle that drives off the end of the map stays invalid); remaining: (N, T)
    float64, m of route left ahead of the rear axle; route: (N, T) int64, the route followed
    (changes at lane changes).
    """

    rear_xy: np.ndarray
    yaw: np.ndarray
    speed: np.ndarray
    valid: np.ndarray
    remaining: np.ndarray
    route: np.ndarray


def simulate(routes: Routes, drivers: Drivers, route: np.ndarray, arc: np.ndarray,
             speed: np.ndarray, signal_states: np.ndarray, signal_time_to_stop: np.ndarray,
             crosswalk_busy: np.ndarray, dt: float, num_steps: int,
             config: DriverModelConfig) -> TrafficLog:
    """Drive N vehicles for num_steps steps of dt seconds from rear-axle arcs `arc` (N,) on
    `route` (N,) at `speed` (N,) m/s.

    signal_states: (S, T) int8 LightState per signal and step; signal_time_to_stop: (S, T) s until
    each signal next shows STOP; crosswalk_busy: (C, T) bool, a pedestrian is on the carriageway
    part of the crosswalk. Step t records the state at time t * dt, then advances it.
    """
    n = drivers.count
    out_xy = np.zeros((n, num_steps, 2))
    out_yaw = np.zeros((n, num_steps))
    out_speed = np.zeros((n, num_steps))
    out_valid = np.zeros((n, num_steps), np.bool_)
    out_remaining = np.zeros((n, num_steps))
    out_route = np.zeros((n, num_steps), np.int64)
    limits = _Limits(*(float(getattr(config, f)) for f in _Limits._fields))
    _run(float(dt), int(num_steps), routes.spacing, routes.kernel_arrays(),
         drivers.kernel_arrays(), np.asarray(route, np.int64).copy(),
         np.asarray(arc, np.float64).copy(), np.asarray(speed, np.float64).copy(),
         np.ascontiguousarray(signal_states, np.int8),
         np.ascontiguousarray(signal_time_to_stop, np.float64),
         np.ascontiguousarray(crosswalk_busy, np.bool_), limits,
         out_xy, out_yaw, out_speed, out_valid, out_remaining, out_route)
    return TrafficLog(out_xy, np.pi - np.mod(np.pi - out_yaw, 2.0 * np.pi), out_speed, out_valid,
                      out_remaining, out_route)


# ---------------------------------------------------------------------------------------------
# Kernel. Arcs are along a vehicle's route, "centre" is the box centre, "front" the front bumper.
_OCC = 10            # occupancy slots per vehicle (own lane, overhangs, siblings, lane change)
_GO, _CAUTION = int(LightState.GO), int(LightState.CAUTION)


@numba.njit(cache=True, inline='always')
def _idm(v, v0, gap, v_lead, headway, s0, a_max, b):
    """IDM acceleration; gap = inf means a free road."""
    free = 1.0 - (v / max(v0, 0.1)) ** 4
    if gap == np.inf:
        return a_max * free
    s_star = s0 + max(0.0, v * headway + v * (v - v_lead) / (2.0 * np.sqrt(a_max * b)))
    return a_max * (free - (s_star / max(gap, 0.01)) ** 2)


@numba.njit(cache=True, inline='always')
def _acc(v, v0, gap, v_lead, headway, s0, a_max, b):
    """ACC model (Kesting, Treiber, Helbing 2010): IDM, but where IDM would brake harder than
    the constant-acceleration heuristic (CAH) needs, the braking is blended towards CAH + b, so a
    late-noticed slow car or stop line costs about the deceleration it needs (IDM alone
    over-brakes, then eases off). Obstacles have v_lead = 0; gap = inf is a free road."""
    a_idm = _idm(v, v0, gap, v_lead, headway, s0, a_max, b)
    if gap == np.inf:
        return a_idm
    closing = max(v - v_lead, 0.0)
    a_cah = -closing * closing / (2.0 * max(gap, 0.01))
    if a_idm >= a_cah:
        return a_idm
    return 0.01 * a_idm + 0.99 * (a_cah + b * np.tanh((a_idm - a_cah) / b))


@numba.njit(cache=True, inline='always')
def _smooth(q):
    """Minimum-jerk profile from 0 to 1 over q in [0, 1]."""
    q = min(max(q, 0.0), 1.0)
    return q * q * q * (10.0 - 15.0 * q + 6.0 * q * q)


@numba.njit(cache=True, inline='always')
def _in_old_lane(offset, progress, width):
    """During a lane change the body (with 0.3 m for its yaw) still overlaps the old lane."""
    return abs(offset) * (1.0 - _smooth(progress)) + 0.5 * width + 0.3 > 0.5 * abs(offset)


# a lane change has left the old lane by this progress for any body up to 2.55 m wide
_CLEAR_PROGRESS = 0.85


@numba.njit(cache=True, inline='always')
def _sample(values, r, arc, spacing):
    m = min(max(arc / spacing, 0.0), values.shape[1] - 1.000001)
    i0 = int(m)
    f = m - i0
    return (1.0 - f) * values[r, i0] + f * values[r, i0 + 1]


@numba.njit(cache=True)
def _arc_at_station(station, r, value, length, spacing):
    """Arc on route r where its station equals `value` (stations increase); NaN if outside."""
    n = min(int(length / spacing) + 1, station.shape[1])
    if not (station[r, 0] <= value <= station[r, n - 1]):
        return np.nan
    lo, hi = 0, n - 1
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if station[r, mid] <= value:
            lo = mid
        else:
            hi = mid
    span = station[r, hi] - station[r, lo]
    f = 0.0 if span <= 0.0 else (value - station[r, lo]) / span
    return (lo + f) * spacing


@numba.njit(cache=True)
def _slot(R, r, centre):
    """Index of the lane of route r that contains arc `centre`."""
    j = 0
    while j + 1 < R.lane_count[r] and R.lane_start[r, j + 1] <= centre:
        j += 1
    return j


@numba.njit(cache=True)
def _nearest(R, r, centre, me, length, occ_n, occ_lane, occ_u, ahead):
    """Nearest other vehicle ahead of (or behind) arc `centre` on route r: (index, bumper gap)."""
    best, best_gap = -1, np.inf
    for j in range(occ_n.shape[0]):
        if j == me:
            continue
        for m in range(occ_n[j]):
            start = R.lane_position[r, occ_lane[j, m]]
            if np.isnan(start):
                continue
            d = start + occ_u[j, m] - centre
            if (d > 0.0) != ahead or d == 0.0:
                continue
            gap = abs(d) - 0.5 * (length[me] + length[j])
            if gap < best_gap:
                best, best_gap = j, gap
    return best, best_gap


@numba.njit(cache=True)
def _run(dt, num_steps, spacing, R, D, route, s, v, signal_state, time_to_stop, crosswalk_busy,
         L, out_xy, out_yaw, out_speed, out_valid, out_remaining, out_route):
    n = route.shape[0]
    length = D.length
    active = np.ones(n, np.bool_)
    odometer = np.zeros(n)
    # lane change: source route, arc where it began, its length, lateral offset to remove
    lc_source = np.full(n, -1, np.int64)
    lc_start = np.zeros(n)
    lc_length = np.ones(n)
    lc_offset = np.zeros(n)
    lc_done_time = np.full(n, -1e9)
    holds = np.full(n, -1, np.int64)          # connector lane the vehicle holds the right to
    wait_since = np.full(n, -1, np.int64)     # step it came to a halt at an all-way stop
    occ_n = np.zeros(n, np.int64)
    occ_lane = np.zeros((n, _OCC), np.int64)
    occ_u = np.zeros((n, _OCC))
    leader = np.full(n, -1, np.int64)
    leader_gap = np.full(n, np.inf)
    accel = np.zeros(n)
    car_accel = np.zeros(n)                   # against the leader only (MOBIL's a_c)
    v0_eff = np.zeros(n)
    max_decel = L.max_decel

    for t in range(num_steps):
        # --- where everyone is: pose output and lane occupancy ---------------------------
        for i in range(n):
            occ_n[i] = 0
            # a vehicle leaves the map (and the log) when its front reaches the end of its route
            if active[i] and s[i] + D.axle[i] + 0.5 * length[i] > R.length[route[i]]:
                active[i] = False
                holds[i] = -1
            if not active[i]:
                continue
            r = route[i]
            # pose: centreline + lane-change offset + wander, heading along that offset path
            x0 = _sample(R.xy[:, :, 0], r, s[i], spacing)
            y0 = _sample(R.xy[:, :, 1], r, s[i], spacing)
            m = min(s[i] / spacing, R.yaw.shape[1] - 2.0)
            i0 = int(m)
            yaw = R.yaw[r, i0] + (m - i0) * (R.yaw[r, i0 + 1] - R.yaw[r, i0])
            kappa = (R.yaw[r, i0 + 1] - R.yaw[r, i0]) / spacing
            phase = 2.0 * np.pi * odometer[i] / D.wander_wavelength[i] + D.wander_phase[i]
            d = D.wander_amplitude[i] * np.sin(phase)
            dd = D.wander_amplitude[i] * np.cos(phase) * 2.0 * np.pi / D.wander_wavelength[i]
            if lc_source[i] >= 0:
                q = min(max((s[i] - lc_start[i]) / lc_length[i], 0.0), 1.0)
                d += lc_offset[i] * (1.0 - _smooth(q))
                dd -= lc_offset[i] * 30.0 * q * q * (1.0 - q) * (1.0 - q) / lc_length[i]
            out_xy[i, t, 0] = x0 - d * np.sin(yaw)
            out_xy[i, t, 1] = y0 + d * np.cos(yaw)
            out_yaw[i, t] = yaw + np.arctan2(dd, 1.0 - kappa * d)
            out_speed[i, t] = v[i]
            out_valid[i, t] = True
            out_remaining[i, t] = R.length[r] - s[i]
            out_route[i, t] = r

            centre = s[i] + D.axle[i]
            j = _slot(R, r, centre)
            k = R.lanes[r, j]
            u = centre - R.lane_start[r, j]
            half = 0.5 * length[i]
            c = 0
            occ_lane[i, c], occ_u[i, c] = k, u
            c += 1
            if u - half < 0.0 and j > 0:
                p = R.lanes[r, j - 1]
                occ_lane[i, c], occ_u[i, c] = p, u + R.lane_length[p]
                c += 1
            if u + half > R.lane_length[k] and j + 1 < R.lane_count[r]:
                occ_lane[i, c], occ_u[i, c] = R.lanes[r, j + 1], u - R.lane_length[k]
                c += 1
            if u - half < L.diverge_zone:
                for e in range(R.sibling_offsets[k], R.sibling_offsets[k + 1]):
                    if c < _OCC - 2:
                        occ_lane[i, c], occ_u[i, c] = R.siblings[e], u
                        c += 1
            if lc_source[i] >= 0 and _in_old_lane(lc_offset[i], (s[i] - lc_start[i]) / lc_length[i],
                                                  D.width[i]):
                src = lc_source[i]
                station = _sample(R.station, r, s[i], spacing)
                arc_src = _arc_at_station(R.station, src, station, R.length[src], spacing)
                if not np.isnan(arc_src):
                    cs = arc_src + D.axle[i]
                    js = _slot(R, src, cs)
                    occ_lane[i, c], occ_u[i, c] = R.lanes[src, js], cs - R.lane_start[src, js]
                    c += 1
            occ_n[i] = c

        # --- car following ------------------------------------------------------------------
        for i in range(n):
            leader[i], leader_gap[i] = -1, np.inf
            if not active[i]:
                continue
            r = route[i]
            centre = s[i] + D.axle[i]
            # a lane changer follows the new lane only: its change was sized to leave the old
            # lane before the old lane's leader (who never reverses) could be reached
            leader[i], leader_gap[i] = _nearest(R, r, centre, i, length, occ_n, occ_lane, occ_u,
                                                True)
            cap = D.cap_factor[i] * _sample(R.cap, r, centre, spacing)
            v0_eff[i] = min(D.desired_speed[i], cap)
            v_lead = v[leader[i]] if leader[i] >= 0 else 0.0
            car_accel[i] = _acc(v[i], v0_eff[i], leader_gap[i], v_lead, D.time_headway[i],
                                D.min_gap[i], D.max_accel[i], D.comfort_decel[i])

        # --- stop lines, junction rights, crosswalks, lane ends (sequential: rights are claimed
        # in index order so two conflicting claims in one step cannot both succeed) -----------
        for i in range(n):
            if not active[i]:
                continue
            r = route[i]
            a = car_accel[i]
            front = s[i] + D.axle[i] + 0.5 * length[i]
            hw, s0, am, b = D.time_headway[i], D.min_gap[i], D.max_accel[i], D.comfort_decel[i]
            if R.dead_end[r]:
                a = min(a, _acc(v[i], v0_eff[i], R.length[r] - front, 0.0, hw, s0, am, b))
            # release a held connector once the rear has passed its last conflict point
            if holds[i] >= 0:
                clear = R.lane_position[r, holds[i]] + R.clear_arc[holds[i]]
                if np.isnan(clear) or s[i] + D.axle[i] - 0.5 * length[i] > clear:
                    holds[i] = -1
            # the first controlled connector ahead
            jslot = _slot(R, r, s[i] + D.axle[i])
            for jj in range(jslot + 1, R.lane_count[r]):
                q = R.lanes[r, jj]
                line = R.lane_start[r, jj]
                gap_line = line - front
                if gap_line > L.lookahead:
                    break
                if R.entry_signal[q] < 0 and R.entry_stop[q] < 0:
                    continue
                if holds[i] == q:
                    break
                if gap_line < -0.5:
                    holds[i] = q      # already across the line (should not happen): let it go
                    break
                allowed = True
                claim_now = gap_line <= max(L.commit_distance, v[i] * L.commit_time)
                sig = R.entry_signal[q]
                if sig >= 0:
                    state = signal_state[sig, t]
                    if state == _CAUTION:
                        stop_need = v[i] * v[i] / (2.0 * max(gap_line - 0.5, 0.1))
                        clears = v[i] * time_to_stop[sig, t] >= gap_line + 1.0
                        allowed = stop_need > D.stop_decel[i] and clears
                        claim_now = allowed
                    elif state != _GO:
                        allowed = False
                node = R.entry_stop[q]
                if node >= 0:
                    halted = gap_line <= s0 + 2.0 and v[i] < 0.3
                    if halted and wait_since[i] < 0:
                        wait_since[i] = t
                    if not halted:
                        wait_since[i] = -1
                    allowed = halted and (t - wait_since[i]) * dt >= D.stop_wait[i]
                    claim_now = True
                    if allowed:
                        for o in range(n):
                            if (o != i and active[o] and wait_since[o] >= 0
                                    and (wait_since[o] < wait_since[i]
                                         or (wait_since[o] == wait_since[i] and o < i))):
                                # o waits at a line ahead of a connector that conflicts with q
                                ro = route[o]
                                jo = _slot(R, ro, s[o] + D.axle[o])
                                if jo + 1 < R.lane_count[ro] and R.conflict[q, R.lanes[ro, jo + 1]]:
                                    allowed = False
                                    break
                if allowed:
                    for o in range(n):
                        if o == i or not active[o]:
                            continue
                        if holds[o] >= 0 and (R.conflict[q, holds[o]]):
                            allowed = False
                            break
                        for m in range(occ_n[o]):
                            c_o = occ_lane[o, m]
                            if (R.conflict[q, c_o]
                                    and occ_u[o, m] - 0.5 * length[o] < R.clear_arc[c_o]):
                                allowed = False
                        if not allowed:
                            break
                if allowed and leader[i] >= 0 and v[leader[i]] < 2.0:
                    # keep the box clear: no entry unless the car ahead has left room behind it
                    exit_arc = line + R.lane_length[q] + length[i] + s0
                    if front + leader_gap[i] < exit_arc:
                        allowed = False
                if allowed and claim_now:
                    holds[i] = q
                elif not allowed:
                    a = min(a, _acc(v[i], v0_eff[i], gap_line, 0.0, hw, s0, am, b))
                break
            # occupied crosswalks ahead: yield while a stop is still physically possible
            for e in range(R.crosswalk_entry.shape[1]):
                cw = R.crosswalk_id[r, e]
                if cw < 0:
                    break
                gap_cw = R.crosswalk_entry[r, e] - 1.0 - front
                if gap_cw < 0.0 or gap_cw > L.lookahead or not crosswalk_busy[cw, t]:
                    continue
                if v[i] * v[i] <= 2.0 * max_decel * gap_cw:
                    a = min(a, _acc(v[i], v0_eff[i], gap_cw, 0.0, hw, s0, am, b))
            accel[i] = a

            # --- lane change (MOBIL) ----------------------------------------------------------
            if lc_source[i] >= 0 or (t * dt - lc_done_time[i]) < L.change_cooldown:
                continue
            k = R.lanes[r, jslot]
            # a lane that ends forces the change, at any speed (queued traffic must merge too)
            forced = R.dead_end[r] and R.length[r] - s[i] < L.mandatory_distance
            if v[i] < L.change_min_speed and not forced:
                continue
            for side in range(2):
                target = R.change_left[k] if side == 0 else R.change_right[k]
                if target < 0 or (R.dead_end[target] and not R.dead_end[r]):
                    continue
                station = _sample(R.station, r, s[i], spacing)
                arc_t = _arc_at_station(R.station, target, station, R.length[target], spacing)
                if np.isnan(arc_t) or R.length[target] - arc_t < 2.0 * v[i] * D.change_duration[i]:
                    continue
                centre_t = arc_t + D.axle[i]
                nl, gap_l = _nearest(R, target, centre_t, i, length, occ_n, occ_lane, occ_u, True)
                nf, gap_f = _nearest(R, target, centre_t, i, length, occ_n, occ_lane, occ_u, False)
                if gap_l < s0 or gap_f < 2.0:
                    continue
                v0_t = min(D.desired_speed[i],
                           D.cap_factor[i] * _sample(R.cap, target, centre_t, spacing))
                new_own = _acc(v[i], v0_t, gap_l, v[nl] if nl >= 0 else 0.0, hw, s0, am, b)
                gain_f = 0.0
                if nf >= 0:
                    new_f = _acc(v[nf], v0_eff[nf], gap_f, v[i], D.time_headway[nf], D.min_gap[nf],
                                 D.max_accel[nf], D.comfort_decel[nf])
                    if new_f < -D.safe_decel[i] or new_own < -D.safe_decel[i]:
                        continue
                    gain_f = new_f - car_accel[nf]
                elif new_own < -D.safe_decel[i]:
                    continue
                # the old follower gets i's leader as its new leader
                old_f, old_gap = -1, np.inf
                for o in range(n):
                    if leader[o] == i and leader_gap[o] < old_gap:
                        old_f, old_gap = o, leader_gap[o]
                gain_o = 0.0
                if old_f >= 0:
                    gap_o = old_gap + length[i] + leader_gap[i] if leader[i] >= 0 else np.inf
                    v_l = v[leader[i]] if leader[i] >= 0 else 0.0
                    gain_o = _acc(v[old_f], v0_eff[old_f], gap_o, v_l, D.time_headway[old_f],
                                  D.min_gap[old_f], D.max_accel[old_f],
                                  D.comfort_decel[old_f]) - car_accel[old_f]
                bias = L.keep_right_bias if side == 0 else -L.keep_right_bias
                incentive = (new_own - car_accel[i] + D.politeness[i] * (gain_f + gain_o)
                             - D.change_threshold[i] - bias)
                if not (forced and side == 0) and incentive <= 0.0:
                    continue
                # the body must have left the old lane before it reaches where the old lane's
                # leader is now, or the end of an ending lane (whose pavement runs on ~10 m);
                # below ~2.6 v the sideways acceleration of the manoeuvre would exceed ~3 m/s^2
                shortest = max(2.6 * v[i], 10.0)
                change_length = max(v[i] * D.change_duration[i], shortest)
                room = np.inf
                if leader[i] >= 0:
                    room = (leader_gap[i] - 0.5 * s0) / _CLEAR_PROGRESS
                if R.dead_end[r]:
                    room = min(room, (R.length[r] - front + 10.0) / _CLEAR_PROGRESS)
                if room < shortest:
                    continue
                change_length = min(change_length, room)
                # start the change: switch to the target route, remove the sideways offset
                # smoothly over the distance the change takes at the current speed
                x_t = _sample(R.xy[:, :, 0], target, arc_t, spacing)
                y_t = _sample(R.xy[:, :, 1], target, arc_t, spacing)
                yaw_t = _sample(R.yaw, target, arc_t, spacing)
                x_i = _sample(R.xy[:, :, 0], r, s[i], spacing)
                y_i = _sample(R.xy[:, :, 1], r, s[i], spacing)
                lc_offset[i] = -(x_i - x_t) * np.sin(yaw_t) + (y_i - y_t) * np.cos(yaw_t)
                lc_source[i] = r
                lc_start[i] = arc_t
                lc_length[i] = change_length
                route[i] = target
                s[i] = arc_t
                r = target
                # occupy the target lane at once, so nobody else takes this gap this step
                if occ_n[i] < _OCC:
                    jt = _slot(R, target, centre_t)
                    occ_lane[i, occ_n[i]] = R.lanes[target, jt]
                    occ_u[i, occ_n[i]] = centre_t - R.lane_start[target, jt]
                    occ_n[i] += 1
                break

        # --- integrate ------------------------------------------------------------------------
        for i in range(n):
            if not active[i]:
                continue
            a = min(max(accel[i], -max_decel), D.max_accel[i])
            # drivers come to a full stop and set off only when clearly free to; IDM alone would
            # creep towards a stop line at centimetres per second for seconds
            if v[i] == 0.0 and a < 0.3 * D.max_accel[i]:
                a = 0.0
            if a < 0.0 and v[i] + a * dt < 0.1:
                a = min(a, -v[i] / dt)
                ds = v[i] * v[i] / (-2.0 * a)
                v[i] = 0.0            # exactly: the test above must see the standstill
            else:
                ds = v[i] * dt + 0.5 * a * dt * dt
                v[i] += a * dt
            s[i] += ds
            odometer[i] += ds
            if lc_source[i] >= 0 and s[i] - lc_start[i] >= lc_length[i]:
                lc_source[i] = -1
                lc_done_time[i] = t * dt
