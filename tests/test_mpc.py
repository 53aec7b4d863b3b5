"""The MPC tracking controller, its vehicle models and its benchmark (issue 6).

Closed-loop tracking tolerances (plan re-cut from the reference at every 0.1 s step, executed by
the model the MPC predicts with; tracking is free for the first 1.0 s of the horizon, so errors
are judged from 2 s on):
- straight 15 m/s from 13 m/s and 0.5 m off: error <= 0.3 m (kinematic) / 0.45 m (dynamic)
  after 2 s, <= 0.05 m after 4 s, speed within 0.05 m/s of 15 m/s at 6 s;
- curve r = 40 m at 12 m/s: error <= 0.05 m after 2 s;
- stop from 12 m/s at 3 m/s^2 (24 m): error <= 0.5 m after 2 s, at 8 s within 0.1 m of the stop
  point at under 0.1 m/s.
"""
import json
import math
import subprocess
import sys

import casadi as ca
import numpy as np
import pytest

from opted_sim import dynamics
from opted_control import tracking
from opted_control import vehicle
from opted_control.mpc import (
    GRAVITY, ControlStatus, MPCConfig, PlanError, TrackingMPC, plan_reference, to_plan_frame,
)

PARAMS = dynamics.VehicleParams()
DYNAMIC = vehicle.DynamicBicycleParams()
TIMES = tracking.PLAN_TIMES


@pytest.fixture(scope='module')
def controllers():
    """Built once per configuration for the whole module (building is the expensive part)."""
    cache = {}

    def get(**kwargs):
        key = tuple(sorted(kwargs.items()))
        if key not in cache:
            cache[key] = TrackingMPC(MPCConfig(**kwargs))
        return cache[key]
    return get


# --- vehicle models -----------------------------------------------------------------------

def test_symbolic_kinematic_step_is_the_executor():
    rng = np.random.default_rng(0)
    states = np.zeros((200, 6))
    states[:, :2] = rng.normal(size=(200, 2))
    states[:, 2] = rng.uniform(-3, 3, 200)
    states[:, 3] = rng.uniform(1.0, 35.0, 200)
    # Within the bounds and without stopping inside the step, where the executor has no clamps.
    actions = np.stack([rng.uniform(-8, 6, 200) * 0.1, rng.uniform(-0.7, 0.7, 200)], axis=1)
    actions[:5, 1] = 0.0
    s, u = ca.SX.sym('s', 6), ca.SX.sym('u', 2)
    step = ca.Function('f', [s, u], [vehicle.kinematic_symbolic_step(s, u, 0.1, PARAMS)])
    symbolic = np.asarray(step.map(200)(states.T, actions.T)).T
    symbolic[:, 2] = dynamics.wrap_angle(symbolic[:, 2])
    np.testing.assert_allclose(symbolic, dynamics.step(states, actions, 0.1, PARAMS), atol=1e-9)


def test_symbolic_dynamic_step_is_the_executor():
    rng = np.random.default_rng(1)
    kin = np.zeros((200, 6))
    kin[:, 3] = rng.uniform(0.5, 30.0, 200)
    kin[:, 5] = rng.uniform(-0.1, 0.1, 200)
    states = vehicle.from_kinematic(kin, PARAMS)
    commands = np.stack([rng.uniform(-3, 3, 200), rng.uniform(-0.2, 0.2, 200)], axis=1)
    s, u = ca.SX.sym('s', 8), ca.SX.sym('u', 2)
    step = ca.Function('f', [s, u], [vehicle.dynamic_symbolic_step(s, u, 0.1, PARAMS, DYNAMIC)])
    executed = vehicle.step(states, commands, 0.1, PARAMS)
    symbolic = np.asarray(step.map(200)(states.T, commands.T)).T
    symbolic[:, 2] = dynamics.wrap_angle(symbolic[:, 2])
    inside = executed[:, vehicle.VX] > 0.0   # the executor clamps at standstill
    assert inside.mean() > 0.9
    np.testing.assert_allclose(symbolic[inside], executed[inside], atol=1e-9)


