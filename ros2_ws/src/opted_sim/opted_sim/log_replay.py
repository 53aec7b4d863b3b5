"""Consistency of the simulator with its logs: inverse-dynamics replay and log replay.

- inverse replay: drive each ego with the actions `dynamics.inverse_actions` recovers from its
  log and measure the average displacement from the log over the whole episode;
- log replay: place the ego on its logged pose at every step and count at-fault collisions and
  off-road events (a human log should have none: the rest is label noise or a simulator bug).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from opted_sim.kernels import FRONT, LATERAL
from opted_sim.simulator import Simulator


@dataclass(frozen=True)
class ReplayReport:
    scene_ids: tuple[str, ...]
    inverse_ade_m: np.ndarray      # (S,) m, mean centre displacement over valid log steps
    at_fault_collision: np.ndarray  # (S,) bool, log replay
    offroad: np.ndarray            # (S,) bool, log replay
    first_event_step: np.ndarray   # (S,) int64, -1 where none

    def summary(self, ade_threshold_m: float = 0.5) -> dict:
        clean = ~(self.at_fault_collision | self.offroad)
        return {'episodes': len(self.scene_ids),
                'inverse_ade_below_threshold': float(np.mean(self.inverse_ade_m < ade_threshold_m)),
                'inverse_ade_median_m': float(np.median(self.inverse_ade_m)),
                'log_replay_clean': float(np.mean(clean)),
                'log_replay_at_fault': int(self.at_fault_collision.sum()),
                'log_replay_offroad': int(self.offroad.sum())}


def replay_report(sim: Simulator) -> ReplayReport:
    """Run both replays on one env per bank scene (sim.num_envs must equal the scene count)."""
    bank = sim.bank
    n = bank.num_scenes
    if sim.num_envs != n:
        raise ValueError(f'replay_report needs one env per scene ({n}), got {sim.num_envs}')
    envs = np.arange(n)
    ego = bank.ego_agent
    last = bank.num_steps - 1
    horizon = int(last.max())
    sim.reset(envs)
    err_sum = np.zeros(n)
    err_count = np.zeros(n)
    for _ in range(horizon):
        t = np.minimum(sim.state.t, sim.expert_actions.shape[1] - 1)
        sim.step(sim.expert_actions[envs, t])
        valid = bank.agent_valid[ego, sim.state.t]
        err = np.linalg.norm(sim.measurements.ego_centre[:, :2] - bank.agent_xy[ego, sim.state.t],
                             axis=1)
        err_sum += np.where(valid, err, 0.0)
        err_count += valid
    ade = err_sum / np.maximum(err_count, 1)

    at_fault = np.zeros(n, bool)
    offroad = np.zeros(n, bool)
    first = np.full(n, -1, np.int64)
    for step in range(horizon + 1):
        steps = np.minimum(step, last)
        sim.set_ego_state(envs, envs, steps, sim.log_ego_state(envs, steps), reset_episode=step == 0)
        valid = bank.agent_valid[ego, steps] & (step <= last)
        hit = valid & np.isin(sim.measurements.collision, (FRONT, LATERAL))
        off = valid & sim.measurements.offroad
        first[(hit | off) & (first < 0)] = step
        at_fault |= hit
        offroad |= off
    return ReplayReport(bank.scene_ids, ade, at_fault, offroad, first)


def main(argv=None) -> int:
    """`scripts/opted log-replay`: both replays on a scene set, with the exceptions."""
    import argparse
    import json
    from opted_sim.bank import pack_scenes
    from opted_sim.scenes.sources import load_scene_set

    parser = argparse.ArgumentParser(
        prog='opted log-replay',
        description='Replay every real ego-episode through the simulator: inverse-dynamics '
                    'actions (ADE to the log) and the log itself (collisions, off-road).')
    parser.add_argument('--scenes', default='womd:all',
                        help='scene set: a named set or your own files (docs/scenes.md)')
    parser.add_argument('--ade-threshold', type=float, default=0.5, help='m')
    args = parser.parse_args(argv)
    bank = pack_scenes(load_scene_set(args.scenes))
    report = replay_report(Simulator(bank, bank.num_scenes))
    summary = report.summary(args.ade_threshold)
    print(f"{summary['episodes']} ego-episodes")
    print(f"inverse replay: {100 * summary['inverse_ade_below_threshold']:.1f} % within "
          f"{args.ade_threshold} m ADE (median {summary['inverse_ade_median_m']:.3f} m)")
    print(f"log replay: {100 * summary['log_replay_clean']:.1f} % without at-fault collision or "
          f"off-road ({summary['log_replay_at_fault']} at-fault, {summary['log_replay_offroad']} "
          f"off-road)")
    for i in np.argsort(-report.inverse_ade_m):
        if report.inverse_ade_m[i] < args.ade_threshold:
            break
        print(f'  inverse ADE {report.inverse_ade_m[i]:7.2f} m  {report.scene_ids[i]}')
    for i in np.nonzero(report.at_fault_collision | report.offroad)[0]:
        kinds = [k for k, f in (('at-fault collision', report.at_fault_collision[i]),
                                ('off-road', report.offroad[i])) if f]
        print(f"  log replay {' + '.join(kinds)} from step {report.first_event_step[i]}: "
              f"{report.scene_ids[i]}")
    print(json.dumps(summary))
    return 0
