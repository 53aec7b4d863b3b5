"""`scripts/opted finetune`: closed-loop post-training of a camera student (OPTED or a baseline).

Methods: `opted` (Lambda labels from the frozen teacher at the student's own states), `bc` (the
logged continuation at logged states, re-rendered), `road` (RoaD-style recovery targets at the
student's states). A run folder holds args.json, checkpoint.pt (model, optimiser, buffer, rng;
atomic, written every iteration), log.csv, curve.png and student.pt; re-running resumes. With
--eval-scenes the student is scored closed loop before and after (eval.json).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import torch

from opted_common.config_flags import add_config_flags, config_values
from opted_common.json_io import write_json
from opted_common.paths import repo_root
from opted_common.run_folder import pin_settings, save_figure
from opted_control.mpc import MPCConfig
from opted_sim.bank import BankConfig, pack_scenes
from opted_sim.render.rasterizer import Rasterizer
from opted_sim.scenes.sources import load_scene_set
from opted_sim.simulator import SimConfig, Simulator
from opted_student.driver import CameraStudentDriver, score_student
from opted_student.models import load_student, save_student
from opted_teacher.lambda_labeller import Lambda, LogReplayTeacher, lambda_from_checkpoint
from opted_trainer.opted import (DECODER_LOSSES, IMPLIED_CONFIG, LABEL_WINDOWS, METHODS,
                                 OptedConfig, OptedTrainer)

REPO = repo_root()
DEFAULT_TEACHER = REPO / 'checkpoints' / 'teacher-attention' / 'teacher.pt'
DEFAULT_STUDENT = REPO / 'checkpoints' / 'student-ltf' / 'student.pt'
LOG_TEACHER = 'log'
CONFIG_FLAGS = ('method', 'scenes_per_iteration', 'buffer_rollouts', 'epochs',
                'updates_per_iteration', 'batch', 'lr', 'consumed_s', 'consumed_weight',
                'label_window', 'label_goal_beyond_m', 'decoder_loss', 'train_backbone', 'seed')


def _labeller(teacher: Path, bank, config: OptedConfig) -> Lambda:
    """Lambda over `bank` with the teacher of a checkpoint, or with `LogReplayTeacher` for
    '--teacher log' (in the default simulator settings; it reads no observation)."""
    if str(teacher) == LOG_TEACHER:
        return Lambda(Simulator(bank, 1, SimConfig()), LogReplayTeacher(),
                      config.label_horizon_steps)
    return lambda_from_checkpoint(teacher, bank, config.label_horizon_steps,
                                  goal_beyond_end_m=config.label_goal_override)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog='opted finetune', description=__doc__.splitlines()[0])
    p.add_argument('--run-dir', type=Path, required=True, help='run folder (resumes if present)')
    p.add_argument('--student', type=Path, default=DEFAULT_STUDENT, help='student checkpoint')
    p.add_argument('--teacher', type=Path, default=DEFAULT_TEACHER,
                   help=f"teacher checkpoint; '{LOG_TEACHER}': the log-replaying reference teacher "
                        '(the logged actions driven from the student\'s state; an ablation that '
                        'keeps all of OPTED but the learned teacher)')
    p.add_argument('--scenes', default='womd:train', help='training scene set')
    p.add_argument('--eval-scenes', default='', help='score before and after on this set')
    p.add_argument('--iterations', type=int, default=0,
                   help='stop after this many iterations in total (0: all epochs)')
    p.add_argument('--friction-circle', action='store_true', help='MPC friction circle')
    p.add_argument('--threads', type=int, default=1,
                   help='torch threads (1: the networks of the loop run small batches; a second '
                        'thread gains little and, while the other core is busy, costs ~10x)')
    add_config_flags(p, OptedConfig, CONFIG_FLAGS, choices={
        'method': METHODS, 'label_window': LABEL_WINDOWS, 'decoder_loss': DECODER_LOSSES})
    return p


def score(model, renderer, scenes_spec: str, mpc: MPCConfig) -> dict:
    return score_student(model, renderer, pack_scenes(load_scene_set(scenes_spec)), mpc)


def plot_curve(log: Path, png: Path):
    import csv

    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    rows = list(csv.DictReader(open(log)))
    if not rows:
        return
    fig, ax = plt.subplots(figsize=(5, 3.5))
    ep = [int(r['episodes']) for r in rows]
    ax.plot(ep, [float(r['loss_first']) for r in rows], label='first step of iteration')
    ax.plot(ep, [float(r['loss_last']) for r in rows], label='last step')
    ax.set_xlabel('closed-loop episodes')
    ax.set_ylabel('decoder loss on the buffer')
    ax.legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, png)


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    torch.set_num_threads(args.threads)
    config = OptedConfig(**config_values(args, OptedConfig, CONFIG_FLAGS))
    run = args.run_dir
    settings = {'student': str(args.student), 'teacher': str(args.teacher), 'scenes': args.scenes,
                'friction_circle': args.friction_circle, **dataclasses.asdict(config)}
    if not pin_settings(run, settings, 'finetune', implied=IMPLIED_CONFIG):
        return 2

    model, payload = load_student(args.student)
    scenes = load_scene_set(args.scenes)
    eval_scenes = load_scene_set(args.eval_scenes) if args.eval_scenes else []
    renderer = Rasterizer(scenes + eval_scenes)
    bank = pack_scenes(scenes, BankConfig())
    labeller = _labeller(args.teacher, bank, config) if config.method == 'opted' else None
    mpc = MPCConfig(friction_circle=args.friction_circle)
    trainer = OptedTrainer(model, CameraStudentDriver(model, renderer, mpc), labeller, bank,
                           config)
    checkpoint = run / 'checkpoint.pt'
    results = json.loads((run / 'eval.json').read_text()) if (run / 'eval.json').exists() else {}
    if checkpoint.exists():
        trainer.restore(checkpoint)
        print(f'resumed {run} at iteration {trainer.iteration} ({trainer.episodes} episodes)')
    elif args.eval_scenes:
        results['before'] = score(model, renderer, args.eval_scenes, mpc)
        print(f"before: scene score {results['before']['scene_score']:.3f} on {args.eval_scenes}")
        write_json(run / 'eval.json', results)
    total = trainer.total_iterations if not args.iterations else min(args.iterations,
                                                                     trainer.total_iterations)
    from opted_common.logs import write_log_row
    from tqdm import tqdm
    bar = tqdm(total=total, initial=trainer.iteration, unit='it', desc=f'{config.method}')
    started = time.perf_counter()
    while trainer.iteration < total:
        stats = trainer.train_iteration()
        write_log_row(run / 'log.csv', stats)
        trainer.save(checkpoint)
        save_student(run / 'student.pt', model, {
            'finetuned_from': str(args.student), 'method': config.method,
            'trained_on': args.scenes, 'episodes': trainer.episodes})
        plot_curve(run / 'log.csv', run / 'curve.png')
        bar.update(1)
        bar.set_postfix(loss=f"{stats['loss_last']:.3f}", label_s=f"{stats['label_s']:.1f}")
    bar.close()
    wall = time.perf_counter() - started
    if args.eval_scenes and trainer.iteration >= total and 'after' not in results:
        results['after'] = score(model, renderer, args.eval_scenes, mpc)
        results['episodes'] = trainer.episodes
        write_json(run / 'eval.json', results)
    for key in ('before', 'after'):
        if key in results:
            print(f"{key}: scene score {results[key]['scene_score']:.3f}, km/infr "
                  f"{results[key]['km_per_infraction']:.2f} on {args.eval_scenes}")
    print(f'{trainer.iteration} iterations, {trainer.episodes} episodes; this session {wall:.0f} s;'
          f' student: {run / "student.pt"}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