def test_dynamic_bicycle_understeers_at_speed_and_is_kinematic_when_slow():
    steer = 0.03
    for speed, kinematic in [(20.0, False), (3.0, True)]:
        state = vehicle.from_kinematic(np.array([[0, 0, 0, speed, 0, steer]]), PARAMS)
        for _ in range(50):
            state = vehicle.step(state, np.array([[0.0, steer]]), 0.1, PARAMS)
        no_slip = speed * math.tan(steer) / PARAMS.wheelbase
        if kinematic:
            assert state[0, vehicle.YAW_RATE] == pytest.approx(no_slip, rel=1e-9)
        else:  # AlpaSim's stiffnesses put more load on the front axle: understeer
            assert 0.3 * no_slip < state[0, vehicle.YAW_RATE] < 0.8 * no_slip
        assert state[0, vehicle.VX] == pytest.approx(speed)


def test_dynamic_bicycle_lags_commands_and_never_reverses():
    state = vehicle.from_kinematic(np.array([[0, 0, 0, 10.0, 0, 0]]), PARAMS)
    after = vehicle.step(state, np.array([[-9.0, 0.4]]), 0.1, PARAMS)
    # One time constant: 1 - 1/e of the way (to RK2 accuracy), the acceleration within bounds.
    assert after[0, vehicle.ACCEL] == pytest.approx(-9.0 * (1 - math.exp(-1)), rel=2e-3)
    assert after[0, vehicle.STEER] == pytest.approx(0.4 * (1 - math.exp(-1)), rel=2e-3)
    for _ in range(40):
        after = vehicle.step(after, np.array([[-9.0, 0.0]]), 0.1, PARAMS)
        assert after[0, vehicle.ACCEL] >= PARAMS.min_accel
        assert after[0, vehicle.VX] >= 0.0
    stopped = after.copy()
    assert stopped[0, vehicle.VX] == 0.0 and stopped[0, vehicle.ACCEL] == 0.0
    np.testing.assert_allclose(vehicle.step(stopped, np.array([[-9.0, 0.0]]), 0.1, PARAMS)[:, :2],
                               stopped[:, :2])
    assert DYNAMIC.substeps(0.1) == 10 and DYNAMIC.substeps(0.105) == 11


def test_kinematic_and_dynamic_states_convert():
    kin = np.array([[1.0, 2.0, 0.3, 12.0, -1.0, 0.05]])
    dyn = vehicle.from_kinematic(kin, PARAMS)
    np.testing.assert_allclose(vehicle.to_kinematic(dyn), kin)
    assert dyn[0, vehicle.YAW_RATE] == pytest.approx(12.0 * math.tan(0.05) / PARAMS.wheelbase)


# --- plan reference -----------------------------------------------------------------------

def test_reference_follows_the_plan_in_time_and_beyond_it():
    xy = np.stack([10.0 * TIMES, np.zeros_like(TIMES)], axis=1)
    query = np.array([0.0, 0.25, 1.0, 5.0, 6.0])
    ref = plan_reference(TIMES, xy, query)
    np.testing.assert_allclose(ref[:, 0], 10.0 * query, atol=1e-12)  # origin leads, then beyond
    np.testing.assert_allclose(ref[:, 1:], 0.0, atol=1e-12)


def test_reference_is_exact_for_braking_and_never_overshoots_a_stop():
    trajectory = tracking.stop(12.0, 3.0)
    query = 0.1 * np.arange(81)
    ref = plan_reference(TIMES, trajectory.plan(0.0, np.zeros(3)), query)
    np.testing.assert_allclose(ref[:, 0], trajectory.position(query)[:, 0], atol=1e-9)
    assert np.all(np.diff(ref[:, 0]) >= -1e-12)
    assert np.all(ref[:, 2] == 0.0)


def test_reference_heading_is_the_path_tangent():
    for radius in (40.0, -15.0):
        trajectory = tracking.curve(8.0, radius)
        query = 0.1 * np.arange(21)
        ref = plan_reference(TIMES, trajectory.plan(0.0, np.zeros(3)), query)
        np.testing.assert_allclose(ref[:, :2], trajectory.position(query), atol=0.02)
        np.testing.assert_allclose(ref[:, 2], 8.0 * query / radius, atol=0.01)


