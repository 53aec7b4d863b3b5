"""Table I: both camera students x {base, +BC, +RoaD-recovery, +OPTED} on held-out real scenes,
through the renderer and the MPC."""
from __future__ import annotations

import argparse
import json
import sys
import time

import torch

from opted_common import json_io
from opted_common.atomic import write_text_atomic
from opted_sim import metrics
from opted_sim.bank import pack_scenes
from opted_trainer.experiments.common import METHODS, REPO, STUDENTS, commit, results_path


def _latency_ms(model, obs, repeats: int = 30) -> float:
    from opted_student.bench import planning_latency_ms
    return planning_latency_ms(model, obs.take(slice(0, 1)), repeats, warmup=3)[0]


def evaluate_student(model, renderer, eval_spec: str, pretrain_spec: str) -> dict:
    """Closed-loop metrics on eval_spec, open-loop ADE@3 s there and on pretrain_spec, latency."""
    from opted_sim.scenes.sources import load_scene_set
    from opted_student.bc import Evaluator
    from opted_student.data import LogSamples
    from opted_student.driver import score_student
    bank = pack_scenes(load_scene_set(eval_spec))
    out = score_student(model, renderer, bank)
    target = Evaluator(LogSamples(bank, model.config), renderer, 512)
    pretrain = Evaluator(LogSamples(pack_scenes(load_scene_set(pretrain_spec)), model.config),
                         renderer, 512)
    out['ade_3s_m'] = target(model)
    out['ade_3s_pretrain_m'] = pretrain(model)
    torch.set_num_threads(1)
    out['latency_median_ms'] = _latency_ms(model, target.obs)
    torch.set_num_threads(1)
    return {k: float(v) for k, v in out.items() if isinstance(v, (int, float))}


def table1(argv=None) -> int:
    from opted_trainer.opted import LABEL_WINDOWS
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
    p.add_argument('--label-window', choices=LABEL_WINDOWS, default='episode',
                   help="OptedConfig.label_window of the fine-tunes (BC ignores it)")
    p.add_argument('--teacher', default='', help='labeller of the OPTED fine-tunes (default: '
                   'the finetune default, checkpoints/teacher-attention/teacher.pt)')
    p.add_argument('--label-goal-beyond-m', type=float, default=0.0,
                   help="OptedConfig.label_goal_beyond_m of the OPTED fine-tunes: Lambda's goal "
                        "at the log's end moved this far past it (0: where the teacher's "
                        'checkpoint has it)')
    p.add_argument('--out', default='table1', help='results/<out>.md and .json')
    p.add_argument('--finished-only', action='store_true',
                   help='tabulate the runs that have finished, train nothing (rows name their '
                        'seed count when it is short of --seeds)')
    args = p.parse_args(argv)
    from opted_sim.render.rasterizer import Rasterizer
    from opted_sim.scenes.sources import load_scene_set
    from opted_student.models import load_student
    from opted_trainer import finetune
    torch.set_num_threads(1)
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
                if args.finished_only:
                    continue
                if method == 'base':
                    model, _ = load_student(STUDENTS[student])
                else:
                    code = finetune.main([
                        '--run-dir', str(run), '--student', str(STUDENTS[student]),
                        '--scenes', args.scenes, '--method', method, '--seed', str(seed),
                        '--epochs', str(args.epochs),
                        '--scenes-per-iteration', str(args.scenes_per_iteration),
                        '--updates-per-iteration', str(args.updates_per_iteration),
                        '--label-window', args.label_window,
                        '--label-goal-beyond-m', str(args.label_goal_beyond_m),
                        *(['--teacher', args.teacher] if args.teacher else [])])
                    if code:
                        return code
                    model, _ = load_student(run / 'student.pt')
                result = evaluate_student(model, renderer, args.eval_scenes, args.pretrain_scenes)
                run.mkdir(parents=True, exist_ok=True)
                json_io.write_json(done, result)
                per_seed.append(result)
                print(f"{student} {method} seed {seed}: scene score {result['scene_score']:.3f}")
            name = f"{student.upper()} {'base' if method == 'base' else '+ ' + method.upper()}"
            if not per_seed:
                continue
            if method != 'base' and len(per_seed) < args.seeds:
                name += f' ({len(per_seed)} seed{"s" if len(per_seed) > 1 else ""})'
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
    goal = (f", Lambda's goal {args.label_goal_beyond_m:g} m past the log's end"
            if args.label_goal_beyond_m else '')
    teacher = f', labeller {args.teacher}' if args.teacher else ''
    # Scored on the fine-tuning scenes themselves (comparing labellers): not held out.
    where = 'their fine-tuning scenes' if args.eval_scenes == args.scenes else \
        'held-out real scenes'
    header = (f'# Table I analogue: camera students on {where} ({args.eval_scenes})\n\n'
              f'Command: `{command.strip()}`  \nCommit: {commit()}  \nWall time of this '
              f'invocation: {wall:.0f} s (2 CPU cores; finished runs are reused)  \n'
              f'Fine-tuning: {args.scenes}, {args.epochs} epochs, {args.scenes_per_iteration} '
              f'episodes per iteration, labels of the {args.label_window} window'
              f'{goal}{teacher}; mean ± std '
              f'over {args.seeds} training seeds (base: one deterministic evaluation).\n\n')
    write_text_atomic(results_path(args.out, '.md'), header + table)
    json_io.write_json(results_path(args.out, '.json'),
                       {'command': command, 'commit': commit(), 'wall_s': wall, 'rows': raw})
    print(header + table)
    return 0
