"""Batched plan tracking for the simulator: one MPC solve per env per step, warm starts kept per
env, and the safe command (brake, keep the wheel) for a plan the controller refuses.

What every waypoint policy that drives the render-free simulator needs between its plan and the
next `Simulator.step`: the camera students (`opted_student.driver`) and the vectorized waypoint
student (`opted_student.vector_waypoint`) drive through the same code.
"""
from __future__ import annotations

import numpy as np

from opted_control.mpc import MPCConfig, PlanError, TrackingMPC
from opted_sim.simulator import Simulator


class PlanTracker:
    def __init__(self, mpc_config: MPCConfig = MPCConfig()):
        self.mpc_config = mpc_config
        self.mpc: TrackingMPC | None = None     # built on first use, for the sim's vehicle
        self._warm: list = []
        self.fallbacks = 0      # solves that ended in the controller's fallback status
        self.rejected = 0       # plans the controller refused (non-finite, too far, too fast)

    def reset(self, batch: int):
        """A new episode in every env: the warm starts go."""
        self._warm = [None] * batch

    def commands(self, sim: Simulator, times: np.ndarray, plans: np.ndarray) -> np.ndarray:
        """(N, 2) (accel, steer) commands that track (N, K, 2) plans at `times` (s), each in
        base_link at the env's current state."""
        if self.mpc is None:
            self.mpc = TrackingMPC(self.mpc_config, sim.config.vehicle)
        if len(self._warm) != sim.num_envs:
            self._warm = [None] * sim.num_envs
        st = sim.state
        actions = np.zeros((sim.num_envs, 2))
        for i in range(sim.num_envs):
            # The plan is in base_link at the current state: there the ego sits at the origin.
            local = np.array([0.0, 0.0, 0.0, st.ego[i, 3], st.ego[i, 4], st.ego[i, 5]])
            try:
                result = self.mpc.solve(times, plans[i], local, self._warm[i])
            except PlanError:
                self.rejected += 1
                self._warm[i] = None
                actions[i] = self.mpc.safe_command(st.ego[i, 5])
                continue
            self._warm[i] = result.next_warm_start
            self.fallbacks += int(result.status != 0)
            actions[i] = (result.accel, result.steer)
        return actions