def test_reference_heading_when_standing_and_behind():
    query = 0.1 * np.arange(21)
    standing = plan_reference(np.array([1.0, 2.0]), np.zeros((2, 2)), query)
    np.testing.assert_allclose(standing, 0.0)
    # Standing first, then moving left: the heading is the coming direction throughout.
    starts = plan_reference(np.array([1.0, 2.0]), np.array([[0.0, 0.0], [0.0, 3.0]]), query)
    np.testing.assert_allclose(starts[:, 2], math.pi / 2)
    # Headings come within pi of the car's yaw, whole turns apart.
    behind = plan_reference(np.array([1.0, 2.0]), np.array([[-5.0, 0.0], [-10.0, 0.0]]), query,
                            start_yaw=-3.0)
    np.testing.assert_allclose(behind[:, 2], -math.pi)


def test_to_plan_frame_moves_only_the_pose():
    state = np.array([11.0, 2.0, 0.5 + math.pi / 2, 7.0, 1.0, 0.1])
    local = to_plan_frame(state, np.array([10.0, 1.0, math.pi / 2]))
    np.testing.assert_allclose(local, [1.0, -1.0, 0.5, 7.0, 1.0, 0.1], atol=1e-12)


# --- tracking ------------------------------------------------------------------------------

@pytest.mark.parametrize('solver', ['fatrop', 'ipopt'])
def test_tracks_a_straight_plan_from_an_offset(controllers, solver):
    log = tracking.run(controllers(solver=solver), tracking.straight(15.0),
                       tracking.initial_state('kinematic', 13.0, y=0.5), 60)
    assert all(r.status == ControlStatus.OK for r in log.results)
    assert log.position_error[20:].max() <= 0.3
    assert log.position_error[40:].max() <= 0.05
    assert log.states[-1, dynamics.SPEED] == pytest.approx(15.0, abs=0.05)


@pytest.mark.parametrize('radius', [40.0, -40.0])
def test_tracks_a_curve(controllers, radius):
    log = tracking.run(controllers(), tracking.curve(12.0, radius),
                       tracking.initial_state('kinematic', 12.0), 60)
    assert all(r.success for r in log.results)
    assert log.position_error[20:].max() <= 0.05
    assert log.lateral_accel[-1] == pytest.approx(12.0 ** 2 / radius, rel=0.02)


def test_tracks_a_stopping_plan(controllers):
    log = tracking.run(controllers(), tracking.stop(12.0, 3.0),
                       tracking.initial_state('kinematic', 12.0), 80)
    assert all(r.success for r in log.results)
    assert log.position_error[20:].max() <= 0.5
    assert log.states[-1, dynamics.X] == pytest.approx(24.0, abs=0.1)
    assert log.states[-1, dynamics.SPEED] < 0.1


@pytest.mark.parametrize('name, trajectory, speed, steps, tolerance', [
    ('straight', tracking.straight(15.0), 13.0, 60, 0.45),
    ('curve', tracking.curve(12.0, 40.0), 12.0, 60, 0.05),
    ('stop', tracking.stop(12.0, 3.0), 12.0, 80, 0.5),
])
def test_dynamic_model_tracks_with_the_dynamic_executor(controllers, name, trajectory, speed,
                                                        steps, tolerance):
    y0 = 0.5 if name == 'straight' else 0.0
    log = tracking.run(controllers(model='dynamic'), trajectory,
                       tracking.initial_state('dynamic', speed, y=y0), steps)
    assert all(r.success for r in log.results)
    assert log.position_error[20:].max() <= tolerance
    if name == 'stop':
        assert log.states[-1, vehicle.X] == pytest.approx(24.0, abs=0.1)
        assert log.states[-1, vehicle.VX] < 0.1


# --- bounds --------------------------------------------------------------------------------

def _demanding_plans():
    """Plans that push every bound: harsh braking, faster than 40 m/s, a tight swerve."""
    t = TIMES
    return [np.stack([5.0 * t, 0.0 * t], 1),                   # far slower than the car
            np.stack([60.0 * t, 0.0 * t], 1),                  # faster than the speed cap
            np.stack([20.0 * t, 6.0 * np.minimum(t, 1.0)], 1)]  # jumps sideways


