"""OPTED for the vectorized action student (paper Section IV-B): the student drives the render-free
simulator on its mean actions; at every visited state the frozen teacher's action distribution at
that same state is the label; a FIFO buffer of recent episodes; all parameters are updated with
the forward KL of Eq. (2), KL(pi_teacher || pi_student), between diagonal Gaussians in normalised
action units. The vectorized student sees the teacher's observation, so Lambda reduces to one
teacher forward pass per state (no rollout is needed to read its actions).
"""
from __future__ import annotations

import time

import numpy as np
import torch

from opted_sim.bank import SceneBank
from opted_sim.simulator import SimConfig, Simulator
from opted_teacher.policy import ACTION_SCALE
from opted_teacher.ppo import obs_to_torch
from opted_trainer.opted import EpisodeLoop, OptedConfig, OptedLearner

OBS_KEYS = ('ego', 'agents', 'agent_mask', 'roads', 'road_type', 'road_mask')
FIELDS = tuple('obs.' + k for k in OBS_KEYS) + ('teacher_mean', 'teacher_log_std')


def forward_kl(mean_t, log_std_t, mean_s, log_std_s) -> torch.Tensor:
    """KL(N(mean_t, std_t^2) || N(mean_s, std_s^2)) summed over action dimensions, per row."""
    var_t, var_s = (2 * log_std_t).exp(), (2 * log_std_s).exp()
    return (log_std_s - log_std_t + (var_t + (mean_t - mean_s) ** 2) / (2 * var_s) - 0.5).sum(-1)


def _policy(model, obs: dict):
    mean, log_std, _, _ = model(obs, model.initial_state(len(obs['ego'])))
    return mean, log_std.expand_as(mean)


class VectorOptedLoop(EpisodeLoop):
    """What the vectorized students' OPTED loops share: the episode schedule
    (`opted.episode_schedule`), the learner (`opted.OptedLearner` over all parameters: AdamW,
    the FIFO buffer, the update) and the iteration (collect 32 episodes, then update). A subclass
    gives `collect(rows) -> (rollouts, stats)` and `loss(batch) -> scalar`."""

    def __init__(self, student, bank: SceneBank, config: OptedConfig, sim_config: SimConfig,
                 fields: tuple[str, ...]):
        self.student = student
        self.bank, self.config, self.sim_config = bank, config, sim_config
        self.learner = OptedLearner(student, config, loss=lambda batch: self.loss(batch),
                                    parameters=student.parameters(), fields=fields)
        self.start_schedule(bank.num_scenes, config)

    def episodes_of(self, parts: list[list[dict]], started: float, label_s: float
                    ) -> tuple[list[dict], dict]:
        """collect's result: one rollout per episode (its states' fields stacked, empty episodes
        left out) and the collection stats; `started`: perf_counter at the collection's start,
        `label_s`: the seconds of it spent labelling."""
        fields = self.buffer.FIELDS
        rollouts = [{f: torch.stack([q[f] for q in p]) for f in fields} for p in parts if p]
        total = time.perf_counter() - started
        return rollouts, {'states': sum(len(p) for p in parts), 'collect_s': total - label_s,
                          'label_s': label_s}

    def update(self) -> list[float]:
        """One update of every parameter on the buffer (no iteration counted); its losses."""
        return self.learner.steps()

    def train_iteration(self) -> dict:
        k = self.config.scenes_per_iteration
        rows = self.schedule[(self.iteration * k) % len(self.schedule):][:k]
        rollouts, stats = self.collect(rows)
        for r in rollouts:
            self.buffer.add(r)
        done = self.learner.update()
        stats['update_s'] = done['update_s']
        self.episodes += len(rows)
        return {'iteration': done['iteration'], 'episodes': self.episodes, **stats,
                'loss_first': done['loss_first'], 'loss_last': done['loss_last']}


class ActionOptedTrainer(VectorOptedLoop):
    def __init__(self, student, teacher, bank: SceneBank, config: OptedConfig,
                 sim_config: SimConfig):
        super().__init__(student, bank, config, sim_config, FIELDS)
        self.teacher = teacher.eval()
        self.sim = None

    @torch.no_grad()
    def collect(self, rows: np.ndarray) -> tuple[list[dict], dict]:
        bank, n = self.bank, len(rows)
        if self.sim is None or self.sim.num_envs != n:
            self.sim = Simulator(bank, n, self.sim_config)
        sim = self.sim
        sim.reset(rows)
        self.student.eval()
        parts: list[list[dict]] = [[] for _ in rows]
        label_s, started = 0.0, time.perf_counter()
        scale = torch.tensor(ACTION_SCALE, dtype=torch.float32)
        for _ in range(int(bank.num_steps[rows].max()) - 1):
            st = sim.state
            live = st.t < bank.num_steps[st.scene] - 1
            obs = obs_to_torch(sim.obs)
            mean_s, _ = _policy(self.student, obs)
            t0 = time.perf_counter()
            mean_t, log_std_t = _policy(self.teacher, obs)
            label_s += time.perf_counter() - t0
            for i in np.nonzero(live)[0]:
                parts[i].append({**{'obs.' + k: obs[k][i].clone() for k in OBS_KEYS},
                                 'teacher_mean': mean_t[i], 'teacher_log_std': log_std_t[i]})
            sim.step((mean_s * scale).double().numpy())
        return self.episodes_of(parts, started, label_s)

    def loss(self, batch: dict) -> torch.Tensor:
        """Eq. (2), the forward KL from the teacher's action distribution, on buffer rows."""
        mean_s, log_std_s = _policy(self.student, {k: batch['obs.' + k] for k in OBS_KEYS})
        return forward_kl(batch['teacher_mean'], batch['teacher_log_std'], mean_s,
                          log_std_s).mean()
