"""Lambda, the labelling function of OPTED (Sec. III-C): place the frozen teacher at each student
state in forked copies of the render-free simulator, let it drive K steps with its mean actions
over the bicycle model and log-replayed traffic, and resample the rear-axle positions it drives
through to the student's waypoint times, in the student's base_link frame at the state.
Given perceived agents (perception.py) instead, the traffic is those objects extrapolated at
constant velocity, the way a real stack without the log's future would have to label.

Batched and deterministic. A teacher is anything with `act(sim) -> (mean, std)`, both (N, 2) in
physical units (acceleration m/s^2, steering rad), read from the simulator's current state. One
that keeps no state between calls says so with `concurrent = True`: Lambda then drives it from
several threads, and acts only for the states whose log still has steps to drive (a state 2 s
before the log's end needs 20 of the K steps, not 40).
"""
from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from typing import Protocol, Sequence

import numpy as np
import torch

from opted_sim.bank import with_agents
from opted_sim.simulator import SimConfig, Simulator
from opted_teacher.inference import AttentionInference, tensor_versions
from opted_teacher.labeller import (
    LabelBatch, LabelRequestError, StudentStates, UnknownSceneError, validate_times,
)
from opted_teacher.perception import PerceivedAgents, constant_velocity_tracks
from opted_teacher.policy import ACTION_SCALE, AttentionTeacher, TeacherEnsemble
from opted_teacher.ppo import obs_to_torch
from opted_teacher.workers import in_worker, run_parts


class Teacher(Protocol):
    def act(self, sim: Simulator) -> tuple[np.ndarray, np.ndarray]:
        ...


class TorchTeacher:
    """A trained teacher network as a Lambda teacher (mean actions; recurrent ones start fresh).

    An AttentionTeacher runs through `AttentionInference` (the same mean actions up to float32
    rounding at a fraction of the cost), rebuilt whenever the module's weights have changed; a
    TeacherEnsemble through one per member, averaged as its forward averages them."""

    def __init__(self, model: torch.nn.Module):
        self.model = model.eval()
        self._state = None
        self._fast, self._fast_key = None, None
        self._scale = torch.tensor(ACTION_SCALE)

    def reset(self, batch: int):
        self._state = self.model.initial_state(batch)
        self._inference()

    @property
    def concurrent(self) -> bool:
        """act may run in several threads at once (on different simulators): no recurrent state."""
        return type(self.model) in (AttentionTeacher, TeacherEnsemble)

    def _inference(self):
        """The AttentionInference of each attention teacher in the model (None: a recurrent one)."""
        if not self.concurrent:
            return None
        tensors = [*self.model.parameters(), *self.model.buffers()]
        key = tensor_versions(tensors)
        if key != self._fast_key:
            members = self.model.members if type(self.model) is TeacherEnsemble else [self.model]
            self._fast, self._fast_key = [AttentionInference(m) for m in members], key
        return self._fast

    def act(self, sim: Simulator):
        fast = self._inference()
        with torch.inference_mode():
            obs = obs_to_torch(sim.obs)
            if fast is not None:
                outs = [member(obs) for member in fast]
                mean, log_std = outs[0] if len(outs) == 1 else (
                    torch.stack(x).mean(0) for x in zip(*outs))
            else:
                if self._state is not None and self._state[0].shape[0] != sim.num_envs:
                    self.reset(sim.num_envs)
                mean, log_std, _, self._state = self.model(obs, self._state)
            std = (log_std.exp() * self._scale).expand_as(mean)
            return (mean * self._scale).double().numpy(), std.double().numpy()


class LogReplayTeacher:
    """Drives the recovered log actions of each scene at the env's current step (a reference
    teacher for tests and for measuring the labelling path itself)."""

    concurrent = True

    def act(self, sim: Simulator):
        t = np.minimum(sim.state.t, sim.expert_actions.shape[1] - 1)
        mean = sim.expert_actions[sim.state.scene, t]
        return mean, np.full_like(mean, 1e-3)


@dataclass(frozen=True)
class Labels:
    """waypoints: (B, H, 2) m in base_link at each state; valid: (B, H) bool (False beyond the
    end of the scene log); action_mean, action_std: (B, 2) teacher action distribution at s_t;
    rollout: (B, K + 1, 3) the teacher's rear-axle x, y, yaw in the scene frame."""

    waypoints: np.ndarray
    valid: np.ndarray
    action_mean: np.ndarray
    action_std: np.ndarray
    rollout: np.ndarray


