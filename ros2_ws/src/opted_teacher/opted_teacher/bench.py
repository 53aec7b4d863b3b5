"""`scripts/opted bench ppo`, `bench label` and `bench teacher` (last line: one JSON object)."""
from __future__ import annotations

import argparse
import dataclasses
import json
import time

import numpy as np
import torch

from opted_common.paths import repo_root
from opted_common.runtime import keep_freed_memory, resolve_device
from opted_common.timing import median_ms
from opted_sim.bank import pack_scenes
from opted_sim.rewards import DenseRouteReward
from opted_sim.scenes.sources import load_scene_set
from opted_sim.simulator import SimConfig, Simulator
from opted_teacher.lambda_labeller import Lambda, TorchTeacher, teacher_sim_config
from opted_teacher.policy import TeacherConfig, build_teacher, load_teacher
from opted_teacher.ppo import PPOConfig, PPOTrainer

SHIPPED_TEACHER = repo_root() / 'checkpoints' / 'teacher-attention' / 'teacher.pt'
BASELINE_TEACHERS = (repo_root() / 'checkpoints' / 'teacher-lstm-sparse' / 'teacher.pt',
                     repo_root() / 'checkpoints' / 'teacher-lstm-dense' / 'teacher.pt')


def _kind(config: TeacherConfig) -> str:
    """'attention', 'puffer', or 'attention x3' for an ensemble of three."""
    return config.kind + (f' x{config.members}' if config.members > 1 else '')


def _parser(prog: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog)
    p.add_argument('--scenes', default='womd:train', help='scene set')
    p.add_argument('--max-agents', type=int, default=None,
                   help='partner slots (default: 32, or the --teacher checkpoint\'s)')
    p.add_argument('--max-roads', type=int, default=None,
                   help='road slots (default: 64, or the --teacher checkpoint\'s)')
    p.add_argument('--width', type=int, default=64, help='width of an untrained teacher')
    p.add_argument('--threads', type=int, default=2, help='torch threads (2 cores)')
    return p


def _simulator(args, num_envs: int, config: SimConfig = SimConfig(max_agents=32, max_roads=64)
               ) -> Simulator:
    """The benchmarks' simulator over the chosen scenes, torch threads set; --max-agents and
    --max-roads override `config`'s observation sizes."""
    torch.set_num_threads(args.threads)
    bank = pack_scenes(load_scene_set(args.scenes))
    config = dataclasses.replace(
        config, max_agents=config.max_agents if args.max_agents is None else args.max_agents,
        max_roads=config.max_roads if args.max_roads is None else args.max_roads)
    return Simulator(bank, num_envs, config)


def ppo(argv=None) -> int:
    p = _parser('opted bench ppo')
    p.add_argument('--num-envs', type=int, default=256)
    p.add_argument('--iterations', type=int, default=3)
    p.add_argument('--kind', choices=('attention', 'puffer'), default='attention',
                   help="the teacher network; 'puffer': the PufferDrive LSTM baseline")
    p.add_argument('--bptt-steps', type=int, default=1,
                   help='--kind puffer: back-propagation through time over this many steps')
    p.add_argument('--epochs', type=int, default=PPOConfig.epochs,
                   help="optimisation epochs per rollout (default: train-teacher's)")
    p.add_argument('--minibatches', type=int, default=PPOConfig.minibatches)
    p.add_argument('--device', default='cpu',
                   help="where the network trains: 'cpu', 'cuda[:N]' or 'auto' (train-teacher's "
                        "default: CUDA where torch sees a GPU)")
    args = p.parse_args(argv)
    try:
        device = resolve_device(args.device)
    except ValueError as exc:
        p.error(f'--device: {exc}')
    keep_freed_memory()
    sim = _simulator(args, args.num_envs)
    trainer = PPOTrainer(sim, DenseRouteReward(), PPOConfig(num_envs=args.num_envs,
                                                            bptt_steps=args.bptt_steps,
                                                            epochs=args.epochs,
                                                            minibatches=args.minibatches),
                         TeacherConfig(kind=args.kind, width=args.width), device=device)
    trainer.train_iteration()                                  # compile and warm up
    start, steps = time.perf_counter(), trainer.env_steps
    for _ in range(args.iterations):
        trainer.train_iteration()
    rate = (trainer.env_steps - steps) / (time.perf_counter() - start)
    print(f'PPO ({args.kind} teacher, width {args.width}, {sim.config.max_agents} agents / '
          f'{sim.config.max_roads} roads, {args.num_envs} envs, {args.epochs} epoch(s) of '
          f'{args.minibatches} minibatches, {args.threads} threads, {device}'
          + (f', BPTT {args.bptt_steps} steps' if args.kind == 'puffer' else '') + '): '
          f'{rate:,.0f} env steps/s end to end')
    print(json.dumps({'ppo_env_steps_per_s': round(rate)}))
    return 0


