"""Student node: camera frames + odometry + navigation command -> a waypoint plan.

Inputs (QoS reliable, volatile, depth 10), paired by header stamp (the sim time of the state):
`~/input/<camera>/image` (sensor_msgs/Image rgb8, one per camera of the checkpoint's rig, at the
size the student was trained on), `~/input/odometry` (nav_msgs/Odometry: speed in
twist.linear.x), `~/input/acceleration` (geometry_msgs/AccelWithCovarianceStamped: accel.linear.x),
`~/input/navigation_command` (opted_interfaces/NavigationCommand). Output `~/output/plan`
(opted_interfaces/WaypointPlan, frame `base_link`, stamped with the observation's stamp).
`~/output/sample` (opted_interfaces/StudentSample, same stamp): the backbone latent, speed,
acceleration and command the decoder read and the plan, per observation (what the OPTED trainer
pairs with the state's label). `~/input/decoder_weights` (opted_interfaces/DecoderWeights: the
decoder's tensors as bytes, with the trainer's version, the architecture they are for and their
sha256) replaces the planning decoder's weights between two steps (a callback between two
observations: no step is dropped). The payload is read with torch.load(weights_only=True) only
(`opted_student.models.load_decoder_bytes`); a wrong sha256, another architecture or a tensor
name or shape that is not this decoder's is refused with an error naming it, and the student
drives on with the weights it had. After a successful load the payload's sha256 is echoed on
`~/output/decoder_weights_loaded` (std_msgs/String), so the sender knows which weights drive
from the next observation on. Both weight topics are latched (QoS reliable, transient local,
`LATCHED_QOS`): a student that starts after the trainer's last update gets the current decoder
on joining, and a trainer that subscribes late still gets the last acknowledgement.

The frame history of a video student is `FrameHistory` (what StudentObserver uses); an
observation stamped before the previous one starts a new episode (the history restarts); one
with the previous stamp is a repeat and gets the previous plan again.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
from geometry_msgs.msg import AccelWithCovarianceStamped
from nav_msgs.msg import Odometry
from opted_interfaces.msg import (
    DecoderWeights, NavigationCommand, StudentSample, Waypoint, WaypointPlan,
)
from rclpy.node import Node
from sensor_msgs.msg import Image
from std_msgs.msg import String

from opted_common.paths import repo_root
from opted_common.ros.lifecycle import run_node
from opted_common.ros.params import declare_config
from opted_common.ros.sync import (
    LATCHED_INPUT_QOS, LATCHED_QOS, LOCKSTEP_QOS, StampSync, time_from_ns,
)
from opted_common.ros.vehicle_topics import BASE_LINK, read_speed_accel
from opted_sim.render.camera import CameraSpec
from opted_student.models import load_decoder_bytes, load_student, measurements_to_tensors
from opted_student.observation import CameraObservation, Command, FrameHistory

DEFAULT_CHECKPOINT = repo_root() / 'checkpoints' / 'student-ltf' / 'student.pt'


@dataclass(frozen=True)
class StudentNodeConfig:
    checkpoint: str = field(default=str(DEFAULT_CHECKPOINT), metadata={
        'doc': 'student checkpoint (opted_student.models.save_student)'})


def image_to_array(msg: Image, camera: CameraSpec) -> np.ndarray:
    """sensor_msgs/Image rgb8 of `camera`'s size -> (H, W, 3) uint8; ValueError names the field."""
    if msg.encoding != 'rgb8':
        raise ValueError(f"{camera.name} image.encoding: expected 'rgb8', got '{msg.encoding}'")
    if (msg.height, msg.width) != (camera.height_px, camera.width_px):
        raise ValueError(f'{camera.name} image: {msg.width}x{msg.height} px, the student sees '
                         f'{camera.width_px}x{camera.height_px}')
    if msg.step != 3 * msg.width or len(msg.data) != msg.step * msg.height:
        raise ValueError(f'{camera.name} image.data: {len(msg.data)} bytes with step {msg.step} '
                         f'for {msg.width}x{msg.height} rgb8')
    return np.frombuffer(bytes(msg.data), np.uint8).reshape(msg.height, msg.width, 3)


