"""Gymnasium vector-environment adapter over the batched simulator core.

`DrivingVectorEnv` exposes the simulator as a `gymnasium.vector.VectorEnv` so any RL library that
speaks Gymnasium can train on it. Observations are a Dict of the simulator's batched arrays;
actions are continuous (acceleration m/s^2, steering rad) within the vehicle bounds. Episodes are
truncated at the end of each scene's log (never terminated: the paper's teacher drives on
through infractions) and reset in the same step onto a randomly drawn scene; the final
observation of a finished episode is in infos['final_obs'] (autoreset mode SAME_STEP).
"""
from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space

from opted_sim import kernels as K
from opted_sim.bank import SceneBank
from opted_sim.rewards import DenseRouteReward
from opted_sim.simulator import SimConfig, Simulator


def single_observation_space(config: SimConfig) -> gym.spaces.Dict:
    m, r = config.max_agents, config.road_slots
    box = lambda *shape: gym.spaces.Box(-np.inf, np.inf, shape, np.float32)  # noqa: E731
    return gym.spaces.Dict({
        'ego': box(K.EGO_FEATURES), 'agents': box(m, K.AGENT_FEATURES),
        'agent_mask': gym.spaces.MultiBinary(m), 'roads': box(r, K.ROAD_FEATURES),
        'road_type': gym.spaces.Box(0, K.ROUTE_TOKEN_TYPE, (r,), np.int8),
        'road_mask': gym.spaces.MultiBinary(r)})


class DrivingVectorEnv(gym.vector.VectorEnv):
    metadata = {'autoreset_mode': AutoresetMode.SAME_STEP}

    def __init__(self, bank: SceneBank, num_envs: int, config: SimConfig = SimConfig(),
                 reward_fn=DenseRouteReward(), seed: int | None = None):
        self.sim = Simulator(bank, num_envs, config)
        self.num_envs = num_envs
        self.reward_fn = reward_fn
        v = config.vehicle
        self.single_action_space = gym.spaces.Box(
            np.array([v.min_accel, -v.max_steer], np.float32),
            np.array([v.max_accel, v.max_steer], np.float32))
        self.action_space = batch_space(self.single_action_space, num_envs)
        self.single_observation_space = single_observation_space(config)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self._rng = np.random.default_rng(seed)

    def _obs(self) -> dict:
        o = self.sim.obs
        return {'ego': o.ego.copy(), 'agents': o.agents.copy(),
                'agent_mask': o.agent_mask.astype(np.int8), 'roads': o.roads.copy(), 'road_type': o.road_type.copy(),
                'road_mask': o.road_mask.astype(np.int8)}

    def _draw_scenes(self, count: int) -> np.ndarray:
        return self._rng.integers(0, self.sim.bank.num_scenes, count)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        scenes = (np.asarray(options['scenes']) if options and 'scenes' in options
                  else self._draw_scenes(self.num_envs))
        self.sim.reset(scenes)
        return self._obs(), {'scene': self.sim.state.scene.copy()}

    def step(self, actions):
        _, measurements, terminated, truncated = self.sim.step(np.asarray(actions, np.float64))
        rewards = self.reward_fn(measurements)
        infos = {'collision': measurements.collision.copy(), 'offroad': measurements.offroad.copy(),
                 'progress': measurements.progress.copy(),
                 'goal_reached': measurements.goal_reached.copy(),
                 'goal_first': measurements.goal_first.copy()}
        done = np.nonzero(terminated | truncated)[0]
        if len(done):
            infos['final_obs'] = self._obs()
            infos['_final_obs'] = terminated | truncated
            self.sim.reset(self._draw_scenes(len(done)), envs=done)
        return self._obs(), rewards, terminated, truncated.copy(), infos
