"""Teacher node: answers LabelState service calls with a labeller's plan at the student's state.

Services `~/label_state` (opted_interfaces/srv/LabelState, one state) and `~/label_states`
(LabelStates: up to `max_batch` states with shared waypoint times, labelled in one batch of the
core, the way the trainer sends a finished episode; each state gets the answer the one-state
service would give it, a bad state is refused alone). The node only converts messages and
validates; the labelling itself is the pure core in `opted_teacher.labeller`. Every request is
checked before it reaches the core (sizes, finiteness of every number, waypoint times in
(0, horizon] and strictly increasing); a refusal is STATUS_INVALID_REQUEST with a message naming
the field and its value. A state whose log ends before the last waypoint time is refused too
unless the request sets `allow_partial`: then it is answered with the waypoints the labeller
reached and `valid` false beyond them (the OPTED trainer asks so; those waypoints get no loss
weight).

Parameter `agents_source` says where the other agents come from: 'scene' (the labeller's scene
log, the simulator's ground truth) or 'perception': the TrackedObjects on `~/input/objects`
(frame `map`; QoS reliable, volatile, keep last `objects_history`) whose stamp is nearest the
state's, if within `objects_stamp_tolerance_s`, moved at constant velocity to the state's stamp.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np
from opted_interfaces.msg import ActionDistribution, StateLabel, TrackedObjects, Waypoint
from opted_interfaces.srv import LabelState, LabelStates
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.time import Time

from opted_common.ros.lifecycle import run_node
from opted_common.ros.params import declare_config
from opted_teacher.labeller import (
    ConstantAccelerationLabeller, Labeller, LabelRequestError, StudentStates, UnknownSceneError,
    validate_times,
)
from opted_teacher.perception import MAX_PERCEIVED_AGENTS, PerceivedAgents, PerceptionError

BASE_LINK = 'base_link'
MAP = 'map'
AGENTS_SOURCES = ('scene', 'perception')


@dataclass(frozen=True)
class LabelServerConfig:
    """Where the other agents come from and how large a request may be."""

    agents_source: str = field(default='scene', metadata={
        'doc': "'scene': the labeller's scene log (simulator ground truth); 'perception': the "
               'TrackedObjects on ~/input/objects nearest the state stamp'})
    objects_stamp_tolerance_s: float = field(default=0.05, metadata={
        'doc': 's, > 0: the largest |objects stamp - state stamp| that is labelled with'})
    objects_history: int = field(default=20, metadata={
        'doc': 'TrackedObjects messages kept for stamp matching (also the QoS depth), >= 1'})
    max_waypoints: int = field(default=64, metadata={
        'doc': 'the most waypoint_times one request may ask for, >= 1'})
    max_batch: int = field(default=1024, metadata={
        'doc': 'the most states one LabelStates call may carry, >= 1'})

    def __post_init__(self):
        if self.agents_source not in AGENTS_SOURCES:
            raise ValueError(f"parameter agents_source: '{self.agents_source}' is not one of "
                             f'{AGENTS_SOURCES}')
        if not (math.isfinite(self.objects_stamp_tolerance_s)
                and self.objects_stamp_tolerance_s > 0.0):
            raise ValueError('parameter objects_stamp_tolerance_s: must be finite and > 0, got '
                             f'{self.objects_stamp_tolerance_s}')
        for name in ('objects_history', 'max_waypoints', 'max_batch'):
            if getattr(self, name) < 1:
                raise ValueError(f'parameter {name}: must be >= 1, got {getattr(self, name)}')


_EGO_FIELDS = ('x', 'y', 'yaw', 'speed', 'acceleration', 'steering_angle', 'length', 'width',
               'rear_overhang')
_AGENT_FIELDS = ('x', 'y', 'yaw', 'vx', 'vy', 'length', 'width', 'height')


def state_error(state) -> str:
    """Why `state` (SceneState) cannot be labelled ('' if it can): the first bad field."""
    for name in _EGO_FIELDS:
        if not math.isfinite(getattr(state.ego, name)):
            return f'state.ego.{name}: not finite ({getattr(state.ego, name)})'
    if len(state.agents) > MAX_PERCEIVED_AGENTS:
        return f'state.agents: {len(state.agents)} agents exceed the cap of {MAX_PERCEIVED_AGENTS}'
    for i, agent in enumerate(state.agents):
        for name in _AGENT_FIELDS:
            if not math.isfinite(getattr(agent, name)):
                return f'state.agents[{i}].{name}: not finite ({getattr(agent, name)})'
    return ''


def times_error(waypoint_times, max_waypoints: int, horizon_s: float) -> str:
    """Why these waypoint times cannot be labelled ('' if they can)."""
    if len(waypoint_times) > max_waypoints:
        return f'waypoint_times: {len(waypoint_times)} times exceed the cap of {max_waypoints}'
    try:
        validate_times(np.asarray(waypoint_times, np.float64)[None, :], horizon_s)
    except LabelRequestError as exc:
        return str(exc)
    return ''


# The TrackedObject field each PerceivedAgents field comes from, for error messages.
_MSG_FIELD = {
    'ids': 'track_id', 'types': 'classification', 'probability': 'classification_probability',
    'xy': 'pose.pose.position', 'yaw': 'pose.pose.orientation', 'velocity': 'twist.twist.linear',
    'length': 'dimensions.x', 'width': 'dimensions.y', 'height': 'dimensions.z',
    'pose_covariance': 'pose.covariance', 'velocity_covariance': 'twist.covariance',
}


def perceived_agents(msg: TrackedObjects) -> PerceivedAgents:
    """TrackedObjects -> PerceivedAgents; raises ValueError naming the object and field.

    Heading is the quaternion's rotation about z; the twist (object frame) is turned into `map`.
    Ignored: z, roll, pitch, the angular velocity and covariance rows beyond (x, y, yaw)."""
    if msg.header.frame_id != MAP:
        raise ValueError(f"header.frame_id: '{msg.header.frame_id}', expected '{MAP}'")
    objects = msg.objects
    if len(objects) > MAX_PERCEIVED_AGENTS:
        raise ValueError(f'objects: {len(objects)} objects exceed the cap of '
                         f'{MAX_PERCEIVED_AGENTS}')
    n = len(objects)
    numbers = {
        'pose.pose.position': [(o.pose.pose.position.x, o.pose.pose.position.y,
                                o.pose.pose.position.z) for o in objects],
        'pose.pose.orientation': [(o.pose.pose.orientation.x, o.pose.pose.orientation.y,
                                   o.pose.pose.orientation.z, o.pose.pose.orientation.w)
                                  for o in objects],
        'twist.twist.linear': [(o.twist.twist.linear.x, o.twist.twist.linear.y,
                                o.twist.twist.linear.z) for o in objects],
        'twist.twist.angular': [(o.twist.twist.angular.x, o.twist.twist.angular.y,
                                 o.twist.twist.angular.z) for o in objects],
        'dimensions': [(o.dimensions.x, o.dimensions.y, o.dimensions.z) for o in objects],
        'classification_probability': [(o.classification_probability,) for o in objects],
        'pose.covariance': [o.pose.covariance for o in objects],
        'twist.covariance': [o.twist.covariance for o in objects],
    }
    numbers = {name: np.asarray(v, np.float64).reshape(n, -1) for name, v in numbers.items()}
    for name, values in numbers.items():
        bad = np.flatnonzero(~np.isfinite(values).all(axis=1))
        if bad.size:
            i = int(bad[0])
            raise ValueError(f'objects[{i}].{name}: not finite ({values[i].tolist()})')
    qx, qy, qz, qw = numbers['pose.pose.orientation'].T
    norm = np.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
    bad = np.flatnonzero(np.abs(norm - 1.0) > 1e-3)
    if bad.size:
        i = int(bad[0])
        raise ValueError(f'objects[{i}].pose.pose.orientation: not a unit quaternion '
                         f'(norm {norm[i]:.4f})')
    yaw = np.arctan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
    c, s = np.cos(yaw), np.sin(yaw)
    rotation = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)       # (N, 2, 2)
    body_velocity = numbers['twist.twist.linear'][:, :2]
    pose_cov = numbers['pose.covariance'].reshape(n, 6, 6)[:, [0, 1, 5]][:, :, [0, 1, 5]]
    body_cov = numbers['twist.covariance'].reshape(n, 6, 6)[:, :2, :2]
    dims = numbers['dimensions']
    try:
        return PerceivedAgents(
            ids=np.array([o.track_id for o in objects], np.int64),
            types=np.array([o.classification for o in objects], np.int64),
            probability=numbers['classification_probability'][:, 0],
            xy=numbers['pose.pose.position'][:, :2], yaw=yaw,
            velocity=np.einsum('nij,nj->ni', rotation, body_velocity),
            length=dims[:, 0], width=dims[:, 1], height=dims[:, 2], pose_covariance=pose_cov,
            velocity_covariance=rotation @ body_cov @ rotation.transpose(0, 2, 1))
    except PerceptionError as exc:
        where = f'objects[{exc.index}].' if exc.index is not None else ''
        raise ValueError(f'{where}{_MSG_FIELD[exc.field]}: {exc.reason}') from None


class LabelServer(Node):
    def __init__(self, labeller: Labeller | None = None, **kwargs):
        super().__init__('teacher', **kwargs)
        self.config = declare_config(self, LabelServerConfig)
        self.labeller = labeller or declare_config(self, ConstantAccelerationLabeller)
        # (stamp ns, the objects or why they were refused), newest last.
        self._objects: deque[tuple[int, PerceivedAgents | str]] = deque(
            maxlen=self.config.objects_history)
        if self.config.agents_source == 'perception':
            qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=self.config.objects_history,
                             reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.VOLATILE)
            self.create_subscription(TrackedObjects, '~/input/objects', self._on_objects, qos)
        self.create_service(LabelState, '~/label_state', self._on_label)
        self.create_service(LabelStates, '~/label_states', self._on_label_states)
        self.get_logger().info(
            f'labelling with {type(self.labeller).__name__} on '
            f'{self.resolve_service_name("~/label_state")}, other agents from '
            f'{self.config.agents_source}')

    def _on_objects(self, msg: TrackedObjects):
        stamp = Time.from_msg(msg.header.stamp).nanoseconds
        try:
            self._objects.append((stamp, perceived_agents(msg)))
        except ValueError as exc:
            self._objects.append((stamp, str(exc)))
            self.get_logger().warning(f'refused TrackedObjects at {stamp * 1e-9:.3f} s: {exc}',
                                      throttle_duration_sec=5.0)

    def _perceived_at(self, stamp) -> PerceivedAgents | str:
        """The perceived agents at the state's stamp, or why there are none."""
        topic = self.resolve_topic_name('~/input/objects')
        wanted = Time.from_msg(stamp).nanoseconds
        if not self._objects:
            return f'state.header.stamp: no TrackedObjects received on {topic} yet'
        nearest, agents = min(self._objects, key=lambda entry: abs(entry[0] - wanted))
        offset_s = (wanted - nearest) * 1e-9
        if abs(offset_s) > self.config.objects_stamp_tolerance_s:
            return (f'state.header.stamp: no TrackedObjects on {topic} within '
                    f'{self.config.objects_stamp_tolerance_s} s of {wanted * 1e-9:.3f} s '
                    f'(nearest at {nearest * 1e-9:.3f} s)')
        if isinstance(agents, str):
            return f'{topic} at {nearest * 1e-9:.3f} s: {agents}'
        return agents.propagated(offset_s)

    def _on_label(self, request: LabelState.Request, response: LabelState.Response):
        label = self.label_batch([request.state], request.waypoint_times, request.allow_partial,
                                 times_checked=False)[0]
        for name in ('status', 'message', 'plan', 'valid', 'action'):
            setattr(response, name, getattr(label, name))
        return response

    def _on_label_states(self, request: LabelStates.Request, response: LabelStates.Response):
        error = ''
        if len(request.states) > self.config.max_batch:
            error = (f'states: {len(request.states)} states exceed the cap of '
                     f'{self.config.max_batch} (parameter max_batch)')
        error = error or times_error(request.waypoint_times, self.config.max_waypoints,
                                     self.labeller.max_horizon_s)
        if error:
            response.status, response.message = LabelStates.Response.STATUS_INVALID_REQUEST, error
            return response
        response.labels = self.label_batch(request.states, request.waypoint_times,
                                           request.allow_partial, times_checked=True)
        response.status = LabelStates.Response.STATUS_OK
        return response

    def label_batch(self, states, waypoint_times, allow_partial: bool,
                    times_checked: bool) -> list[StateLabel]:
        """One StateLabel per SceneState: the valid states labelled in one call of the core."""
        labels = [StateLabel() for _ in states]
        times_problem = '' if times_checked else times_error(
            waypoint_times, self.config.max_waypoints, self.labeller.max_horizon_s)
        chosen, agents = [], []
        for i, (state, label) in enumerate(zip(states, labels)):
            label.plan.header.stamp = state.header.stamp
            label.plan.header.frame_id = BASE_LINK
            error = state_error(state) or times_problem
            perceived = None
            if not error and self.config.agents_source == 'perception':
                perceived = self._perceived_at(state.header.stamp)
                error = perceived if isinstance(perceived, str) else ''
            if error:
                label.status, label.message = StateLabel.STATUS_INVALID_REQUEST, error
            else:
                chosen.append(i)
                agents.append(perceived)
        if not chosen:
            return labels
        times = np.asarray(waypoint_times, dtype=np.float64)
        try:
            batch = self._label([states[i] for i in chosen], times, agents)
        except UnknownSceneError:
            # One unknown scene refuses the whole call of the core: label state by state.
            for i, perceived in zip(chosen, agents):
                self._fill(labels[i], [states[i]], times, [perceived], allow_partial)
            return labels
        except LabelRequestError as exc:
            for i in chosen:
                labels[i].status, labels[i].message = StateLabel.STATUS_INVALID_REQUEST, str(exc)
            return labels
        for row, i in enumerate(chosen):
            self._write(labels[i], batch, row, times, allow_partial)
        return labels

    def _label(self, states, times: np.ndarray, agents):
        ego = np.array([[s.ego.x, s.ego.y, s.ego.yaw, s.ego.speed, s.ego.acceleration,
                         s.ego.steering_angle] for s in states])
        student = StudentStates(tuple(s.scene_id for s in states),
                                np.array([s.step for s in states]), ego,
                                None if self.config.agents_source == 'scene' else tuple(agents))
        return self.labeller.label(student, np.repeat(times[None, :], len(states), axis=0))

    def _fill(self, label: StateLabel, states, times, agents, allow_partial: bool):
        try:
            batch = self._label(states, times, agents)
        except UnknownSceneError as exc:
            label.status, label.message = StateLabel.STATUS_UNKNOWN_SCENE, str(exc)
            return
        except LabelRequestError as exc:
            label.status, label.message = StateLabel.STATUS_INVALID_REQUEST, str(exc)
            return
        self._write(label, batch, 0, times, allow_partial)

    @staticmethod
    def _write(label: StateLabel, batch, row: int, times: np.ndarray, allow_partial: bool):
        valid = batch.valid[row]
        if not valid.all() and not allow_partial:
            label.status = StateLabel.STATUS_INVALID_REQUEST
            label.message = f'waypoint_times: the scene log ends before {times[~valid][0]:.2f} s'
            return
        label.plan.waypoints = [Waypoint(t=float(t), x=float(x), y=float(y))
                                for t, (x, y) in zip(times, batch.waypoints[row])]
        label.valid = [bool(v) for v in valid]
        mean, std = batch.action_mean[row], batch.action_std[row]
        label.action = ActionDistribution(
            acceleration_mean=float(mean[0]), steering_mean=float(mean[1]),
            acceleration_std=float(std[0]), steering_std=float(std[1]))
        label.status = StateLabel.STATUS_OK


def main(args=None):
    return run_node(LabelServer, args)
