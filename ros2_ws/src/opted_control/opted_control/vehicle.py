"""The vehicle models the MPC can predict with, each with a symbolic CasADi twin of its executor.

Two models, selected by name:
- 'kinematic': the exact kinematic bicycle of `opted_sim.dynamics` (6 columns: x, y, yaw, speed,
  accel, steer). Its executor is `dynamics.step`; `kinematic_symbolic_step` is the same arc update.
- 'dynamic': AlpaSim's 8-state dynamic bicycle (columns below). Its executor is `step` here;
  `dynamic_symbolic_step` runs the same sub-stepped RK2 on the same rates.

Dynamic bicycle, following Rajamani (Vehicle Dynamics and Control) with linear tyres and the
pose taken at the rear axle (base_link) as in AlpaSim: x, y, yaw of the rear axle; vx, vy the CG
velocity in the body frame; yaw rate; front-wheel angle and longitudinal acceleration, which follow
their commands through first-order lags. Below `kinematic_below_speed` the slip-angle model is
singular, so the motion is the kinematic bicycle's and vy, yaw rate are set to the no-slip values.
Commands per step: (acceleration command m/s^2, steering command rad), held over dt.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from types import SimpleNamespace

import casadi as ca
import numpy as np

from opted_sim import dynamics
from opted_sim.dynamics import VehicleParams, wrap_angle

# Column order of a packed dynamic-bicycle state array (..., 8). x, y, yaw come first in both
# models, so frame changes treat either layout alike.
X, Y, YAW, VX, VY, YAW_RATE, STEER, ACCEL = range(8)
DYNAMIC_STATE_DIM = 8

MODELS = ('kinematic', 'dynamic')


@dataclass(frozen=True)
class DynamicBicycleParams:
    """AlpaSim's controller vehicle model; wheelbase and bounds come from `VehicleParams`."""

    mass: float = field(default=2014.4, metadata={'doc': 'kg'})
    yaw_inertia: float = field(default=3414.2, metadata={'doc': 'kg m^2, about the CG'})
    rear_axle_to_cg: float = field(default=1.59, metadata={'doc': 'm, CG ahead of the rear axle'})
    cornering_stiffness_front: float = field(default=93534.5, metadata={'doc': 'N/rad, axle'})
    cornering_stiffness_rear: float = field(default=176162.1, metadata={'doc': 'N/rad, axle'})
    steer_time_constant: float = field(
        default=0.1, metadata={'doc': 's, first-order lag from steering command to wheel angle'})
    accel_time_constant: float = field(
        default=0.1, metadata={'doc': 's, first-order lag from acceleration command to vx rate'})
    kinematic_below_speed: float = field(
        default=5.0, metadata={'doc': 'm/s, vx below which the kinematic bicycle moves the car'})
    max_substep: float = field(default=0.01, metadata={'doc': 's, longest RK2 sub-step'})
    min_accel_command: float = field(
        default=-9.0, metadata={'doc': 'm/s^2, lowest acceleration command (the lag keeps the '
                                      'acceleration itself within VehicleParams.min_accel)'})
    max_accel_command: float = field(default=6.0, metadata={'doc': 'm/s^2, highest command'})

    def substeps(self, dt: float) -> int:
        """Number of equal RK2 sub-steps that keep each one at most `max_substep` long."""
        return max(1, math.ceil(dt / self.max_substep - 1e-9))


_NUMERIC = SimpleNamespace(sin=np.sin, cos=np.cos, tan=np.tan, fmax=np.maximum, where=np.where)
_SYMBOLIC = SimpleNamespace(sin=ca.sin, cos=ca.cos, tan=ca.tan, fmax=ca.fmax, where=ca.if_else)


