"""Closed-loop evaluation of a vectorized policy in the render-free simulator.

A policy is anything with `act(sim) -> (mean, std)` ((N, 2) physical actions from the simulator's
current state); it drives every scene of a bank from its first step to the end of its log (the
first `warmup_steps` follow the log), and the episodes are scored with `metrics`.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from opted_sim import metrics
from opted_sim.bank import SceneBank
from opted_sim.simulator import SimConfig, Simulator


@dataclass(frozen=True)
class Driven:
    """Recorded episodes: `batch` for scoring, plus the human logs for the jerk comparison."""

    batch: metrics.EpisodeBatch
    log_yaw: np.ndarray      # (N, T) the ego's logged yaw

    @staticmethod
    def of(bank: SceneBank, xy: np.ndarray, yaw: np.ndarray, alive: np.ndarray,
           collision: np.ndarray, offroad: np.ndarray, warmup_steps: int) -> 'Driven':
        """Episodes of the bank's N scenes (in bank order) from what was recorded per step:
        xy (N, T, 2) box centre, yaw (N, T), alive (N, T) prefix mask, collision (N, T) kind,
        offroad (N, T); the human logs come from the bank."""
        j = bank.ego_agent
        batch = metrics.EpisodeBatch(ego_xy=xy, ego_yaw=yaw, alive=alive, collision=collision,
                                     offroad=offroad, log_xy=bank.agent_xy[j].astype(np.float64),
                                     log_valid=bank.agent_valid[j], warmup_steps=warmup_steps)
        return Driven(batch, bank.agent_yaw[j].astype(np.float64))


def drive(bank: SceneBank, policy, config: SimConfig = SimConfig(), chunk: int = 512) -> Driven:
    n, steps = bank.num_scenes, int(bank.num_steps.max())
    xy = np.zeros((n, steps, 2))
    yaw = np.zeros((n, steps))
    alive = np.zeros((n, steps), bool)
    collision = np.zeros((n, steps), np.int8)
    offroad = np.zeros((n, steps), bool)
    base = None
    for lo in range(0, n, chunk):
        rows = np.arange(lo, min(n, lo + chunk))
        sim = Simulator(bank, len(rows), config) if base is None else base.fork(
            np.zeros(len(rows), np.int64))
        base = base or sim
        sim.reset(rows)
        if hasattr(policy, 'reset'):
            policy.reset(len(rows))
        for t in range(steps):
            m = sim.measurements
            live = t <= bank.num_steps[rows] - 1
            xy[rows, t], yaw[rows, t] = m.ego_centre[:, :2], m.ego_centre[:, 2]
            collision[rows, t], offroad[rows, t], alive[rows, t] = m.collision, m.offroad, live
            if t < steps - 1:
                sim.step(policy.act(sim)[0])
    return Driven.of(bank, xy, yaw, alive, collision, offroad, config.warmup_steps)


def evaluate(driven: Driven, config: metrics.MetricsConfig = metrics.MetricsConfig()) -> dict:
    """The aggregate metrics plus jerk W1 to the human logs of the same scenes."""
    b = driven.batch
    out = metrics.aggregate(metrics.evaluate_scenes(b, config))
    from_warmup = np.arange(b.ego_xy.shape[1]) >= b.warmup_steps
    out.update(metrics.jerk_wasserstein(b.ego_xy, b.ego_yaw, b.alive & from_warmup, b.log_xy,
                                        driven.log_yaw, b.log_valid & from_warmup, config))
    return out
