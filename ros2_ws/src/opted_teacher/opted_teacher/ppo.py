"""PPO for the teacher, readable in the order of the paper's recipe (cleanrl's structure, as a
class instead of a script): collect a rollout from the batched simulator, compute GAE advantages
(bootstrapping at truncation, never across a reset), then optimise the clipped surrogate with a
clipped value loss and an entropy bonus over minibatches, logging approx-KL, clip fraction and
explained variance.

Runs are resumable: a checkpoint (atomic, loadable with weights_only=True) holds the model,
optimiser, RNG states and simulator state at an iteration boundary, so a killed run continues
exactly where the last checkpoint left it.
"""
from __future__ import annotations

import dataclasses
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from opted_common.checkpoint import rng_from_payload, rng_to_payload
from opted_sim.simulator import SimState, Simulator
from opted_teacher.inference import AttentionInference
from opted_teacher.policy import (
    AttentionTeacher, TeacherConfig, build_teacher, gaussian_entropy, gaussian_log_prob,
    save_teacher, to_physical, with_route_type_column,
)
from opted_teacher.workers import in_worker, run_parts


@dataclass(frozen=True)
class PPOConfig:
    num_envs: int = field(default=256, metadata={'doc': 'parallel environments'})
    rollout_steps: int = field(default=32, metadata={'doc': 'steps per env per iteration'})
    gamma: float = field(default=0.98, metadata={'doc': 'discount (PufferDrive)'})
    gae_lambda: float = field(default=0.95, metadata={'doc': 'GAE lambda'})
    clip: float = field(default=0.2, metadata={'doc': 'ratio clip'})
    value_clip: float = field(default=0.2, metadata={'doc': 'value clip (<= 0 disables)'})
    value_coef: float = field(default=0.5, metadata={'doc': 'value loss weight'})
    entropy_coef: float = field(default=0.001, metadata={'doc': 'entropy bonus weight'})
    lr: float = field(default=3e-4, metadata={'doc': 'Adam learning rate'})
    epochs: int = field(default=1, metadata={
        'doc': 'optimisation epochs per rollout (PufferDrive: 1; `train-teacher --epochs`)'})
    minibatches: int = field(default=4, metadata={'doc': 'minibatches per epoch'})
    max_grad_norm: float = field(default=0.5, metadata={'doc': 'gradient clip'})
    seed: int = field(default=0, metadata={'doc': 'seeds torch and numpy generators'})
    random_start_s: float = field(default=0.0, metadata={
        'doc': 's, episodes start at a log time drawn uniformly from [0, this] (leaving at least '
               'min_episode_s of log) instead of the log\'s first step, so that the states the '
               'log reaches later (mid-turn, after the start of a queue) are trained on even by '
               'a policy that would not reach them itself. 0: always the first step'})
    min_episode_s: float = field(default=3.0, metadata={
        'doc': 's of log a randomly started episode keeps at least'})
    bptt_steps: int = field(default=1, metadata={
        'doc': 'recurrent policies: back-propagation through time over sequences of this many '
               'steps of one env (minibatches draw whole sequences; rollout_steps must be a '
               'multiple). 1: every step restarts from its stored, detached state. PufferDrive '
               'trains its LSTM on 32-step sequences'})
    update_normalisation: bool = field(default=True, metadata={
        'doc': "update the policy's running input statistics from the rollouts; off to fine-tune "
               'a policy whose statistics come from elsewhere (RLFT from BC: 8,192 RLFT states '
               'an iteration against the 45,000 of BC move its inputs within a few iterations)'})
    value_warmup_iterations: int = field(default=0, metadata={
        'doc': 'first iterations that fit only the value head (trunk and policy parameters '
               'frozen; the input statistics follow update_normalisation): a '
               'policy started from behaviour cloning has no critic, and advantages from an '
               'untrained one are noise that pulls the policy away (RLFT)'})
    bc_coef: float = field(default=0.0, metadata={
        'doc': 'human regularisation (HR-PPO, Cornelisse et al. 2024): weight of a behaviour-'
               'cloning term added to every minibatch loss, the weighted mean squared error in '
               'normalised units between the policy mean and the logged actions at logged '
               'states (`PPOTrainer.set_demonstrations`, `bc_init.logged_demonstrations`). It '
               'keeps the policy near what people do in states PPO rarely visits or never '
               'learns to leave (a teacher that stalls in low-speed turns). 0: plain PPO'})
    bc_batch: int = field(default=512, metadata={'doc': 'logged states per minibatch of bc_coef'})
    perturb_fraction: float = field(default=0.0, metadata={
        'doc': 'fraction of new episodes that start off the log: the logged start state moved '
               'sideways by up to perturb_lateral_m and turned by up to perturb_yaw_rad '
               '(uniform), the states a student that drifted hands the teacher through Lambda. '
               'A teacher only ever started on the log learns nothing there (measured: at '
               'student states over 6 m from the log its labels brake at a median 5 m/s^2). '
               '0: every episode starts on the log'})
    perturb_lateral_m: float = field(default=3.0, metadata={'doc': 'm, see perturb_fraction'})
    perturb_yaw_rad: float = field(default=0.25, metadata={'doc': 'rad, see perturb_fraction'})
    anneal_iterations: int = field(default=0, metadata={
        'doc': 'linear learning-rate annealing (cleanrl and PufferLib anneal by default): the '
               'update of iteration i (from 0) runs at lr (1 - i / anneal_iterations), 0 from '
               'there on; a run of N iterations sets N. 0: lr throughout'})


