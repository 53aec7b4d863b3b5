"""A teacher driven the way a waypoint student is: Lambda plan -> MPC tracking controller.

Section IV-A of the paper compares the teacher's labels executed through the downstream
controller with the teacher driving on its native actions. `PlanFollowingTeacher` re-plans every
step: Lambda produces the teacher's plan at the student's waypoint times from the current state
(in base_link), and the MPC turns it into the next command. It has the same `act(sim)` interface
as every vectorized policy, so `closed_loop.drive` scores it like any other.
"""
from __future__ import annotations

import numpy as np

from opted_control.mpc import MPCConfig, TrackingMPC
from opted_sim.simulator import Simulator
from opted_teacher.lambda_labeller import Lambda

STUDENT_TIMES_S = 0.5 * np.arange(1, 9)       # LTFv6's 8 waypoints at 0.5 s


class PlanFollowingTeacher:
    def __init__(self, labeller: Lambda, mpc_config: MPCConfig = MPCConfig(),
                 times: np.ndarray = STUDENT_TIMES_S):
        self.labeller, self.times = labeller, np.asarray(times, np.float64)
        self.mpc = TrackingMPC(mpc_config, labeller.base.vehicle)
        self.fallbacks = 0
        self._warm: list = []

    def reset(self, batch: int):
        self._warm = [None] * batch

    def act(self, sim: Simulator):
        st = sim.state
        labels = self.labeller.label(st.scene, st.t, st.ego, self.times)
        if len(self._warm) != sim.num_envs:
            self.reset(sim.num_envs)
        actions = np.zeros((sim.num_envs, 2))
        for i in range(sim.num_envs):
            # The plan is in base_link at the current state: there the ego sits at the origin.
            local = np.array([0.0, 0.0, 0.0, st.ego[i, 3], st.ego[i, 4], st.ego[i, 5]])
            valid = labels.valid[i]
            if valid.sum() < 2:
                actions[i] = labels.action_mean[i]      # too close to the log's end to plan
                continue
            result = self.mpc.solve(self.times[valid], labels.waypoints[i][valid], local,
                                    self._warm[i])
            self._warm[i] = result.next_warm_start
            self.fallbacks += int(result.status != 0)
            actions[i] = (result.accel, result.steer)
        return actions, np.zeros_like(actions)
