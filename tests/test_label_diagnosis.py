"""experiment labels: what Lambda tells a student at the states it visits."""
import numpy as np
import pytest
from helpers import parked_car_loop

from opted_sim.render.rasterizer import Rasterizer
from opted_student.driver import CameraStudentDriver
from opted_trainer.label_diagnosis import (VisitedStates, implied_accel, label_rows,
                                           labels_against_log, visit_and_label)
from opted_trainer.opted import OptedConfig, collect

TIMES = np.array([0.5, 1.0, 1.5])


def _states(speed, accel, goal_m, scored):
    """Labels of constant acceleration `accel` from `speed` at TIMES."""
    speed, accel = np.asarray(speed, float), np.asarray(accel, float)
    x = speed[:, None] * TIMES + 0.5 * accel[:, None] * TIMES ** 2
    label = np.stack([x, np.zeros_like(x)], -1)
    return VisitedStates(TIMES, speed, label, np.ones(x.shape, bool), np.asarray(goal_m, float),
                         np.asarray(scored, bool))


def test_implied_accel_and_the_rows_match_hand_computed_cases():
    s = _states([10.0, 10.0, 8.0, 8.0, 1.0, 10.0], [-4.0, -6.0, 1.0, -1.0, -8.0, -9.0],
                [5.0, 8.0, 50.0, 90.0, 5.0, 5.0], [True, True, True, True, True, False])
    np.testing.assert_allclose(implied_accel(s.label, s.speed, s.times),
                               [-4.0, -6.0, 1.0, -1.0, -8.0, -9.0], atol=1e-9)
    rows = label_rows(s)           # the state at 1 m/s and the unscored one are left out
    assert rows['all']['states'] == 4
    assert rows['goal 0-10 m']['states'] == 2
    assert rows['goal 0-10 m']['median_accel_mps2'] == pytest.approx(-5.0)
    assert rows['goal 0-10 m']['brake_share'] == 1.0
    assert rows['goal 40-80 m']['brake_share'] == 0.0
    assert rows['goal over 80 m']['median_accel_mps2'] == pytest.approx(-1.0)
    # pace: x at 1.5 s over v * 1.5 for 8 m/s and -1 m/s^2 is 1 - 0.75 / 8
    assert rows['goal over 80 m']['median_pace'] == pytest.approx(1.0 - 0.75 / 8.0)
    assert rows['goal 10-20 m']['states'] == 0 and np.isnan(rows['goal 10-20 m']['brake_share'])
    assert label_rows(s, scored_only=False)['goal 0-10 m']['states'] == 3


def test_visited_states_are_the_collected_ones_with_their_goal_distance():
    """The student drives into a car parked in its lane: every visited state is kept, the
    scored ones are the states OPTED's 'scored' window labels, and the goal distance at the
    start is the log's 24 m ahead (8 m/s for 3 s)."""
    scene, bank, model, labeller = parked_car_loop()
    states = visit_and_label(CameraStudentDriver(model, Rasterizer([scene])), labeller, bank,
                             np.array([0]))
    scored, _ = collect(CameraStudentDriver(model, Rasterizer([scene])), labeller, bank,
                        np.array([0]), OptedConfig(label_window='scored'))
    assert len(states.speed) == 30
    assert 0 < states.scored.sum() == len(scored[0]['latent']) < 30
    assert states.scored[:int(states.scored.sum())].all()       # the window is a prefix
    valid = states.label_valid[states.scored]             # the buffer fills invalid waypoints
    assert np.array_equal(valid, scored[0]['valid'].numpy())
    np.testing.assert_allclose(states.label[states.scored][valid],
                               scored[0]['target'].numpy()[valid], atol=1e-5)
    assert states.goal_m[0] == pytest.approx(24.0, abs=0.05)
    # on its log at 8 m/s the log-replaying teacher keeps the pace
    assert implied_accel(states.label, states.speed, states.times)[0] == pytest.approx(0.0,
                                                                                      abs=0.5)


class _Braking:
    """A teacher that brakes at a constant 2 m/s^2, straight ahead."""

    def act(self, sim):
        mean = np.tile([-2.0, 0.0], (sim.num_envs, 1))
        return mean, np.full_like(mean, 1e-3)


def test_labels_against_the_log_are_zero_for_the_log_and_hand_computed_for_a_braking_teacher():
    """Log at 8 m/s along x. Replaying it labels the log itself; braking at 2 m/s^2 from 8 m/s
    lags it by t^2 at each waypoint time t (16 m at 4 s, half the log's 32 m)."""
    from hand_scenes import scene_with
    from opted_sim.bank import pack_scenes
    from opted_sim.simulator import Simulator
    from opted_teacher.lambda_labeller import Lambda, LogReplayTeacher
    from opted_trainer.opted import horizon_weights
    bank = pack_scenes([scene_with([], ego_speed=8.0, steps=81)])
    times = np.arange(1, 9) * 0.5
    alpha = horizon_weights(times, 2.0, 2.0)
    replay = labels_against_log(Lambda(Simulator(bank, 1), LogReplayTeacher(), 40), times, alpha)
    assert replay['states'] == 3                       # log steps 10, 20, 30 leave 4 s of log
    assert replay['l1_m'] < 0.05 and replay['pace_last'] == pytest.approx(1.0, abs=0.01)
    braking = labels_against_log(Lambda(Simulator(bank, 1), _Braking(), 40), times, alpha)
    assert braking['l1_m'] == pytest.approx(float(alpha @ times ** 2), rel=0.05)
    assert braking['dx_last_m'] == pytest.approx(16.0, rel=0.05)
    assert braking['dy_last_m'] < 0.05
    assert braking['pace_last'] == pytest.approx(0.5, rel=0.05)


def test_label_gap_rows_name_checkpoints_that_share_a_file_name_by_their_paths():
    from opted_trainer.experiments.common import checkpoint_names
    assert checkpoint_names(['checkpoints/t/teacher.pt', 'runs/a/teacher.pt', 'x/teacher-hr.pt']) \
        == ['checkpoints/t/teacher.pt', 'runs/a/teacher.pt', 'teacher-hr.pt']
    assert checkpoint_names(['a/one.pt', 'b/two.pt']) == ['one.pt', 'two.pt']