class Lambda:
    """workers: threads that each drive a contiguous part of a batch, for a teacher that can act
    from several threads at once (`concurrent`, e.g. a TorchTeacher over an AttentionTeacher; any
    other teacher drives the whole batch in the calling thread). Each worker has one torch thread;
    the simulator's kernels and torch release the GIL, so the parts run on separate cores. None: 2
    where the machine has two cores or more and each part gets at least `min_part` states, else 1
    (the calling thread, with its torch threads). The labels do not depend on the split beyond
    float32 rounding."""

    min_part = 32

    def __init__(self, sim: Simulator, teacher: Teacher, horizon_steps: int = 40,
                 workers: int | None = None):
        self.base, self.teacher, self.horizon_steps = sim, teacher, horizon_steps
        self.dt = sim.config.dt
        self.workers = workers

    @property
    def max_horizon_s(self) -> float:
        return self.horizon_steps * self.dt

    def label(self, scenes: np.ndarray, steps: np.ndarray, ego: np.ndarray,
              times: np.ndarray, agents: Sequence[PerceivedAgents] | None = None) -> Labels:
        """scenes, steps: (B,) bank scene index and log step of each student state; ego: (B, 6)
        dynamics state (rear axle); times: (H,) or (B, H) s after the state; agents: the other
        agents perceived at each state, in place of the scene's logged ones (None: the log)."""
        scenes = np.asarray(scenes, np.int64)
        batch = len(scenes)
        times = np.broadcast_to(np.asarray(times, np.float64), (batch, np.shape(times)[-1]))
        times = validate_times(times, self.max_horizon_s)
        if np.any(scenes < 0) or np.any(scenes >= self.base.bank.num_scenes):
            raise LabelRequestError('scenes: index outside the scene bank')
        steps = np.asarray(steps, np.int64)
        ego = np.asarray(ego, np.float64)
        if agents is None:
            source, sim_scenes = self.base, scenes
        else:
            source, sim_scenes = self._perceived_traffic(scenes, steps, agents), np.arange(batch)
        if hasattr(self.teacher, 'reset'):
            self.teacher.reset(batch)
        # The log steps each state can still drive (at most K). A stateless teacher drives its
        # states longest first, so those still driving at step k are a prefix of the part; the
        # parts deal the sorted states out in turn and get the same work.
        left = np.minimum(source.bank.num_steps[sim_scenes] - 1 - steps, self.horizon_steps)
        if getattr(self.teacher, 'concurrent', False):
            order = np.argsort(-left, kind='stable')
            n = self._parts(batch)
            parts = [order[p::n] for p in range(n)]
        else:
            parts, left = [np.arange(batch)], np.full(batch, self.horizon_steps)
        jobs = [(source, sim_scenes[p], steps[p], ego[p], left[p]) for p in parts]
        results = run_parts(lambda job: self._drive(*job), jobs)
        rows = np.concatenate(parts)
        mean0, std0, rollout, reached = (_unpermute(np.concatenate(r), rows) for r in zip(*results))
        return Labels(*_resample(rollout, reached, times, self.dt), mean0, std0, rollout)

    def _parts(self, batch: int) -> int:
        if not getattr(self.teacher, 'concurrent', False) or in_worker():
            return 1                  # (a label call from a worker runs inline: no deadlock)
        if self.workers is not None:
            return max(1, min(self.workers, batch))
        return 2 if (os.cpu_count() or 1) >= 2 and batch >= 2 * self.min_part else 1

    def _drive(self, source: Simulator, scenes, steps, ego, left):
        """The teacher's K-step rollout from each state, in a fork of `source` (one env a state).
        left: (B,) the steps each state's log has left to drive, non-increasing; from step k on
        only the states with left >= k are stepped and acted for (the others stay where they
        are, as the simulator keeps an env at the end of its log)."""
        batch = len(scenes)
        sim = source.fork(np.zeros(batch, np.int64))
        sim.set_ego_state(np.arange(batch), scenes, steps, ego, reset_episode=True)
        mean0, std0 = self.teacher.act(sim)
        rollout = np.zeros((batch, self.horizon_steps + 1, 3))
        rollout[:, 0] = sim.state.ego[:, :3]
        reached = np.zeros((batch, self.horizon_steps + 1), bool)
        reached[:, 0] = True
        mean = mean0
        driving = np.count_nonzero(left[:, None] >= np.arange(self.horizon_steps + 2), 0)
        for k in range(1, self.horizon_steps + 1):
            live, nxt = int(driving[k]), int(driving[k + 1])      # states stepped at k, k + 1
            part = sim if live == batch else sim.shard(0, live) if live else None
            if part is not None:
                before = part.state.t.copy()
                part.step(mean[:live])
                reached[:live, k] = part.state.t > before   # the log had a step left to drive
            rollout[:, k] = sim.state.ego[:, :3]
            if k < self.horizon_steps and nxt:             # (the last state's action is unused)
                mean, _ = self.teacher.act(sim if nxt == batch else sim.shard(0, nxt))
        return mean0, std0, rollout, reached

    def _perceived_traffic(self, scenes, steps, agents) -> Simulator:
        """One env per state over a bank whose scene b is scenes[b] with agents[b] extrapolated."""
        if len(agents) != len(scenes):
            raise LabelRequestError(f'agents: {len(agents)} perceptions for {len(scenes)} states')
        bank = self.base.bank
        tracks = constant_velocity_tracks(agents, steps, self.horizon_steps, self.dt,
                                          bank.agent_xy.shape[1])
        return Simulator(with_agents(bank, scenes, tracks), len(scenes), self.base.config)


