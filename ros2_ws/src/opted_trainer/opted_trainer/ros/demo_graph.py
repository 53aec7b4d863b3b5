"""`scripts/opted demo`: the teacher labelling graph on a shipped real scene.

Nodes on one deterministic executor: a log-replay scene source (the simulator stand-in: /clock,
SceneState, Odometry), the teacher label server answering LabelState with Lambda (the shipped
teacher checkpoint driving 4 s from each state in the render-free simulator), and a student-side
client that requests labels at LTFv6's 8 waypoint times for every state it receives. It prints
the teacher's plans against what the human did next.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import rclpy
from opted_interfaces.msg import SceneState
from opted_interfaces.srv import LabelState
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node

from opted_common.ros import network
from opted_sim.bank import pack_scenes
from opted_sim.ros.log_replay_source import LogReplaySource
from opted_sim.scenes.sources import REPO, WOMD_DIR
from opted_sim.scenes.womd import load_womd_file
from opted_sim.simulator import Simulator
from opted_teacher.lambda_labeller import TeacherLabeller, lambda_from_checkpoint
from opted_teacher.ros.label_server import LabelServer

STUDENT_TIMES_S = [0.5 * (k + 1) for k in range(8)]
DEFAULT_SCENE = 'tfrecord-00000-of-01000_222.json.gz'   # held-out split, with an SDC
DEFAULT_TEACHER = REPO / 'checkpoints' / 'teacher-attention' / 'teacher.pt'


class LabelClient(Node):
    """Asks for a label of every SceneState it receives, at the student's waypoint `times` (s)."""

    def __init__(self, state_topic: str, service: str, times=STUDENT_TIMES_S, **kwargs):
        super().__init__('student_labels', **kwargs)
        self.times = [float(t) for t in times]
        self.client = self.create_client(LabelState, service)
        self.create_subscription(SceneState, state_topic, self._on_state, 10)
        self.answers: dict[int, LabelState.Response] = {}

    def _on_state(self, msg: SceneState):
        future = self.client.call_async(LabelState.Request(state=msg, waypoint_times=self.times))
        future.add_done_callback(lambda f, step=msg.step: self.answers.__setitem__(step, f.result()))


def _spin_until(executor, done, budget=400):
    while not done() and budget:
        executor.spin_once(timeout_sec=0.05)
        budget -= 1
    return done()


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog='opted demo', description=__doc__.splitlines()[0])
    parser.add_argument('--scene', default=DEFAULT_SCENE, help=f'file in {WOMD_DIR}')
    parser.add_argument('--teacher', type=Path, default=DEFAULT_TEACHER, help='teacher.pt')
    parser.add_argument('--steps', type=int, default=40, help='states to label (10 Hz)')
    network.add_arguments(parser)
    args = parser.parse_args(argv)
    net = network.from_arguments(args)
    scenes = load_womd_file(WOMD_DIR / args.scene)
    bank = pack_scenes(scenes)
    teacher = lambda_from_checkpoint(args.teacher, bank, 40)
    config = teacher.base.config             # the source observes as the teacher was trained
    labeller = TeacherLabeller(teacher)
    last = int(bank.num_steps[0]) - 41            # 4 s of log must remain after each state
    steps = min(args.steps, last + 1)
    network.init(net)
    try:
        source = LogReplaySource(Simulator(bank, 1, config), scene=0)
        server = LabelServer(labeller)
        client = LabelClient('/scene_source/output/scene_state', '/teacher/label_state')
        executor = SingleThreadedExecutor()
        for node in (source, server, client):
            executor.add_node(node)
        if not client.client.wait_for_service(timeout_sec=10.0) or not _spin_until(
                executor, lambda: source.state_pub.get_subscription_count() > 0):
            raise RuntimeError('the demo graph did not connect')
        for step in range(steps):
            source.publish_step(step)
            _spin_until(executor, lambda s=step: s in client.answers)
    finally:
        rclpy.try_shutdown()
    print(f'scene {bank.scene_ids[0]}: {steps} states labelled by {args.teacher.name} over ROS')
    j = bank.ego_agent[0]
    errors = []
    for step in sorted(client.answers):
        answer = client.answers[step]
        if answer.status != LabelState.Response.STATUS_OK:
            print(f'  step {step}: status {answer.status}: {answer.message}')
            continue
        plan = np.array([[w.x, w.y] for w in answer.plan.waypoints])
        ego = source.sim.log_ego_state(np.array([0]), np.array([step]))[0]
        future = bank.agent_xy[j, [step + int(round(10 * t)) for t in STUDENT_TIMES_S]]
        yaw_f = bank.agent_yaw[j, [step + int(round(10 * t)) for t in STUDENT_TIMES_S]]
        rear = future - source.sim.vehicle.rear_axle_offset * np.stack([np.cos(yaw_f),
                                                                        np.sin(yaw_f)], 1)
        c, s = np.cos(ego[2]), np.sin(ego[2])
        d = rear - ego[:2]
        human = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], 1)
        errors.append(np.linalg.norm(plan - human, axis=1).mean())
        if step % 10 == 0:
            print(f'  t = {step / 10:4.1f} s  teacher 4 s ahead ({plan[-1, 0]:6.2f}, '
                  f'{plan[-1, 1]:5.2f}) m, human ({human[-1, 0]:6.2f}, {human[-1, 1]:5.2f}) m, '
                  f'accel {answer.action.acceleration_mean:+.2f} m/s^2')
    print(f'{len(errors)}/{steps} labels ok; mean distance teacher plan vs human future '
          f'{np.mean(errors):.2f} m')
    return 0 if len(errors) == steps else 1
