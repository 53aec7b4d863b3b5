"""Simulator node: one ego-episode of a scene set, driven in lockstep by ControlCommand.

The node owns the simulation clock (the graph's one `/clock` source) and never advances it on
its own: it publishes the state of step t, waits for the command stamped with step t's time,
applies it with `Simulator.step` and publishes step t + 1. Step 0 goes out on `~/reset` (or at
start-up with `autostart`, once a controller publishes on `~/input/control`). A state whose
command has not come within `resend_s` (wall time) is published again with the same stamp, so a
message lost while the graph connects does not stall it; downstream nodes treat a repeated stamp
as a repeat. The episode ends with the log (`EpisodeStatus.done`), or at `max_episode_steps`;
infractions do not end it. `follow_log` puts the ego back on its logged state after every step
(the states behaviour cloning trains at: `opted graph --train bc`). `scene_index`,
`max_episode_steps` and `follow_log` may be set while the node runs (in process or through the
parameter services, as `opted graph` drives a worker group in another process): a new
`scene_index` stops the current episode and switches to that ego-episode of the scene set for
the next `~/reset` (`start_episode`).

Outputs per state (QoS reliable, volatile, depth 10: lockstep must not drop a step), all stamped
with the state's sim time:
`/clock`; `~/output/<camera>/image` (sensor_msgs/Image rgb8, frame `<camera>_optical`) and
`~/output/<camera>/camera_info` per camera; `~/output/odometry`, `~/output/acceleration`,
`~/output/steering` (vehicle_topics.py); `~/output/navigation_command`
(opted_interfaces/NavigationCommand, from the logged route 40 m ahead);
`~/output/scene_state` (opted_interfaces/SceneState, what Lambda needs); `~/output/episode_status`
(opted_interfaces/EpisodeStatus). Input `~/input/control` (opted_interfaces/ControlCommand).
Service `~/reset` (std_srvs/Trigger): restart the episode at step 0.

`mode`: `lockstep` (above) or `realtime`: the simulator steps on a wall timer every `sim.dt`
(10 Hz) whatever has arrived, with the latest finite command (before the first one: no
acceleration, the wheel kept); a step whose state's own command (stamped with its time) had not
arrived when the timer fired counts as missed (`missed_steps`), the deadline a real car's stack
must meet.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
from geometry_msgs.msg import AccelWithCovarianceStamped
from nav_msgs.msg import Odometry
from opted_interfaces.msg import (
    ControlCommand, EpisodeStatus, NavigationCommand, SceneState, SteeringReport,
)
from rcl_interfaces.msg import SetParametersResult
from rclpy.clock import Clock as RosClock, ClockType
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import CameraInfo, Image
from std_msgs.msg import Header
from std_srvs.srv import Trigger

from opted_common.ros.lifecycle import run_node
from opted_common.ros.params import declare_config
from opted_common.ros.sync import LOCKSTEP_QOS, stamp_ns
from opted_common.ros.vehicle_topics import vehicle_messages
from opted_sim.bank import pack_scenes
from opted_sim.dynamics import STEER
from opted_sim.metrics import AT_FAULT_COLLISIONS
from opted_sim.render.camera import CameraSpec, camera_info, check_rig
from opted_sim.render.rasterizer import Rasterizer
from opted_sim.ros.log_replay_source import scene_state_message
from opted_sim.scenes.model import Scene
from opted_sim.scenes.sources import load_scene_set
from opted_sim.simulator import SimConfig, Simulator
# The route planner's command lives with the student's observation; the simulator stands in for
# the route planner, so it computes it (see docs/graph.md).
from opted_sim.navigation import CommandConfig, navigation_command


@dataclass(frozen=True)
class SimNodeConfig:
    scenes: str = field(default='womd:test', metadata={
        'doc': 'scene set (opted_sim.scenes.sources), e.g. womd:test or gen:target:100:1000'})
    scene_index: int = field(default=0, metadata={'doc': 'ego-episode of the set to drive'})
    autostart: bool = field(default=True, metadata={
        'doc': 'publish step 0 once a controller publishes on ~/input/control (else: ~/reset)'})
    resend_s: float = field(default=1.0, metadata={
        'doc': 's of wall time without the command of the current step before its state is '
               'published again (same stamp); <= 0 never'})
    mode: str = field(default='lockstep', metadata={
        'doc': "lockstep: step on the command of the current state; realtime: step every "
               "sim.dt of wall time with the latest command, counting late commands as missed"})
    max_episode_steps: int = field(default=0, metadata={
        'doc': 'the episode is done at this step (short training episodes); 0: at the log end'})
    follow_log: bool = field(default=False, metadata={
        'doc': 'put the ego back on its logged state after every step (a command only moves '
               'time on): the states behaviour cloning collects at'})


MODES = ('lockstep', 'realtime')


def camera_info_message(spec: CameraSpec, stamp) -> CameraInfo:
    info = camera_info(spec)
    msg = CameraInfo(header=Header(stamp=stamp, frame_id=info.frame_id), width=info.width,
                     height=info.height, distortion_model=info.distortion_model)
    msg.d, msg.k, msg.r, msg.p = (list(map(float, a)) for a in (info.d, info.k, info.r, info.p))
    return msg


def image_message(frame: np.ndarray, stamp, frame_id: str) -> Image:
    """(H, W, 3) uint8 RGB -> sensor_msgs/Image rgb8."""
    height, width = frame.shape[:2]
    msg = Image(header=Header(stamp=stamp, frame_id=frame_id), height=height, width=width,
                encoding='rgb8', is_bigendian=0, step=3 * width)
    msg.data = np.ascontiguousarray(frame, np.uint8).tobytes()
    return msg


class SimNode(Node):
    def __init__(self, cameras: Sequence[CameraSpec] | None = None,
                 scenes: Sequence[Scene] | None = None, **kwargs):
        """cameras / scenes: given in process instead of the `camera.*` / `scenes` parameters."""
        super().__init__('sim', **kwargs)
        self.settings = declare_config(self, SimNodeConfig)
        if self.settings.mode not in MODES:
            raise ValueError(f"mode: '{self.settings.mode}', expected one of {MODES}")
        self.cameras = list(cameras) if cameras is not None else [
            declare_config(self, CameraSpec, 'camera.')]
        check_rig(self.cameras)
        sim_config = declare_config(self, SimConfig, 'sim.')
        self.command_config = declare_config(self, CommandConfig, 'command.')
        scenes = list(scenes) if scenes is not None else load_scene_set(self.settings.scenes)
        if not 0 <= self.settings.scene_index < len(scenes):
            raise ValueError(f'scene_index: {self.settings.scene_index} outside the '
                             f'{len(scenes)} scenes of {self.settings.scenes}')
        self.scenes = scenes
        self.sim_config = sim_config
        self.follow_log = self.settings.follow_log
        self.max_episode_steps = self.settings.max_episode_steps
        self._load_scene(self.settings.scene_index)

        self.clock_pub = self.create_publisher(Clock, '/clock', LOCKSTEP_QOS)
        self.image_pubs = [self.create_publisher(Image, f'~/output/{c.name}/image', LOCKSTEP_QOS)
                           for c in self.cameras]
        self.info_pubs = [self.create_publisher(CameraInfo, f'~/output/{c.name}/camera_info',
                                                LOCKSTEP_QOS) for c in self.cameras]
        self.odom_pub = self.create_publisher(Odometry, '~/output/odometry', LOCKSTEP_QOS)
        self.accel_pub = self.create_publisher(AccelWithCovarianceStamped, '~/output/acceleration',
                                               LOCKSTEP_QOS)
        self.steer_pub = self.create_publisher(SteeringReport, '~/output/steering', LOCKSTEP_QOS)
        self.command_pub = self.create_publisher(NavigationCommand, '~/output/navigation_command',
                                                 LOCKSTEP_QOS)
        self.state_pub = self.create_publisher(SceneState, '~/output/scene_state', LOCKSTEP_QOS)
        self.status_pub = self.create_publisher(EpisodeStatus, '~/output/episode_status',
                                                LOCKSTEP_QOS)
        self.control_sub = self.create_subscription(ControlCommand, '~/input/control',
                                                    self._on_control, LOCKSTEP_QOS)
        self.create_service(Trigger, '~/reset', self._on_reset)
        self.step_stamp_ns: int | None = None     # stamp of the published state awaiting control
        self.done = False
        self.commands_applied = 0
        self._outbox: list = []
        self._published_at = 0.0
        self.realtime = self.settings.mode == 'realtime'
        self.stop_at_step: int | None = None      # in process: take no command from this step
        self.missed_steps = 0
        self._latest_command: tuple[float, float] | None = None
        self._command_in_time = False
        self._tick = None
        if self.realtime:
            # Wall time, whatever the node's clock: the deadline is the real one.
            self._tick = self.create_timer(sim_config.dt, self._realtime_step,
                                           clock=RosClock(clock_type=ClockType.STEADY_TIME))
        elif self.settings.resend_s > 0.0:
            self.create_timer(self.settings.resend_s / 2.0, self._resend_if_stalled)
        self._autostart = self.create_timer(0.05, self._try_autostart) \
            if self.settings.autostart else None
        self.add_on_set_parameters_callback(self._on_parameters)
        self.get_logger().info(
            f'{self.bank.scene_ids[0]}: {int(self.bank.num_steps[0])} steps, cameras '
            f'{[c.name for c in self.cameras]}, {self.settings.mode}, waiting to '
            f'{"start" if self.settings.autostart else "be reset"}')

    # ------------------------------------------------------------------------------ episode
    def _load_scene(self, index: int) -> None:
        self.scene_index = index
        self.scene = self.scenes[index]
        self.bank = pack_scenes([self.scene])
        self.sim = Simulator(self.bank, 1, self.sim_config)
        self.renderer = Rasterizer([self.scene])

    def _on_parameters(self, params) -> SetParametersResult:
        """The episode settings that may change while the node runs (checked, then applied)."""
        for p in params:
            if p.name == 'scene_index' and not 0 <= p.value < len(self.scenes):
                return SetParametersResult(successful=False, reason=(
                    f'scene_index: {p.value} outside the {len(self.scenes)} scenes'))
            if p.name == 'max_episode_steps' and p.value < 0:
                return SetParametersResult(successful=False,
                                           reason='max_episode_steps: must be >= 0')
        for p in params:
            if p.name == 'scene_index':
                self.pause()
                if p.value != self.scene_index:
                    self._load_scene(p.value)
            elif p.name == 'max_episode_steps':
                self.max_episode_steps = p.value
            elif p.name == 'follow_log':
                self.follow_log = p.value
        return SetParametersResult(successful=True)

    def start_episode(self) -> None:
        """Reset to the log's first state and publish it (step 0)."""
        self.sim.reset(np.array([0]))
        self.done = False
        self.commands_applied = 0
        self.missed_steps = 0
        self._latest_command, self._command_in_time = None, False
        self.get_logger().info(f'{self.bank.scene_ids[0]}: episode started')
        self._publish_state()
        if self._tick is not None:
            self._tick.reset()                 # step 0 gets a full period

    def pause(self) -> None:
        """Take no further command: the episode stays at its current state (until a reset)."""
        self.step_stamp_ns = None

    def _try_autostart(self):
        if self.count_publishers(self.control_sub.topic_name) > 0:
            self._autostart.cancel()
            self.start_episode()

    def _on_reset(self, request, response):
        if self._autostart is not None:
            self._autostart.cancel()
        self.start_episode()
        response.success = True
        response.message = f'{self.bank.scene_ids[0]} restarted at step 0'
        return response

    def _on_control(self, msg: ControlCommand):
        if self.realtime:
            self._on_control_realtime(msg)
            return
        stamp = stamp_ns(msg.header.stamp)
        if self.step_stamp_ns is None or self.done or stamp != self.step_stamp_ns:
            # Not the command of the state awaiting one: a repeat, or for an older state.
            self.get_logger().debug(f'ignored a command stamped {stamp} ns')
            return
        if not (math.isfinite(msg.acceleration) and math.isfinite(msg.steering_angle)):
            self.get_logger().error(
                f'command for step {int(self.sim.state.t[0])} is not finite (acceleration '
                f'{msg.acceleration}, steering_angle {msg.steering_angle}): not applied')
            return
        self._advance((msg.acceleration, msg.steering_angle))

    def _advance(self, action) -> None:
        """Apply one command and publish the next state."""
        self.sim.step(np.array([action], np.float64))
        if self.follow_log:
            # As opted.collect does for BC: the next state is the logged one.
            scene = self.sim.state.scene
            t = np.minimum(self.sim.state.t, self.bank.num_steps[scene] - 1)
            self.sim.set_ego_state(np.array([0]), scene, t, self.sim.log_ego_state(scene, t),
                                   reset_episode=False)
        self.commands_applied += 1
        self._publish_state()

    def _on_control_realtime(self, msg: ControlCommand):
        if not (math.isfinite(msg.acceleration) and math.isfinite(msg.steering_angle)):
            self.get_logger().error(f'command stamped {stamp_ns(msg.header.stamp)} ns is not '
                                    'finite: not used')
            return
        self._latest_command = (msg.acceleration, msg.steering_angle)
        if self.step_stamp_ns is not None and stamp_ns(msg.header.stamp) == self.step_stamp_ns:
            self._command_in_time = True

    def _realtime_step(self):
        if self.step_stamp_ns is None or self.done:
            return
        if not self._command_in_time:
            self.missed_steps += 1
        if self._latest_command is None:
            action = (0.0, float(self.sim.state.ego[0, STEER]))   # none yet: keep the wheel
        else:
            action = self._latest_command
        self._command_in_time = False
        self._advance(action)

    # ------------------------------------------------------------------------------ outputs
    def _publish_state(self):
        """Publish the simulator's current state; it then waits for its command."""
        sim, step = self.sim, int(self.sim.state.t[0])
        state = scene_state_message(sim, 0)
        header = state.header
        ego = sim.state.ego[0]
        m = sim.measurements
        self.done = step >= int(self.bank.num_steps[0]) - 1 or (
            self.max_episode_steps > 0 and step >= self.max_episode_steps)
        collision = int(m.collision[0])
        status = EpisodeStatus(header=header, scene_id=state.scene_id, step=step,
                               collision=collision,
                               at_fault=collision in [int(k) for k in AT_FAULT_COLLISIONS],
                               offroad=bool(m.offroad[0]), done=self.done)
        odom, accel, steer = vehicle_messages(header, ego, sim.vehicle.wheelbase)
        command = NavigationCommand(header=header, command=int(navigation_command(
            self.bank, sim.state.scene, sim.state.ego, self.command_config)[0]))
        frames = self.renderer.render(self.bank, sim.state.scene, sim.state.t, sim.state.ego,
                                      self.cameras)[0]
        outbox = [(self.clock_pub, Clock(clock=header.stamp)), (self.state_pub, state),
                  (self.status_pub, status), (self.odom_pub, odom), (self.accel_pub, accel),
                  (self.steer_pub, steer), (self.command_pub, command)]
        for spec, frame, image_pub, info_pub in zip(self.cameras, frames, self.image_pubs,
                                                    self.info_pubs):
            outbox.append((info_pub, camera_info_message(spec, header.stamp)))
            outbox.append((image_pub, image_message(frame, header.stamp, f'{spec.name}_optical')))
        stop = self.done or (self.stop_at_step is not None and step >= self.stop_at_step)
        self.step_stamp_ns = None if stop else stamp_ns(header.stamp)
        self._outbox = outbox
        self._send()
        if self.done:
            self.get_logger().info(f'{state.scene_id}: the log ends at step {step}, episode done '
                                   f'({self.commands_applied} commands applied'
                                   + (f', {self.missed_steps} steps missed their command)'
                                      if self.realtime else ')'))

    def _send(self):
        for publisher, msg in self._outbox:
            publisher.publish(msg)
        self._published_at = time.monotonic()

    def _resend_if_stalled(self):
        if self.step_stamp_ns is not None and \
                time.monotonic() - self._published_at >= self.settings.resend_s:
            self.get_logger().info(f'no command for step {int(self.sim.state.t[0])} within '
                                   f'{self.settings.resend_s} s: publishing it again')
            self._send()


def main(args=None):
    return run_node(SimNode, args)
