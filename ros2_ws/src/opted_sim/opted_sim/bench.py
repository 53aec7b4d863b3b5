"""`scripts/opted bench sim`: simulator throughput with full observations, on one core.

Prints readable lines, then one JSON object as the last line (keys agent_steps_per_s_b1,
agent_steps_per_s_b64, agent_steps_per_s_b512, fork40_states_per_s, highway_env_steps_per_s,
peak_rss_mb). An agent-step is one controlled ego advanced by one 0.1 s step, with collision,
off-road, route, lane and goal measurements and its 63-agent / 200-segment observation written.
highway-env runs in a throwaway venv (cache/bench-highway-env) for the comparison.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time

import numpy as np

from opted_sim.bank import pack_scenes
from opted_sim.scenes.sources import REPO, WOMD_DIR
from opted_sim.scenes.womd import load_womd_dir
from opted_sim.simulator import Simulator

HIGHWAY_ENV = 'highway-env==1.12.1'
HIGHWAY_SCRIPT = '''
import time, gymnasium as gym, highway_env  # noqa: F401
env = gym.make("highway-fast-v0")
env.reset(seed=0)
steps, start = 0, time.perf_counter()
while time.perf_counter() - start < {seconds}:
    _, _, term, trunc, _ = env.step(env.action_space.sample())
    steps += 1
    if term or trunc:
        env.reset()
print(steps / (time.perf_counter() - start))
'''


def _throughput(bank, batch: int, seconds: float, rng, policy: str) -> float:
    """Agent-steps/s of `batch` envs. policy 'log': the recovered log actions plus Gaussian noise
    (a driver that stays near its route, as trained policies do); 'random': uniform random
    accelerations and steering each step (wanders off the precomputed grid more often)."""
    sim = Simulator(bank, batch)
    sim.reset(np.arange(batch) % bank.num_scenes)
    last = sim.expert_actions.shape[1] - 1
    noise = rng.normal(0.0, [0.5, 0.02], (64, batch, 2))
    uniform = np.stack([rng.uniform(-4, 4, (64, batch)), rng.uniform(-0.3, 0.3, (64, batch))], -1)

    def actions(k):
        if policy == 'random':
            return uniform[k % 64]
        return sim.expert_actions[sim.state.scene, np.minimum(sim.state.t, last)] + noise[k % 64]

    sim.step(actions(0))                                # compile outside the timing
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        _, _, _, truncated = sim.step(actions(steps))
        steps += 1
        if truncated.any():
            done = np.nonzero(truncated)[0]
            sim.reset(sim.state.scene[done], envs=done)
    return batch * steps / (time.perf_counter() - start)


def _fork40(bank, rounds: int) -> float:
    sim = Simulator(bank, 512)
    sim.reset(np.arange(512) % bank.num_scenes)
    for _ in range(10):
        sim.step(np.zeros((512, 2)))
    actions = np.tile([0.5, 0.0], (512, 1))
    sim.fork(np.arange(512)).step(actions)              # compile
    start = time.perf_counter()
    for _ in range(rounds):
        child = sim.fork(np.arange(512))
        for _ in range(40):
            child.step(actions)
    return 512 * rounds / (time.perf_counter() - start)


def _highway_env(seconds: float) -> tuple[float | None, str]:
    venv = REPO / 'cache' / 'bench-highway-env'
    python = venv / 'bin' / 'python'
    if not python.exists():
        print(f'installing {HIGHWAY_ENV} into a throwaway venv at {venv} ...', flush=True)
        try:
            subprocess.run(['python3.11', '-m', 'venv', str(venv)],
                           check=True, capture_output=True)
            subprocess.run([str(python), '-m', 'pip', 'install', '-q', HIGHWAY_ENV], check=True,
                           capture_output=True, timeout=900)
        except (subprocess.SubprocessError, OSError) as exc:
            return None, f'could not install {HIGHWAY_ENV}: {exc}'
    env = dict(os.environ, SDL_VIDEODRIVER='dummy', OMP_NUM_THREADS='1')
    env.pop('PYTHONPATH', None)
    try:
        out = subprocess.run(['taskset', '-c', '0', str(python), '-c',
                              HIGHWAY_SCRIPT.format(seconds=seconds)], check=True,
                             capture_output=True, text=True, env=env, timeout=600)
        return float(out.stdout.strip().splitlines()[-1]), 'ok'
    except (subprocess.SubprocessError, OSError, ValueError) as exc:
        return None, f'highway-env run failed: {exc}'


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog='opted bench sim', description=__doc__.splitlines()[0])
    parser.add_argument('--seconds', type=float, default=5.0, help='timing window per batch size')
    parser.add_argument('--data', default=str(WOMD_DIR), help='WOMD scene folder')
    parser.add_argument('--skip-highway-env', action='store_true', help='do not run highway-env')
    args = parser.parse_args(argv)
    try:
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})   # one core
    except (AttributeError, OSError):
        pass
    rng = np.random.default_rng(0)
    scenes = load_womd_dir(args.data)
    bank = pack_scenes(scenes)
    print(f'{bank.num_scenes} real WOMD ego-episodes, 63 agent / 200 road-segment observations, '
          f'one core')
    result = {}
    for batch in (1, 64, 512):
        rate = _throughput(bank, batch, args.seconds, rng, 'log')
        result[f'agent_steps_per_s_b{batch}'] = round(rate)
        print(f'batch {batch:4d}: {rate:12,.0f} agent-steps/s (log actions + noise)')
    rate = _throughput(bank, 512, args.seconds, rng, 'random')
    result['agent_steps_per_s_b512_random_actions'] = round(rate)
    print(f'batch  512: {rate:12,.0f} agent-steps/s (uniform random actions)')
    result['fork40_states_per_s'] = round(_fork40(bank, rounds=3))
    print(f'fork 512 states + 40 steps: {result["fork40_states_per_s"]:,} states/s')
    if args.skip_highway_env:
        result['highway_env_steps_per_s'] = None
    else:
        rate, status = _highway_env(args.seconds)
        result['highway_env_steps_per_s'] = None if rate is None else round(rate, 1)
        if rate is None:
            print(status)
        else:
            ratio = result['agent_steps_per_s_b512'] / rate
            print(f'highway-env highway-fast-v0: {rate:,.1f} steps/s; ours at batch 512 is '
                  f'{ratio:,.0f}x faster')
            result['ratio_vs_highway_env_b512'] = round(ratio)
    result['peak_rss_mb'] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
    print(f'peak RSS {result["peak_rss_mb"]} MB')
    print(json.dumps(result))
    return 0


if __name__ == '__main__':
    sys.exit(main())
