"""`scripts/opted train-teacher`: PPO training of a teacher, resumable, with logs and curves.

A run folder holds: args.json (the run's settings; a resumed run must match them), checkpoint.pt
(latest full state, atomic), log.csv (one row per iteration), curve.png, and teacher.pt (the
model alone, what evaluation and Lambda load). Re-running the same command resumes.
Fine-tuning starts a new run from another run's teacher.pt with --init-from.
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np
import torch

from opted_common.config_flags import add_config_flags, config_values, flag_name, given_values
from opted_common.logs import truncate_log, write_log_row
from opted_common.run_folder import pin_settings, save_figure
from opted_common.runtime import keep_freed_memory, resolve_device
from opted_sim.bank import pack_scenes
from opted_sim.rewards import DenseRouteReward, SparseGoalReward
from opted_sim.scenes.sources import load_scene_set
from opted_sim.simulator import SimConfig, Simulator
from opted_teacher.lambda_labeller import recorded_sim_config
from opted_teacher.policy import TeacherConfig, load_teacher, save_teacher
from opted_teacher.ppo import PPOConfig, PPOTrainer

# PPOConfig fields set from the command line (their flags generated from the dataclass)
PPO_FLAGS = ('num_envs', 'rollout_steps', 'lr', 'epochs', 'minibatches', 'entropy_coef', 'seed',
             'random_start_s', 'bptt_steps', 'bc_coef', 'perturb_fraction', 'perturb_lateral_m',
             'perturb_yaw_rad')
# SimConfig fields set from the command line (their flags generated from the dataclass)
SIM_FLAGS = ('goal_beyond_end_m', 'long_scene_s', 'goal_observation', 'view_fov_deg',
             'route_tokens', 'route_spacing_m')
# the weights of both rewards, each a --reward-<name> flag
REWARD_FIELDS = tuple(dict.fromkeys(f.name for r in (DenseRouteReward, SparseGoalReward)
                                    for f in dataclasses.fields(r)))
SETTINGS = ('scenes', 'kind', 'reward', 'num_envs', 'rollout_steps', 'max_agents', 'max_roads',
            'width', 'lr', 'epochs', 'minibatches', 'entropy_coef', 'seed', 'init_from',
            'bc_init_epochs', 'bptt_steps', 'random_start_s', 'bc_coef', 'bc_scenes',
            'perturb_fraction', 'perturb_lateral_m', 'perturb_yaw_rad', 'goal_beyond_end_m',
            'anneal_lr', 'long_scene_s', 'goal_observation', 'view_fov_deg', 'route_tokens',
            'route_spacing_m', 'reward_overrides')
# the settings of runs recorded before the settings existed
IMPLIED = {'bptt_steps': 1, 'random_start_s': 0.0, 'bc_coef': 0.0, 'bc_scenes': '',
           'perturb_fraction': 0.0, 'perturb_lateral_m': 3.0, 'perturb_yaw_rad': 0.25,
           'goal_beyond_end_m': 0.0, 'anneal_lr': False, 'long_scene_s': SimConfig.long_scene_s,
           'goal_observation': SimConfig.goal_observation, 'view_fov_deg': SimConfig.view_fov_deg,
           'route_tokens': 0, 'route_spacing_m': SimConfig.route_spacing_m, 'reward_overrides': {}}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog='opted train-teacher', description=__doc__.splitlines()[0])
    p.add_argument('--run-dir', type=Path, required=True, help='run folder (resumes if present)')
    p.add_argument('--scenes', default='gen:pretrain:10000', help='training scene set')
    p.add_argument('--kind', choices=('attention', 'puffer'), default='attention')
    p.add_argument('--reward', choices=('dense', 'sparse'), default='dense',
                   help='Eq. (1) or the PufferDrive goal reward')
    p.add_argument('--iterations', type=int, required=True, help='total PPO iterations of the run')
    p.add_argument('--max-agents', type=int, default=32, help='partner tokens observed')
    p.add_argument('--max-roads', type=int, default=64, help='road-segment tokens observed')
    p.add_argument('--width', type=int, default=64)
    p.add_argument('--anneal-lr', action='store_true',
                   help='anneal the learning rate linearly to 0 over --iterations '
                        '(PPOConfig.anneal_iterations)')
    p.add_argument('--init-from', default='', help='teacher.pt to fine-tune from')
    p.add_argument('--bc-init-epochs', type=int, default=0,
                   help='warm start: epochs of behaviour cloning on the logs before PPO '
                        '(a CPU-budget deviation from the paper; 0 = PPO from scratch)')
    p.add_argument('--bc-scenes', default='womd:train',
                   help='scene set whose logged states and actions --bc-coef regularises towards')
    ppo = p.add_argument_group('PPO (PPOConfig)')
    add_config_flags(ppo, PPOConfig, PPO_FLAGS)
    sim = p.add_argument_group(
        'simulator (SimConfig)', 'recorded in the checkpoint: Lambda, evaluate and the benches '
        'drive the teacher with them')
    add_config_flags(sim, SimConfig, SIM_FLAGS,
                     choices={'goal_observation': SimConfig.GOAL_OBSERVATIONS})
    reward = p.add_argument_group(
        'reward (DenseRouteReward for --reward dense, SparseGoalReward for sparse)',
        "unset: the reward's own default; the weights are recorded in the checkpoint "
        '(reward_config) and pinned in the run folder')
    for name in REWARD_FIELDS:
        owner = DenseRouteReward if name in DenseRouteReward.__dataclass_fields__ else \
            SparseGoalReward
        add_config_flags(reward, owner, [name], prefix='reward_', unset_default=True)
    p.add_argument('--checkpoint-every', type=int, default=10, help='iterations')
    p.add_argument('--threads', type=int, default=2, help='torch threads')
    p.add_argument('--device', default='auto',
                   help="where the network trains: 'auto' (CUDA where torch sees a GPU, else "
                        "the CPU), 'cpu' or 'cuda[:N]'; the simulator runs on the CPU")
    return p


def reward_overrides(args, reward_type) -> dict | str:
    """The --reward-* weights given, for `reward_type`; or why one does not apply to it."""
    foreign = [name for name in REWARD_FIELDS if name not in reward_type.__dataclass_fields__
               and getattr(args, 'reward_' + name) is not None]
    if foreign:
        return (f'{flag_name("reward_", foreign[0])}: {reward_type.__name__} (--reward '
                f'{args.reward}) has no such weight')
    return given_values(args, reward_type, prefix='reward_')


def plot_curve(log_path: Path, png: Path):
    plot_curves({log_path.parent.name: log_path}, png)


CURVE_KEYS = ('episode_return', 'mean_reward', 'approx_kl')


def plot_curves(logs: dict, png: Path, smooth: int = 1):
    """Episode return, mean reward and approximate KL against environment steps of one or more
    runs' log.csv (`logs`: label -> path), each curve a running mean over `smooth` iterations."""
    import csv

    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.5))
    for label, log_path in logs.items():
        rows = list(csv.DictReader(open(log_path)))
        if not rows:
            continue
        steps = np.array([float(r['env_steps']) for r in rows])
        for ax, key in zip(axes, CURVE_KEYS):
            values = np.array([float(r[key]) for r in rows])
            if smooth > 1 and len(values) >= smooth:
                values = np.convolve(values, np.ones(smooth) / smooth, mode='valid')
            ax.plot(steps[len(steps) - len(values):], values, label=label)
    for ax, key in zip(axes, CURVE_KEYS):
        ax.set_xlabel('environment steps')
        ax.set_title(key + (f' (running mean of {smooth})' if smooth > 1 else ''))
    if len(logs) > 1:
        axes[0].legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, png)