def _rates(s, accel_cmd, steer_cmd, vehicle: VehicleParams, p: DynamicBicycleParams, ops):
    """Time derivatives of the 8 state components `s` (numeric arrays or CasADi SX alike)."""
    _, _, yaw, vx, vy, r, steer, accel = s
    lr = p.rear_axle_to_cg
    lf = vehicle.wheelbase - lr
    kinematic = vx < p.kinematic_below_speed
    # The slip angles divide by vx; the floor only matters where the kinematic branch is taken.
    u = ops.fmax(vx, p.kinematic_below_speed)
    force_front = p.cornering_stiffness_front * (steer - (vy + lf * r) / u)
    force_rear = p.cornering_stiffness_rear * (-(vy - lr * r) / u)
    vy_rate = (force_front * ops.cos(steer) + force_rear) / p.mass - vx * r
    r_rate = (lf * force_front * ops.cos(steer) - lr * force_rear) / p.yaw_inertia
    # The rear axle moves with the CG velocity minus the yaw lever arm; kinematically it cannot
    # slip sideways and the yaw rate is set by the steering geometry.
    rear_lateral = ops.where(kinematic, 0.0, vy - lr * r)
    yaw_rate = ops.where(kinematic, vx * ops.tan(steer) / vehicle.wheelbase, r)
    c, s_ = ops.cos(yaw), ops.sin(yaw)
    return (vx * c - rear_lateral * s_,
            vx * s_ + rear_lateral * c,
            yaw_rate,
            accel,
            ops.where(kinematic, 0.0, vy_rate),
            ops.where(kinematic, 0.0, r_rate),
            (steer_cmd - steer) / p.steer_time_constant,
            (accel_cmd - accel) / p.accel_time_constant)


def _rk2_substep(s, accel_cmd, steer_cmd, h, vehicle, p, ops):
    """One explicit-midpoint step of length h, then the no-slip values below the switch speed."""
    k1 = _rates(s, accel_cmd, steer_cmd, vehicle, p, ops)
    mid = [si + 0.5 * h * ki for si, ki in zip(s, k1)]
    k2 = _rates(mid, accel_cmd, steer_cmd, vehicle, p, ops)
    new = [si + h * ki for si, ki in zip(s, k2)]
    kinematic = new[VX] < p.kinematic_below_speed
    r_kin = new[VX] * ops.tan(new[STEER]) / vehicle.wheelbase
    new[YAW_RATE] = ops.where(kinematic, r_kin, new[YAW_RATE])
    new[VY] = ops.where(kinematic, p.rear_axle_to_cg * r_kin, new[VY])
    return new


def step(states: np.ndarray, actions: np.ndarray, dt: float, params: VehicleParams,
         dynamic: DynamicBicycleParams = DynamicBicycleParams(),
         out: np.ndarray | None = None) -> np.ndarray:
    """Advance (B, 8) dynamic-bicycle states by (B, 2) commands (accel, steer) over dt seconds.

    Commands are clipped to their bounds; after every sub-step vx stays in [0, max_speed] (no
    reversing), the acceleration in [min_accel, max_accel], and a car held at a bound has no
    acceleration pushing past it (a stopped car does not keep decelerating).
    """
    states = np.ascontiguousarray(states, dtype=np.float64)
    actions = np.asarray(actions, dtype=np.float64)
    accel_cmd = np.clip(actions[:, 0], dynamic.min_accel_command, dynamic.max_accel_command)
    steer_cmd = np.clip(actions[:, 1], -params.max_steer, params.max_steer)
    n = dynamic.substeps(dt)
    h = dt / n
    s = [states[:, i].copy() for i in range(DYNAMIC_STATE_DIM)]
    for _ in range(n):
        s = _rk2_substep(s, accel_cmd, steer_cmd, h, params, dynamic, _NUMERIC)
        s[ACCEL] = np.clip(s[ACCEL], params.min_accel, params.max_accel)
        s[ACCEL] = np.where(s[VX] <= 0.0, np.maximum(s[ACCEL], 0.0), s[ACCEL])
        s[ACCEL] = np.where(s[VX] >= params.max_speed, np.minimum(s[ACCEL], 0.0), s[ACCEL])
        s[VX] = np.clip(s[VX], 0.0, params.max_speed)
    if out is None:
        out = np.empty_like(states)
    for i in range(DYNAMIC_STATE_DIM):
        out[:, i] = s[i]
    out[:, YAW] = wrap_angle(out[:, YAW])
    return out


