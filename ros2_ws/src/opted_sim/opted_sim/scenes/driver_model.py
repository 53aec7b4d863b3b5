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

The lane network and its routes are in driver_routes.py, the numba kernel that drives the
vehicles in driver_kernel.py; this module holds the settings, the drivers and `simulate`.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from opted_sim.scenes.driver_kernel import _DriverArrays, _Limits, _run
from opted_sim.scenes.driver_routes import (
    LaneNetwork, Routes, compile_routes, polyline_arc, resample_polyline,
)

__all__ = [
    'DriverModelConfig', 'Drivers', 'LaneNetwork', 'Routes', 'TrafficLog', 'compile_routes',
    'draw_drivers', 'polyline_arc', 'resample_polyline', 'simulate',
]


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
