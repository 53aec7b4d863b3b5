"""`scripts/opted pretrain-student`: open-loop behaviour cloning of a camera student on logs.

Trains on logged human trajectories of the generated "pretrain" domain, rendered on the fly with a
fresh random appearance per sample; evaluates ADE@3 s on held-out pretrain-domain scenes and on the
target domain (where it should be worse: the domain gap OPTED closes), against the constant-
velocity baseline. A run folder holds args.json, checkpoint.pt (full state, atomic), log.csv,
curve.png and student.pt; re-running the same command resumes.
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch

from opted_common.run_folder import pin_settings, save_figure
from opted_sim.bank import pack_scenes
from opted_sim.render.rasterizer import Rasterizer
from opted_sim.scenes.sources import load_scene_set
from opted_student.data import LogSamples, ade, constant_velocity
from opted_student.models import (build_student, ltf_config, measurements_to_tensors,
                                  save_student, vavam_config)

SETTINGS = ('student', 'scenes', 'batch', 'lr', 'width', 'seed', 'randomize', 'ground_texture',
            'odometry')


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog='opted pretrain-student', description=__doc__.splitlines()[0])
    p.add_argument('--student', choices=('ltf', 'vavam', 'action', 'waypoint'), required=True,
                   help='camera waypoint students ltf, vavam; the vectorized study\'s action '
                        'and waypoint students')
    p.add_argument('--run-dir', type=Path, required=True, help='run folder (resumes if present)')
    p.add_argument('--scenes', default='gen:pretrain:1000', help='training scene set')
    p.add_argument('--eval-scenes', default='gen:pretrain:100:1000',
                   help='held-out scenes of the training domain')
    p.add_argument('--target-scenes', default='gen:target:100:1000',
                   help='held-out scenes of the target domain')
    p.add_argument('--steps', type=int, default=3000,
                   help='total optimiser steps of the run (camera students)')
    p.add_argument('--epochs', type=int, default=20,
                   help='behaviour-cloning epochs over the logged states (vectorized students)')
    p.add_argument('--batch', type=int, default=64)
    p.add_argument('--lr', type=float, default=5e-4, help='(action student: 1e-3 is usual)')
    p.add_argument('--width', type=int, default=32,
                   help='channels of the first conv layer (vectorized students: token width)')
    p.add_argument('--ground-texture', type=float, default=None,
                   help="the camera's world-anchored ground texture contrast "
                        '(CameraSpec.ground_texture; 0: flat ground). Default: the student\'s '
                        'camera, flat for ltf, 0.15 for vavam with odometry')
    p.add_argument('--odometry', type=int, choices=(0, 1), default=None,
                   help='vavam: 1 reads the speed by ground-plane visual odometry '
                        '(StudentConfig.odometry, the default), 0 from the CNN latent (the '
                        'student before it); ltf: 0 only')
    p.add_argument('--seed', type=int, default=0)
    p.add_argument('--randomize', type=int, default=1,
                   help='1: random appearance per training sample, 0: canonical look')
    p.add_argument('--eval-every', type=int, default=250, help='steps between held-out ADE')
    p.add_argument('--eval-samples', type=int, default=512)
    p.add_argument('--threads', type=int, default=2, help='torch threads')
    return p


class Evaluator:
    """ADE@3 s on a fixed subset of held-out samples, rendered once with the canonical look."""

    def __init__(self, samples: LogSamples, renderer, count: int, seed: int = 0):
        rows = np.random.default_rng(seed).choice(len(samples), min(count, len(samples)),
                                                  replace=False)
        self.obs, self.target = samples.batch(np.sort(rows), renderer, seed=None)
        self.times = samples.config.times
        self.cv_ade = ade(constant_velocity(self.obs.speed, self.times), self.target, self.times)

    @torch.inference_mode()
    def _each_chunk(self, model, fn) -> np.ndarray:
        """fn(model, observation chunk) over the samples in chunks of 128, in eval mode (the
        model's mode is restored), concatenated."""
        was = model.training
        model.eval()
        out = [fn(model, self.obs.take(slice(lo, lo + 128))).numpy()
               for lo in range(0, self.obs.batch, 128)]
        model.train(was)
        return np.concatenate(out)

    def __call__(self, model) -> float:
        return ade(self._each_chunk(model, lambda m, obs: m(obs)), self.target, self.times)

    def speed_error(self, model) -> tuple[float, float]:
        """An ego-motion student's speed read off the video against the measured speed on the
        same samples: (mean absolute error in m/s, correlation)."""
        if not getattr(model.config, 'ego_motion', False):
            raise ValueError(f'speed_error: a {model.config.kind} student without ego_motion '
                             f'does not estimate its speed')
        est = self._each_chunk(model, lambda m, obs: m.estimate_speed(m.encode(obs.frames)))
        speed = np.asarray(self.obs.speed, np.float64)
        return float(np.abs(est - speed).mean()), float(np.corrcoef(est, speed)[0, 1])


def plot_curve(log_path: Path, png: Path):
    import csv

    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    rows = list(csv.DictReader(open(log_path)))
    if not rows:
        return
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.5))
    steps = [int(r['step']) for r in rows]
    axes[0].plot(steps, [float(r['loss']) for r in rows])
    axes[0].set_title('training loss')
    axes[0].set_yscale('log')
    ev = [r for r in rows if r['ade_pretrain']]
    for key, label in (('ade_pretrain', 'pretrain domain'), ('ade_target', 'target domain'),
                       ('cv_pretrain', 'const. velocity, pretrain'),
                       ('cv_target', 'const. velocity, target')):
        axes[1].plot([int(r['step']) for r in ev], [float(r[key]) for r in ev], label=label,
                     linestyle='--' if key.startswith('cv') else '-')
    axes[1].set_title('held-out ADE@3 s (m)')
    axes[1].legend(fontsize=7)
    for ax in axes:
        ax.set_xlabel('optimiser step')
    fig.tight_layout()
    save_figure(fig, png)


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if args.student == 'action':
        from opted_student.action import pretrain_action_student
        return pretrain_action_student(args)
    if args.student == 'waypoint':
        from opted_student.vector_waypoint import pretrain_waypoint_student
        return pretrain_waypoint_student(args)
    torch.set_num_threads(args.threads)
    run = args.run_dir
    if args.odometry is None:
        args.odometry = int(args.student == 'vavam')
    if args.odometry and args.student != 'vavam':
        print(f'opted pretrain-student: --odometry 1 is for the vavam student, not '
              f'{args.student}', file=sys.stderr)
        return 2
    kind = {'odometry': bool(args.odometry)} if args.student == 'vavam' else {}
    make_config = ltf_config if args.student == 'ltf' else vavam_config
    camera = make_config(**kind).camera
    if args.ground_texture is None:
        args.ground_texture = camera.ground_texture
    settings = {k: getattr(args, k) for k in SETTINGS}
    # Runs made before a setting existed had what it now names: flat ground, no odometry.
    if not pin_settings(run, settings, 'pretrain-student',
                        implied={'ground_texture': 0.0, 'odometry': 0}):
        return 2

    config = make_config(width=args.width, **kind, camera=dataclasses.replace(
        camera, ground_texture=args.ground_texture))
    train_scenes = load_scene_set(args.scenes, progress=True)
    eval_scenes = load_scene_set(args.eval_scenes)
    target_scenes = load_scene_set(args.target_scenes)
    renderer = Rasterizer(train_scenes + eval_scenes + target_scenes)
    samples = LogSamples(pack_scenes(train_scenes), config)
    evals = {name: Evaluator(LogSamples(pack_scenes(s), config), renderer, args.eval_samples)
             for name, s in (('pretrain', eval_scenes), ('target', target_scenes))}
    print(f'{len(samples):,} training samples from {len(train_scenes)} scenes; constant-velocity '
          f'ADE@3 s: pretrain {evals["pretrain"].cv_ade:.3f} m, target {evals["target"].cv_ade:.3f} m')

    torch.manual_seed(args.seed)
    model = build_student(config)
    if hasattr(model, 'fit_target_stats'):
        ego, targets = samples.targets(np.random.default_rng(args.seed).choice(
            len(samples), min(8192, len(samples)), replace=False))
        model.fit_target_stats(targets, ego[:, 3])
    model.train()
    optim = torch.optim.AdamW(model.parameters(), lr=args.lr, weight_decay=1e-4)
    warmup = max(1, min(100, args.steps // 10))
    sched = torch.optim.lr_scheduler.LambdaLR(optim, lambda k: min(1.0, (k + 1) / warmup) * 0.5 * (
        1.0 + math.cos(math.pi * min(1.0, k / args.steps))))   # linear warm-up, cosine decay
    step, rng = 0, np.random.default_rng(args.seed)
    checkpoint = run / 'checkpoint.pt'
    if checkpoint.exists():
        state = torch.load(checkpoint, map_location='cpu', weights_only=True)
        model.load_state_dict(state['model'])
        optim.load_state_dict(state['optim'])
        sched.load_state_dict(state['sched'])
        step = state['step']
        rng.bit_generator.state = state['rng']
        torch.set_rng_state(state['torch_rng'])
        print(f'resumed {run} at step {step}')

    from opted_common.atomic import write_atomic
    from opted_common.logs import write_log_row
    from tqdm import tqdm

    def save():
        write_atomic(checkpoint, lambda f: torch.save(
            {'model': model.state_dict(), 'optim': optim.state_dict(),
             'sched': sched.state_dict(), 'step': step, 'rng': rng.bit_generator.state,
             'torch_rng': torch.get_rng_state()}, f))
        save_student(run / 'student.pt', model, {
            'trained_on': args.scenes, 'steps': step, 'command': 'opted pretrain-student ' +
            ' '.join(argv if argv is not None else sys.argv[1:])})

    log = run / 'log.csv'
    # An ego-motion student's held-out speed error joins the log (not in a log begun without it).
    speed_column = config.ego_motion and config.kind == 'vavam' and (
        not log.exists() or 'speed_mae_pretrain' in log.read_text().split('\n', 1)[0])
    bar = tqdm(total=args.steps, initial=step, unit='step', desc=f'bc {args.student}')
    started, running = time.perf_counter(), None
    while step < args.steps:
        rows = rng.integers(0, len(samples), args.batch)
        obs, target = samples.batch(rows, renderer,
                                    seed=int(rng.integers(2**31)) if args.randomize else None)
        latent = model.encode(obs.frames)
        loss = model.loss(latent, *measurements_to_tensors(obs),
                          torch.as_tensor(target, dtype=torch.float32))
        optim.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        optim.step()
        sched.step()
        step += 1
        running = loss.item() if running is None else 0.95 * running + 0.05 * loss.item()
        bar.update(1)
        bar.set_postfix(loss=f'{running:.4f}')
        row = {'step': step, 'loss': loss.item(), 'lr': sched.get_last_lr()[0],
               'ade_pretrain': '', 'ade_target': '', 'cv_pretrain': '', 'cv_target': ''}
        if speed_column:
            row['speed_mae_pretrain'] = ''
        if step % args.eval_every == 0 or step == args.steps:
            for name, ev in evals.items():
                row[f'ade_{name}'], row[f'cv_{name}'] = ev(model), ev.cv_ade
            speed = ''
            if speed_column:
                row['speed_mae_pretrain'] = evals['pretrain'].speed_error(model)[0]
                speed = f", speed read off the video {row['speed_mae_pretrain']:.3f} m/s MAE"
            bar.write(f"step {step}: ADE@3s pretrain {row['ade_pretrain']:.3f} m "
                      f"(CV {row['cv_pretrain']:.3f}), target {row['ade_target']:.3f} m "
                      f"(CV {row['cv_target']:.3f}){speed}")
            write_log_row(log, row)
            save()
            plot_curve(log, run / 'curve.png')
        elif step % 10 == 0:
            write_log_row(log, row)
    bar.close()
    print(f'{step} steps; this session {time.perf_counter() - started:.0f} s; '
          f'student: {run / "student.pt"}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