class StudentNode(Node):
    def __init__(self, **kwargs):
        super().__init__('student', **kwargs)
        self.settings = declare_config(self, StudentNodeConfig)
        self.model, _ = load_student(self.settings.checkpoint)
        cfg = self.model.config
        self.cameras = [cfg.camera]
        self.times = np.asarray(cfg.times, np.float64)
        self.history = FrameHistory(cfg.frames, cfg.frame_stride)
        inputs = [f'{c.name}/image' for c in self.cameras] + [
            'odometry', 'acceleration', 'navigation_command']
        self.sync = StampSync(inputs, self._on_observation)
        for camera in self.cameras:
            self.create_subscription(Image, f'~/input/{camera.name}/image',
                                     self.sync.callback(f'{camera.name}/image'), LOCKSTEP_QOS)
        self.create_subscription(Odometry, '~/input/odometry', self.sync.callback('odometry'),
                                 LOCKSTEP_QOS)
        self.create_subscription(AccelWithCovarianceStamped, '~/input/acceleration',
                                 self.sync.callback('acceleration'), LOCKSTEP_QOS)
        self.create_subscription(NavigationCommand, '~/input/navigation_command',
                                 self.sync.callback('navigation_command'), LOCKSTEP_QOS)
        self.create_subscription(DecoderWeights, '~/input/decoder_weights',
                                 self._on_decoder_weights, LATCHED_INPUT_QOS)
        self.plan_pub = self.create_publisher(WaypointPlan, '~/output/plan', LOCKSTEP_QOS)
        self.sample_pub = self.create_publisher(StudentSample, '~/output/sample', LOCKSTEP_QOS)
        self.loaded_pub = self.create_publisher(String, '~/output/decoder_weights_loaded',
                                                LATCHED_QOS)
        self.last_stamp_ns: int | None = None
        self.last_plan: WaypointPlan | None = None
        self.last_sample: StudentSample | None = None
        self.observations = 0
        self.decoder_loads = 0
        self.decoder_refusals = 0
        self.decoder_version: int | None = None     # the trainer's, of the weights loaded last
        self.decoder_sha256 = ''
        self.get_logger().info(f'{cfg.kind} student from {self.settings.checkpoint}, cameras '
                               f'{[c.name for c in self.cameras]}')

    def _observation(self, msgs: dict) -> CameraObservation:
        """The student's input from the paired messages (checked before the model sees them)."""
        image = np.stack([image_to_array(msgs[f'{c.name}/image'], c) for c in self.cameras])
        speed, accel = read_speed_accel(msgs['odometry'], msgs['acceleration'])
        command = msgs['navigation_command'].command
        if command not in [int(c) for c in Command]:
            raise ValueError(f'navigation_command.command: {command} is not a Command')
        return CameraObservation(self.history.push(image[None]), np.array([speed]),
                                 np.array([accel]), np.array([command], np.int64))

    def _on_observation(self, stamp: int, msgs: dict):
        if stamp == self.last_stamp_ns and self.last_plan is not None:
            self.sample_pub.publish(self.last_sample)   # a repeated state: the same plan
            self.plan_pub.publish(self.last_plan)
            return
        if self.last_stamp_ns is not None and stamp < self.last_stamp_ns:
            self.get_logger().info('observation older than the last one: a new episode')
            self.history.reset()
        try:
            obs = self._observation(msgs)
        except ValueError as exc:
            self.get_logger().error(f'observation at {stamp} ns rejected: {exc}')
            return
        with torch.inference_mode():
            self.model.eval()
            latent = self.model.encode(obs.frames)
            plan = self.model.plan(latent, *measurements_to_tensors(obs)).double().numpy()[0]
        if not np.all(np.isfinite(plan)):
            self.get_logger().warning(f'the student planned a non-finite waypoint at {stamp} ns')
        msg = WaypointPlan()
        msg.header.stamp, msg.header.frame_id = time_from_ns(stamp), BASE_LINK
        msg.waypoints = [Waypoint(t=float(t), x=float(x), y=float(y))
                         for t, (x, y) in zip(self.times, plan)]
        sample = StudentSample(header=msg.header, speed=float(obs.speed[0]),
                               acceleration=float(obs.accel[0]), command=int(obs.command[0]),
                               plan=msg)
        sample.latent = latent[0].float().numpy()
        self.last_stamp_ns, self.last_plan, self.last_sample = stamp, msg, sample
        self.observations += 1
        self.sample_pub.publish(sample)       # before the plan: the trainer holds it when the
        self.plan_pub.publish(msg)            # plan moves the controller (and the simulator)

    def _on_decoder_weights(self, msg: DecoderWeights):
        """Load the decoder (everything but the perception modules) the trainer sent, or refuse
        it naming why and drive on with the current one."""
        try:
            load_decoder_bytes(self.model, msg.data, msg.sha256, msg.student_config)
        except ValueError as exc:
            self.decoder_refusals += 1
            self.get_logger().error(
                f'decoder weights version {msg.version} ({len(msg.data)} bytes) refused, '
                'driving on with the weights loaded '
                + (f'before (version {self.decoder_version})' if self.decoder_version is not None
                   else f'from {self.settings.checkpoint}') + f': {exc}')
            return
        self.decoder_loads += 1
        self.decoder_version, self.decoder_sha256 = int(msg.version), msg.sha256
        self.get_logger().info(f'decoder weights version {msg.version} loaded '
                               f'({len(msg.data)} bytes, sha256 {msg.sha256[:12]})')
        self.loaded_pub.publish(String(data=msg.sha256))


def main(args=None):
    return run_node(StudentNode, args)
