"""Behaviour-cloning warm start of a teacher from the logs' recovered actions.

A deviation from the paper, which trains its teacher with PPO from scratch on billions of steps:
on two CPU cores we first regress the policy mean onto the inverse-dynamics actions of the
training logs at logged states (every `stride`-th step), then PPO takes over. The dataset is built
with the simulator itself (`set_ego_state` to each logged state), so observations are exactly
what the policy sees in closed loop.
"""
from __future__ import annotations

import numpy as np
import torch

from opted_sim.simulator import Simulator
from opted_teacher.policy import ACTION_SCALE
from opted_teacher.ppo import obs_to_torch


def logged_states(sim: Simulator, stride: int = 3):
    """Yield (obs dict of tensors, scenes (M,), steps (M,)) for the logged ego states of every
    scene at every `stride`-th step (those with a logged action after them), a sim batch at a time."""
    bank = sim.bank
    for lo in range(0, bank.num_scenes, sim.num_envs):
        scenes = np.arange(lo, min(bank.num_scenes, lo + sim.num_envs))
        envs = np.arange(len(scenes))
        last = bank.num_steps[scenes] - 2
        for t in range(0, int(last.max()) + 1, stride):
            steps = np.minimum(t, last)
            keep = (t <= last) & bank.agent_valid[bank.ego_agent[scenes], steps]
            sim.set_ego_state(envs, scenes, steps, sim.log_ego_state(scenes, steps))
            obs = obs_to_torch(sim.obs)
            rows = torch.from_numpy(np.nonzero(keep)[0])
            yield {k: v[rows].clone() for k, v in obs.items()}, scenes[keep], steps[keep]


def logged_dataset(sim: Simulator, stride: int = 3, rng: np.random.Generator | None = None):
    """(obs dict of tensors, normalised expert actions (M, 2)) at logged states of every scene."""
    obs_parts, act_parts = [], []
    scale = np.asarray(ACTION_SCALE)
    for obs, scenes, steps in logged_states(sim, stride):
        obs_parts.append(obs)
        act_parts.append(torch.from_numpy(sim.expert_actions[scenes, steps] / scale).float())
    obs = {k: torch.cat([o[k] for o in obs_parts]) for k in obs_parts[0]}
    return obs, torch.cat(act_parts)


def behaviour_clone(model: torch.nn.Module, obs: dict, actions: torch.Tensor, epochs: int,
                    batch: int = 512, lr: float = 1e-3, seed: int = 0) -> list[float]:
    """Fit the policy mean (MSE in normalised action units); returns the loss per epoch."""
    generator = torch.Generator().manual_seed(seed)
    model.update_normalisation(obs)
    optimiser = torch.optim.Adam(model.parameters(), lr=lr)
    losses = []
    for _ in range(epochs):
        order = torch.randperm(len(actions), generator=generator)
        total = 0.0
        for start in range(0, len(order), batch):
            idx = order[start:start + batch]
            state = model.initial_state(len(idx))
            mean = model({k: v[idx] for k, v in obs.items()}, state)[0]
            loss = ((mean - actions[idx]) ** 2).mean()
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            total += loss.item() * len(idx)
        losses.append(total / len(actions))
    return losses
