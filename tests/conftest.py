import os
import random

import pytest

from helpers import small_student


def pytest_configure(config):
    # Keep this run's DDS traffic away from other runs and other machines: a random domain,
    # localhost-only discovery. Must be set before any rclpy.init().
    os.environ['ROS_DOMAIN_ID'] = str(random.SystemRandom().randint(1, 101))
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    # Tests score test splits too: their looks go to a ledger of their own, not results/.
    import tempfile
    os.environ['OPTED_LEDGER'] = os.path.join(tempfile.mkdtemp(prefix='opted-ledger-'),
                                              'heldout-ledger.md')


@pytest.fixture
def ros_context():
    """An initialised rclpy context for one test, shut down afterwards."""
    import rclpy
    context = rclpy.Context()
    rclpy.init(context=context)
    yield context
    context.try_shutdown()


@pytest.fixture
def checkpoint(tmp_path):
    """A small untrained student saved as a checkpoint file (`helpers.small_student`)."""
    from opted_student.models import save_student
    path = tmp_path / 'student.pt'
    save_student(path, small_student())
    return path
