"""`scripts/opted evaluate`: closed-loop metrics of a policy on a scene set, as JSON + Markdown.

Policies: `teacher` (a checkpoint, driven with its mean actions), `log` (the recovered log
actions: the human reference every metric is read against), `student` (a camera student
checkpoint: rendered camera -> waypoints -> MPC, the way it drives in the OPTED loop).
"""
from __future__ import annotations

import argparse
import sys
import time
from collections import Counter
from pathlib import Path

import torch

from opted_common import json_io
from opted_sim import metrics
from opted_sim.bank import pack_scenes
from opted_sim.closed_loop import drive, evaluate
from opted_sim.scenes.sources import load_scene_set
from opted_sim.simulator import EVENT_RULES, SimConfig
from opted_trainer import ledger


def policy_from_args(args):
    from opted_teacher.lambda_labeller import LogReplayTeacher, TorchTeacher, teacher_sim_config
    if args.policy == 'log':
        return LogReplayTeacher(), SimConfig()
    from opted_teacher.policy import load_teacher
    if not args.checkpoint:
        raise SystemExit('evaluate: --policy teacher needs --checkpoint')
    model, payload = load_teacher(args.checkpoint)
    return TorchTeacher(model), teacher_sim_config(payload)


def student_policy(args, scenes):
    from opted_control.mpc import MPCConfig
    from opted_sim.render.rasterizer import Rasterizer
    from opted_student.driver import CameraStudentDriver
    from opted_student.models import load_student
    if not args.checkpoint:
        raise SystemExit('evaluate: --policy student needs --checkpoint')
    model, _ = load_student(args.checkpoint)
    return CameraStudentDriver(model, Rasterizer(scenes),
                               MPCConfig(friction_circle=args.friction_circle))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog='opted evaluate', description=__doc__.splitlines()[0])
    parser.add_argument('--policy', choices=('teacher', 'log', 'student'), required=True)
    parser.add_argument('--through-mpc', action='store_true',
                        help='drive the teacher through Lambda plans (8 waypoints at 0.5 s) and '
                             'the MPC controller, as a waypoint student is driven')
    parser.add_argument('--friction-circle', action='store_true', help='MPC friction circle')
    parser.add_argument('--checkpoint', help='teacher or student checkpoint (.pt)')
    parser.add_argument('--scenes', default='womd:test', help='scene set (see scenes/sources.py)')
    parser.add_argument('--corridor-m', type=float, default=metrics.MetricsConfig().corridor_m,
                        help="MetricsConfig.corridor_m: m from the logged path that fails a scene; "
                             "inf drops the corridor condition, as the paper's WOMD figures do")
    parser.add_argument('--events', choices=tuple(EVENT_RULES), default='alpasim',
                        help="collision and off-road rules: 'alpasim' (Eq. (3)'s metrics) or "
                             "'pufferdrive' (where the paper's WOMD figures come from: other "
                             "agents' boxes at 0.7x, off-road on any road-edge contact)")
    parser.add_argument('--name', default=None, help='row name in the table')
    parser.add_argument('--out', type=Path, default=None, help='write <out>.json and <out>.md')
    parser.add_argument('--per-scene', action='store_true',
                        help='also write <out>-scenes.csv: score, outcome (collision, off-road, '
                             'corridor, slow, ok), progress and mean speed against the log\'s, '
                             'per episode')
    args = parser.parse_args(argv)
    if args.per_scene and args.out is None:
        parser.error('--per-scene needs --out (it writes <out>-scenes.csv)')
    torch.set_num_threads(1)
    scenes = load_scene_set(args.scenes)
    bank = pack_scenes(scenes)
    if args.policy == 'student':
        policy, sim_config = student_policy(args, scenes), SimConfig()
    else:
        policy, sim_config = policy_from_args(args)
    sim_config = sim_config.with_events(args.events)
    if args.through_mpc and args.policy != 'student':
        from opted_control.mpc import MPCConfig
        from opted_sim.simulator import Simulator
        from opted_teacher.lambda_labeller import Lambda
        from opted_teacher.plan_following import PlanFollowingTeacher
        policy = PlanFollowingTeacher(Lambda(Simulator(bank, 1, sim_config), policy, 40),
                                      MPCConfig(friction_circle=args.friction_circle))
    start = time.perf_counter()
    driven = drive(bank, policy, sim_config)
    config = metrics.MetricsConfig(corridor_m=args.corridor_m)
    result = evaluate(driven, config)
    result['wall_s'] = time.perf_counter() - start
    rows = metrics.scene_rows(driven.batch, metrics.evaluate_scenes(driven.batch, config),
                              bank.scene_ids, sim_config.dt)
    outcomes = Counter(r['outcome'] for r in rows)
    result['slow_rate'] = outcomes['slow'] / max(len(rows), 1)
    name = args.name or (Path(args.checkpoint).stem if args.checkpoint else args.policy)
    table = metrics.markdown_table({name: {k: {'mean': v} for k, v in result.items()
                                           if isinstance(v, (int, float))}})
    print(f'{len(scenes)} episodes of {args.scenes}')
    print(table)
    print('outcomes: ' + ', '.join(f'{k} {outcomes[k]}' for k in
                                   ('ok', 'slow', 'collision', 'off-road', 'corridor')))
    if ledger.record(args.scenes, args.checkpoint, result, len(scenes), outcomes['slow'],
                     argv=sys.argv[1:] if argv is None else ['evaluate', *argv]):
        print(f'test split scored: a row was added to {ledger.ledger_path()}')
    if args.out:
        # <out>.json, appended: with_suffix would cut a name with a dot ('teacher-hr-0.1-...')
        json_io.write_json(Path(f'{args.out}.json'), {'policy': name, 'scenes': args.scenes,
                                                     'corridor_m': args.corridor_m,
                                                     'events': args.events,
                                                     'metrics': result})
        metrics.write_text_atomic(Path(f'{args.out}.md'), table)
        print(f'wrote {args.out}.json and .md')
    if args.per_scene:
        path = args.out.parent / f'{args.out.name}-scenes.csv'
        metrics.write_scene_csv(path, rows)
        print(f'per scene: wrote {path}')
    return 0