def gae(rewards, values, next_values, episode_end, gamma: float, lam: float):
    """Generalised advantage estimates over a (T, N) rollout.

    next_values[t] is V(s_{t+1}) of the same episode: for a truncated step it is the value of the
    final observation (bootstrapped), for a terminated step 0. episode_end[t] stops the recursion
    from flowing across a reset. Returns (advantages, returns), both (T, N).
    """
    steps = rewards.shape[0]
    adv = torch.zeros_like(rewards)
    last = torch.zeros_like(rewards[0])
    for t in reversed(range(steps)):
        delta = rewards[t] + gamma * next_values[t] - values[t]
        last = delta + gamma * lam * (1.0 - episode_end[t]) * last
        adv[t] = last
    return adv, adv + values


def obs_to_torch(obs) -> dict:
    return {'ego': torch.from_numpy(obs.ego), 'agents': torch.from_numpy(obs.agents),
            'agent_mask': torch.from_numpy(obs.agent_mask),
            'roads': torch.from_numpy(obs.roads), 'road_type': torch.from_numpy(obs.road_type),
            'road_mask': torch.from_numpy(obs.road_mask)}


# Uniforms per reset (`PPOTrainer.reset_envs`): scene, start step, perturbed?, side, yaw.
RESET_DRAWS = 5


@dataclass
class Rollout:
    """What `PPOTrainer.collect` gathers: (T, N, ...) tensors over T steps of N envs."""

    obs: dict                   # obs_to_torch's keys, each (T, N, ...)
    actions: torch.Tensor       # (T, N, 2) normalised actions taken
    log_probs: torch.Tensor     # (T, N) their log-probabilities under the rollout's policy
    values: torch.Tensor        # (T, N) V(s_t)
    rewards: torch.Tensor       # (T, N)
    next_values: torch.Tensor   # (T, N) V(s_{t+1}) of the same episode (`gae`)
    ends: torch.Tensor          # (T, N) 1.0 where the episode ended at step t
    states: tuple | None        # recurrent baselines: the (detached) state before each step


