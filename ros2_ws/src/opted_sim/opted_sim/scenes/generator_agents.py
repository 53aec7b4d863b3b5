"""What the procedural generator places on a built map besides the road, every draw from the
scene's rng: the signal plan of a signalised intersection (`_signal_plan`), pedestrians walking
the sidewalks and crossing in the pedestrian phase (`_pedestrians`), cars in the parking strips
(`_parked_cars`), and the initial vehicles spawned along the lanes near steady flow, with their
drivers (`_spawn`), whose logs the driver model (driver_model.py) then writes.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from opted_sim.dynamics import VehicleParams
from opted_sim.scenes.driver_model import Drivers, draw_drivers
from opted_sim.scenes.driver_routes import LaneNetwork, Routes, polyline_arc
from opted_sim.scenes.generator_config import GeneratorConfig, _Class
from opted_sim.scenes.generator_map import _Map
from opted_sim.scenes.model import LightState

_CAR_AXLE = VehicleParams().rear_axle_offset   # the ego must match the simulator's bicycle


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
