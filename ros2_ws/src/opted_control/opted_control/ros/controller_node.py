"""Controller node: a waypoint plan + the vehicle state -> ControlCommand, by TrackingMPC.

Inputs (QoS reliable, volatile, depth 10): `~/input/plan` (opted_interfaces/WaypointPlan, frame
`base_link` at its stamp), and the vehicle state at each sim time (vehicle_topics.py), paired
by stamp: `~/input/odometry`, `~/input/acceleration`, `~/input/steering`. Output
`~/output/control` (opted_interfaces/ControlCommand), stamped with the vehicle state it starts
from.

A plan is tracked from the newest vehicle state, expressed in base_link at the plan's stamp
(so the controller needs the state at that stamp too; the plan waits for it). In lockstep both
are the same state. A plan the MPC refuses (`PlanError`: non-finite, not increasing in time, too
far, too fast) or one not in `base_link` gets the safe command (brake, keep the wheel) with
STATUS_REJECTED and a logged reason; a failed solve gives the MPC's own fallback with
STATUS_FALLBACK. A plan stamped like the last one is a repeat and gets the last command again;
one stamped before it starts a new episode (cold MPC start).
"""
from __future__ import annotations

from collections import OrderedDict

import numpy as np
from geometry_msgs.msg import AccelWithCovarianceStamped
from nav_msgs.msg import Odometry
from opted_interfaces.msg import ControlCommand, SteeringReport, WaypointPlan
from rclpy.node import Node

from opted_common.ros.lifecycle import run_node
from opted_common.ros.params import declare_config
from opted_common.ros.sync import LOCKSTEP_QOS, StampSync, stamp_ns, time_from_ns
from opted_common.ros.vehicle_topics import BASE_LINK, read_vehicle_state
from opted_control.mpc import ControlStatus, MPCConfig, PlanError, TrackingMPC, to_plan_frame
from opted_sim.dynamics import STEER, VehicleParams

# Vehicle states kept for plans still to come (10 s at 10 Hz).
_STATE_HISTORY = 100


class ControllerNode(Node):
    def __init__(self, **kwargs):
        super().__init__('controller', **kwargs)
        self.mpc = TrackingMPC(declare_config(self, MPCConfig, 'mpc.'),
                               declare_config(self, VehicleParams, 'vehicle.'))
        self.states: OrderedDict[int, np.ndarray] = OrderedDict()   # stamp ns -> (6,) in map
        self.sync = StampSync(('odometry', 'acceleration', 'steering'), self._on_vehicle_state)
        self.create_subscription(Odometry, '~/input/odometry', self.sync.callback('odometry'),
                                 LOCKSTEP_QOS)
        self.create_subscription(AccelWithCovarianceStamped, '~/input/acceleration',
                                 self.sync.callback('acceleration'), LOCKSTEP_QOS)
        self.create_subscription(SteeringReport, '~/input/steering',
                                 self.sync.callback('steering'), LOCKSTEP_QOS)
        self.create_subscription(WaypointPlan, '~/input/plan', self._on_plan, LOCKSTEP_QOS)
        self.command_pub = self.create_publisher(ControlCommand, '~/output/control',
                                                 LOCKSTEP_QOS)
        self.pending: WaypointPlan | None = None
        self.last_plan_ns: int | None = None
        self.last_command: ControlCommand | None = None
        self._warm = None
        self.counts = {status: 0 for status in ControlStatus}
        self.get_logger().info(f'MPC {self.mpc.config.solver}, {self.mpc.config.model} model')

    def _on_vehicle_state(self, stamp: int, msgs: dict):
        try:
            state = read_vehicle_state(msgs['odometry'], msgs['acceleration'], msgs['steering'])
        except ValueError as exc:
            self.get_logger().error(f'vehicle state at {stamp} ns rejected: {exc}')
            return
        if self.states and stamp < next(reversed(self.states)):
            self.states.clear()                       # the clock went back: a new episode
        self.states[stamp] = state
        while len(self.states) > _STATE_HISTORY:
            self.states.popitem(last=False)
        self._try_control()

    def _on_plan(self, msg: WaypointPlan):
        self.pending = msg
        self._try_control()

    def _try_control(self):
        plan = self.pending
        if plan is None:
            return
        stamp = stamp_ns(plan.header.stamp)
        if stamp == self.last_plan_ns and self.last_command is not None:
            self.pending = None
            self.command_pub.publish(self.last_command)     # a repeated plan
            return
        if stamp not in self.states:
            if self.states and stamp < next(iter(self.states)):
                self.pending = None
                self._reject(plan, stamp, next(reversed(self.states)),
                             'no vehicle state at the plan stamp (older than the history kept)')
            return                                           # its state is still to come
        self.pending = None
        if self.last_plan_ns is not None and stamp < self.last_plan_ns:
            self._warm = None                                # a new episode starts cold
        now = next(reversed(self.states))
        if plan.header.frame_id != BASE_LINK:
            self._reject(plan, stamp, now, f"header.frame_id: expected '{BASE_LINK}', got "
                                           f"'{plan.header.frame_id}'")
            return
        times = np.array([w.t for w in plan.waypoints], np.float64)
        xy = np.array([[w.x, w.y] for w in plan.waypoints], np.float64).reshape(-1, 2)
        local = to_plan_frame(self.states[now], self.states[stamp][:3])
        try:
            result = self.mpc.solve(times, xy, local, self._warm, (now - stamp) * 1e-9)
        except PlanError as exc:
            self._reject(plan, stamp, now, str(exc))
            return
        self._warm = result.next_warm_start
        self._send(stamp, now, result.accel, result.steer, result.status)

    def _reject(self, plan: WaypointPlan, stamp: int, now: int, reason: str):
        self.get_logger().warning(f'plan at {stamp} ns rejected: {reason}')
        self._warm = None
        accel, steer = self.mpc.safe_command(self.states[now][STEER])
        self._send(stamp, now, accel, steer, ControlStatus.REJECTED)

    def _send(self, plan_ns: int, now: int, accel: float, steer: float, status: ControlStatus):
        msg = ControlCommand(acceleration=float(accel), steering_angle=float(steer),
                             status=int(status))
        msg.header.stamp, msg.header.frame_id = time_from_ns(now), BASE_LINK
        self.last_plan_ns, self.last_command = plan_ns, msg
        self.counts[status] += 1
        self.command_pub.publish(msg)


def main(args=None):
    return run_node(ControllerNode, args)