@pytest.mark.parametrize('model', ['kinematic', 'dynamic'])
@pytest.mark.parametrize('friction', [False, True])
def test_every_bound_holds(controllers, model, friction):
    controller = controllers(model=model, friction_circle=friction)
    lay = controller.layout
    grip = controller.config.friction_coefficient * GRAVITY
    tol = 1e-3  # the predicted horizon meets the bounds to the solver's tolerance
    for plan in _demanding_plans():
        for speed in (2.0, 30.0, 39.5):
            result = controller.solve(TIMES, plan, tracking.initial_state(model, speed))
            commands, predicted = result.commands, result.predicted
            # The command sent meets its bounds exactly.
            assert lay.min_accel_command <= result.accel <= lay.max_accel_command
            assert abs(result.steer) <= PARAMS.max_steer
            assert np.all(commands[:, 0] >= lay.min_accel_command - tol)
            assert np.all(commands[:, 0] <= lay.max_accel_command + tol)
            assert np.all(np.abs(commands[:, 1]) <= PARAMS.max_steer + tol)
            assert np.all(predicted[1:, lay.speed] >= -tol)
            assert np.all(predicted[1:, lay.speed] <= PARAMS.max_speed + tol)
            assert np.all(predicted[1:, lay.accel] >= PARAMS.min_accel - tol)
            assert np.all(predicted[1:, lay.accel] <= PARAMS.max_accel + tol)
            if friction and result.success:
                lateral = vehicle.lateral_acceleration(predicted[1:], model, PARAMS)
                assert np.all(np.hypot(predicted[1:, lay.accel], lateral) <= grip + tol)


def test_speed_cap_holds_in_closed_loop(controllers):
    log = tracking.run(controllers(), tracking.straight(45.0),
                       tracking.initial_state('kinematic', 38.0), 40)
    assert log.states[:, dynamics.SPEED].max() <= PARAMS.max_speed + 1e-9
    assert log.states[-1, dynamics.SPEED] == pytest.approx(PARAMS.max_speed, abs=0.05)


# --- warm start ----------------------------------------------------------------------------

@pytest.mark.parametrize('solver', ['fatrop', 'ipopt'])
def test_warm_start_changes_speed_not_the_answer(controllers, solver):
    controller = controllers(solver=solver)
    trajectory = tracking.curve(12.0, 40.0)
    log = tracking.run(controller, trajectory, tracking.initial_state('kinematic', 11.0, y=0.3), 25)
    cold_iterations = warm_iterations = 0
    for k in range(1, 25):
        pose = log.states[k, :3]
        plan, state = trajectory.plan(0.1 * k, pose), to_plan_frame(log.states[k], pose)
        cold = controller.solve(TIMES, plan, state)
        warm = controller.solve(TIMES, plan, state, warm_start=log.results[k - 1].next_warm_start)
        np.testing.assert_allclose(warm.commands, cold.commands, atol=1e-4)
        assert warm.iterations <= cold.iterations
        cold_iterations += cold.iterations
        warm_iterations += warm.iterations
    assert warm_iterations < 0.85 * cold_iterations


# --- friction circle -----------------------------------------------------------------------

def _slower_plan_at_highway_speed(controller, steps=30):
    """VaVAM at 30 m/s: every plan drives at 15 m/s and 1 m to the left, whatever the car does.

    Returns the executed states (steps + 1, 6) and results.
    """
    state = tracking.initial_state('kinematic', 30.0)
    plan = np.stack([15.0 * TIMES, np.ones_like(TIMES)], axis=1)
    states, results, warm = [state], [], None
    for _ in range(steps):
        result = controller.solve(TIMES, plan, to_plan_frame(state, state[:3]), warm)
        warm = result.next_warm_start
        state = dynamics.step(state[None], np.array([[result.accel, result.steer]]), 0.1,
                              PARAMS)[0]
        states.append(state)
        results.append(result)
    return np.array(states), results


