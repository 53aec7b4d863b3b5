"""The ego vehicle's measured state on standard topics, written by the simulator and read by the
student and the controller (the same three topics a real car's localisation and CAN provide).

- `nav_msgs/Odometry` (`map` -> `base_link`): pose of base_link (rear axle) in `map`; twist in
  base_link: linear.x = speed (m/s), angular.z = yaw rate (rad/s) of the kinematic bicycle,
  speed * tan(steering) / wheelbase. Covariances are zero (the simulator knows its state).
- `geometry_msgs/AccelWithCovarianceStamped` (`base_link`): accel.linear.x = longitudinal
  acceleration (m/s^2), the measured acceleration LTF's decoder reads (Autoware's
  /localization/acceleration).
- `opted_interfaces/SteeringReport` (`base_link`): front-wheel steering angle (rad).
"""
from __future__ import annotations

import math

import numpy as np
from geometry_msgs.msg import AccelWithCovarianceStamped
from nav_msgs.msg import Odometry
from opted_interfaces.msg import SteeringReport
from std_msgs.msg import Header

MAP, BASE_LINK = 'map', 'base_link'


def vehicle_messages(header: Header, ego: np.ndarray, wheelbase: float):
    """(Odometry, AccelWithCovarianceStamped, SteeringReport) of a (6,) dynamics state
    (x, y, yaw, speed, accel, steer; opted_sim.dynamics) at `header` (frame `map`)."""
    x, y, yaw, speed, accel, steer = map(float, ego)
    odom = Odometry(header=header, child_frame_id=BASE_LINK)
    odom.pose.pose.position.x, odom.pose.pose.position.y = x, y
    odom.pose.pose.orientation.z = math.sin(0.5 * yaw)
    odom.pose.pose.orientation.w = math.cos(0.5 * yaw)
    odom.twist.twist.linear.x = speed
    odom.twist.twist.angular.z = speed * math.tan(steer) / wheelbase
    local = Header(stamp=header.stamp, frame_id=BASE_LINK)
    acceleration = AccelWithCovarianceStamped(header=local)
    acceleration.accel.accel.linear.x = accel
    return odom, acceleration, SteeringReport(header=local, steering_angle=steer)


def _finite(name: str, value: float) -> float:
    if not math.isfinite(value):
        raise ValueError(f'{name}: not finite ({value})')
    return float(value)


def read_speed_accel(odom: Odometry, acceleration: AccelWithCovarianceStamped) -> tuple[float,
                                                                                        float]:
    """(speed m/s, accel m/s^2), checked finite; ValueError names the field."""
    return (_finite('odometry.twist.twist.linear.x', odom.twist.twist.linear.x),
            _finite('acceleration.accel.accel.linear.x', acceleration.accel.accel.linear.x))


def read_vehicle_state(odom: Odometry, acceleration: AccelWithCovarianceStamped,
                       steering: SteeringReport) -> np.ndarray:
    """(6,) dynamics state (x, y, yaw in `map`, speed, accel, steer) from the three messages,
    checked (frames, finite, a unit yaw-only quaternion); ValueError names the field."""
    if odom.header.frame_id != MAP or odom.child_frame_id != BASE_LINK:
        raise ValueError(f"odometry: expected frames '{MAP}' -> '{BASE_LINK}', got "
                         f"'{odom.header.frame_id}' -> '{odom.child_frame_id}'")
    p, q = odom.pose.pose.position, odom.pose.pose.orientation
    x = _finite('odometry.pose.pose.position.x', p.x)
    y = _finite('odometry.pose.pose.position.y', p.y)
    qz = _finite('odometry.pose.pose.orientation.z', q.z)
    qw = _finite('odometry.pose.pose.orientation.w', q.w)
    if abs(q.x) > 1e-6 or abs(q.y) > 1e-6 or abs(math.hypot(qz, qw) - 1.0) > 1e-6:
        raise ValueError('odometry.pose.pose.orientation: expected a unit rotation about z')
    speed, accel = read_speed_accel(odom, acceleration)
    steer = _finite('steering.steering_angle', steering.steering_angle)
    return np.array([x, y, 2.0 * math.atan2(qz, qw), speed, accel, steer])
