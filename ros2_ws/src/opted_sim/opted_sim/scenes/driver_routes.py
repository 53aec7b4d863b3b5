"""The lanes as the driver model sees them and the routes compiled from them: `LaneNetwork` (the
lanes, their topology and junction controls, written by a scene layout), `Routes` (every lane
chain a vehicle can follow, resampled at a uniform arc spacing, with curve speed caps, crosswalk
entries, lane-change targets and junction conflicts precomputed for the kernel),
`compile_routes`, and the polyline helpers `polyline_arc` and `resample_polyline`. Shapes as in
driver_model.py.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial import cKDTree

from opted_sim.scenes.driver_kernel import _RouteArrays

if TYPE_CHECKING:
    from opted_sim.scenes.driver_model import DriverModelConfig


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
