"""Kinematic bicycle at the rear axle (base_link), its exact one-step integration and its inverse.

State per vehicle: x, y (rear-axle centre, m), yaw (rad), speed (m/s, >= 0: no reversing, as in
AlpaSim), plus the last applied acceleration (m/s^2) and steering angle (rad).
Action: (acceleration, front-wheel steering angle), held constant over one step of dt.
Within a step the curvature kappa = tan(steer) / wheelbase is constant, so the rear axle moves on
a circular arc whose length s follows the speed profile (braking stops at zero speed, never
reverses); the update is exact for that model, which makes the inverse exact too.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numba
import numpy as np

# Column order of a packed ego state array (..., 6).
X, Y, YAW, SPEED, ACCEL, STEER = range(6)
STATE_DIM = 6


@dataclass(frozen=True)
class VehicleParams:
    """Kinematic bicycle parameters. Defaults follow AlpaSim's vehicle and controller bounds."""

    wheelbase: float = field(default=2.85, metadata={'doc': 'm, rear to front axle (AlpaSim)'})
    min_accel: float = field(default=-8.0, metadata={'doc': 'm/s^2, strongest braking'})
    max_accel: float = field(default=6.0, metadata={'doc': 'm/s^2, strongest acceleration'})
    max_steer: float = field(default=0.7853981633974483,
                             metadata={'doc': 'rad, front-wheel angle bound (pi/4)'})
    max_speed: float = field(default=40.0, metadata={'doc': 'm/s, speed cap'})

    @property
    def rear_axle_offset(self) -> float:
        """m, the rear axle lies this far behind the box centre (wheelbase centred in the box)."""
        return 0.5 * self.wheelbase


def wrap_angle(angle):
    """Wrap radians to (-pi, pi]."""
    return np.pi - np.mod(np.pi - angle, 2.0 * np.pi)


def centre_to_rear_axle(xy: np.ndarray, yaw: np.ndarray, params: VehicleParams) -> np.ndarray:
    """(..., 2) box-centre positions -> rear-axle positions for headings (...)."""
    d = params.rear_axle_offset
    return xy - d * np.stack([np.cos(yaw), np.sin(yaw)], axis=-1)


def rear_axle_to_centre(xy: np.ndarray, yaw: np.ndarray, params: VehicleParams) -> np.ndarray:
    d = params.rear_axle_offset
    return xy + d * np.stack([np.cos(yaw), np.sin(yaw)], axis=-1)


@numba.njit(cache=True, inline='always')
def _sinc_half(u):
    # sin(u / 2) / (u / 2), accurate near 0
    h = 0.5 * u
    if abs(h) < 1e-4:
        return 1.0 - h * h / 6.0
    return np.sin(h) / h


@numba.njit(cache=True)
def _step_one(state, accel, steer, dt, wheelbase, min_a, max_a, max_steer, max_v, out):
    a = min(max(accel, min_a), max_a)
    d = min(max(steer, -max_steer), max_steer)
    v = state[SPEED]
    # Cap the speed: the acceleration that would pass max_v within the step is reduced.
    if v + a * dt > max_v:
        a = (max_v - v) / dt
    if v + a * dt < 0.0:
        t_move = -v / a if a < 0.0 else 0.0
        v_new = 0.0
    else:
        t_move = dt
        v_new = v + a * dt
    s = v * t_move + 0.5 * a * t_move * t_move
    if s < 0.0:
        s = 0.0
    kappa = np.tan(d) / wheelbase
    dpsi = kappa * s
    chord = s * _sinc_half(dpsi)
    heading = state[YAW] + 0.5 * dpsi
    out[X] = state[X] + chord * np.cos(heading)
    out[Y] = state[Y] + chord * np.sin(heading)
    yaw = state[YAW] + dpsi
    out[YAW] = np.pi - np.mod(np.pi - yaw, 2.0 * np.pi)
    out[SPEED] = v_new
    out[ACCEL] = a
    out[STEER] = d


@numba.njit(cache=True)
def _step_batch(states, actions, dt, wheelbase, min_a, max_a, max_steer, max_v, out):
    for i in range(states.shape[0]):
        _step_one(states[i], actions[i, 0], actions[i, 1], dt, wheelbase, min_a, max_a,
                  max_steer, max_v, out[i])


def step(states: np.ndarray, actions: np.ndarray, dt: float, params: VehicleParams,
         out: np.ndarray | None = None) -> np.ndarray:
    """Advance (B, 6) float64 states by (B, 2) actions (clipped to the bounds) over dt seconds."""
    states = np.ascontiguousarray(states, dtype=np.float64)
    actions = np.ascontiguousarray(actions, dtype=np.float64)
    if out is None:
        out = np.empty_like(states)
    _step_batch(states, actions, dt, params.wheelbase, params.min_accel, params.max_accel,
                params.max_steer, params.max_speed, out)
    return out