def test_friction_circle_stops_the_swerve_of_an_infeasible_braking_plan(controllers):
    grip = 0.9 * GRAVITY
    free, free_results = _slower_plan_at_highway_speed(controllers())
    bounded, bounded_results = _slower_plan_at_highway_speed(controllers(friction_circle=True))
    free_lat = np.abs(vehicle.lateral_acceleration(free, 'kinematic', PARAMS))
    bounded_lat = np.abs(vehicle.lateral_acceleration(bounded, 'kinematic', PARAMS))
    # The unconstrained controller turns the braking it cannot do into a swerve...
    assert free_lat.max() > 3.0 * grip
    assert np.abs(free[:, dynamics.Y]).max() > 5.0
    # ...the friction circle keeps every executed step inside the circle and the car near lane.
    assert bounded_lat.max() < 0.5 * free_lat.max()
    assert np.all(np.hypot(bounded[1:, dynamics.ACCEL], bounded_lat[1:]) <= grip * (1 + 1e-3))
    assert np.abs(bounded[:, dynamics.Y]).max() < 0.5 * np.abs(free[:, dynamics.Y]).max()
    # Both brake as hard as they may; the one that swerved ends further off its heading.
    assert bounded[:, dynamics.ACCEL].min() == pytest.approx(PARAMS.min_accel, abs=0.05)
    assert abs(free[-1, dynamics.YAW]) > abs(bounded[-1, dynamics.YAW])
    assert any(r.success for r in bounded_results) and any(r.success for r in free_results)


def test_friction_circle_leaves_a_gentle_plan_alone(controllers):
    trajectory, start = tracking.curve(12.0, 40.0), tracking.initial_state('kinematic', 12.0)
    free = tracking.run(controllers(), trajectory, start, 20)
    bounded = tracking.run(controllers(friction_circle=True), trajectory, start, 20)
    np.testing.assert_allclose(bounded.commands, free.commands, atol=1e-3)


# --- robustness ----------------------------------------------------------------------------

GOOD_XY = np.stack([10.0 * TIMES, np.zeros_like(TIMES)], axis=1)


@pytest.mark.parametrize('times, xy, field, reason', [
    (TIMES, np.where(np.arange(20).reshape(10, 2) == 7, np.nan, GOOD_XY), 'plan.xy',
     'non-finite'),
    (np.where(np.arange(10) == 3, np.nan, TIMES), GOOD_XY, 'plan.times', 'non-finite'),
    (TIMES[:1], GOOD_XY[:1], 'plan.times', 'H>=2'),
    (np.array([0.5, 1.0, 1.0, 2.0]), GOOD_XY[:4], 'plan.times', 'strictly increase'),
    (TIMES[::-1], GOOD_XY, 'plan.times', 'strictly increase'),
    (TIMES, GOOD_XY + [2000.0, 0.0], 'plan.xy', '1000.0 m away'),
    (TIMES * 20.0, GOOD_XY, 'plan.times', '[0, 60.0] s'),
    (TIMES - 1.0, GOOD_XY, 'plan.times', '[0, 60.0] s'),
    (TIMES, GOOD_XY[:, :1], 'plan.xy', 'shape'),
    (TIMES, GOOD_XY + np.where(np.arange(10) == 4, 200.0, 0.0)[:, None] * [1.0, 0.0], 'plan.xy',
     'm/s between waypoints'),
])
def test_malformed_plans_are_rejected_with_the_reason(controllers, times, xy, field, reason):
    with pytest.raises(PlanError) as info:
        controllers().solve(times, xy, tracking.initial_state('kinematic', 10.0))
    assert str(info.value).startswith(field)
    assert reason in str(info.value)


@pytest.mark.parametrize('state, warm, field', [
    (np.array([0, 0, 0, np.nan, 0, 0]), None, 'state'),
    (np.zeros(8), None, 'state'),
    (np.array([0, 0, 0, 10.0, 0, 0]), np.zeros((5, 2)), 'warm_start'),
    (np.array([0, 0, 0, 10.0, 0, 0]), np.full((20, 2), np.inf), 'warm_start'),
])
def test_malformed_state_or_warm_start_is_rejected(controllers, state, warm, field):
    with pytest.raises(PlanError, match=f'^{field}'):
        controllers().solve(TIMES, GOOD_XY, state, warm_start=warm)


