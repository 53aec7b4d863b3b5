"""Smoke graph: a clock + scene-state source, the teacher label server and a labelling client.

It checks that the workspace's nodes exchange the project's custom messages and call its custom
service on one deterministic executor, driven by simulated time. The source drives a straight
road at constant speed; it is the stand-in for the simulator node until that node exists.
"""
from __future__ import annotations

import argparse
from dataclasses import dataclass

import rclpy
from builtin_interfaces.msg import Time
from opted_interfaces.msg import SceneState
from opted_interfaces.srv import LabelState
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock

from opted_teacher.ros.label_server import LabelServer

DT_S = 0.1
STUDENT_TIMES_S = tuple(0.5 * (k + 1) for k in range(8))


def _stamp(step: int) -> Time:
    nanos = step * int(DT_S * 1e9)
    return Time(sec=nanos // 1_000_000_000, nanosec=nanos % 1_000_000_000)


class StraightRoadSource(Node):
    """Publishes /clock and `~/output/scene_state` for an ego driving along +x at constant speed."""

    def __init__(self, speed: float):
        super().__init__('scene_source')
        self.speed = speed
        self.step = 0
        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        self.clock_pub = self.create_publisher(Clock, '/clock', qos)
        self.state_pub = self.create_publisher(SceneState, '~/output/scene_state', qos)

    def publish_step(self):
        stamp = _stamp(self.step)
        self.clock_pub.publish(Clock(clock=stamp))
        msg = SceneState(scene_id='smoke#straight', step=self.step)
        msg.header.stamp, msg.header.frame_id = stamp, 'map'
        msg.ego.x, msg.ego.speed = self.speed * DT_S * self.step, self.speed
        msg.ego.length, msg.ego.width, msg.ego.rear_overhang = 4.8, 2.0, 1.0
        self.state_pub.publish(msg)
        self.step += 1


@dataclass
class Labelled:
    step: int
    status: int
    last_waypoint: tuple[float, float]


class LabelClient(Node):
    """Sends every received scene state to the label service and keeps the answers."""

    def __init__(self, state_topic: str, service: str):
        super().__init__('label_client')
        self.client = self.create_client(LabelState, service)
        self.create_subscription(SceneState, state_topic, self._on_state, 10)
        self.results: list[Labelled] = []

    def _on_state(self, msg: SceneState):
        request = LabelState.Request(state=msg, waypoint_times=list(STUDENT_TIMES_S))
        future = self.client.call_async(request)
        future.add_done_callback(lambda f, step=msg.step: self._on_label(step, f.result()))

    def _on_label(self, step: int, response: LabelState.Response):
        last = response.plan.waypoints[-1] if response.plan.waypoints else None
        self.results.append(Labelled(step, response.status, (last.x, last.y) if last else (0.0, 0.0)))


def run(steps: int, speed: float) -> list[Labelled]:
    rclpy.init()
    try:
        source, server = StraightRoadSource(speed), LabelServer()
        client = LabelClient('/scene_source/output/scene_state', '/teacher/label_state')
        executor = SingleThreadedExecutor()
        for node in (source, server, client):
            executor.add_node(node)
        if not client.client.wait_for_service(timeout_sec=10.0):
            raise RuntimeError('label service /teacher/label_state did not appear within 10 s')
        for _ in range(200):
            if source.state_pub.get_subscription_count() > 0:
                break
            executor.spin_once(timeout_sec=0.05)
        for _ in range(steps):
            source.publish_step()
            for _ in range(4):
                executor.spin_once(timeout_sec=0.05)
        deadline = 200
        while len(client.results) < steps and deadline:
            executor.spin_once(timeout_sec=0.05)
            deadline -= 1
        return client.results
    finally:
        rclpy.try_shutdown()


def main(argv=None):
    parser = argparse.ArgumentParser(prog='opted demo', description=__doc__.splitlines()[0])
    parser.add_argument('--steps', type=int, default=50, help='scene states to publish (10 Hz)')
    parser.add_argument('--speed', type=float, default=10.0, help='ego speed, m/s')
    args = parser.parse_args(argv)
    results = run(args.steps, args.speed)
    for r in results[:3] + results[-1:]:
        print(f'step {r.step:3d}: status {r.status}, waypoint at {STUDENT_TIMES_S[-1]} s = '
              f'({r.last_waypoint[0]:.2f}, {r.last_waypoint[1]:.2f}) m in base_link')
    ok = sum(r.status == LabelState.Response.STATUS_OK for r in results)
    print(f'smoke graph: {len(results)}/{args.steps} states labelled, {ok} ok')
    return 0 if ok == args.steps else 1
