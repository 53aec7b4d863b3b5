"""Log-replay scene source: publishes /clock and the synchronised scene state of a logged scene.

The stand-in for the full simulator node: the ego follows its log. Topics (QoS reliable,
volatile, depth 10): `/clock` (rosgraph_msgs/Clock, the one sim-time source), `~/output/scene_state`
(opted_interfaces/SceneState, frame `map`), `~/output/odometry` (nav_msgs/Odometry, `map` ->
`base_link`).
"""
from __future__ import annotations

import math

import numpy as np
from builtin_interfaces.msg import Time
from nav_msgs.msg import Odometry
from opted_interfaces.msg import AgentState, SceneState
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock

from opted_sim.simulator import Simulator


def sim_time(step: int, dt: float) -> Time:
    nanos = int(round(step * dt * 1e9))
    return Time(sec=nanos // 1_000_000_000, nanosec=nanos % 1_000_000_000)


def scene_state_message(sim: Simulator, env: int) -> SceneState:
    """SceneState of env `env` of a simulator (ego from its state, agents from the bank log)."""
    bank, st = sim.bank, sim.state
    scene, t = int(st.scene[env]), int(st.t[env])
    msg = SceneState(scene_id=bank.scene_ids[scene], step=t)
    msg.header.stamp, msg.header.frame_id = sim_time(t, sim.config.dt), 'map'
    x, y, yaw, speed, accel, steer = st.ego[env]
    ego_agent = bank.ego_agent[scene]
    msg.ego.x, msg.ego.y, msg.ego.yaw = float(x), float(y), float(yaw)
    msg.ego.speed, msg.ego.acceleration, msg.ego.steering_angle = map(float, (speed, accel, steer))
    length, width = bank.agent_size[ego_agent]
    msg.ego.length, msg.ego.width = float(length), float(width)
    msg.ego.rear_overhang = float(0.5 * length - sim.vehicle.rear_axle_offset)
    lo, hi = bank.agent_offset[scene], bank.agent_offset[scene + 1]
    for j in range(lo, hi):
        if j == ego_agent:
            continue
        valid = bool(bank.agent_valid[j, t])
        agent = AgentState(id=int(j - lo), type=int(bank.agent_type[j]), valid=valid)
        if valid:
            agent.x, agent.y = map(float, bank.agent_xy[j, t])
            agent.yaw = float(bank.agent_yaw[j, t])
            agent.vx, agent.vy = map(float, bank.agent_vel[j, t])
            agent.length, agent.width = map(float, bank.agent_size[j])
        msg.agents.append(agent)
    return msg


class LogReplaySource(Node):
    def __init__(self, sim: Simulator, scene: int, **kwargs):
        super().__init__('scene_source', **kwargs)
        self.sim, self.scene = sim, scene
        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        self.clock_pub = self.create_publisher(Clock, '/clock', qos)
        self.state_pub = self.create_publisher(SceneState, '~/output/scene_state', qos)
        self.odom_pub = self.create_publisher(Odometry, '~/output/odometry', qos)

    def publish_step(self, step: int):
        steps = np.array([step])
        self.sim.set_ego_state(np.array([0]), np.array([self.scene]), steps,
                               self.sim.log_ego_state(np.array([self.scene]), steps))
        msg = scene_state_message(self.sim, 0)
        self.clock_pub.publish(Clock(clock=msg.header.stamp))
        odom = Odometry()
        odom.header, odom.child_frame_id = msg.header, 'base_link'
        odom.pose.pose.position.x, odom.pose.pose.position.y = msg.ego.x, msg.ego.y
        odom.pose.pose.orientation.z = math.sin(0.5 * msg.ego.yaw)
        odom.pose.pose.orientation.w = math.cos(0.5 * msg.ego.yaw)
        odom.twist.twist.linear.x = msg.ego.speed
        self.odom_pub.publish(odom)
        self.state_pub.publish(msg)
        return msg