def from_kinematic(states: np.ndarray, params: VehicleParams,
                   dynamic: DynamicBicycleParams = DynamicBicycleParams()) -> np.ndarray:
    """(B, 6) `dynamics` states -> (B, 8) dynamic-bicycle states in steady no-slip cornering."""
    states = np.atleast_2d(np.asarray(states, dtype=np.float64))
    out = np.zeros((states.shape[0], DYNAMIC_STATE_DIM))
    out[:, [X, Y, YAW]] = states[:, [dynamics.X, dynamics.Y, dynamics.YAW]]
    out[:, VX] = states[:, dynamics.SPEED]
    out[:, STEER] = states[:, dynamics.STEER]
    out[:, ACCEL] = states[:, dynamics.ACCEL]
    out[:, YAW_RATE] = out[:, VX] * np.tan(out[:, STEER]) / params.wheelbase
    out[:, VY] = dynamic.rear_axle_to_cg * out[:, YAW_RATE]
    return out


def to_kinematic(states: np.ndarray) -> np.ndarray:
    """(B, 8) dynamic-bicycle states -> (B, 6) `dynamics` states (speed = body-frame vx)."""
    states = np.atleast_2d(np.asarray(states, dtype=np.float64))
    out = np.zeros((states.shape[0], dynamics.STATE_DIM))
    out[:, [dynamics.X, dynamics.Y, dynamics.YAW]] = states[:, [X, Y, YAW]]
    out[:, dynamics.SPEED] = states[:, VX]
    out[:, dynamics.ACCEL] = states[:, ACCEL]
    out[:, dynamics.STEER] = states[:, STEER]
    return out


def lateral_acceleration(states: np.ndarray, model: str, params: VehicleParams) -> np.ndarray:
    """(B, nx) states -> (B,) centripetal acceleration speed * yaw rate, m/s^2."""
    states = np.atleast_2d(states)
    if model == 'kinematic':
        return states[:, dynamics.SPEED] ** 2 * np.tan(states[:, dynamics.STEER]) / params.wheelbase
    return states[:, VX] * states[:, YAW_RATE]


def kinematic_symbolic_step(s: ca.SX, u: ca.SX, dt: float, params: VehicleParams) -> ca.SX:
    """(6,) state, (2,) command (accel, steer) -> state after dt: `dynamics.step` without its
    clamps (the MPC keeps speed and commands inside the bounds by constraints instead)."""
    accel, steer = u[0], u[1]
    dist = s[dynamics.SPEED] * dt + 0.5 * accel * dt * dt
    half_turn = 0.5 * ca.tan(steer) / params.wheelbase * dist
    # sin(h) / h with its series near 0, where the quotient has no usable derivative.
    sinc = ca.if_else(ca.fabs(half_turn) < 1e-4, 1.0 - half_turn ** 2 / 6.0,
                      ca.sin(half_turn) / half_turn)
    heading = s[dynamics.YAW] + half_turn
    return ca.vertcat(s[dynamics.X] + dist * sinc * ca.cos(heading),
                      s[dynamics.Y] + dist * sinc * ca.sin(heading),
                      s[dynamics.YAW] + 2.0 * half_turn,
                      s[dynamics.SPEED] + accel * dt,
                      accel,
                      steer)


def dynamic_symbolic_step(s: ca.SX, u: ca.SX, dt: float, params: VehicleParams,
                          dynamic: DynamicBicycleParams) -> ca.SX:
    """(8,) state, (2,) command (accel, steer) -> state after dt: `step` without its clamps."""
    n = dynamic.substeps(dt)
    state = [s[i] for i in range(DYNAMIC_STATE_DIM)]
    for _ in range(n):
        state = _rk2_substep(state, u[0], u[1], dt / n, params, dynamic, _SYMBOLIC)
    return ca.vertcat(*state)