def label(argv=None) -> int:
    p = _parser('opted bench label')
    p.add_argument('--teacher', default=str(SHIPPED_TEACHER),
                   help="teacher checkpoint, labelling in the simulator settings it was trained "
                        "with (default: the shipped one); 'untrained': an untrained attention "
                        "teacher of --width")
    p.add_argument('--batch', type=int, default=512)
    p.add_argument('--rounds', type=int, default=3)
    p.add_argument('--workers', type=int, default=None,
                   help="Lambda's worker threads (default: 2 on two cores or more)")
    args = p.parse_args(argv)
    if args.teacher == 'untrained':
        model, config = build_teacher(TeacherConfig(width=args.width)), SimConfig(max_agents=32,
                                                                                  max_roads=64)
    else:
        model, payload = load_teacher(args.teacher)
        config = teacher_sim_config(payload)
    sim = _simulator(args, 1, config)
    bank = sim.bank
    labeller = Lambda(sim, TorchTeacher(model), 40, workers=args.workers)
    c = model.config
    print(f'teacher: {args.teacher} ({_kind(c)}, width {c.width}, {c.heads} heads); observation '
          f'{sim.config.max_agents} agents / {sim.config.max_roads} roads; {bank.num_scenes} '
          f'scenes of {args.scenes}')
    rng = np.random.default_rng(0)
    scenes = rng.integers(0, bank.num_scenes, args.batch)
    steps = np.minimum(rng.integers(0, 50, args.batch), bank.num_steps[scenes] - 2)
    ego = sim.log_ego_state(scenes, steps)
    times = 0.5 * np.arange(1, 9)
    labeller.label(scenes, steps, ego, times)
    start = time.perf_counter()
    labelled = 0
    for _ in range(args.rounds):
        out = labeller.label(scenes, steps, ego, times)
        labelled += len(out.waypoints)
    rate = labelled / (time.perf_counter() - start)
    workers = labeller._parts(args.batch)
    print(f'Lambda, K = {labeller.horizon_steps} ({labeller.max_horizon_s:g} s), batch '
          f'{args.batch}, {workers} worker thread(s) ({args.threads} torch threads if 1): '
          f'{rate:,.0f} labels/s')
    print(json.dumps({'labels_per_s_k40': round(rate), 'horizon_steps': out.rollout.shape[1] - 1,
                      'labels': labelled, 'waypoints': int(out.waypoints.shape[1]),
                      'valid_fraction': round(float(out.valid.mean()), 4),
                      'teacher': args.teacher, 'max_agents': sim.config.max_agents,
                      'max_roads': sim.config.max_roads, 'batch': args.batch, 'workers': workers,
                      'threads': args.threads}))
    return 0


def teacher(argv=None) -> int:
    """Parameter count and the time of one forward pass over a batch of observations for each
    teacher checkpoint: the module itself, and the path Lambda and evaluation use (TorchTeacher:
    the folded inference for an attention teacher, the module for a recurrent one)."""
    p = _parser('opted bench teacher')
    p.add_argument('--checkpoints', default=','.join(str(x) for x in (SHIPPED_TEACHER,
                                                                       *BASELINE_TEACHERS)),
                   help='comma-separated teacher.pt files (missing ones are skipped)')
    p.add_argument('--batch', type=int, default=512)
    p.add_argument('--repeats', type=int, default=20)
    args = p.parse_args(argv)
    from opted_teacher.ppo import obs_to_torch
    from pathlib import Path
    out = {}
    for path in [Path(x) for x in args.checkpoints.split(',') if x]:
        if not path.is_file():
            print(f'{path}: not found, skipped')
            continue
        model, payload = load_teacher(path)
        model.eval()
        sim = _simulator(args, args.batch, teacher_sim_config(payload))
        sim.reset(np.random.default_rng(0).integers(0, sim.bank.num_scenes, args.batch))
        obs = obs_to_torch(sim.obs)
        actor = TorchTeacher(model)
        actor.reset(args.batch)

        def module():
            model(obs, model.initial_state(args.batch))

        with torch.inference_mode():
            timings = {name: median_ms(fn, args.repeats, warmup=1)[0]
                       for name, fn in (('forward_ms', module), ('act_ms', lambda: actor.act(sim)))}
        params = sum(t.numel() for t in model.parameters())
        c = model.config
        print(f'{path}: {_kind(c)}, {params:,} parameters; batch {args.batch} '
              f'({sim.config.max_agents} agents / {sim.config.max_roads} roads), {args.threads} '
              f"threads: forward {timings['forward_ms']:.1f} ms, TorchTeacher.act "
              f"{timings['act_ms']:.1f} ms (median of {args.repeats})")
        out[str(path)] = {'kind': c.kind, 'members': c.members, 'parameters': params,
                          'batch': args.batch, **timings}
    print(json.dumps(out))
    return 0
