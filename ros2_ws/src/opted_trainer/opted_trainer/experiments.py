"""`scripts/opted experiment <name>`: the paper's experiments, one command each, resumable.

Every experiment writes `results/<name>.md` (the table, the exact command, the commit, the wall
time) and `results/<name>.json`; its training runs live under `runs/experiments/<name>/` and
resume when the command is re-run.

- table1: both camera students x {base, +BC, +RoaD-recovery, +OPTED} on the held-out real WOMD
  scenes (womd:test) through the renderer and the MPC; closed-loop metrics, ADE@3 s on the target
  (womd:test logs) and pretrain (held-out generated) domains, planning latency; mean and std over
  training seeds.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

from opted_sim import metrics
from opted_sim.atomic import write_text_atomic
from opted_sim.bank import pack_scenes
from opted_sim.paths import repo_root

REPO = repo_root()
STUDENTS = {'ltf': REPO / 'checkpoints' / 'student-ltf' / 'student.pt',
            'vavam': REPO / 'checkpoints' / 'student-vavam' / 'student.pt'}
METHODS = ('base', 'bc', 'road', 'opted')


def _commit() -> str:
    try:
        return subprocess.run(['git', 'rev-parse', '--short', 'HEAD'], cwd=REPO, text=True,
                              capture_output=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return 'unknown'


def _latency_ms(model, obs, repeats: int = 30) -> float:
    from opted_student.models import measurements_to_tensors
    from opted_student.observation import CameraObservation
    one = CameraObservation(obs.frames[:1], obs.speed[:1], obs.accel[:1], obs.command[:1])
    times = []
    with torch.inference_mode():
        for i in range(repeats + 3):
            t0 = time.perf_counter()
            model.plan(model.encode(one.frames), *measurements_to_tensors(one))
            if i >= 3:
                times.append(time.perf_counter() - t0)
    return 1000.0 * float(np.median(times))


def evaluate_student(model, renderer, eval_spec: str, pretrain_spec: str) -> dict:
    """Closed-loop metrics on eval_spec, open-loop ADE@3 s there and on pretrain_spec, latency."""
    from opted_sim.closed_loop import drive, evaluate
    from opted_sim.scenes.sources import load_scene_set
    from opted_student.bc import Evaluator
    from opted_student.data import LogSamples
    from opted_student.driver import CameraStudentDriver
    bank = pack_scenes(load_scene_set(eval_spec))
    out = evaluate(drive(bank, CameraStudentDriver(model, renderer)))
    target = Evaluator(LogSamples(bank, model.config), renderer, 512)
    pretrain = Evaluator(LogSamples(pack_scenes(load_scene_set(pretrain_spec)), model.config),
                         renderer, 512)
    out['ade_3s_m'] = target(model)
    out['ade_3s_pretrain_m'] = pretrain(model)
    torch.set_num_threads(1)
    out['latency_median_ms'] = _latency_ms(model, target.obs)
    torch.set_num_threads(2)
    return {k: float(v) for k, v in out.items() if isinstance(v, (int, float))}


def table1(argv=None) -> int:
    p = argparse.ArgumentParser(prog='opted experiment table1', description='Table I analogue')
    p.add_argument('--students', default='ltf,vavam')
    p.add_argument('--methods', default=','.join(METHODS))
    p.add_argument('--seeds', type=int, default=3)
    p.add_argument('--scenes', default='womd:train', help='fine-tuning scenes')
    p.add_argument('--eval-scenes', default='womd:test', help='held-out evaluation scenes')
    p.add_argument('--pretrain-scenes', default='gen:pretrain:100:1000',
                   help='held-out pretrain-domain scenes for ADE@3 s')
    p.add_argument('--epochs', type=int, default=8, help='passes over the fine-tuning scenes')
    p.add_argument('--scenes-per-iteration', type=int, default=28)
    p.add_argument('--updates-per-iteration', type=int, default=40)
    p.add_argument('--out', default='table1', help='results/<out>.md and .json')
    args = p.parse_args(argv)
    from opted_sim.render.rasterizer import Rasterizer
    from opted_sim.scenes.sources import load_scene_set
    from opted_student.models import load_student
    from opted_trainer import finetune
    torch.set_num_threads(2)
    started = time.perf_counter()
    root = REPO / 'runs' / 'experiments' / args.out
    renderer = Rasterizer(load_scene_set(args.scenes) + load_scene_set(args.eval_scenes)
                          + load_scene_set(args.pretrain_scenes))
    rows, raw = {}, {}
    for student in args.students.split(','):
        for method in args.methods.split(','):
            per_seed = []
            for seed in range(args.seeds if method != 'base' else 1):
                run = root / f'{student}-{method}-s{seed}'
                done = run / 'result.json'
                if done.exists():
                    per_seed.append(json.loads(done.read_text()))
                    continue
                if method == 'base':
                    model, _ = load_student(STUDENTS[student])
                else:
                    code = finetune.main([
                        '--run-dir', str(run), '--student', str(STUDENTS[student]),
                        '--scenes', args.scenes, '--method', method, '--seed', str(seed),
                        '--epochs', str(args.epochs),
                        '--scenes-per-iteration', str(args.scenes_per_iteration),
                        '--updates-per-iteration', str(args.updates_per_iteration)])
                    if code:
                        return code
                    model, _ = load_student(run / 'student.pt')
                result = evaluate_student(model, renderer, args.eval_scenes, args.pretrain_scenes)
                run.mkdir(parents=True, exist_ok=True)
                metrics.write_json(done, result)
                per_seed.append(result)
                print(f"{student} {method} seed {seed}: scene score {result['scene_score']:.3f}")
            name = f"{student.upper()} {'base' if method == 'base' else '+ ' + method.upper()}"
            raw[name] = per_seed
            if len(per_seed) == 1:
                rows[name] = {k: {'mean': v} for k, v in per_seed[0].items()}
            else:
                rows[name] = metrics.aggregate_over_seeds(per_seed)
    columns = list(metrics.TABLE_COLUMNS[:7]) + [
        metrics.Column('ade_3s_pretrain_m', 'ADE@3 s pretrain (m) ↓', 1.0, 2)] + list(
        metrics.TABLE_COLUMNS[7:])
    table = metrics.markdown_table(rows, columns)
    wall = time.perf_counter() - started
    command = 'scripts/opted experiment table1 ' + ' '.join(argv if argv is not None
                                                              else sys.argv[2:])
    header = (f'# Table I analogue: camera students on held-out real scenes ({args.eval_scenes})\n\n'
              f'Command: `{command.strip()}`  \nCommit: {_commit()}  \nWall time of this '
              f'invocation: {wall:.0f} s (2 CPU cores; finished runs are reused)  \n'
              f'Fine-tuning: {args.scenes}, {args.epochs} epochs, {args.scenes_per_iteration} '
              f'episodes per iteration; mean ± std over {args.seeds} training seeds (base: one '
              f'deterministic evaluation).\n\n')
    (REPO / 'results').mkdir(exist_ok=True)
    write_text_atomic(REPO / 'results' / f'{args.out}.md', header + table)
    metrics.write_json(REPO / 'results' / f'{args.out}.json',
                       {'command': command, 'commit': _commit(), 'wall_s': wall, 'rows': raw})
    print(header + table)
    return 0


EXPERIMENTS = {'table1': table1}


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] not in EXPERIMENTS:
        print(f"opted experiment: name one of {sorted(EXPERIMENTS)}", file=sys.stderr)
        return 2
    return EXPERIMENTS[argv[0]](argv[1:])
