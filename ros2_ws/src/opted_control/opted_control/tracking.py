"""Closed-loop tracking of a reference motion: the MPC plans, the matching model executes.

A `Trajectory` is a reference motion in `map` (dense timed positions). At every control step a
plan is cut from it in the vehicle's current `base_link` (what a perfect waypoint planner would
emit), the MPC answers, and the executor that matches the MPC's model advances the vehicle. The
scenario families (straight, curve, stop, lane change) serve the tests and the benchmark.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from opted_sim import dynamics
from opted_control import vehicle
from opted_control.mpc import MPCResult, TrackingMPC, to_plan_frame

# Waypoint times of the plans cut from a trajectory: 10 waypoints over 5 s, as waypoint
# students emit them.
PLAN_TIMES = 0.5 * np.arange(1, 11)


@dataclass(frozen=True)
class Trajectory:
    """Reference motion: times (T,) s from 0, strictly increasing; xy (T, 2) m in `map`."""

    times: np.ndarray
    xy: np.ndarray

    def position(self, t: np.ndarray) -> np.ndarray:
        """(K,) times -> (K, 2) positions, held at the last one beyond the end."""
        return np.stack([np.interp(t, self.times, self.xy[:, 0]),
                         np.interp(t, self.times, self.xy[:, 1])], axis=-1)

    def plan(self, now: float, pose: np.ndarray, plan_times: np.ndarray = PLAN_TIMES) -> np.ndarray:
        """(H, 2) positions at now + plan_times in base_link at pose (x, y, yaw in `map`)."""
        d = self.position(now + plan_times) - pose[:2]
        c, s = np.cos(pose[2]), np.sin(pose[2])
        return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], axis=-1)


def _sampled(duration: float, xy_of_t) -> Trajectory:
    t = np.arange(0.0, duration + 1e-9, 0.05)
    return Trajectory(t, xy_of_t(t))


def straight(speed: float, duration: float = 12.0, heading: float = 0.0) -> Trajectory:
    """Constant speed (m/s) along a line from the origin at `heading` (rad)."""
    return _sampled(duration, lambda t: speed * t[:, None] * [np.cos(heading), np.sin(heading)])


def curve(speed: float, radius: float, duration: float = 12.0) -> Trajectory:
    """Constant speed on a circle of `radius` m (positive: to the left) from the origin."""
    def xy(t):
        angle = speed * t / radius
        return np.stack([radius * np.sin(angle), radius * (1.0 - np.cos(angle))], axis=-1)
    return _sampled(duration, xy)


def stop(speed: float, decel: float, duration: float = 12.0) -> Trajectory:
    """From `speed` m/s brake at `decel` m/s^2 (> 0) along +x to a standstill, then stay."""
    t_stop = speed / decel

    def xy(t):
        moving = np.minimum(t, t_stop)
        return np.stack([speed * moving - 0.5 * decel * moving ** 2, np.zeros_like(t)], axis=-1)
    return _sampled(duration, xy)


def lane_change(speed: float, offset: float, change_time: float, start: float = 1.0,
                duration: float = 12.0) -> Trajectory:
    """Constant speed along +x with a smooth (quintic) lateral move of `offset` m."""
    def xy(t):
        u = np.clip((t - start) / change_time, 0.0, 1.0)
        return np.stack([speed * t, offset * u ** 3 * (10.0 - 15.0 * u + 6.0 * u ** 2)], axis=-1)
    return _sampled(duration, xy)


@dataclass(frozen=True, eq=False)
class ClosedLoopLog:
    """A run of K control steps. nx as the controller's model.

    states: (K + 1, nx) in `map`; commands: (K, 2) applied (accel, steer); results: K solves;
    reference: (K + 1, 2) the trajectory's position at each state's time;
    lateral_accel: (K + 1,) speed * yaw rate of each state, m/s^2.
    """

    states: np.ndarray
    commands: np.ndarray
    results: list[MPCResult]
    reference: np.ndarray
    lateral_accel: np.ndarray

    @property
    def position_error(self) -> np.ndarray:
        """(K + 1,) distance from the reference position at the same time, m."""
        return np.hypot(*(self.states[:, :2] - self.reference).T)


def initial_state(model: str, speed: float, y: float = 0.0, yaw: float = 0.0,
                  params: dynamics.VehicleParams = dynamics.VehicleParams()) -> np.ndarray:
    """(nx,) state at (0, y) heading yaw, at speed with the wheel straight, for `model`."""
    state = np.array([0.0, y, yaw, speed, 0.0, 0.0])
    return state if model == 'kinematic' else vehicle.from_kinematic(state[None], params)[0]


def run(controller: TrackingMPC, trajectory: Trajectory, initial: np.ndarray, steps: int,
        plan_times: np.ndarray = PLAN_TIMES) -> ClosedLoopLog:
    """Re-plan and execute `steps` control steps of the controller's step_s from `initial`."""
    dt = controller.config.step_s
    params = controller.params
    states = np.empty((steps + 1, len(initial)))
    states[0] = initial
    commands = np.empty((steps, 2))
    results = []
    warm = None
    for k in range(steps):
        pose = states[k, :3]
        result = controller.solve(plan_times, trajectory.plan(k * dt, pose, plan_times),
                                  to_plan_frame(states[k], pose), warm_start=warm)
        warm = result.next_warm_start
        commands[k] = result.accel, result.steer
        if controller.config.model == 'kinematic':
            states[k + 1] = dynamics.step(states[k:k + 1], commands[k:k + 1], dt, params)[0]
        else:
            states[k + 1] = vehicle.step(states[k:k + 1], commands[k:k + 1], dt, params,
                                         controller.dynamic)[0]
        results.append(result)
    return ClosedLoopLog(states=states, commands=commands, results=results,
                         reference=trajectory.position(dt * np.arange(steps + 1)),
                         lateral_accel=vehicle.lateral_acceleration(
                             states, controller.config.model, params))
