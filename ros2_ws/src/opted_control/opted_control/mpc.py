"""Model-predictive tracking of a timed waypoint plan: AlpaSim's formulation plus a friction circle.

A waypoint student drives only through this controller. At each control step it receives a plan
(timed positions in `base_link` at the plan's stamp) and the vehicle state in that frame, and
solves, over N steps of dt (20 x 0.1 s),

    min  sum_{k >= k0} w_lon e_lon,k^2 + w_lat e_lat,k^2 + w_head e_head,k^2 + w_acc a_k^2
       + sum_{k < N}   w_dsteer (steer_cmd,k - steer_k)^2 + w_daccel (accel_cmd,k - accel_k)^2
    s.t. x_{k+1} = F(x_k, u_k) (the model that executes the commands), x_0 = current state,
         command bounds, speed in [0, max_speed], acceleration in its bounds,
         optionally a_lon^2 + a_lat^2 <= (mu g)^2 at every node (the friction circle),

where e_lon, e_lat are the position errors along and across the reference heading and tracking
starts at step k0 = 10 (1.0 s) so the first second is free for transients (AlpaSim). With the
kinematic bicycle the state's accel/steer columns hold the previous command, so the second sum is
AlpaSim's command-change regularisation; with the dynamic bicycle they are the lagged actuator
values, and the same terms penalise how fast each command asks the actuator to move.

Without the friction circle only the longitudinal acceleration is bounded, so a plan that demands
more braking than the car can give is met by steering (the lateral swerve of VaVAM at highway
speed, paper "Controller analysis"); the friction circle bounds both together.

The NLP is built once per controller with CasADi (state and reference as parameters, multiple
shooting, variables and constraints ordered stage by stage so FATROP can detect the OCP
structure); every solve reuses it, warm-started from the previous command sequence. A malformed
plan or state raises `PlanError`; a solve that fails returns a flagged fallback command (brake,
keep the wheel), never an exception.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from enum import IntEnum
from typing import Sequence

import casadi as ca
import numba
import numpy as np

from opted_sim import dynamics
from opted_control import vehicle
from opted_control.vehicle import DynamicBicycleParams
from opted_sim.dynamics import VehicleParams

GRAVITY = 9.81  # m/s^2
# rad per unit of the steering variables. At highway speed a hundredth of a radian moves the car
# a metre within a second, so in radians the steering directions of the NLP are ~1e4 times
# stiffer than the acceleration ones; interior-point regularisation is not scale-invariant and
# then crawls (measured: 6 % of friction-circle solves failed unscaled, none at 1/30).
STEER_SCALE = 1.0 / 30.0
SOLVERS = ('fatrop', 'ipopt')


class PlanError(ValueError):
    """A plan or state the controller refuses; the message names the field and the reason."""


class ControlStatus(IntEnum):
    """Same numbering as opted_interfaces/msg/ControlCommand STATUS_*."""

    OK = 0
    FALLBACK = 1
    REJECTED = 2     # the plan raised PlanError; the caller sends `safe_command`


@dataclass(frozen=True)
class MPCConfig:
    """Tracking MPC. Weights are per squared error in m, rad, m/s^2; defaults follow AlpaSim."""

    model: str = field(default='kinematic', metadata={
        'doc': "prediction model, must match the executor: 'kinematic' (opted_sim.dynamics) or "
               "'dynamic' (AlpaSim's dynamic bicycle, opted_control.vehicle)"})
    solver: str = field(default='fatrop', metadata={
        'doc': "'fatrop' (interior point exploiting the OCP structure: the fast route) or "
               "'ipopt' (general sparse interior point, AlpaSim's nonlinear MPC)"})
    horizon_steps: int = field(default=20, metadata={'doc': 'N, prediction steps'})
    step_s: float = field(default=0.1, metadata={'doc': 's, prediction step (commands held)'})
    tracking_start_step: int = field(
        default=10, metadata={'doc': 'first horizon step whose tracking error is penalised'})
    weight_longitudinal: float = field(default=2.0, metadata={'doc': '1/m^2, along-track error'})
    weight_lateral: float = field(default=1.0, metadata={'doc': '1/m^2, cross-track error'})
    weight_heading: float = field(default=1.0, metadata={'doc': '1/rad^2, heading error'})
    weight_accel: float = field(default=0.1, metadata={'doc': 's^4/m^2, acceleration'})
    weight_steer_change: float = field(
        default=5.0, metadata={'doc': '1/rad^2, steering command minus current wheel angle'})
    weight_accel_change: float = field(
        default=1.0, metadata={'doc': 's^4/m^2, acceleration command minus current acceleration'})
    friction_circle: bool = field(
        default=False, metadata={'doc': 'constrain a_lon^2 + a_lat^2 <= (mu g)^2 over the horizon'})
    friction_coefficient: float = field(
        default=0.9, metadata={'doc': 'mu of the friction circle (0.9: dry asphalt)'})
    max_iter: int = field(default=30, metadata={'doc': 'solver iteration limit (AlpaSim: 30)'})
    tolerance: float = field(default=1e-4, metadata={
        'doc': 'solver KKT tolerance (1e-4 moves the commands by < 1e-3 against 1e-6 and ends '
               'the slow tail some cold starts have)'})
    barrier_init: float = field(default=1e-3, metadata={
        'doc': 'initial interior-point barrier parameter (solver default 0.1); warm-started '
               'problems start near their solution, and 1e-3 saves a quarter of the iterations'})
    fallback_accel: float = field(
        default=-4.0, metadata={'doc': 'm/s^2, braking commanded when a solve fails'})
    max_plan_distance: float = field(
        default=1000.0, metadata={'doc': 'm, a waypoint farther than this is rejected'})
    max_plan_time: float = field(
        default=60.0, metadata={'doc': 's, a waypoint time later than this is rejected'})
    max_plan_speed: float = field(
        default=100.0, metadata={'doc': 'm/s, faster implied motion between waypoints is rejected'})

    def __post_init__(self):
        if self.model not in vehicle.MODELS:
            raise ValueError(f'model: {self.model!r} is not one of {vehicle.MODELS}')
        if self.solver not in SOLVERS:
            raise ValueError(f'solver: {self.solver!r} is not one of {SOLVERS}')
        if not 0 <= self.tracking_start_step <= self.horizon_steps:
            raise ValueError('tracking_start_step: must lie in [0, horizon_steps]')


@dataclass(frozen=True, eq=False)
class MPCResult:
    """One solve. N = horizon_steps, nx = 6 (kinematic) or 8 (dynamic).

    accel, steer: the command for the next step (m/s^2, rad); on FALLBACK the safe command.
    success: the solver converged; solver_status: its own word for the outcome.
    solve_time_s: wall time of the whole call (validation, reference, solve); iterations: solver's.
    commands: (N, 2) optimised (accel, steer) commands; predicted: (N + 1, nx) states they give.
    reference: (N + 1, 3) reference (x, y, heading) at the horizon nodes, plan frame.
    next_warm_start: (N, 2) commands shifted by one step for the next control step, or None
    after a failed solve (the next one starts cold).
    """

    accel: float
    steer: float
    status: ControlStatus
    success: bool
    solver_status: str
    iterations: int
    solve_time_s: float
    cost: float
    commands: np.ndarray
    predicted: np.ndarray
    reference: np.ndarray
    next_warm_start: np.ndarray | None


def validate_plan(times: np.ndarray, xy: np.ndarray, config: MPCConfig) -> tuple[np.ndarray,
                                                                                    np.ndarray]:
    """Check a plan of H waypoints: times (H,) s after the stamp, xy (H, 2) m in base_link."""
    times = np.asarray(times, dtype=np.float64)
    xy = np.asarray(xy, dtype=np.float64)
    if times.ndim != 1 or times.shape[0] < 2:
        raise PlanError(f'plan.times: expected shape (H>=2,), got {times.shape}')
    if xy.shape != (times.shape[0], 2):
        raise PlanError(f'plan.xy: expected shape ({times.shape[0]}, 2), got {xy.shape}')
    if not np.all(np.isfinite(times)):
        raise PlanError('plan.times: contains a non-finite value')
    if not np.all(np.isfinite(xy)):
        raise PlanError('plan.xy: contains a non-finite value')
    if np.any(np.diff(times) <= 0.0):
        raise PlanError('plan.times: times must strictly increase')
    if times[0] < 0.0 or times[-1] > config.max_plan_time:
        raise PlanError(f'plan.times: times must lie in [0, {config.max_plan_time}] s, '
                        f'got [{times[0]:.3f}, {times[-1]:.3f}]')
    if np.max(np.hypot(xy[:, 0], xy[:, 1])) > config.max_plan_distance:
        raise PlanError(f'plan.xy: a waypoint lies more than {config.max_plan_distance} m away')
    speeds = np.hypot(*np.diff(xy, axis=0).T) / np.diff(times)
    if np.max(speeds) > config.max_plan_speed:
        raise PlanError(f'plan.xy: implies {np.max(speeds):.1f} m/s between waypoints, more '
                        f'than {config.max_plan_speed} m/s')
    return times, xy


# m/s: below this reference speed the path has no usable direction (waypoint noise at a stop).
_MIN_HEADING_SPEED = 0.1


@numba.njit(cache=True)
def _hermite_tangents(times, xy):
    """(M, 2) velocities at M >= 2 waypoints: see `plan_reference`."""
    m = len(times)
    h = times[1:] - times[:-1]
    slope = (xy[1:] - xy[:-1]) / h.reshape(-1, 1)
    tangent = np.empty_like(xy)
    if m == 2:
        tangent[0] = slope[0]
        tangent[1] = slope[0]
    else:
        for j in range(1, m - 1):
            tangent[j] = (h[j] * slope[j - 1] + h[j - 1] * slope[j]) / (h[j - 1] + h[j])
        tangent[0] = ((2.0 * h[0] + h[1]) * slope[0] - h[0] * slope[1]) / (h[0] + h[1])
        tangent[m - 1] = (((2.0 * h[m - 2] + h[m - 3]) * slope[m - 2] - h[m - 2] * slope[m - 3])
                          / (h[m - 2] + h[m - 3]))
    for j in range(m):
        before = slope[max(j - 1, 0)]
        after = slope[min(j, m - 2)]
        limit = 3.0 * min(np.hypot(before[0], before[1]), np.hypot(after[0], after[1]))
        speed = np.hypot(tangent[j, 0], tangent[j, 1])
        if speed > limit:
            tangent[j] *= limit / speed
    return tangent


@numba.njit(cache=True)
def _reference_kernel(times, xy, query, start_yaw, min_speed, out):
    tangent = _hermite_tangents(times, xy)
    m = len(times)
    moving = np.zeros(len(query), dtype=np.bool_)
    j = 0
    for q in range(len(query)):
        t = query[q]
        if t >= times[m - 1]:
            vx, vy = tangent[m - 1, 0], tangent[m - 1, 1]
            out[q, 0] = xy[m - 1, 0] + (t - times[m - 1]) * vx
            out[q, 1] = xy[m - 1, 1] + (t - times[m - 1]) * vy
        else:
            t = max(t, times[0])
            while j > 0 and times[j] > t:
                j -= 1
            while times[j + 1] <= t:
                j += 1
            h = times[j + 1] - times[j]
            s = (t - times[j]) / h
            s2, s3 = s * s, s * s * s
            p = ((2 * s3 - 3 * s2 + 1) * xy[j] + (s3 - 2 * s2 + s) * h * tangent[j]
                 + (3 * s2 - 2 * s3) * xy[j + 1] + (s3 - s2) * h * tangent[j + 1])
            v = ((6 * s2 - 6 * s) / h * (xy[j] - xy[j + 1]) + (3 * s2 - 4 * s + 1) * tangent[j]
                 + (3 * s2 - 2 * s) * tangent[j + 1])
            out[q, 0], out[q, 1] = p[0], p[1]
            vx, vy = v[0], v[1]
        moving[q] = np.hypot(vx, vy) > min_speed
        out[q, 2] = np.arctan2(vy, vx)
    # Continuous headings; standing nodes keep the last direction (the first one before any).
    last = np.nan
    for q in range(len(query)):
        if moving[q]:
            raw = out[q, 2]
            last = raw if np.isnan(last) else last + np.pi - np.mod(np.pi - (raw - last),
                                                                     2.0 * np.pi)
        out[q, 2] = last
    if np.isnan(last):
        out[:, 2] = 0.0
        return
    first = 0
    while not moving[first]:
        first += 1
    out[:first, 2] = out[first, 2]
    out[:, 2] -= 2.0 * np.pi * np.round((out[0, 2] - start_yaw) / (2.0 * np.pi))


def plan_reference(times: np.ndarray, xy: np.ndarray, query: np.ndarray,
                   start_yaw: float = 0.0) -> np.ndarray:
    """Reference (x, y, heading) of a validated plan at increasing query times (K,) s -> (K, 3).

    The plan frame is base_link at the stamp, so the car was at the origin at t = 0: that point
    leads the plan when its first waypoint is later. Positions follow a cubic Hermite curve in
    time through the waypoints: unlike straight segments its speed has no steps at the
    waypoints (steps a tracking controller would chase). The velocity at each waypoint is the
    derivative of the parabola through it and its neighbours (rotation invariant, second-order
    accurate on curves, exact for constant braking), limited to 3x the speed of either adjacent
    segment so that no piece overshoots (Fritsch-Carlson) and a stop stays a stop. Beyond the
    last waypoint the motion goes on at the final velocity. The heading is the direction of the
    interpolated velocity; where the reference stands still it keeps the last direction (the
    first one before the car moves; the frame's heading 0 for a plan that never moves). Headings
    are continuous and shifted by whole turns to lie within pi of `start_yaw` at the first query.
    """
    if times[0] > 0.0:
        times = np.concatenate([[0.0], times])
        xy = np.concatenate([np.zeros((1, 2)), xy])
    out = np.empty((len(query), 3))
    _reference_kernel(np.ascontiguousarray(times, np.float64), np.ascontiguousarray(xy, np.float64),
                      np.ascontiguousarray(query, np.float64), float(start_yaw),
                      _MIN_HEADING_SPEED, out)
    return out


def to_plan_frame(state: np.ndarray, plan_pose: np.ndarray) -> np.ndarray:
    """State (..., nx) with x, y, yaw in `map` -> the same state in base_link at the plan's stamp.

    plan_pose: (3,) x, y, yaw of base_link in `map` at the plan's stamp. Both state layouts
    (dynamics, vehicle) start with x, y, yaw, and the other columns are frame-independent.
    """
    state = np.array(state, dtype=np.float64)
    c, s = math.cos(plan_pose[2]), math.sin(plan_pose[2])
    dx, dy = state[..., 0] - plan_pose[0], state[..., 1] - plan_pose[1]
    state[..., 0], state[..., 1] = c * dx + s * dy, -s * dx + c * dy
    state[..., 2] = dynamics.wrap_angle(state[..., 2] - plan_pose[2])
    return state


@dataclass(frozen=True)
class _Layout:
    """Where a model keeps what the cost and the bounds need, and its command bounds."""

    nx: int
    speed: int
    accel: int
    steer: int
    min_accel_command: float
    max_accel_command: float


class TrackingMPC:
    """One built NLP, solved once per control step for any number of scenes."""

    def __init__(self, config: MPCConfig = MPCConfig(), params: VehicleParams = VehicleParams(),
                 dynamic: DynamicBicycleParams = DynamicBicycleParams()):
        self.config, self.params, self.dynamic = config, params, dynamic
        if config.model == 'kinematic':
            # The kinematic executor applies the action itself, so its bounds are the commands'.
            self.layout = _Layout(dynamics.STATE_DIM, dynamics.SPEED, dynamics.ACCEL,
                                  dynamics.STEER, params.min_accel, params.max_accel)
        else:
            self.layout = _Layout(vehicle.DYNAMIC_STATE_DIM, vehicle.VX, vehicle.ACCEL,
                                  vehicle.STEER, dynamic.min_accel_command,
                                  dynamic.max_accel_command)
        s, u = ca.SX.sym('s', self.layout.nx), ca.SX.sym('u', 2)
        if config.model == 'kinematic':
            nxt = vehicle.kinematic_symbolic_step(s, u, config.step_s, params)
        else:
            nxt = vehicle.dynamic_symbolic_step(s, u, config.step_s, params, dynamic)
        self._build(ca.Function('step', [s, u], [nxt]))

    def _lateral_accel(self, s, steer):
        """Centripetal acceleration speed * yaw rate of a state (SX), with `steer` applied."""
        if self.config.model == 'kinematic':
            return s[dynamics.SPEED] ** 2 * ca.tan(steer) / self.params.wheelbase
        return s[vehicle.VX] * s[vehicle.YAW_RATE]

    def _build(self, step: ca.Function) -> None:
        cfg, lay, prm = self.config, self.layout, self.params
        n, k0 = cfg.horizon_steps, cfg.tracking_start_step
        p_state = ca.SX.sym('x_init', lay.nx)
        # Reference x, y, heading at the tracked nodes k0..N.
        p_ref = ca.SX.sym('ref', 3, n - k0 + 1)
        # The decision variables are the physical states and commands over these scales.
        self._x_scale = np.ones(lay.nx)
        self._x_scale[lay.steer] = STEER_SCALE
        self._u_scale = np.array([1.0, STEER_SCALE])
        x_vars = [ca.SX.sym(f'x{k}', lay.nx) for k in range(n + 1)]
        u_vars = [ca.SX.sym(f'u{k}', 2) for k in range(n)]
        xs = [v * self._x_scale for v in x_vars]
        us = [v * self._u_scale for v in u_vars]
        grip2 = (cfg.friction_coefficient * GRAVITY) ** 2

        def grip_used(accel, steer, s):
            # (a_lon^2 + a_lat^2) / (mu g)^2: normalised so the constraint is O(1) like the
            # others; in m^2/s^4 the interior-point solvers start from multipliers ~80x too
            # strong and crawl (measured: a third of the solves hit the iteration limit).
            return (accel ** 2 + self._lateral_accel(s, steer) ** 2) / grip2

        cost = 0
        # Constraints go stage by stage, each stage's gap-closing x_{k+1} - F(x_k, u_k) first and
        # then the stage's own constraints (initial state, friction circle): FATROP's layout.
        g, lbg, ubg, per_stage = [], [], [], []

        def constrain(expr, lo, hi):
            g.append(expr)
            lbg.extend([lo] * expr.shape[0])
            ubg.extend([hi] * expr.shape[0])
            return expr.shape[0]

        for k in range(n + 1):
            x = xs[k]
            if k < n:
                # In the scaled variables, so the gap keeps the identity FATROP requires.
                constrain(x_vars[k + 1] - step(x, us[k]) / self._x_scale, 0.0, 0.0)
            count = 0
            if k == 0:
                count += constrain(x - p_state, 0.0, 0.0)
            if k >= k0:
                rx, ry, heading = p_ref[0, k - k0], p_ref[1, k - k0], p_ref[2, k - k0]
                c, s_ = ca.cos(heading), ca.sin(heading)
                dx, dy = x[0] - rx, x[1] - ry
                cost += (cfg.weight_longitudinal * (c * dx + s_ * dy) ** 2
                         + cfg.weight_lateral * (-s_ * dx + c * dy) ** 2
                         + cfg.weight_heading * (x[2] - heading) ** 2
                         + cfg.weight_accel * x[lay.accel] ** 2)
            if cfg.friction_circle and k >= 1:
                # The initial state is given; every later node keeps within the circle.
                count += constrain(grip_used(x[lay.accel], x[lay.steer], x), -ca.inf, 1.0)
            if k < n:
                u = us[k]
                cost += (cfg.weight_steer_change * (u[1] - x[lay.steer]) ** 2
                         + cfg.weight_accel_change * (u[0] - x[lay.accel]) ** 2)
                if cfg.friction_circle and cfg.model == 'kinematic':
                    # The kinematic car's acceleration jumps to the command at once, so the
                    # start of the step (speed v_k with the new command) needs its own check.
                    count += constrain(grip_used(u[0], u[1], x), -ca.inf, 1.0)
            per_stage.append(count)

        w, lbw, ubw = [], [], []
        state_lo = np.full(lay.nx, -np.inf)
        state_hi = np.full(lay.nx, np.inf)
        state_lo[lay.speed], state_hi[lay.speed] = 0.0, prm.max_speed
        if cfg.model == 'dynamic':
            state_lo[lay.accel], state_hi[lay.accel] = prm.min_accel, prm.max_accel
        for k in range(n + 1):
            w.append(x_vars[k])
            # x_0 is pinned by its equality constraint, so a slightly out-of-bounds measured
            # state cannot make the problem infeasible.
            lbw.extend([-np.inf] * lay.nx if k == 0 else state_lo / self._x_scale)
            ubw.extend([np.inf] * lay.nx if k == 0 else state_hi / self._x_scale)
            if k < n:
                w.append(u_vars[k])
                lbw.extend(np.array([lay.min_accel_command, -prm.max_steer]) / self._u_scale)
                ubw.extend(np.array([lay.max_accel_command, prm.max_steer]) / self._u_scale)
        nlp = {'x': ca.vertcat(*w), 'p': ca.vertcat(p_state, ca.vec(p_ref)), 'f': cost,
               'g': ca.vertcat(*g)}
        options = {'expand': True, 'print_time': False, 'error_on_fail': False}
        if cfg.solver == 'ipopt':
            options['ipopt'] = {'max_iter': cfg.max_iter, 'tol': cfg.tolerance,
                                'mu_init': cfg.barrier_init, 'print_level': 0, 'sb': 'yes'}
        else:
            options.update(structure_detection='manual', N=n, nx=[lay.nx] * (n + 1),
                           nu=[2] * n + [0], ng=per_stage,
                           fatrop={'max_iter': cfg.max_iter, 'tol': cfg.tolerance,
                                   'mu_init': cfg.barrier_init, 'print_level': 0})
        self._solver = ca.nlpsol('tracking_mpc', cfg.solver, nlp, options)
        self._bounds = {'lbx': ca.DM(lbw), 'ubx': ca.DM(ubw), 'lbg': ca.DM(lbg),
                        'ubg': ca.DM(ubg)}
        commands = ca.SX.sym('commands', 2, n)
        self._rollout = ca.Function('rollout', [p_state, commands],
                                    [step.mapaccum(n)(p_state, commands)])

    def _cold_commands(self, state: np.ndarray, reference: np.ndarray) -> np.ndarray:
        """(N, 2) commands of a simple tracker along the (N + 1, 3) reference, for a cold start.

        Speed follows the reference's as closely as the acceleration bounds allow and the
        steering is the reference's curvature, kept inside the friction circle when that is on.
        Rolled out, they give a start that is dynamically consistent, feasible and near the plan:
        a coasting start runs ahead of a braking plan into the region where turning looks like
        progress (nonconvex: 30+ iterations), and a start on the plan itself can lie far outside
        the friction circle where the plan swerves, which interior-point solvers do not recover.
        """
        cfg, lay, prm, dt = self.config, self.layout, self.params, self.config.step_s
        dist = np.hypot(*np.diff(reference[:, :2], axis=0).T)
        step_speed = dist / dt
        steer_ref = np.arctan(np.diff(reference[:, 2]) / np.maximum(dist, 1e-3) * prm.wheelbase)
        grip2 = (cfg.friction_coefficient * GRAVITY) ** 2
        commands = np.empty((cfg.horizon_steps, 2))
        v = state[lay.speed]
        for k in range(cfg.horizon_steps):
            accel = min(max((step_speed[k] - v) / dt, lay.min_accel_command),
                        lay.max_accel_command)
            bound = prm.max_steer
            if cfg.friction_circle:
                v_top = max(v, v + accel * dt)
                lateral = math.sqrt(max(grip2 - accel * accel, 0.0))
                bound = min(bound, math.atan(lateral * prm.wheelbase / max(v_top * v_top, 1e-6)))
            commands[k] = accel, min(max(steer_ref[k], -bound), bound)
            v = max(v + accel * dt, 0.0)
        return commands

    def safe_command(self, steer: float) -> tuple[float, float]:
        """(accel, steer) sent when no plan can be tracked: brake at `fallback_accel`, keep the
        wheel where it is (a sudden steer at speed is worse than braking straight on)."""
        lay, prm = self.layout, self.params
        accel = float(np.clip(self.config.fallback_accel, lay.min_accel_command, 0.0))
        return accel, float(np.clip(steer, -prm.max_steer, prm.max_steer))

    def solve(self, plan_times: np.ndarray, plan_xy: np.ndarray, state: np.ndarray,
              warm_start: np.ndarray | None = None, time_since_plan: float = 0.0) -> MPCResult:
        """Commands that track a plan from a state.

        plan_times: (H,) s after the plan's stamp; plan_xy: (H, 2) m, x forward, y left in
        base_link at the stamp. state: (nx,) in the same frame (`to_plan_frame` converts a
        `map` state), columns as in opted_sim.dynamics (kinematic) or control.vehicle (dynamic).
        warm_start: (N, 2) command guess, normally the previous result's `next_warm_start`.
        time_since_plan: s from the plan's stamp to now (the horizon starts there).
        """
        started = time.perf_counter()
        cfg, lay, prm = self.config, self.layout, self.params
        n = cfg.horizon_steps
        times, xy = validate_plan(plan_times, plan_xy, cfg)
        state = np.array(state, dtype=np.float64)
        if state.shape != (lay.nx,):
            raise PlanError(f'state: expected shape ({lay.nx},) for the {cfg.model} model, '
                            f'got {state.shape}')
        if not np.all(np.isfinite(state)):
            raise PlanError('state: contains a non-finite value')
        if not 0.0 <= time_since_plan <= cfg.max_plan_time:
            raise PlanError(f'time_since_plan: {time_since_plan} s is outside [0, '
                            f'{cfg.max_plan_time}] s')
        # The executors keep speed within its bounds, and the dynamic one does not let a stopped
        # car decelerate (its lagged acceleration would then make any command reverse it): a
        # measured state past them by rounding would make the NLP infeasible.
        state[lay.speed] = min(max(state[lay.speed], 0.0), prm.max_speed)
        if cfg.model == 'dynamic' and state[lay.speed] == 0.0:
            state[lay.accel] = max(state[lay.accel], 0.0)
        reference = plan_reference(times, xy, time_since_plan + cfg.step_s * np.arange(n + 1),
                                   start_yaw=state[2])
        if warm_start is None:
            commands = self._cold_commands(state, reference)
        else:
            commands = np.asarray(warm_start, dtype=np.float64)
            if commands.shape != (n, 2) or not np.all(np.isfinite(commands)):
                raise PlanError(f'warm_start: expected finite ({n}, 2) commands, got shape '
                                f'{commands.shape}')
        states = np.concatenate([state[None], np.asarray(self._rollout(state, commands.T)).T])
        guess = np.empty(n * (lay.nx + 2) + lay.nx)
        body = guess[:-lay.nx].reshape(n, lay.nx + 2)
        body[:, :lay.nx] = states[:n] / self._x_scale
        body[:, lay.nx:] = commands / self._u_scale
        guess[-lay.nx:] = states[n] / self._x_scale
        p = np.concatenate([state, reference[cfg.tracking_start_step:].ravel()])
        try:
            sol = self._solver(x0=guess, p=p, **self._bounds)
            stats = self._solver.stats()
            w = np.asarray(sol['x']).ravel()
            success = bool(stats['success']) and bool(np.all(np.isfinite(w)))
            solver_status = f"{stats['unified_return_status']} ({stats['return_status']})"
            iterations, cost = int(stats['iter_count']), float(sol['f'])
        except RuntimeError as error:  # a solver that throws instead of reporting failure
            w = guess
            success, solver_status, iterations, cost = False, f'exception: {error}', -1, np.nan
        body = w[:n * (lay.nx + 2)].reshape(n, lay.nx + 2)
        commands = body[:, lay.nx:] * self._u_scale
        predicted = np.concatenate([body[:, :lay.nx], w[None, -lay.nx:]]) * self._x_scale
        if success:
            # Solvers meet bounds to their tolerance; the command sent meets them exactly.
            accel = float(np.clip(commands[0, 0], lay.min_accel_command, lay.max_accel_command))
            steer = float(np.clip(commands[0, 1], -prm.max_steer, prm.max_steer))
            status, warm = ControlStatus.OK, np.concatenate([commands[1:], commands[-1:]])
        else:
            accel, steer = self.safe_command(state[lay.steer])
            status, warm = ControlStatus.FALLBACK, None
        return MPCResult(accel=accel, steer=steer, status=status, success=success,
                         solver_status=solver_status, iterations=iterations,
                         solve_time_s=time.perf_counter() - started, cost=cost,
                         commands=commands, predicted=predicted, reference=reference,
                         next_warm_start=warm)

    def solve_batch(self, plan_times: Sequence[np.ndarray], plan_xy: Sequence[np.ndarray],
                    states: np.ndarray, warm_starts: Sequence[np.ndarray | None] | None = None,
                    time_since_plan: np.ndarray | float = 0.0) -> list[MPCResult]:
        """`solve` for B scenes with the one built solver; per-scene warm starts stay with the
        caller. plan_times, plan_xy: B plans (their lengths may differ); states: (B, nx);
        warm_starts: B command guesses or None; time_since_plan: (B,) or one value, s.

        One NLP per scene is inherent to MPC; the loop costs microseconds per scene against a
        solve of a fraction of a millisecond, and keeps each scene's failure its own.
        """
        states = np.atleast_2d(np.asarray(states, dtype=np.float64))
        count = states.shape[0]
        if len(plan_times) != count or len(plan_xy) != count:
            raise PlanError(f'plans: {len(plan_times)} times and {len(plan_xy)} xy for '
                            f'{count} states')
        warm_starts = [None] * count if warm_starts is None else warm_starts
        since = np.broadcast_to(np.asarray(time_since_plan, dtype=np.float64), (count,))
        return [self.solve(plan_times[b], plan_xy[b], states[b], warm_starts[b], float(since[b]))
                for b in range(count)]