def test_config_rejects_unknown_names():
    with pytest.raises(ValueError, match='solver'):
        MPCConfig(solver='snopt')
    with pytest.raises(ValueError, match='model'):
        MPCConfig(model='unicycle')


@pytest.mark.parametrize('solver', ['fatrop', 'ipopt'])
def test_failed_solve_returns_the_flagged_safe_command(controllers, solver):
    state = np.array([0.0, 0.0, 0.0, 20.0, 0.5, 0.1])
    result = controllers(solver=solver, max_iter=0).solve(TIMES, GOOD_XY, state)
    assert result.status == ControlStatus.FALLBACK and not result.success
    assert result.accel == -4.0 and result.steer == 0.1   # brake within bounds, keep the wheel
    assert result.next_warm_start is None


@pytest.mark.parametrize('solver', ['fatrop', 'ipopt'])
def test_infeasible_problem_returns_the_flagged_safe_command(controllers, solver):
    # Nearly stopped while braking at the bound: the actuator lag makes any command reverse the
    # car within the first step, which the speed bound forbids.
    state = np.zeros(8)
    state[vehicle.VX], state[vehicle.ACCEL], state[vehicle.STEER] = 0.1, -8.0, 0.05
    result = controllers(solver=solver, model='dynamic').solve(TIMES, np.zeros((10, 2)), state)
    assert result.status == ControlStatus.FALLBACK and not result.success
    assert result.accel == -4.0 and result.steer == 0.05


def test_batch_reuses_the_built_solver(controllers, monkeypatch):
    controller = controllers()
    trajectories = [tracking.straight(10.0), tracking.curve(8.0, -30.0), tracking.stop(12.0, 3.0)]
    states = np.stack([tracking.initial_state('kinematic', v, y=0.2) for v in (9.0, 8.0, 12.0)])
    plans_times = [TIMES, TIMES[:6], TIMES]
    plans_xy = [tr.plan(0.0, s[:3], t) for tr, s, t in zip(trajectories, states, plans_times)]
    built = []
    monkeypatch.setattr(ca, 'nlpsol', lambda *args, **kwargs: built.append(args))
    first = controller.solve_batch(plans_times, plans_xy, states)
    second = controller.solve_batch(plans_times, plans_xy, states,
                                    warm_starts=[r.next_warm_start for r in first])
    assert not built
    for b in range(3):
        alone = controller.solve(plans_times[b], plans_xy[b], states[b])
        np.testing.assert_allclose(first[b].commands, alone.commands, atol=1e-12)
        np.testing.assert_allclose(second[b].commands, first[b].commands, atol=1e-4)
    with pytest.raises(PlanError, match='plans'):
        controller.solve_batch(plans_times[:2], plans_xy, states)


# --- benchmark -----------------------------------------------------------------------------

def test_bench_prints_the_figures_as_its_last_line():
    # A separate process: the benchmark pins itself to one core.
    out = subprocess.run([sys.executable, '-m', 'opted_control.bench', '--steps', '2'],
                         capture_output=True, text=True, timeout=120, check=True).stdout
    figures = json.loads(out.strip().splitlines()[-1])
    runs = sorted({key.rsplit('_median_ms', 1)[0] for key in figures if key.endswith('_median_ms')})
    assert 'fast' in runs and 'ipopt' in runs
    for run in runs:
        # 12 scenarios x 2 steps, each timed once; the order statistics of one sample of times
        assert figures[f'{run}_problems'] == 24
        assert 0.0 < figures[f'{run}_median_ms'] <= figures[f'{run}_p95_ms'] <= \
            figures[f'{run}_max_ms']
        assert figures[f'{run}_iterations_median'] >= 1
        assert figures[f'{run}_cpu_per_step_ms'] > 0.0
    assert figures['fast_success_rate'] == 1.0 and figures['ipopt_success_rate'] == 1.0
