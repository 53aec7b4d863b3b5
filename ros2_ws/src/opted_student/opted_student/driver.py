"""A camera student driving closed loop: render its cameras -> plan waypoints -> MPC -> command.

`CameraStudentDriver` has the `act(sim)` interface of every vectorized policy, so
`opted_sim.closed_loop.drive` scores a camera student exactly like the teacher. It keeps what the
OPTED loop needs from the last step (`last`: observation, backbone latent, plan), so collection and
evaluation run the very same code.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from opted_sim.bank import SceneBank
from opted_sim.closed_loop import drive, evaluate
from opted_control.mpc import MPCConfig
from opted_control.plan_tracker import PlanTracker
from opted_sim.render.interface import Renderer
from opted_sim.simulator import Simulator
from opted_student.models import measurements_to_tensors
from opted_student.observation import CameraObservation, StudentObserver


@dataclass(eq=False)
class PlanStep:
    obs: CameraObservation
    latent: torch.Tensor      # (B, latent)
    plan: np.ndarray          # (B, K, 2) m in base_link


class CameraStudentDriver:
    def __init__(self, model, renderer: Renderer, mpc_config: MPCConfig = MPCConfig(),
                 seed: int | None = None):
        self.model = model
        cfg = model.config
        self.times = np.asarray(cfg.times, np.float64)
        self.observer = StudentObserver(renderer, [cfg.camera], cfg.frames, cfg.frame_stride)
        self.tracker = PlanTracker(mpc_config)
        self.rng = None if seed is None else np.random.default_rng(seed)
        self.last: PlanStep | None = None

    @property
    def fallbacks(self) -> int:
        return self.tracker.fallbacks

    @property
    def rejected(self) -> int:
        """Plans the controller refused (non-finite, too far, too fast)."""
        return self.tracker.rejected

    def reset(self, batch: int):
        self.observer.reset()
        self.tracker.reset(batch)

    @torch.inference_mode()
    def plan(self, sim: Simulator) -> PlanStep:
        st = sim.state
        obs = self.observer.observe(sim.bank, st.scene, st.t, st.ego, self.rng)
        self.model.eval()
        latent = self.model.encode(obs.frames)
        plan = self.model.plan(latent, *measurements_to_tensors(obs)).double().numpy()
        self.last = PlanStep(obs, latent.clone(), plan)
        return self.last

    def act(self, sim: Simulator):
        return self.control(sim, self.plan(sim).plan)

    def control(self, sim: Simulator, plans: np.ndarray):
        """MPC commands that track (B, K, 2) plans (at the model's waypoint times) from the
        simulator's current state: the student's own, or one that replaces it (RoaD-recovery).
        A plan the controller refuses gets the safe command: brake, keep the wheel."""
        actions = self.tracker.commands(sim, self.times, plans)
        return actions, np.zeros_like(actions)


def score_student(model, renderer: Renderer, bank: SceneBank,
                  mpc_config: MPCConfig = MPCConfig()) -> dict:
    """Closed-loop metrics (opted_sim.closed_loop.evaluate) of a camera student driving every
    ego-episode of `bank` through the renderer and the MPC, with the controller's fallback commands
    and refused plans counted ('mpc_fallbacks', 'plans_rejected')."""
    driver = CameraStudentDriver(model, renderer, mpc_config)
    out = evaluate(drive(bank, driver))
    out['mpc_fallbacks'], out['plans_rejected'] = driver.fallbacks, driver.rejected
    return out
