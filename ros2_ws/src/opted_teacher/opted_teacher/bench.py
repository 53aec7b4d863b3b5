"""`scripts/opted bench ppo` and `scripts/opted bench label` (last line: one JSON object)."""
from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from opted_sim.bank import pack_scenes
from opted_sim.rewards import DenseRouteReward
from opted_sim.scenes.sources import load_scene_set
from opted_sim.simulator import SimConfig, Simulator
from opted_teacher.lambda_labeller import Lambda, TorchTeacher
from opted_teacher.policy import TeacherConfig, build_teacher
from opted_teacher.ppo import PPOConfig, PPOTrainer


def _parser(prog: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog)
    p.add_argument('--scenes', default='womd:train', help='scene set')
    p.add_argument('--max-agents', type=int, default=32)
    p.add_argument('--max-roads', type=int, default=64)
    p.add_argument('--width', type=int, default=64)
    p.add_argument('--threads', type=int, default=2, help='torch threads (2 cores)')
    return p


def _simulator(args, num_envs: int) -> Simulator:
    """The benchmarks' simulator over the chosen scenes, torch threads set."""
    torch.set_num_threads(args.threads)
    bank = pack_scenes(load_scene_set(args.scenes))
    return Simulator(bank, num_envs, SimConfig(max_agents=args.max_agents,
                                               max_roads=args.max_roads))


def ppo(argv=None) -> int:
    p = _parser('opted bench ppo')
    p.add_argument('--num-envs', type=int, default=256)
    p.add_argument('--iterations', type=int, default=3)
    args = p.parse_args(argv)
    sim = _simulator(args, args.num_envs)
    trainer = PPOTrainer(sim, DenseRouteReward(), PPOConfig(num_envs=args.num_envs),
                         TeacherConfig(width=args.width))
    trainer.train_iteration()                                  # compile and warm up
    start, steps = time.perf_counter(), trainer.env_steps
    for _ in range(args.iterations):
        trainer.train_iteration()
    rate = (trainer.env_steps - steps) / (time.perf_counter() - start)
    print(f'PPO (attention teacher, width {args.width}, {args.max_agents} agents / '
          f'{args.max_roads} roads, {args.num_envs} envs, {args.threads} threads): '
          f'{rate:,.0f} env steps/s end to end')
    print(json.dumps({'ppo_env_steps_per_s': round(rate)}))
    return 0


def label(argv=None) -> int:
    p = _parser('opted bench label')
    p.add_argument('--batch', type=int, default=512)
    p.add_argument('--rounds', type=int, default=3)
    args = p.parse_args(argv)
    sim = _simulator(args, 1)
    bank = sim.bank
    labeller = Lambda(sim, TorchTeacher(build_teacher(TeacherConfig(width=args.width))), 40)
    rng = np.random.default_rng(0)
    scenes = rng.integers(0, bank.num_scenes, args.batch)
    steps = np.minimum(rng.integers(0, 50, args.batch), bank.num_steps[scenes] - 2)
    ego = sim.log_ego_state(scenes, steps)
    times = 0.5 * np.arange(1, 9)
    labeller.label(scenes, steps, ego, times)
    start = time.perf_counter()
    for _ in range(args.rounds):
        labeller.label(scenes, steps, ego, times)
    rate = args.batch * args.rounds / (time.perf_counter() - start)
    print(f'Lambda, K = 40 (4 s), batch {args.batch}, {args.threads} threads: {rate:,.0f} labels/s')
    print(json.dumps({'labels_per_s_k40': round(rate)}))
    return 0