class PPOTrainer:
    """PPO on a Simulator whose envs are reset onto scenes drawn uniformly from its bank.

    reward_fn maps Measurements -> (N,) rewards (opted_sim.rewards). Recurrent baselines keep
    their state per env; it is reset with the episode. device: where the network is trained
    ('cpu', or e.g. 'cuda'; `opted_common.runtime.resolve_device`). The simulator and the rollout's buffers stay on
    the CPU; on another device the rollout's forward runs the module there, one batch per step,
    and the update moves the rollout there once.
    """

    # Rows per forward and backward pass of the update, not its math; None: `pass_rows`.
    chunk: int | None = None
    # Rows a worker thread takes at least (`_shards`).
    min_shard_rows = 64
    # The attention teacher's rollout forward through `AttentionInference` (`_rollout_policy`).
    fast_rollout = True

    def __init__(self, sim: Simulator, reward_fn: Callable, config: PPOConfig = PPOConfig(),
                 teacher: TeacherConfig = TeacherConfig(), run_dir: str | os.PathLike | None = None,
                 device: str | torch.device = 'cpu'):
        if sim.num_envs != config.num_envs:
            raise ValueError(f'simulator has {sim.num_envs} envs, PPOConfig.num_envs is '
                             f'{config.num_envs}')
        if config.bptt_steps < 1 or config.rollout_steps % config.bptt_steps:
            raise ValueError(f'PPOConfig.bptt_steps={config.bptt_steps} must be >= 1 and divide '
                             f'rollout_steps={config.rollout_steps}')
        self.sim, self.reward_fn, self.config = sim, reward_fn, config
        torch.manual_seed(config.seed)
        self.rng = np.random.default_rng(config.seed)
        self.device = torch.device(device)
        if teacher.members != 1:
            raise ValueError(f'PPO trains one teacher, got TeacherConfig.members={teacher.members} '
                             '(an ensemble is assembled from trained ones: scripts/opted '
                             'ensemble-teacher)')
        self.model = build_teacher(teacher).to(self.device)
        # (fused: one kernel over all parameters, ~1 ms a step less than the per-tensor loop)
        self.optimiser = torch.optim.Adam(self.model.parameters(), lr=config.lr, eps=1e-5,
                                          fused=True)
        self.iteration = 0
        self.env_steps = 0
        self.run_dir = Path(run_dir) if run_dir else None
        self.episode_return = np.zeros(config.num_envs)
        self.finished_returns: list[float] = []
        self.reset_envs(np.arange(config.num_envs))
        self.state = self.model.initial_state(config.num_envs)
        self.demonstrations: tuple[dict, torch.Tensor, torch.Tensor] | None = None

    def set_demonstrations(self, obs: dict, actions: torch.Tensor,
                           weights: torch.Tensor | None = None) -> None:
        """Logged states (obs dict of tensors), their normalised logged actions (M, 2) and
        per-dimension weights (M, 2; default 1), e.g. `bc_init.logged_demonstrations`: what the
        bc_coef term pulls the policy mean towards."""
        weights = torch.ones_like(actions) if weights is None else weights
        if len(actions) == 0 or any(len(v) != len(actions) for v in obs.values()) or \
                weights.shape != actions.shape:
            raise ValueError('PPOTrainer.set_demonstrations: obs, actions and weights must be '
                             'non-empty and of one length')
        to = lambda t: t.to(self.device)                                        # noqa: E731
        self.demonstrations = {k: to(v) for k, v in obs.items()}, to(actions), to(weights)

    def _bc_backward(self, coef: float) -> float:
        """The human-regularisation term on `bc_batch` logged states drawn with the run's rng:
        accumulates the gradient of coef x the term (none for 0) and returns the term."""
        obs, actions, weights = self.demonstrations
        rows = torch.from_numpy(self.rng.integers(0, len(actions), self.config.bc_batch)).to(
            self.device)
        total = weights[rows].sum().clamp_min(1.0)

        def terms(part):
            with torch.set_grad_enabled(coef > 0):
                mean = self.model({k: v[part] for k, v in obs.items()},
                                  self.model.initial_state(len(part)))[0]
                loss = ((mean - actions[part]) ** 2 * weights[part]).sum() / total
            return coef * loss, loss.detach()[None]
        return float(self._backward_in_shards(terms, rows, 1, backward=coef > 0))

    def _shards(self, units: torch.Tensor, rows_per_unit: int) -> list[torch.Tensor]:
        """Parts of `units` for the worker threads: one per torch thread of the calling thread
        (`workers.py`), each of at least `min_shard_rows` rows; one part on a thread with one
        torch thread, and on a device other than the CPU."""
        parts = min(torch.get_num_threads(), len(units) * rows_per_unit // self.min_shard_rows)
        if parts <= 1 or in_worker() or self.device.type != 'cpu':
            return [units]
        return list(torch.tensor_split(units, parts))

    def _backward_in_shards(self, terms: Callable, units: torch.Tensor, rows_per_unit: int,
                            backward: bool = True) -> torch.Tensor:
        """terms(part) -> (loss, logged) over parts of `units` (`_shards`): accumulates the
        gradient of the parts' summed loss into the parameters' .grad, in the parts' order, and
        returns the summed logged tensors."""
        shards = self._shards(units, rows_per_unit)
        if len(shards) == 1:
            loss, logged = terms(units)
            if backward:
                loss.backward()
            return logged
        params = [p for p in self.model.parameters() if p.requires_grad]

        def part(units):
            with torch.enable_grad():
                loss, logged = terms(units)
                if not backward:
                    return None, logged
                return torch.autograd.grad(loss, params, allow_unused=True), logged
        results = run_parts(part, shards)
        if backward:
            for grads, _ in results:
                for p, g in zip(params, grads):
                    if g is not None:
                        p.grad = g if p.grad is None else p.grad + g
        return torch.stack([logged for _, logged in results]).sum(0)

    def _draw(self, count: int) -> np.ndarray:
        """(count, RESET_DRAWS) uniforms in [0, 1) from the run's rng: what `reset_envs` draws
        its scenes, start steps and perturbations from."""
        return self.rng.random((count, RESET_DRAWS))

    def reset_envs(self, envs: np.ndarray, draws: np.ndarray | None = None,
                   sim: Simulator | None = None) -> None:
        """Start new episodes in `envs` of `sim` (default: the trainer's): a scene drawn
        uniformly, at the first log step or (random_start_s) at a drawn one, and a drawn
        `perturb_fraction` of them moved off the log. draws: (len(envs), RESET_DRAWS) uniforms in
        [0, 1) (default: `_draw`), so a rollout can hand each env its own."""
        sim = self.sim if sim is None else sim
        envs = np.asarray(envs, np.int64)
        u = self._draw(len(envs)) if draws is None else draws
        count = sim.bank.num_scenes
        scenes = np.minimum((u[:, 0] * count).astype(np.int64), count - 1)
        c, dt = self.config, sim.config.dt
        if c.random_start_s <= 0:
            sim.reset(scenes, envs=envs)
        else:
            keep = int(round(c.min_episode_s / dt))
            latest = np.clip(sim.bank.num_steps[scenes] - 1 - keep, 0,
                             int(round(c.random_start_s / dt)))
            sim.reset(scenes, np.minimum((u[:, 1] * (latest + 1)).astype(np.int64), latest),
                      envs=envs)
        if c.perturb_fraction > 0:
            moved = u[:, 2] < c.perturb_fraction
            self._perturb_starts(sim, envs[moved], u[moved, 3:])

    def _perturb_starts(self, sim: Simulator, envs: np.ndarray, u: np.ndarray) -> None:
        """Move freshly reset `envs` off their logged start: sideways and turned by (2 u - 1)
        times perturb_lateral_m and perturb_yaw_rad, u (len(envs), 2) uniforms."""
        if not len(envs):
            return
        c, st = self.config, sim.state
        ego = st.ego[envs].copy()
        side = (2.0 * u[:, 0] - 1.0) * c.perturb_lateral_m
        ego[:, 0] -= side * np.sin(ego[:, 2])
        ego[:, 1] += side * np.cos(ego[:, 2])
        ego[:, 2] += (2.0 * u[:, 1] - 1.0) * c.perturb_yaw_rad
        sim.set_ego_state(envs, st.scene[envs].copy(), st.t[envs].copy(), ego, reset_episode=True)

    # ------------------------------------------------------------------------------ rollout
    def _rollout_policy(self) -> Callable:
        """The rollout's forward, (obs, state) -> (mean, log_std, value, state). For the
        attention teacher on the CPU (and `fast_rollout`): `AttentionInference`, built once per
        rollout with the input statistics of that moment (`collect`); the module's forward up to
        float32 rounding at about two thirds of its cost. Else the module: on another device
        with the observation moved there and the outputs back (the recurrent state stays)."""
        model = self.model
        if self.device.type != 'cpu':
            def on_device(obs, state):
                mean, log_std, value, state = model(
                    {k: v.to(self.device, non_blocking=True) for k, v in obs.items()}, state)
                return mean.cpu(), log_std.cpu(), value.cpu(), state
            return on_device
        if not (self.fast_rollout and type(model) is AttentionTeacher):
            return model
        fast = AttentionInference(model)

        def forward(obs, state):
            mean, value = fast.mean_and_value(obs)
            return mean, model.log_std, value, state
        return forward

    @torch.no_grad()
    def collect(self) -> Rollout:
        """`rollout_steps` steps of every env. The envs run in row shards on the worker threads
        (`_shards`; each shard a `Simulator.shard` of its rows, stepped, reset and run through
        the policy by its thread for the whole rollout). Everything random is drawn here first,
        per env: the action noise from torch's generator, the resets' draws from the run's rng,
        so the rollout does not depend on the number of shards. The input statistics move with
        the rollout's first observations before it and with the others after it: the whole
        rollout runs on the statistics of its start."""
        c, n, steps = self.config, self.config.num_envs, self.config.rollout_steps
        first = obs_to_torch(self.sim.obs)
        if c.update_normalisation:
            self.model.update_normalisation(first)
        out = Rollout(
            obs={k: torch.empty((steps, *v.shape), dtype=v.dtype) for k, v in first.items()},
            actions=torch.empty(steps, n, 2), log_probs=torch.empty(steps, n),
            values=torch.empty(steps, n), rewards=torch.empty(steps, n),
            next_values=torch.empty(steps, n), ends=torch.empty(steps, n),
            states=None if self.state is None else
            tuple(torch.empty(steps, *s.shape) for s in self.state))
        noise = torch.randn(steps, n, 2)
        draws = self._draw(n * steps).reshape(n, steps, RESET_DRAWS)
        policy = self._rollout_policy()
        bounds = [(int(p[0]), int(p[-1]) + 1) for p in self._shards(torch.arange(n), 1)]
        done = run_parts(lambda rows: self._collect_rows(policy, out, noise, draws, *rows),
                         bounds)
        # The episodes' returns in the order they ended (step, env), as one shard lists them.
        self.finished_returns.extend(r for _, _, r in sorted(e for f, _ in done for e in f))
        if self.state is not None:
            self.state = tuple(torch.cat(parts) for parts in zip(*(s for _, s in done)))
        if c.update_normalisation:
            self.model.update_normalisation({k: v[1:].flatten(0, 1) for k, v in out.obs.items()})
        self.env_steps += steps * n
        return out

    @torch.no_grad()            # (grad mode is per thread: the worker's own)
    def _collect_rows(self, policy: Callable, out: Rollout, noise: torch.Tensor,
                      draws: np.ndarray, lo: int, hi: int) -> tuple[list, tuple | None]:
        """`collect` for envs lo..hi-1 (one shard): writes their columns of `out` and returns
        ((step, env, return) of each episode that ended, the recurrent state after the
        rollout)."""
        c, rows = self.config, slice(lo, hi)
        sim = self.sim if hi - lo == self.sim.num_envs else self.sim.shard(lo, hi)
        state = None if self.state is None else tuple(s[rows] for s in self.state)
        returns = self.episode_return[rows]                   # a view: updated in place
        resets = np.zeros(hi - lo, np.int64)                  # per env: draws used so far
        final = torch.zeros(c.rollout_steps, hi - lo)  # V(final observation) where cut, else 0
        finished = []
        obs = obs_to_torch(sim.obs)
        for t in range(c.rollout_steps):
            if state is not None:
                for buf, s in zip(out.states, state):
                    buf[t, rows] = s
            mean, log_std, value, next_state = policy(obs, state)
            action = mean + log_std.exp() * noise[t, rows]
            for key, v in obs.items():
                out.obs[key][t, rows] = v
            out.actions[t, rows], out.values[t, rows] = action, value
            out.log_probs[t, rows] = gaussian_log_prob(mean, log_std, action)
            _, m, terminated, truncated = sim.step(to_physical(action).double().numpy())
            reward = self.reward_fn(m)
            end = terminated | truncated
            if truncated.any():
                # Bootstrap a time-limit cut with the value of the observation it cut at.
                cut = np.nonzero(truncated)[0]
                final_obs = {k: v[cut] for k, v in obs_to_torch(sim.obs).items()}
                final_state = None if next_state is None else tuple(s[cut] for s in next_state)
                final[t, cut] = policy(final_obs, final_state)[2]
            out.rewards[t, rows] = torch.from_numpy(reward)
            out.ends[t, rows] = torch.from_numpy(end)
            returns += reward
            if end.any():
                ended = np.nonzero(end)[0]
                finished.extend((t, lo + e, r) for e, r in zip(ended.tolist(),
                                                               returns[ended].tolist()))
                returns[ended] = 0.0
                self.reset_envs(ended, draws[lo + ended, resets[ended]], sim)
                resets[ended] += 1
                next_state = self._reset_state(next_state, torch.from_numpy(end))
            obs, state = obs_to_torch(sim.obs), next_state
        last_value = policy(obs, state)[2]
        # V(s_{t+1}) of the same episode: the next step's value where the episode goes on, the
        # truncation bootstrap where it was cut, 0 where it terminated.
        following = torch.cat([out.values[1:, rows], last_value[None]])
        out.next_values[:, rows] = following * (1 - out.ends[:, rows]) + final
        return finished, state

    def _reset_state(self, state, end):
        if state is None:
            return None
        fresh = self.model.initial_state(len(end))
        keep = (~end).float()[:, None].to(fresh[0].device)
        return tuple(s * keep + f * (1 - keep) for s, f in zip(state, fresh))

    # ------------------------------------------------------------------------------ update
    def pass_rows(self) -> int:
        """`chunk`, or by default: in torch's token paths (`policy.CrossAttention.folded`, the
        PufferDrive baseline) a pass over 2,048 rows allocates activations of 33 MiB, which malloc
        maps fresh from the system every time (page faults: ~1.5x the update's time), while those
        of 512 rows stay below 32 MiB, reused from the heap (`opted_common.runtime.keep_freed_memory`): 512. The CPU
        update of the attention teacher runs its fused token kernels (`_shards`, `policy`), which
        keep no token activations, and a whole minibatch per pass is faster there (update
        0.35-0.37 against 0.38-0.42 s for 1,024 rows): 2,048. Off the CPU: a whole minibatch."""
        if self.chunk is not None:
            return self.chunk
        if self.device.type != 'cpu':
            return 1 << 30                      # (a whole minibatch)
        return 2048 if isinstance(self.model, AttentionTeacher) else 512

    def learning_rate(self) -> float:
        """The learning rate of the next update (`PPOConfig.anneal_iterations`)."""
        c = self.config
        if c.anneal_iterations <= 0:
            return c.lr
        return c.lr * max(0.0, 1.0 - self.iteration / c.anneal_iterations)

    def update(self, rollout) -> dict:
        c = self.config
        for group in self.optimiser.param_groups:
            group['lr'] = self.learning_rate()
        values = rollout.values
        adv, returns = gae(rollout.rewards, values, rollout.next_values, rollout.ends, c.gamma,
                           c.gae_lambda)
        steps, n = values.shape
        recurrent = rollout.states is not None
        flat = lambda x: x.reshape(steps * n, *x.shape[2:]).to(self.device)  # noqa: E731
        obs = {k: flat(v) for k, v in rollout.obs.items()}
        actions, old_logp = flat(rollout.actions), flat(rollout.log_probs)
        old_values, adv, returns = flat(values), flat(adv), flat(returns)
        if recurrent:
            # Each step's stored (detached) state: where a sequence starts (or, with
            # bptt_steps 1, every step) back-propagation through time starts from it.
            states = tuple(flat(s) for s in rollout.states)
        # Minibatches draw units: single rows, or with sequence BPTT whole sequences of L steps
        # of one env (flat row t * n + env for t = k L .. k L + L - 1).
        seq = c.bptt_steps if recurrent else 1
        if seq > 1:
            sequences = (torch.arange(steps).reshape(steps // seq, 1, seq) * n
                         + torch.arange(n).reshape(1, n, 1)).reshape(-1, seq)
            ended = flat(rollout.ends).bool()
        stats = {'approx_kl': [], 'clipfrac': [], 'policy_loss': [], 'value_loss': [],
                 'entropy': []}
        regularise = c.bc_coef > 0
        if regularise:
            if self.demonstrations is None:
                raise ValueError('PPOConfig.bc_coef > 0 needs set_demonstrations first')
            stats['bc_loss'] = []
        size = steps * n
        units = size // seq
        per_mb = units // c.minibatches
        mb = per_mb * seq
        per_pass = max(1, self.pass_rows() // seq)
        warming = self.iteration < c.value_warmup_iterations
        for _ in range(c.epochs):
            order = torch.from_numpy(self.rng.permutation(units))
            for start in range(0, units - per_mb + 1, per_mb):
                picked = order[start:start + per_mb]
                idx = picked if seq == 1 else sequences[picked].reshape(-1)
                adv_mean, adv_std = adv[idx].mean(), adv[idx].std() + 1e-8
                self.optimiser.zero_grad()
                # The minibatch's losses are means over its rows: their gradient is accumulated
                # over chunks of rows (the same sums up to float rounding; see `pass_rows`), each
                # chunk's rows in shards on the worker threads (`_shards`).
                # policy loss, value loss, approx-KL, clipped ratios
                sums = torch.zeros(4, device=self.device)

                def terms(units):
                    """The chunk part's share of the minibatch losses (its sum over rows / mb),
                    and of the logged statistics."""
                    if seq == 1:
                        rows = units
                        batch = {k: v[rows] for k, v in obs.items()}
                        state = tuple(s[rows] for s in states) if recurrent else None
                        mean, log_std, value, _ = self.model(batch, state)
                    else:
                        grid = sequences[units]                                  # (k, L) rows
                        rows = grid.reshape(-1)
                        resets = torch.zeros(grid.shape, dtype=torch.bool, device=self.device)
                        resets[:, 1:] = ended[grid[:, :-1]]
                        mean, log_std, value, _ = self.model.unroll(
                            {k: v[grid] for k, v in obs.items()},
                            tuple(s[grid[:, 0]] for s in states), resets)
                        mean, value = mean.reshape(len(rows), -1), value.reshape(-1)
                    a = (adv[rows] - adv_mean) / adv_std
                    logp = gaussian_log_prob(mean, log_std, actions[rows])
                    log_ratio = logp - old_logp[rows]
                    ratio = log_ratio.exp()
                    policy_loss = torch.max(-a * ratio,
                                            -a * ratio.clamp(1 - c.clip, 1 + c.clip)).sum() / mb
                    if c.value_clip > 0:
                        clipped = old_values[rows] + (value - old_values[rows]).clamp(
                            -c.value_clip, c.value_clip)
                        value_loss = 0.5 * torch.max((value - returns[rows]) ** 2,
                                                     (clipped - returns[rows]) ** 2).sum() / mb
                    else:
                        value_loss = 0.5 * ((value - returns[rows]) ** 2).sum() / mb
                    loss = c.value_coef * value_loss if warming else \
                        policy_loss + c.value_coef * value_loss
                    with torch.no_grad():
                        logged = torch.stack([policy_loss, value_loss,
                                              ((ratio - 1) - log_ratio).sum() / mb,
                                              ((ratio - 1).abs() > c.clip).sum() / mb])
                    return loss, logged

                for lo in range(0, per_mb, per_pass):
                    sums += self._backward_in_shards(terms, picked[lo:lo + per_pass], seq)
                entropy = gaussian_entropy(self.model.log_std, mb).mean()
                if not warming:
                    (-c.entropy_coef * entropy).backward()
                if regularise:
                    stats['bc_loss'].append(self._bc_backward(0.0 if warming else c.bc_coef))
                if warming:                    # only the value head moves (Adam skips None)
                    for name, param in self.model.named_parameters():
                        if not name.startswith('value.'):
                            param.grad = None
                torch.nn.utils.clip_grad_norm_(self.model.parameters(), c.max_grad_norm)
                self.optimiser.step()
                policy_loss, value_loss, approx_kl, clipfrac = sums.tolist()
                stats['approx_kl'].append(approx_kl)
                stats['clipfrac'].append(clipfrac)
                stats['policy_loss'].append(policy_loss)
                stats['value_loss'].append(value_loss)
                stats['entropy'].append(entropy.item())
        var = returns.var()
        out = {k: float(np.mean(v)) for k, v in stats.items()}
        out['explained_variance'] = float(1 - (returns - old_values).var() / var) if var > 0 else 0.0
        out['mean_reward'] = float(rollout.rewards.mean())
        if c.anneal_iterations > 0:
            out['lr'] = self.optimiser.param_groups[0]['lr']
        return out

    def train_iteration(self) -> dict:
        start = time.perf_counter()
        stats = self.update(self.collect())
        self.iteration += 1
        recent = self.finished_returns[-200:]
        stats.update(iteration=self.iteration, env_steps=self.env_steps,
                     episode_return=float(np.mean(recent)) if recent else float('nan'),
                     seconds=time.perf_counter() - start)
        return stats

    # ------------------------------------------------------------------------------ checkpoints
    def checkpoint_payload(self) -> dict:
        st = self.sim.state
        return {
            'ppo_config': dataclasses.asdict(self.config),
            'optimiser': self.optimiser.state_dict(), 'iteration': self.iteration,
            'env_steps': self.env_steps, 'torch_rng': torch.get_rng_state(),
            'numpy_rng': rng_to_payload(self.rng),
            'sim_state': {f.name: torch.from_numpy(np.ascontiguousarray(getattr(st, f.name)))
                          for f in dataclasses.fields(SimState)},
            'episode_return': torch.from_numpy(self.episode_return.copy()),
            'recurrent_state': list(self.state) if self.state is not None else [],
            'finished_returns': torch.tensor(self.finished_returns[-1000:], dtype=torch.float64),
        }

    def save(self, path):
        save_teacher(path, self.model, self.checkpoint_payload())

    def restore(self, path):
        payload = torch.load(path, map_location='cpu', weights_only=True)
        self.model.load_state_dict(payload['state_dict'])
        optimiser = payload['optimiser']
        params = [p for group in self.optimiser.param_groups for p in group['params']]
        road = {id(p) for p in self.model.road_enc.parameters()}
        for index, moments in optimiser['state'].items():
            # a run saved before the route-token type: its road encoder's moments get the zero
            # column its weights got (policy.with_route_type_column)
            if id(params[int(index)]) in road:
                for key, value in moments.items():
                    if torch.is_tensor(value):
                        moments[key] = with_route_type_column(value, params[int(index)])
        self.optimiser.load_state_dict(optimiser)
        self.iteration, self.env_steps = int(payload['iteration']), int(payload['env_steps'])
        torch.set_rng_state(payload['torch_rng'])
        self.rng = rng_from_payload(payload['numpy_rng'])
        for name, value in payload['sim_state'].items():
            getattr(self.sim.state, name)[...] = value.numpy()
        self.sim.refresh()
        self.episode_return = payload['episode_return'].numpy().copy()
        self.state = tuple(s.to(self.device) for s in payload['recurrent_state']) \
            if payload['recurrent_state'] else None
        self.finished_returns = payload['finished_returns'].tolist()