def _unpermute(values, rows):
    """values[i] belongs to state rows[i]: the same in the states' order."""
    out = np.empty_like(values)
    out[rows] = values
    return out


def _resample(rollout, reached, times, dt):
    """Positions at `times` (B, H) in base_link at rollout[:, 0], linear in time."""
    x0, y0, yaw0 = rollout[:, 0, 0:1], rollout[:, 0, 1:2], rollout[:, 0, 2:3]
    c, s = np.cos(yaw0), np.sin(yaw0)
    dx, dy = rollout[:, :, 0] - x0, rollout[:, :, 1] - y0
    local = np.stack([c * dx + s * dy, -s * dx + c * dy], -1)          # (B, K + 1, 2)
    u = times / dt
    lo = np.clip(np.floor(u).astype(np.int64), 0, rollout.shape[1] - 2)
    w = (u - lo)[..., None]
    rows = np.arange(len(times))[:, None]
    points = (1 - w) * local[rows, lo] + w * local[rows, lo + 1]
    valid = reached[rows, lo] & (reached[rows, lo + 1] | (w[..., 0] == 0))
    return points, valid


class TeacherLabeller:
    """The Labeller contract (labeller.py) over Lambda: scenes are named by their scene_id."""

    def __init__(self, labeller: Lambda):
        self.labeller = labeller
        self.max_horizon_s = labeller.max_horizon_s
        self.index = {sid: i for i, sid in enumerate(labeller.base.bank.scene_ids)}

    def label(self, states: StudentStates, times: np.ndarray) -> LabelBatch:
        missing = [s for s in states.scene_ids if s not in self.index]
        if missing:
            raise UnknownSceneError(f"state.scene_id: '{missing[0]}' is not loaded")
        scenes = np.array([self.index[s] for s in states.scene_ids], np.int64)
        steps = np.asarray(states.steps, np.int64)
        if np.any(steps < 0) or np.any(steps >= self.labeller.base.bank.num_steps[scenes] - 1):
            raise LabelRequestError('state.step: outside the scene log')
        labels = self.labeller.label(scenes, steps, states.ego, times, states.agents)
        return LabelBatch(labels.waypoints, labels.valid, labels.action_mean, labels.action_std)


# The simulator settings a teacher checkpoint records (`train-teacher`) and is driven with.
RECORDED_SIM_SETTINGS = ('max_agents', 'max_roads', 'goal_beyond_end_m', 'long_scene_s',
                         'goal_observation', 'view_fov_deg', 'view_origin_m', 'route_tokens',
                         'route_spacing_m')


def recorded_sim_config(config: SimConfig) -> dict:
    """The `sim_config` entry of a teacher checkpoint trained in `config`."""
    return {name: getattr(config, name) for name in RECORDED_SIM_SETTINGS}


def teacher_sim_config(payload: dict, max_agents: int = 63, max_roads: int = 200) -> SimConfig:
    """The simulator settings a teacher checkpoint was trained with (`recorded_sim_config`); where
    it does not record one, SimConfig's default stands, and for its observation size the one given
    here (that of checkpoints from before it was recorded)."""
    sim = payload.get('sim_config', {})
    config = SimConfig(max_agents=max_agents, max_roads=max_roads)
    return dataclasses.replace(config, **{
        name: type(getattr(config, name))(sim[name]) for name in RECORDED_SIM_SETTINGS
        if name in sim})


def lambda_from_checkpoint(path, bank, horizon_steps: int = 40,
                           goal_beyond_end_m: float | None = None) -> Lambda:
    """Lambda over `bank` with the frozen teacher of a checkpoint, in the simulator settings it
    was trained with; `goal_beyond_end_m` (not None) overrides where its route goal at the log's
    end lies (SimConfig.goal_beyond_end_m)."""
    from opted_teacher.policy import load_teacher
    model, payload = load_teacher(path)
    config = teacher_sim_config(payload)
    if goal_beyond_end_m is not None:
        config = dataclasses.replace(config, goal_beyond_end_m=goal_beyond_end_m)
    return Lambda(Simulator(bank, 1, config), TorchTeacher(model), horizon_steps)
