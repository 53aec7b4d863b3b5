import numpy as np
import pytest

from opted_teacher.labeller import ConstantAccelerationLabeller, LabelRequestError, StudentStates

TIMES = np.arange(1, 9, dtype=np.float64)[None, :]


def _states(speed, accel):
    return StudentStates(('any#0',), np.array([0]), np.array([[0.0, 0.0, 0.0, speed, accel, 0.0]]))


def test_constant_speed_moves_straight_ahead():
    batch = ConstantAccelerationLabeller().label(_states(10.0, 0.0), TIMES)
    np.testing.assert_allclose(batch.waypoints[0, :, 0], 10.0 * TIMES[0])
    np.testing.assert_allclose(batch.waypoints[0, :, 1], 0.0)


def test_braking_stops_instead_of_reversing():
    # v = 10 m/s, a = -2 m/s^2: stops at t = 5 s after 25 m and stays there.
    batch = ConstantAccelerationLabeller().label(_states(10.0, -2.0), TIMES)
    expected = [9.0, 16.0, 21.0, 24.0, 25.0, 25.0, 25.0, 25.0]
    np.testing.assert_allclose(batch.waypoints[0, :, 0], expected)
    np.testing.assert_allclose(batch.action_mean[0], [-2.0, 0.0])


@pytest.mark.parametrize('times, field', [
    (np.array([[1.0, 1.0]]), 'strictly increase'),
    (np.array([[0.5, np.nan]]), 'non-finite'),
    (np.array([[1.0, 9.0]]), '(0, 8.0]'),
    (np.zeros((1, 0)), 'shape'),
])
def test_bad_times_are_rejected_with_the_reason(times, field):
    with pytest.raises(LabelRequestError, match='waypoint_times') as info:
        ConstantAccelerationLabeller().label(_states(1.0, 0.0), times)
    assert field in str(info.value)
