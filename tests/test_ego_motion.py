"""Ground-plane visual odometry: the arc geometry by hand, and the motion read off rendered video
of a textured road at known speeds and turn rates, before any training."""
import dataclasses
import math

import numpy as np
import pytest
import torch
from hand_scenes import scene_with, straight_road

from opted_sim.bank import pack_scenes
from opted_sim.render.camera import CameraSpec
from opted_sim.render.rasterizer import Rasterizer
from opted_student.ego_motion import GroundOdometry, OdometrySpeedHead, arc_pose
from opted_student.models import StudentConfig, frames_to_tensor, vavam_config

CAMERA = CameraSpec(ground_texture=0.15)     # the VaVAM student's: 256 x 128, textured road
AWAY = (-1000.0, 0.0, 0.0, 4.5, 1.9)
INTERVAL = 0.2                               # s between frames (frame_stride 2 at 10 Hz)


def test_arc_pose_by_hand():
    # A quarter circle of radius 10 m to the left ends 10 m ahead and 10 m left, heading +90 deg.
    assert np.allclose(arc_pose(10.0 * math.pi / 2, math.pi / 2), [10.0, 10.0, math.pi / 2])
    assert np.allclose(arc_pose(10.0 * math.pi / 2, -math.pi / 2), [10.0, -10.0, -math.pi / 2])
    assert np.allclose(arc_pose(3.0, 0.0), [3.0, 0.0, 0.0])
    # Its limit for a tiny turn is the straight line.
    assert np.allclose(arc_pose(3.0, 1e-9), [3.0, 0.0, 1e-9], atol=1e-8)


@pytest.fixture(scope='module')
def road():
    scene = scene_with([AWAY], roads=straight_road(lanes_y=(-1.75, 1.75), edges_y=(-3.5, 3.5)))
    return pack_scenes([scene]), Rasterizer([scene])


def video(road, speed, yaw_rate, frames=4, camera=CAMERA):
    """(1, frames, 1, H, W, 3): the camera every INTERVAL s up to t = 0, driving at `speed` on
    an arc of `yaw_rate` through the origin (heading 0 at t = 0)."""
    bank, renderer = road
    out = []
    for i in range(frames):
        t = (i - frames + 1) * INTERVAL
        ego = np.zeros((1, 6))
        ego[0, :3] = arc_pose(speed * t, yaw_rate * t)
        ego[0, 3] = speed
        out.append(renderer.render(bank, np.zeros(1, np.int64), np.zeros(1, np.int64), ego,
                                   [camera]))
    return np.stack(out, axis=1)


@pytest.mark.parametrize('speed,yaw_rate', [(0.0, 0.0), (3.0, 0.0), (12.0, 0.0), (24.0, 0.0),
                                            (8.0, 0.3), (5.0, -0.5)])
def test_odometry_reads_the_motion_of_a_textured_road(road, speed, yaw_rate):
    odometry = GroundOdometry(CAMERA, 4, INTERVAL)
    features = odometry(frames_to_tensor(video(road, speed, yaw_rate)))
    assert features.shape == (1, odometry.features) == (1, 3 * (49 + 7 + 2))
    # Each of the 3 frame pairs: the arc length within 0.15 m (0.75 m/s), the heading change
    # within 0.02 rad (0.1 rad/s) of the truth.
    s_hat = odometry.displacement(features)[0].numpy()
    assert np.abs(s_hat - speed * INTERVAL).max() < 0.15, s_hat
    psi_hat = features.view(3, -1)[:, -1].numpy() * odometry.psi_max
    assert np.abs(psi_hat - yaw_rate * INTERVAL).max() < 0.02, psi_hat
    # The untrained speed head is the newest pair's geometric estimate.
    head = OdometrySpeedHead(odometry)
    assert head(features).item() == pytest.approx(s_hat[-1] / INTERVAL, abs=1e-4)


def test_flat_ground_misleads_it(road):
    """Without texture the plain road ahead matches itself at every arc length, and the shading
    that fades with distance makes "standing" the best match: at 10 m/s the textured road's cost
    is lowest within 0.15 m of the true 2 m, the flat road's near 0 m."""
    odometry = GroundOdometry(CAMERA, 2, INTERVAL)
    best = {}
    for texture in (0.15, 0.0):
        camera = dataclasses.replace(CAMERA, ground_texture=texture)
        cost = odometry.cost_volume(frames_to_tensor(video(road, 10.0, 0.0, 2, camera)))
        best[texture] = float(odometry.s_bins[cost[0, 0].amin(-1).argmin()])
    assert abs(best[0.15] - 2.0) < 0.15 and best[0.0] < 0.5, best


def test_a_camera_that_does_not_see_the_road_is_refused():
    with pytest.raises(ValueError, match='sky.*sees only'):
        GroundOdometry(CameraSpec(name='sky', pitch_rad=-1.0), 4, INTERVAL)
    with pytest.raises(ValueError, match='at least 2 frames'):
        GroundOdometry(CAMERA, 1, INTERVAL)
    with pytest.raises(ValueError, match='odometry needs a vavam student'):
        StudentConfig(kind='ltf', odometry=True)


def test_the_vavam_default_reads_its_speed_by_odometry_on_a_textured_road(road):
    config = vavam_config()
    assert config.odometry and config.camera.ground_texture > 0
    assert not vavam_config(odometry=False).camera.ground_texture
    from opted_student.models import build_student
    torch.manual_seed(0)
    model = build_student(config).eval()
    with torch.no_grad():
        estimate = model.estimate_speed(model.encode(video(road, 12.0, 0.0)))
    assert estimate.item() == pytest.approx(12.0, abs=0.75)