@numba.njit(cache=True)
def _inverse_one(xy, yaw, valid, v0, dt, wheelbase, min_a, max_a, max_steer, max_v,
                 position_gain, speed_gain, actions, ok):
    steps = xy.shape[0]
    state = np.zeros(STATE_DIM)
    nxt = np.zeros(STATE_DIM)
    state[X], state[Y], state[YAW], state[SPEED] = xy[0, 0], xy[0, 1], yaw[0], v0
    last_kappa = 0.0
    for t in range(steps - 1):
        if not (valid[t + 1] and valid[t]):
            actions[t, 0] = 0.0
            actions[t, 1] = np.arctan(last_kappa * wheelbase)
            ok[t] = False
            _step_one(state, actions[t, 0], actions[t, 1], dt, wheelbase, min_a, max_a,
                      max_steer, max_v, nxt)
            state[:] = nxt
            continue
        c, s_ = np.cos(state[YAW]), np.sin(state[YAW])
        dx_w, dy_w = xy[t + 1, 0] - state[X], xy[t + 1, 1] - state[Y]
        dx, dy = c * dx_w + s_ * dy_w, -s_ * dx_w + c * dy_w
        dist2 = dx * dx + dy * dy
        # Arc through the next logged point (exact position) and arc reaching the next logged
        # heading (smooth): blending them damps position noise without letting errors build up.
        dpsi = np.pi - np.mod(np.pi - (yaw[t + 1] - state[YAW]), 2.0 * np.pi)
        ahead = dist2 > 1e-6 and dx > 0.0
        if ahead:
            kappa_pos = 2.0 * dy / dist2
            theta = 2.0 * np.arctan2(dy, dx)
            s_needed = np.sqrt(dist2) if abs(theta) < 1e-6 else theta / kappa_pos
        else:
            # The vehicle is past the next logged point (it cannot reverse): brake by the overshoot
            # and steer by heading alone, so it falls back onto the log instead of turning away.
            s_needed = -np.sqrt(dist2)
            kappa_pos = 0.0
        s_log = 0.0
        if t + 2 < steps and valid[t + 2]:
            s_log = 0.5 * (np.hypot(xy[t + 2, 0] - xy[t + 1, 0], xy[t + 2, 1] - xy[t + 1, 1])
                           + np.hypot(xy[t + 1, 0] - xy[t, 0], xy[t + 1, 1] - xy[t, 1]))
        else:
            s_log = np.hypot(xy[t + 1, 0] - xy[t, 0], xy[t + 1, 1] - xy[t, 1])
        v_ref = s_log / dt
        s_arc = max(abs(s_needed), 0.5 * (state[SPEED] + s_log / dt) * dt)
        kappa_head = dpsi / s_arc if s_arc > 0.05 else last_kappa
        if ahead:
            kappa = position_gain * kappa_pos + (1.0 - position_gain) * kappa_head
        else:
            kappa = kappa_head
        v = state[SPEED]
        s_ref = 0.5 * (v + v_ref) * dt
        accel = (v_ref - v) / dt + speed_gain * 2.0 * (s_needed - s_ref) / (dt * dt)
        steer = np.arctan(kappa * wheelbase)
        ok[t] = (min_a <= accel <= max_a) and (abs(steer) <= max_steer)
        actions[t, 0] = min(max(accel, min_a), max_a)
        actions[t, 1] = min(max(steer, -max_steer), max_steer)
        _step_one(state, actions[t, 0], actions[t, 1], dt, wheelbase, min_a, max_a, max_steer,
                  max_v, nxt)
        state[:] = nxt
        last_kappa = np.tan(actions[t, 1]) / wheelbase


def inverse_actions(rear_xy: np.ndarray, yaw: np.ndarray, valid: np.ndarray, initial_speed: float,
                    dt: float, params: VehicleParams, position_gain: float = 0.5,
                    speed_gain: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Recover the actions that make the bicycle follow a logged trajectory.

    rear_xy: (T, 2) rear-axle positions; yaw: (T,); valid: (T,) bool; initial_speed: m/s.
    The inverse tracks the log in closed loop (each action re-targets the next logged pose from
    the state the previous actions actually reached), so label noise cannot accumulate into drift.
    Returns actions (T-1, 2) float64 (acceleration, steering) and within_bounds (T-1,) bool
    (False where the log demanded more than the bounds allow or was invalid).
    """
    steps = len(rear_xy)
    actions = np.zeros((max(steps - 1, 0), 2))
    ok = np.ones(max(steps - 1, 0), dtype=np.bool_)
    _inverse_one(np.ascontiguousarray(rear_xy, np.float64), np.ascontiguousarray(yaw, np.float64),
                 np.ascontiguousarray(valid, np.bool_), float(initial_speed), dt, params.wheelbase,
                 params.min_accel, params.max_accel, params.max_steer, params.max_speed,
                 position_gain, speed_gain, actions, ok)
    return actions, ok


def rollout(initial: np.ndarray, actions: np.ndarray, dt: float, params: VehicleParams) -> np.ndarray:
    """Integrate (B, 6) initial states through (B, K, 2) actions; returns (B, K + 1, 6)."""
    initial = np.atleast_2d(np.asarray(initial, np.float64))
    actions = np.asarray(actions, np.float64).reshape(initial.shape[0], -1, 2)
    out = np.empty((initial.shape[0], actions.shape[1] + 1, STATE_DIM))
    out[:, 0] = initial
    for k in range(actions.shape[1]):
        step(out[:, k], actions[:, k], dt, params, out=out[:, k + 1])
    return out
