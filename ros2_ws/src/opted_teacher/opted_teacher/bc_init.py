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
    """(obs dict of tensors, normalised expert actions (M, 2)) at logged states of every scene
    (`logged_demonstrations` without its trust weights)."""
    obs, actions, _ = logged_demonstrations(sim, stride)
    return obs, actions


def logged_demonstrations(sim: Simulator, stride: int = 1, min_speed: float = 1.0):
    """(obs, normalised logged actions (M, 2), weights (M, 2)) for human regularisation
    (`PPOConfig.bc_coef`): the logged states of every `stride`-th step, each action dimension weighted
    1 where the log can be trusted and 0 where not. An action whose recovery hit the vehicle's
    bounds (`Simulator.expert_ok` False: a log demanding more than the bicycle allows, mostly
    heading jitter) weighs 0 in both; the steering of a car slower than `min_speed` m/s, whose
    heading barely moves and whose recovered steering is noise (on womd:train 10 % of all
    recovered steering sits at the bound), weighs 0 in steering."""
    obs_parts, act_parts, weight_parts = [], [], []
    scale = np.asarray(ACTION_SCALE)
    for obs, scenes, steps in logged_states(sim, stride):
        ok = sim.expert_ok[scenes, steps].astype(np.float64)
        moving = sim.log_ego_state(scenes, steps)[:, 3] >= min_speed
        obs_parts.append(obs)
        act_parts.append(torch.from_numpy(sim.expert_actions[scenes, steps] / scale).float())
        weight_parts.append(torch.from_numpy(np.stack([ok, ok * moving], 1)).float())
    obs = {k: torch.cat([o[k] for o in obs_parts]) for k in obs_parts[0]}
    return obs, torch.cat(act_parts), torch.cat(weight_parts)


def fit_minibatches(model: torch.nn.Module, obs: dict, targets: torch.Tensor, loss_fn,
                    epochs: int, batch: int = 512, lr: float = 1e-3, seed: int = 0) -> list[float]:
    """Behaviour cloning's loop: the model's input normalisation from `obs`, then Adam over
    shuffled minibatches (moved to the model's device); loss_fn(model, obs batch, target batch)
    -> scalar. Returns the mean loss per epoch."""
    generator = torch.Generator().manual_seed(seed)
    device = next(model.parameters()).device
    model.update_normalisation(obs)
    optimiser = torch.optim.Adam(model.parameters(), lr=lr)
    losses = []
    for _ in range(epochs):
        order = torch.randperm(len(targets), generator=generator)
        total = 0.0
        for start in range(0, len(order), batch):
            idx = order[start:start + batch]
            loss = loss_fn(model, {k: v[idx].to(device) for k, v in obs.items()},
                           targets[idx].to(device))
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()
            total += loss.item() * len(idx)
        losses.append(total / len(targets))
    return losses


def _action_mse(model, obs: dict, actions: torch.Tensor) -> torch.Tensor:
    mean = model(obs, model.initial_state(len(actions)))[0]
    return ((mean - actions) ** 2).mean()


def behaviour_clone(model: torch.nn.Module, obs: dict, actions: torch.Tensor, epochs: int,
                    batch: int = 512, lr: float = 1e-3, seed: int = 0) -> list[float]:
    """Fit the policy mean (MSE in normalised action units); returns the loss per epoch."""
    return fit_minibatches(model, obs, actions, _action_mse, epochs, batch, lr, seed)
