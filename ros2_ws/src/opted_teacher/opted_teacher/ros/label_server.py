"""Teacher node: answers LabelState service calls with a labeller's plan at the student's state.

Service `~/label_state` (opted_interfaces/srv/LabelState). The node only converts messages and
validates; the labelling itself is the pure core in `opted_teacher.labeller`. A state whose log
ends before the last waypoint time is refused (STATUS_INVALID_REQUEST) unless the request sets
`allow_partial`: then it is answered with the waypoints the labeller reached and `valid` false
beyond them (the OPTED trainer asks so; those waypoints get no loss weight).
"""
from __future__ import annotations

import math

import numpy as np
from opted_interfaces.msg import ActionDistribution, Waypoint
from opted_interfaces.srv import LabelState
from rclpy.node import Node

from opted_sim.ros.lifecycle import run_node
from opted_sim.ros.params import declare_config
from opted_teacher.labeller import (
    ConstantAccelerationLabeller, Labeller, LabelRequestError, StudentStates, UnknownSceneError,
)

BASE_LINK = 'base_link'


def _state_error(state) -> str:
    ego = state.ego
    for name in ('x', 'y', 'yaw', 'speed', 'acceleration', 'steering_angle'):
        if not math.isfinite(getattr(ego, name)):
            return f'state.ego.{name}: not finite ({getattr(ego, name)})'
    return ''


class LabelServer(Node):
    def __init__(self, labeller: Labeller | None = None, **kwargs):
        super().__init__('teacher', **kwargs)
        self.labeller = labeller or declare_config(self, ConstantAccelerationLabeller)
        self.create_service(LabelState, '~/label_state', self._on_label)
        self.get_logger().info(
            f'labelling with {type(self.labeller).__name__} on {self.resolve_service_name("~/label_state")}')

    def _on_label(self, request: LabelState.Request, response: LabelState.Response):
        response.plan.header.stamp = request.state.header.stamp
        response.plan.header.frame_id = BASE_LINK
        error = _state_error(request.state)
        if error:
            response.status, response.message = LabelState.Response.STATUS_INVALID_REQUEST, error
            return response
        ego = request.state.ego
        times = np.asarray(request.waypoint_times, dtype=np.float64)[None, :]
        states = StudentStates(
            (request.state.scene_id,), np.array([request.state.step]),
            np.array([[ego.x, ego.y, ego.yaw, ego.speed, ego.acceleration, ego.steering_angle]]))
        try:
            batch = self.labeller.label(states, times)
        except UnknownSceneError as exc:
            response.status, response.message = LabelState.Response.STATUS_UNKNOWN_SCENE, str(exc)
            return response
        except LabelRequestError as exc:
            response.status, response.message = LabelState.Response.STATUS_INVALID_REQUEST, str(exc)
            return response
        if not batch.valid[0].all() and not request.allow_partial:
            response.status = LabelState.Response.STATUS_INVALID_REQUEST
            response.message = ('waypoint_times: the scene log ends before '
                                f'{times[0][~batch.valid[0]][0]:.2f} s')
            return response
        response.plan.waypoints = [
            Waypoint(t=float(t), x=float(x), y=float(y))
            for t, (x, y) in zip(times[0], batch.waypoints[0])]
        response.valid = [bool(v) for v in batch.valid[0]]
        mean, std = batch.action_mean[0], batch.action_std[0]
        response.action = ActionDistribution(
            acceleration_mean=float(mean[0]), steering_mean=float(mean[1]),
            acceleration_std=float(std[0]), steering_std=float(std[1]))
        response.status = LabelState.Response.STATUS_OK
        return response


def main(args=None):
    return run_node(LabelServer, args)
