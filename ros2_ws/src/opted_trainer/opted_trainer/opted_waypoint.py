"""OPTED for the vectorized waypoint student (paper Section IV-B, Table III): the student plans
from the vectorized observation and the MPC tracks its plan in the render-free simulator; at every
visited state Lambda (the frozen teacher driven K steps in a fork of the simulator at that state)
labels the waypoints at the student's times in `base_link`; a FIFO buffer of recent episodes; all
parameters are updated with the weighted L1 of Eq. (3), alpha_k = `horizon_weights` (the
waypoints the MPC consumes weigh more) times the label's validity.

It is the camera loop of `opted.py` without the renderer: the same Lambda, buffer, loss weights
and controller, so Table III's waypoint rows isolate what the output representation costs.
"""
from __future__ import annotations

import time

import numpy as np
import torch

from opted_sim.bank import SceneBank
from opted_control.mpc import MPCConfig
from opted_sim.simulator import SimConfig, Simulator
from opted_student.models import weighted_l1
from opted_student.vector_waypoint import VectorWaypointDriver, VectorWaypointStudent
from opted_trainer.opted import OptedConfig, fill_invalid, horizon_weights
from opted_trainer.opted_action import OBS_KEYS, VectorOptedLoop

FIELDS = tuple('obs.' + k for k in OBS_KEYS) + ('target', 'valid')


class WaypointOptedTrainer(VectorOptedLoop):
    def __init__(self, student: VectorWaypointStudent, labeller, bank: SceneBank,
                 config: OptedConfig, sim_config: SimConfig, mpc_config: MPCConfig = MPCConfig()):
        """labeller: an `opted_teacher.lambda_labeller.Lambda` over the same bank."""
        if config.method != 'opted':
            raise ValueError(f"WaypointOptedTrainer: OptedConfig.method must be 'opted', got "
                             f"'{config.method}'")
        super().__init__(student, bank, config, sim_config, FIELDS)
        self.labeller = labeller
        self.driver = VectorWaypointDriver(student, mpc_config)
        self.alpha = torch.as_tensor(horizon_weights(student.config.times, config.consumed_s,
                                                     config.consumed_weight), dtype=torch.float32)

    def collect(self, rows: np.ndarray) -> tuple[list[dict], dict]:
        bank, times = self.bank, self.driver.times
        sim = Simulator(bank, len(rows), self.sim_config)
        sim.reset(rows)
        self.driver.reset(len(rows))
        parts: list[list[dict]] = [[] for _ in rows]
        label_s, started = 0.0, time.perf_counter()
        for _ in range(int(bank.num_steps[rows].max()) - 1):
            st = sim.state
            live = np.nonzero(st.t < bank.num_steps[st.scene] - 1)[0]
            plans = self.driver.plan(sim)
            if len(live):
                t0 = time.perf_counter()
                labels = self.labeller.label(st.scene[live], st.t[live], st.ego[live], times)
                label_s += time.perf_counter() - t0
                target = fill_invalid(labels.waypoints, labels.valid)
                obs = self.driver.last[0]
                for j, i in enumerate(live):
                    parts[i].append({**{'obs.' + k: obs[k][i].clone() for k in OBS_KEYS},
                                     'target': torch.tensor(target[j], dtype=torch.float32),
                                     'valid': torch.tensor(labels.valid[j])})
            sim.step(self.driver.tracker.commands(sim, times, plans))
        return self.episodes_of(parts, started, label_s)

    def loss(self, batch: dict) -> torch.Tensor:
        """Eq. (3) on a batch of buffer rows."""
        obs = {k: batch['obs.' + k] for k in OBS_KEYS}
        return weighted_l1(self.student(obs), batch['target'],
                           self.alpha[None] * batch['valid'].float())