def curves_main(argv=None) -> int:
    """`scripts/opted teacher-curves`: the learning curves of several train-teacher runs in one
    PNG, to compare levers."""
    p = argparse.ArgumentParser(prog='opted teacher-curves', description=curves_main.__doc__)
    p.add_argument('runs', nargs='+', help='run folders (each with a log.csv), or label=folder')
    p.add_argument('--out', type=Path, required=True, help='the PNG to write')
    p.add_argument('--smooth', type=int, default=10, help='running mean over this many iterations')
    args = p.parse_args(argv)
    logs = {}
    for item in args.runs:
        label, sep, folder = item.partition('=')
        folder = Path(folder if sep else label)
        if not (folder / 'log.csv').is_file():
            p.error(f'{folder}: no log.csv (not a train-teacher run folder)')
        logs[label if sep else folder.name] = folder / 'log.csv'
    plot_curves(logs, args.out, max(args.smooth, 1))
    print(f'wrote {args.out} ({len(logs)} runs)')
    return 0


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    torch.set_num_threads(args.threads)
    keep_freed_memory()
    run = args.run_dir
    if not args.bc_coef:
        args.bc_scenes = ''            # not used: not pinned either
    reward_type = DenseRouteReward if args.reward == 'dense' else SparseGoalReward
    args.reward_overrides = reward_overrides(args, reward_type)
    if isinstance(args.reward_overrides, str):
        print(f'train-teacher: {args.reward_overrides}', file=sys.stderr)
        return 2
    settings = {k: getattr(args, k) for k in SETTINGS}
    if not pin_settings(run, settings, 'train-teacher', IMPLIED):
        return 2

    try:
        device = resolve_device(args.device)
    except ValueError as exc:
        print(f'train-teacher: --device: {exc}', file=sys.stderr)
        return 2
    sim_config = SimConfig(max_agents=args.max_agents, max_roads=args.max_roads,
                           **config_values(args, SimConfig, SIM_FLAGS))
    scenes = load_scene_set(args.scenes, progress=True)
    bank = pack_scenes(scenes, sim_config.bank_config())
    # The bank holds everything the run reads; the scene objects would stay in memory for the
    # whole run (about 0.2 GB per 1,000 generated scenes, beside the bank's 0.65 GB of arrays).
    del scenes
    sim = Simulator(bank, args.num_envs, sim_config)
    reward = reward_type(**args.reward_overrides)
    trainer = PPOTrainer(sim, reward, PPOConfig(
        **config_values(args, PPOConfig, PPO_FLAGS),
        anneal_iterations=args.iterations if args.anneal_lr else 0),
        TeacherConfig(kind=args.kind, width=args.width), device=device)
    if args.bc_coef:
        from opted_teacher.bc_init import logged_demonstrations
        demo_bank = pack_scenes(load_scene_set(args.bc_scenes), sim_config.bank_config())
        demos = logged_demonstrations(
            Simulator(demo_bank, min(args.num_envs, demo_bank.num_scenes), sim_config))
        trainer.set_demonstrations(*demos)
        print(f'human regularisation: {len(demos[1]):,} logged states of {args.bc_scenes}, '
              f'weight {args.bc_coef}')
    checkpoint = run / 'checkpoint.pt'
    if checkpoint.exists():
        trainer.restore(checkpoint)
        dropped = truncate_log(run / 'log.csv', trainer.iteration)
        print(f'resumed {run} at iteration {trainer.iteration} ({trainer.env_steps:,} env steps)'
              + (f'; {dropped} log rows after that checkpoint dropped' if dropped else ''))
    elif args.init_from:
        model, _ = load_teacher(args.init_from)
        if dataclasses.asdict(model.config) != dataclasses.asdict(trainer.model.config):
            print(f'train-teacher: {args.init_from} has another network config', file=sys.stderr)
            return 2
        trainer.model.load_state_dict(model.state_dict())
    elif args.bc_init_epochs:
        from opted_teacher.bc_init import behaviour_clone, logged_dataset
        obs, actions = logged_dataset(sim)
        losses = behaviour_clone(trainer.model, obs, actions, args.bc_init_epochs, seed=args.seed)
        print(f'behaviour cloning on {len(actions):,} logged states: loss per epoch '
              + ', '.join(f'{x:.4f}' for x in losses))
        del obs, actions
        trainer.reset_envs(np.arange(args.num_envs))
    extra = {'sim_config': recorded_sim_config(sim_config), 'trained_on': args.scenes,
             'reward': args.reward, 'reward_config': dataclasses.asdict(reward)}
    from tqdm import tqdm
    bar = tqdm(total=args.iterations, initial=trainer.iteration, unit='it', desc='ppo')
    started = time.perf_counter()
    steps_at_start = trainer.env_steps
    while trainer.iteration < args.iterations:
        stats = trainer.train_iteration()
        write_log_row(run / 'log.csv', stats)
        bar.update(1)
        bar.set_postfix(ret=f"{stats['episode_return']:.3f}", kl=f"{stats['approx_kl']:.4f}")
        last = trainer.iteration == args.iterations
        if trainer.iteration % args.checkpoint_every == 0 or last:
            trainer.save(checkpoint)
            save_teacher(run / 'teacher.pt', trainer.model,
                         {**extra, 'env_steps': trainer.env_steps, 'iteration': trainer.iteration})
            plot_curve(run / 'log.csv', run / 'curve.png')
    bar.close()
    wall = time.perf_counter() - started
    rate = (trainer.env_steps - steps_at_start) / max(wall, 1e-9)
    print(f'{trainer.iteration} iterations, {trainer.env_steps:,} env steps; this session '
          f'{wall:.0f} s at {rate:,.0f} env steps/s; teacher: {run / "teacher.pt"}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
