"""Open-loop samples from logged human driving: camera frames at logged poses, future waypoints.

A sample is (scene, step t): the frames the student's camera sees from the ego's logged poses at
t, t - stride, ... (the other agents as logged at those steps), the logged speed and acceleration,
the navigation command, and as target the logged rear-axle positions at t + 0.5 s, ..., in
`base_link` at t. Frames are rendered on the fly (the rasterizer is fast), so every epoch can draw
a new appearance.
"""
from __future__ import annotations

import numpy as np

from opted_sim.bank import SceneBank
from opted_sim.render.interface import Renderer
from opted_sim.simulator import Simulator
from opted_student.models import StudentConfig
from opted_student.observation import CameraObservation, CommandConfig, navigation_command


def to_local(pose: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """(B, K, 2) map positions into base_link of (B, >= 3) poses."""
    c, s = np.cos(pose[:, 2])[:, None], np.sin(pose[:, 2])[:, None]
    d = xy - pose[:, None, :2]
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], axis=-1)


def ade(pred: np.ndarray, target: np.ndarray, times: np.ndarray, horizon_s: float = 3.0) -> float:
    """Mean displacement (m) over the waypoints at or before `horizon_s` (ADE@3 s)."""
    keep = np.asarray(times) <= horizon_s + 1e-9
    return float(np.linalg.norm(pred[:, keep] - target[:, keep], axis=-1).mean())


def constant_velocity(speed: np.ndarray, times: np.ndarray) -> np.ndarray:
    """(B, K, 2): straight ahead at the current speed, the baseline every ADE is read against."""
    out = np.zeros((len(speed), len(times), 2))
    out[..., 0] = np.asarray(speed)[:, None] * np.asarray(times)[None]
    return out


def logged_continuation(bank: SceneBank, sim: Simulator, scenes: np.ndarray, steps: np.ndarray,
                        times: np.ndarray, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The log's rear-axle positions `times` after each state's log step, in base_link of `pose`;
    valid False beyond the log."""
    dt = sim.config.dt
    offs = np.rint(np.asarray(times) / dt).astype(np.int64)
    last = bank.num_steps[scenes] - 1
    tgt = steps[:, None] + offs[None]
    valid = tgt <= last[:, None]
    valid &= bank.agent_valid[bank.ego_agent[scenes][:, None], np.minimum(tgt, last[:, None])]
    xy = np.stack([sim.log_ego_state(scenes, np.minimum(tgt[:, k], last))[:, :2]
                   for k in range(len(offs))], axis=1)
    return to_local(pose, xy), valid


class LogSamples:
    """Every valid (scene, step) of a bank for one student configuration."""

    def __init__(self, bank: SceneBank, config: StudentConfig, stride: int = 1,
                 command: CommandConfig = CommandConfig()):
        self.bank, self.config, self.command = bank, config, command
        self.sim = Simulator(bank, 1)
        dt = self.sim.config.dt
        self.offsets = np.rint(config.times / dt).astype(np.int64)             # (K,)
        self.history = config.frame_stride * np.arange(config.frames - 1, -1, -1)  # oldest first
        rows = []
        valid = bank.agent_valid[bank.ego_agent]                               # (S, T)
        for s in range(bank.num_scenes):
            n = int(bank.num_steps[s])
            for t in range(int(self.history[0]), n - int(self.offsets[-1]), stride):
                need = np.concatenate([t - self.history, t + self.offsets])
                if valid[s, need].all():
                    rows.append((s, t))
        if not rows:
            raise ValueError('LogSamples: no scene has a logged ego long enough for '
                             f'{config.frames} frames and {config.times[-1]} s of future')
        self.index = np.asarray(rows, np.int64)

    def __len__(self) -> int:
        return len(self.index)

    def targets(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(ego state (B, 6) at t, waypoints (B, K, 2) in base_link at t)."""
        scenes, steps = self.index[rows, 0], self.index[rows, 1]
        ego = self.sim.log_ego_state(scenes, steps)
        future = np.stack([self.sim.log_ego_state(scenes, steps + o)[:, :2] for o in self.offsets],
                          axis=1)
        return ego, to_local(ego, future)

    def batch(self, rows: np.ndarray, renderer: Renderer, seed: int | None = None
              ) -> tuple[CameraObservation, np.ndarray]:
        """Observations and targets of sample rows. seed None: the canonical look; else the look of
        each sample is drawn from the seed, the same for all frames of one sample."""
        rows = np.asarray(rows, np.int64)
        scenes, steps = self.index[rows, 0], self.index[rows, 1]
        ego, target = self.targets(rows)
        frames = []
        for h in self.history:
            pose = self.sim.log_ego_state(scenes, steps - h)
            rng = None if seed is None else np.random.default_rng(seed)
            frames.append(renderer.render(self.bank, scenes, steps - h, pose,
                                          [self.config.camera], rng))
        obs = CameraObservation(np.stack(frames, axis=1), ego[:, 3], ego[:, 4],
                                navigation_command(self.bank, scenes, ego, self.command))
        return obs, target
