"""`scripts/opted experiment <name>`: the paper's experiments, one command each, resumable.

Every experiment writes `results/<name>.md` (the table, the exact command, the commit, the wall
time) and `results/<name>.json`; its training runs live under `runs/experiments/<name>/` and
resume when the command is re-run.

- table1: both camera students x {base, +BC, +RoaD-recovery, +OPTED} on the held-out real WOMD
  scenes (womd:test) through the renderer and the MPC; closed-loop metrics, ADE@3 s on the target
  (womd:test logs) and pretrain (held-out generated) domains, planning latency; mean and std over
  training seeds.
- table3: the vectorized study in the render-free simulator: the teachers (attention + dense
  reward, LSTM + sparse, LSTM + dense), the BC action student, + RLFT, and + OPTED with each
  teacher; scene score (without the corridor condition, as the paper), km/infr. and the jerk
  Wasserstein distances to the human logs.
- sample-efficiency: scene score against closed-loop episodes for OPTED and RLFT.
- teacher: the teacher's labels driven through Lambda + MPC against its native actions.
- controller: the VaVAM-like student before and after OPTED, with and without the friction circle.
- labels: what Lambda tells a student at the states it visits, by distance to the route goal.
- label-gap: how far Lambda's labels lie from the log's own continuation at the log's states.
"""
from __future__ import annotations

import argparse
import json
import math
import re
import shlex
import subprocess
import sys
import time
from pathlib import Path

import torch

from opted_sim import metrics
from opted_sim.atomic import write_text_atomic
from opted_sim.bank import pack_scenes
from opted_sim.paths import repo_root
from opted_sim.run_folder import save_figure

REPO = repo_root()
STUDENTS = {'ltf': REPO / 'checkpoints' / 'student-ltf' / 'student.pt',
            'vavam': REPO / 'checkpoints' / 'student-vavam' / 'student.pt'}
METHODS = ('base', 'bc', 'road', 'opted')
SHIPPED_TEACHER = REPO / 'checkpoints' / 'teacher-attention' / 'teacher.pt'   # the labeller


def _vector_study_teacher(path) -> str | None:
    """Why the teacher at `path` cannot label the vectorized study's action students (Table
    III, sample efficiency), or None when it can: they read the teacher's own observation, so
    it must hold no route tokens (SimConfig.route_tokens)."""
    from opted_teacher.lambda_labeller import teacher_sim_config
    from opted_teacher.policy import load_teacher
    tokens = teacher_sim_config(load_teacher(path)[1]).route_tokens
    if tokens:
        return (f'{path}: observes {tokens} route tokens (sim_config.route_tokens), which the '
                'action students of the vectorized study do not read; give a teacher trained '
                f'without them (the default, {SHIPPED_TEACHER}, has none)')
    return None


def _commit() -> str:
    try:
        return subprocess.run(['git', 'rev-parse', '--short', 'HEAD'], cwd=REPO, text=True,
                              capture_output=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return 'unknown'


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
                metrics.write_json(done, result)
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
              f'Command: `{command.strip()}`  \nCommit: {_commit()}  \nWall time of this '
              f'invocation: {wall:.0f} s (2 CPU cores; finished runs are reused)  \n'
              f'Fine-tuning: {args.scenes}, {args.epochs} epochs, {args.scenes_per_iteration} '
              f'episodes per iteration, labels of the {args.label_window} window'
              f'{goal}{teacher}; mean ± std '
              f'over {args.seeds} training seeds (base: one deterministic evaluation).\n\n')
    (REPO / 'results').mkdir(exist_ok=True)
    write_text_atomic(REPO / 'results' / f'{args.out}.md', header + table)
    metrics.write_json(REPO / 'results' / f'{args.out}.json',
                       {'command': command, 'commit': _commit(), 'wall_s': wall, 'rows': raw})
    print(header + table)
    return 0


def _score_action_policy(model, bank, sim_config) -> float:
    return _vector_metrics(model, bank, sim_config, metrics.MetricsConfig())['scene_score']


def _vector_opted_config(seed: int, updates: int = 40):
    """The vectorized students' OPTED schedule: 32 episodes and `updates` steps of 256 states
    per iteration (40 unless told), AdamW 3e-4 over all parameters, one pass over the scenes."""
    from opted_trainer.opted import OptedConfig
    return OptedConfig(scenes_per_iteration=32, updates_per_iteration=updates, batch=256,
                       lr=3e-4, epochs=1, seed=seed)


def _action_opted(student, teacher, bank, sim_config, seed: int, updates: int = 40):
    """OPTED for the vectorized action student: the teacher labels the student's own states; all
    parameters updated with the forward KL (the schedule of experiment sample-efficiency)."""
    from opted_trainer.opted_action import ActionOptedTrainer
    return ActionOptedTrainer(student, teacher, bank, _vector_opted_config(seed, updates),
                              sim_config)


def _rlft(student, bank, sim_config, value_warmup: int, update_normalisation: bool, seed: int):
    """RLFT: PPO continued from the BC action student with the teacher's configuration."""
    from opted_sim.rewards import DenseRouteReward
    from opted_sim.simulator import Simulator
    from opted_teacher.ppo import PPOConfig, PPOTrainer
    config = PPOConfig(num_envs=256, rollout_steps=32, lr=3e-4, epochs=1, minibatches=4,
                       value_warmup_iterations=value_warmup,
                       update_normalisation=update_normalisation, seed=seed)
    ppo = PPOTrainer(Simulator(bank, 256, sim_config), DenseRouteReward(), config, student.config)
    ppo.model.load_state_dict(student.state_dict())
    return ppo


def _first_reaching(curve: list[tuple[int, float]], bar: float):
    return next((ep for ep, sc in curve if sc >= bar), None)


def sample_efficiency(argv=None) -> int:
    p = argparse.ArgumentParser(prog='opted experiment sample-efficiency',
                                description='scene score against closed-loop training episodes '
                                            'for OPTED and RLFT from the same BC action student')
    p.add_argument('--student', default=str(REPO / 'checkpoints' / 'student-action' / 'student.pt'))
    p.add_argument('--teacher', default=str(SHIPPED_TEACHER),
                   help='attention teacher without route tokens (the students read its '
                        'observation)')
    p.add_argument('--scenes', default='gen:target:2000:1', help='training scenes')
    p.add_argument('--eval-scenes', default='gen:target:200:1000', help='held-out scenes')
    p.add_argument('--opted-iterations', type=int, default=60, help='32 episodes each')
    p.add_argument('--opted-eval-every', type=int, default=5)
    p.add_argument('--opted-updates', type=int, default=40,
                   help='OPTED gradient steps (batches of 256 buffer states) per iteration; '
                        'episodes are what the experiment counts, updates are free in it')
    p.add_argument('--rlft-iterations', type=int, default=150,
                   help='PPO iterations (256 envs x 32 steps each)')
    p.add_argument('--rlft-eval-every', type=int, default=10)
    p.add_argument('--rlft-fixed-normalisation', type=int, default=1,
                   help="1: RLFT keeps the BC student's input statistics (0: they update from "
                        'the RLFT rollouts, as when training from scratch)')
    p.add_argument('--rlft-value-warmup', type=int, default=10,
                   help='RLFT iterations that fit only the value head before PPO moves the '
                        'policy (their episodes count)')
    p.add_argument('--out', default='sample_efficiency')
    args = p.parse_args(argv)
    from opted_sim.scenes.sources import load_scene_set
    from opted_teacher.lambda_labeller import teacher_sim_config
    from opted_teacher.policy import load_teacher
    from opted_teacher.ppo import keep_freed_memory
    torch.set_num_threads(1)
    keep_freed_memory()     # RLFT runs PPO updates (see ppo.keep_freed_memory)
    started = time.perf_counter()
    refused = _vector_study_teacher(args.teacher)
    if refused:
        print(f'opted experiment sample-efficiency: --teacher {refused}', file=sys.stderr)
        return 2
    student, payload = load_teacher(args.student)
    teacher, _ = load_teacher(args.teacher)
    sim_config = teacher_sim_config(payload, max_agents=32, max_roads=64)
    cells = sim_config.bank_config()
    bank = pack_scenes(load_scene_set(args.scenes, progress=True), cells)
    eval_bank = pack_scenes(load_scene_set(args.eval_scenes), cells)
    teacher_score = _score_action_policy(teacher, eval_bank, sim_config)
    base_score = _score_action_policy(student, eval_bank, sim_config)
    print(f'teacher {teacher_score:.3f}, BC student {base_score:.3f} on {args.eval_scenes}')
    # OPTED: the teacher labels the student's own states; all parameters updated (forward KL)
    model, _ = load_teacher(args.student)
    opted = _action_opted(model, teacher, bank, sim_config, seed=0, updates=args.opted_updates)
    opted_curve = [(0, base_score)]
    for _ in range(args.opted_iterations):
        stats = opted.train_iteration()
        if opted.iteration % args.opted_eval_every == 0:
            opted_curve.append((opted.episodes, _score_action_policy(model, eval_bank,
                                                                      sim_config)))
            print(f'OPTED {opted.episodes} episodes: score {opted_curve[-1][1]:.3f} '
                  f'(KL {stats["loss_last"]:.4f})')
    # RLFT: PPO continued from the same BC student with the teacher's configuration
    ppo = _rlft(student, bank, sim_config, args.rlft_value_warmup,
                not args.rlft_fixed_normalisation, seed=0)
    rlft_curve = [(0, base_score)]
    for _ in range(args.rlft_iterations):
        ppo.train_iteration()
        if ppo.iteration % args.rlft_eval_every == 0:
            rlft_curve.append((len(ppo.finished_returns),
                               _score_action_policy(ppo.model, eval_bank, sim_config)))
            print(f'RLFT {rlft_curve[-1][0]} episodes ({ppo.env_steps:,} steps): score '
                  f'{rlft_curve[-1][1]:.3f}')
    bar = 0.95 * teacher_score
    reach = {'OPTED': _first_reaching(opted_curve, bar), 'RLFT': _first_reaching(rlft_curve, bar)}
    wall = time.perf_counter() - started
    _plot_curves(REPO / 'results' / f'{args.out}.png', {'OPTED': opted_curve, 'RLFT': rlft_curve},
                 teacher_score, bar)
    command = 'scripts/opted experiment sample-efficiency ' + ' '.join(
        argv if argv is not None else sys.argv[2:])
    lines = ['# Sample efficiency: OPTED vs RLFT from the same BC action student\n',
             f'Command: `{command.strip()}`  \nCommit: {_commit()}  \nWall time: {wall:.0f} s '
             f'(2 CPU cores)  \nTraining scenes: {args.scenes}; scores on {args.eval_scenes}.\n',
             f'Teacher score {100 * teacher_score:.1f} %; 95 % of it: {100 * bar:.1f} %; BC student '
             f'{100 * base_score:.1f} %.\n',
             '| Method | Episodes to 95 % of the teacher | Best score (%) | Episodes spent |',
             '|---|---:|---:|---:|']
    for name, curve in (('OPTED', opted_curve), ('RLFT', rlft_curve)):
        hit = reach[name]
        lines.append(f'| {name} | {hit if hit is not None else "not reached (> " + str(curve[-1][0]) + ")"}'
                     f' | {100 * max(c[1] for c in curve):.1f} | {curve[-1][0]} |')
    lines.append(f'\n![curve]({args.out}.png)\n')
    text = '\n'.join(lines) + '\n'
    write_text_atomic(REPO / 'results' / f'{args.out}.md', text)
    metrics.write_json(REPO / 'results' / f'{args.out}.json', {
        'command': command, 'commit': _commit(), 'wall_s': wall, 'teacher_score': teacher_score,
        'bc_student_score': base_score, 'opted': opted_curve, 'rlft': rlft_curve,
        'episodes_to_95pct': reach})
    print(text)
    return 0


def _plot_curves(png: Path, curves: dict, teacher: float, bar: float):
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6, 4))
    for name, curve in curves.items():
        ax.plot([max(c[0], 1) for c in curve], [100 * c[1] for c in curve], marker='o', label=name)
    ax.axhline(100 * teacher, color='k', linestyle='--', label='teacher')
    ax.axhline(100 * bar, color='grey', linestyle=':', label='95 % of teacher')
    ax.set_xscale('log')
    ax.set_xlabel('closed-loop training episodes')
    ax.set_ylabel('scene score (%)')
    ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, png)


def _write_table(out: str, title: str, argv, name: str, rows: dict, started: float, notes: str,
                 columns=None, first: str = 'Method'):
    command = f'scripts/opted experiment {name} ' + ' '.join(argv if argv is not None
                                                               else sys.argv[2:])
    wall = time.perf_counter() - started
    table = metrics.markdown_table({k: {m: {'mean': v} for m, v in r.items()}
                                    for k, r in rows.items()}, columns, first)
    text = (f'# {title}\n\nCommand: `{command.strip()}`  \nCommit: {_commit()}  \nWall time: '
            f'{wall:.0f} s (2 CPU cores)  \n{notes}\n\n{table}')
    (REPO / 'results').mkdir(exist_ok=True)
    write_text_atomic(REPO / 'results' / f'{out}.md', text)
    metrics.write_json(REPO / 'results' / f'{out}.json',
                       {'command': command, 'commit': _commit(), 'wall_s': wall, 'rows': rows})
    print(text)


def teacher_experiment(argv=None) -> int:
    p = argparse.ArgumentParser(prog='opted experiment teacher',
                                description='teacher labels executed through Lambda + MPC vs the '
                                            "teacher's native actions")
    p.add_argument('--teacher', default=str(SHIPPED_TEACHER))
    p.add_argument('--scenes', default='womd:test,gen:target:200:1000',
                   help='comma-separated scene sets, one block of rows each')
    p.add_argument('--out', default='teacher_eval')
    args = p.parse_args(argv)
    from opted_sim.closed_loop import drive, evaluate
    from opted_sim.control.mpc import MPCConfig
    from opted_sim.scenes.sources import load_scene_set
    from opted_sim.simulator import Simulator
    from opted_teacher.lambda_labeller import Lambda, TorchTeacher, teacher_sim_config
    from opted_teacher.plan_following import PlanFollowingTeacher
    from opted_teacher.policy import load_teacher
    torch.set_num_threads(1)
    started = time.perf_counter()
    model, payload = load_teacher(args.teacher)
    config = teacher_sim_config(payload)
    rows = {}
    for spec in args.scenes.split(','):
        bank = pack_scenes(load_scene_set(spec))
        rows[f'{spec}: native actions'] = evaluate(drive(bank, TorchTeacher(model), config))
        for fc in (False, True):
            policy = PlanFollowingTeacher(Lambda(Simulator(bank, 1, config), TorchTeacher(model),
                                                 40), MPCConfig(friction_circle=fc))
            name = f"{spec}: Lambda + MPC{' + friction circle' if fc else ''}"
            rows[name] = evaluate(drive(bank, policy, config))
            rows[name]['mpc_fallbacks'] = policy.fallbacks
        for k in rows:
            rows[k] = {m: float(v) for m, v in rows[k].items() if isinstance(v, (int, float))}
    _write_table(args.out, 'Teacher evaluation: native actions vs labels through Lambda and the MPC',
                 argv, 'teacher', rows, started,
                 f'Teacher: {args.teacher}; plans of 8 waypoints at 0.5 s re-planned every step.')
    return 0


def labels_experiment(argv=None) -> int:
    import numpy as np

    from opted_trainer import label_diagnosis as diag
    from opted_trainer.opted import LABEL_WINDOWS
    p = argparse.ArgumentParser(prog='opted experiment labels', description=diag.__doc__
                                .splitlines()[0])
    p.add_argument('--student', default='vavam', help=f'one of {sorted(STUDENTS)}, or a .pt')
    p.add_argument('--teacher', default=str(SHIPPED_TEACHER))
    p.add_argument('--scenes', default='womd:train')
    p.add_argument('--label-goal-beyond-m', type=float, default=None,
                   help="Lambda's goal at the log's end moved this far past it (default: the "
                        "teacher checkpoint's)")
    p.add_argument('--window', choices=LABEL_WINDOWS, default='scored',
                   help='states of the scoring window only, or every visited state')
    p.add_argument('--out', default='label-diagnosis')
    args = p.parse_args(argv)
    from opted_sim.bank import BankConfig
    from opted_sim.control.mpc import MPCConfig
    from opted_sim.render.rasterizer import Rasterizer
    from opted_sim.scenes.sources import load_scene_set
    from opted_student.driver import CameraStudentDriver
    from opted_student.models import load_student
    from opted_teacher.lambda_labeller import lambda_from_checkpoint
    torch.set_num_threads(1)
    started = time.perf_counter()
    model, _ = load_student(STUDENTS.get(args.student, args.student))
    scenes = load_scene_set(args.scenes)
    bank = pack_scenes(scenes, BankConfig())
    labeller = lambda_from_checkpoint(args.teacher, bank, 40, args.label_goal_beyond_m)
    driver = CameraStudentDriver(model, Rasterizer(scenes), MPCConfig())
    states = diag.visit_and_label(driver, labeller, bank, np.arange(bank.num_scenes))
    rows = diag.label_rows(states, scored_only=args.window == 'scored')
    columns = [metrics.Column('states', 'States', 1.0, 0),
               metrics.Column('median_accel_mps2', 'Median implied accel (m/s²)', 1.0, 1),
               metrics.Column('brake_share', 'Labels braking < -2 m/s² (%)', 100.0, 0),
               metrics.Column('median_pace', 'Median x@last / (v t)', 1.0, 2)]
    goal = labeller.base.config.goal_beyond_end_m
    _write_table(args.out, "Lambda's labels at the student's own states, by distance to the goal",
                 argv, 'labels', rows, started,
                 f'Student: {args.student}; teacher: {args.teacher}; scenes: {args.scenes} '
                 f'({len(states.speed)} visited states, {int(states.scored.sum())} in the scoring '
                 f"window); goal {goal:g} m past the log's end; {args.window} window, states at "
                 '3 m/s or more. Implied accel: the constant acceleration reaching the label\'s '
                 'first waypoint.', columns, first='States by distance to the goal')
    return 0


def label_gap_experiment(argv=None) -> int:
    import numpy as np

    from opted_trainer import label_diagnosis as diag
    p = argparse.ArgumentParser(prog='opted experiment label-gap',
                                description="Lambda's labels against the log's continuation at "
                                            "the log's states, per teacher and scene set")
    p.add_argument('--teachers', default=str(SHIPPED_TEACHER), help='comma-separated checkpoints')
    p.add_argument('--scenes', default='womd:train,gen:target:200',
                   help='comma-separated scene sets, one row per teacher each')
    p.add_argument('--student', default='ltf',
                   help=f'whose waypoint times and loss weights (one of {sorted(STUDENTS)})')
    p.add_argument('--stride', type=int, default=10, help='log steps between labelled states')
    p.add_argument('--out', default='label-diagnosis/label-gap')
    args = p.parse_args(argv)
    from opted_sim.scenes.sources import load_scene_set
    from opted_student.models import load_student
    from opted_teacher.lambda_labeller import lambda_from_checkpoint
    from opted_trainer.opted import OptedConfig, horizon_weights
    torch.set_num_threads(1)
    started = time.perf_counter()
    times = np.asarray(load_student(STUDENTS[args.student])[0].config.times, np.float64)
    config = OptedConfig()
    alpha = horizon_weights(times, config.consumed_s, config.consumed_weight)
    rows = {}
    teachers = args.teachers.split(',')
    names = checkpoint_names(teachers)
    for spec in args.scenes.split(','):
        bank = pack_scenes(load_scene_set(spec))
        for teacher, name in zip(teachers, names):
            labeller = lambda_from_checkpoint(teacher, bank, config.label_horizon_steps)
            rows[f'{spec}: {name}'] = diag.labels_against_log(labeller, times, alpha, args.stride)
    columns = [metrics.Column('states', 'States', 1.0, 0),
               metrics.Column('l1_m', 'Weighted L1 to the log (m)', 1.0, 2),
               metrics.Column('dx_last_m', f'Median |dx| at {times[-1]:g} s (m)', 1.0, 2),
               metrics.Column('dy_last_m', f'Median |dy| at {times[-1]:g} s (m)', 1.0, 2),
               metrics.Column('pace_last', f'Median x label / x log at {times[-1]:g} s', 1.0, 2)]
    _write_table(args.out, "Lambda's labels against the log's continuation at the log's states",
                 argv, 'label-gap', rows, started,
                 f"Waypoint times and alpha_k of the {args.student} student; every {args.stride}th "
                 "log step whose horizon stays in the log; the ego on its logged state. The "
                 "weighted L1 is Eq. 3's figure between the teacher's label and the log.",
                 columns, first='Scenes: teacher')
    return 0


def checkpoint_names(paths: list[str]) -> list[str]:
    """Row names for checkpoints: each file's name, or its path as given where two share a
    name (every run folder's `teacher.pt`)."""
    names = [Path(p).name for p in paths]
    return [n if names.count(n) == 1 else p for n, p in zip(names, paths)]


def controller_experiment(argv=None) -> int:
    p = argparse.ArgumentParser(prog='opted experiment controller',
                                description='VaVAM-like student before and after OPTED, driven '
                                            'with and without the MPC friction circle')
    p.add_argument('--before', default=str(STUDENTS['vavam']))
    p.add_argument('--after', default=str(REPO / 'runs' / 'experiments' / 'table1-vavam' /
                                          'vavam-opted-s0' / 'student.pt'),
                   help='the OPTED fine-tuned student (written by experiment table1 '
                        '--out table1-vavam)')
    p.add_argument('--scenes', default='womd:test')
    p.add_argument('--out', default='controller')
    args = p.parse_args(argv)
    from opted_sim.control.mpc import MPCConfig
    from opted_sim.render.rasterizer import Rasterizer
    from opted_sim.scenes.sources import load_scene_set
    from opted_student.driver import score_student
    from opted_student.models import load_student
    torch.set_num_threads(1)
    started = time.perf_counter()
    scenes = load_scene_set(args.scenes)
    bank, renderer = pack_scenes(scenes), Rasterizer(scenes)
    rows = {}
    for label, path in (('base', args.before), ('+ OPTED', args.after)):
        model, _ = load_student(path)
        for fc in (False, True):
            out = score_student(model, renderer, bank, MPCConfig(friction_circle=fc))
            rows[f"VaVAM {label}, {'friction circle' if fc else 'no friction circle'}"] = {
                m: float(v) for m, v in out.items() if isinstance(v, (int, float))}
    _write_table(args.out, f'Controller ablation on {args.scenes}', argv, 'controller', rows,
                 started, f'Before: {args.before}; after: {args.after}.')
    return 0


TEACHERS = {'attention + dense (ours)': SHIPPED_TEACHER,
            'LSTM + sparse': REPO / 'checkpoints' / 'teacher-lstm-sparse' / 'teacher.pt',
            'LSTM + dense': REPO / 'checkpoints' / 'teacher-lstm-dense' / 'teacher.pt'}
WAYPOINT_STUDENT = REPO / 'checkpoints' / 'student-vector-waypoint' / 'student.pt'
TABLE3_COLUMNS = tuple(c for c in metrics.TABLE_COLUMNS if c.key in (
    'scene_score', 'km_per_infraction', 'collision_at_fault_rate', 'offroad_rate', 'progress',
    'jerk_w1_lon_mps3', 'jerk_w1_lat_mps3'))


def _slug(name: str) -> str:
    return re.sub('[^a-z0-9]+', '-', name.lower()).strip('-')


def _vector_metrics(model, bank, sim_config, metrics_config) -> dict:
    """Closed-loop metrics of a vectorized policy on its mean actions (recurrent ones carry their
    state through the episode, as they were trained)."""
    from opted_sim.closed_loop import drive, evaluate
    from opted_teacher.lambda_labeller import TorchTeacher
    out = evaluate(drive(bank, TorchTeacher(model.eval()), sim_config), metrics_config)
    return {k: float(v) for k, v in out.items() if isinstance(v, (int, float))}


def table3(argv=None) -> int:
    p = argparse.ArgumentParser(prog='opted experiment table3',
                                description='Table III analogue (vectorized study): teachers, the '
                                            'BC action student, + RLFT and + OPTED with each '
                                            'teacher, in the render-free simulator')
    p.add_argument('--teachers', default=','.join(f'{k}={v}' for k, v in TEACHERS.items()),
                   help="comma-separated 'name=path' (teacher.pt files; names without commas)")
    p.add_argument('--student', default=str(REPO / 'checkpoints' / 'student-action' / 'student.pt'),
                   help='the BC action student')
    p.add_argument('--waypoint-student', default=str(WAYPOINT_STUDENT),
                   help="the BC vectorized waypoint student ('' leaves its rows out); it is "
                        'post-trained with the first teacher of --teachers, as in the paper')
    p.add_argument('--waypoint-opted-iterations', type=int, default=40, help='32 episodes each')
    p.add_argument('--scenes', default='gen:target:2000:1', help='fine-tuning scenes')
    p.add_argument('--eval-scenes', default='gen:target:200:1000,womd:test',
                   help='comma-separated held-out scene sets, one table each')
    p.add_argument('--seeds', type=int, default=1, help='training seeds of each fine-tuned row')
    p.add_argument('--opted-iterations', type=int, default=40, help='32 episodes each')
    p.add_argument('--rlft-iterations', type=int, default=120,
                   help='PPO iterations, 256 envs x 32 steps each')
    p.add_argument('--rlft-value-warmup', type=int, default=10)
    p.add_argument('--corridor-m', type=float, default=float('inf'),
                   help='corridor condition of the scene score; inf drops it, as the paper\'s '
                        'vectorized evaluation does')
    p.add_argument('--out', default='table3', help='<results-dir>/<out>.md and .json')
    p.add_argument('--results-dir', type=Path, default=REPO / 'results')
    p.add_argument('--runs-dir', type=Path, default=None,
                   help='where each row trains and keeps its result (default '
                        'runs/experiments/<out>); a finished row is read back, not re-run')
    args = p.parse_args(argv)
    from opted_sim.scenes.sources import load_scene_set
    from opted_teacher.lambda_labeller import teacher_sim_config
    from opted_teacher.policy import load_teacher, save_teacher
    from opted_sim.run_folder import pin_settings
    from opted_teacher.ppo import keep_freed_memory
    from opted_student.vector_waypoint import (load_waypoint_student, save_waypoint_student,
                                               score_waypoint_student)
    waypoint_path = Path(args.waypoint_student) if args.waypoint_student else None
    if waypoint_path is not None and not waypoint_path.is_file():
        print(f'opted experiment table3: --waypoint-student: no file {waypoint_path}',
              file=sys.stderr)
        return 2
    teachers = {}
    for item in filter(None, args.teachers.split(',')):
        name, sep, path = item.partition('=')
        if not sep or not name or not path:
            print(f"opted experiment table3: --teachers item '{item}' is not 'name=path'",
                  file=sys.stderr)
            return 2
        if not Path(path).is_file():
            print(f"opted experiment table3: teacher '{name}': no file {path}", file=sys.stderr)
            return 2
        refused = _vector_study_teacher(path)
        if refused:
            print(f"opted experiment table3: teacher '{name}': {refused}", file=sys.stderr)
            return 2
        teachers[name] = Path(path)
    if not teachers:
        print('opted experiment table3: --teachers names no teacher', file=sys.stderr)
        return 2
    if min(args.seeds, args.opted_iterations, args.waypoint_opted_iterations) < 1 or \
            args.rlft_iterations < 0:
        print('opted experiment table3: --seeds, --opted-iterations and '
              '--waypoint-opted-iterations must be >= 1, --rlft-iterations >= 0', file=sys.stderr)
        return 2
    torch.set_num_threads(1)
    keep_freed_memory()
    started = time.perf_counter()
    metrics_config = metrics.MetricsConfig(corridor_m=args.corridor_m)
    student_path = Path(args.student)
    _, payload = load_teacher(student_path)
    sim_config = teacher_sim_config(payload, max_agents=32, max_roads=64)
    cells = sim_config.bank_config()
    eval_specs = [s for s in args.eval_scenes.split(',') if s]
    eval_banks = {spec: pack_scenes(load_scene_set(spec), cells) for spec in eval_specs}
    root = args.runs_dir or REPO / 'runs' / 'experiments' / args.out
    training: list = []     # the fine-tuning bank, packed on first use

    def training_bank():
        if not training:
            training.append(pack_scenes(load_scene_set(args.scenes, progress=True), cells))
        return training[0]

    def opted_with(teacher_path: Path, seed: int):
        model = load_teacher(student_path)[0]
        trainer = _action_opted(model, load_teacher(teacher_path)[0], training_bank(),
                                sim_config, seed)
        kl = [trainer.train_iteration()['loss_last'] for _ in range(args.opted_iterations)]
        return model, {'episodes': trainer.episodes, 'kl_last': kl}

    def rlft(seed: int):
        ppo = _rlft(load_teacher(student_path)[0], training_bank(), sim_config,
                    args.rlft_value_warmup, False, seed)
        for _ in range(args.rlft_iterations):
            ppo.train_iteration()
        return ppo.model, {'episodes': len(ppo.finished_returns), 'env_steps': ppo.env_steps}

    def waypoint_opted(teacher_path: Path, seed: int):
        from opted_teacher.lambda_labeller import lambda_from_checkpoint
        from opted_trainer.opted_waypoint import WaypointOptedTrainer
        model = load_waypoint_student(waypoint_path)[0]
        trainer = WaypointOptedTrainer(model, lambda_from_checkpoint(teacher_path, training_bank()),
                                       training_bank(), _vector_opted_config(seed), sim_config)
        loss = [trainer.train_iteration()['loss_last']
                for _ in range(args.waypoint_opted_iterations)]
        return model, {'episodes': trainer.episodes, 'l1_last': loss}

    def extras(payload: dict) -> dict:
        """What a fine-tuned student's checkpoint keeps of its BC checkpoint's record."""
        return {k: v for k, v in payload.items()
                if k not in ('format', 'config', 'state_dict')}

    action = (load_teacher, save_teacher, _vector_metrics, extras(payload))
    waypoint = (load_waypoint_student, save_waypoint_student, score_waypoint_student,
                extras(load_waypoint_student(waypoint_path)[1]) if waypoint_path else {})
    def where(path: Path) -> str:
        return str(Path(path).resolve())

    common = {'corridor_m': args.corridor_m}
    trained = {**common, 'scenes': args.scenes}
    # (row label, kind, [(run folder, the settings its result depends on, a checkpoint to
    # evaluate or a training that makes one)])
    plan = [(f'Teacher: {name}', action,
             [(_slug(f'teacher-{name}'), {**common, 'checkpoint': where(path)}, path)])
            for name, path in teachers.items()]
    plan.append(('Action student (BC)', action,
                 [('action-student', {**common, 'checkpoint': where(student_path)}, student_path)]))
    seeds = range(args.seeds)
    if args.rlft_iterations:
        plan.append(('Action student + RLFT', action, [
            (f'rlft-s{s}', {**trained, 'student': where(student_path), 'seed': s,
                            'rlft_iterations': args.rlft_iterations,
                            'rlft_value_warmup': args.rlft_value_warmup}, lambda s=s: rlft(s))
            for s in seeds]))
    for name, path in teachers.items():
        plan.append((f'Action student + OPTED ({name})', action, [
            (_slug(f'opted-{name}') + f'-s{s}',
             {**trained, 'student': where(student_path), 'teacher': where(path), 'seed': s,
              'opted_iterations': args.opted_iterations},
             lambda s=s, t=path: opted_with(t, s)) for s in seeds]))
    if waypoint_path is not None:
        plan.append(('Waypoint student (BC)', waypoint, [
            ('waypoint-student', {**common, 'checkpoint': where(waypoint_path)}, waypoint_path)]))
        name, path = next(iter(teachers.items()))
        plan.append((f'Waypoint student + OPTED ({name})', waypoint, [
            (_slug(f'waypoint-opted-{name}') + f'-s{s}',
             {**trained, 'student': where(waypoint_path), 'teacher': where(path), 'seed': s,
              'opted_iterations': args.waypoint_opted_iterations},
             lambda s=s, t=path: waypoint_opted(t, s)) for s in seeds]))
    raw: dict[str, list[dict]] = {}
    made_by: dict[str, list] = {}       # per row folder: the commits that trained and scored it
    for label, (load, save, score, extra), runs in plan:
        raw[label] = []
        for folder, settings, source in runs:
            run = root / folder
            if not pin_settings(run, settings, 'opted experiment table3'):
                return 2            # a row made with other settings: it would be reused wrongly
            done = run / 'result.json'
            result = json.loads(done.read_text()) if done.exists() else {}
            missing = [spec for spec in eval_specs if spec not in result]
            if missing:             # finished rows are read back, not re-run
                row_started = time.perf_counter()
                if isinstance(source, Path):
                    model = load(source)[0]
                elif (run / 'student.pt').exists():    # trained before (or stopped before scoring)
                    model = load(run / 'student.pt')[0]
                else:
                    model, record = source()
                    save(run / 'student.pt', model, {**extra, 'fine_tuning': record})
                for spec in missing:
                    result[spec] = score(model.eval(), eval_banks[spec], sim_config,
                                         metrics_config)
                metrics.write_json(done, result)
                made = json.loads((run / 'made.json').read_text()) if (run / 'made.json').exists() \
                    else []
                made.append({'commit': _commit(), 'specs': missing,
                             'wall_s': time.perf_counter() - row_started})
                write_text_atomic(run / 'made.json', json.dumps(made, indent=1))
                print(f'{label} [{folder}]: ' + ', '.join(
                    f"{spec} {result[spec]['scene_score']:.3f}" for spec in missing), flush=True)
            raw[label].append({spec: result[spec] for spec in eval_specs})
            if (run / 'made.json').exists():
                made_by[folder] = json.loads((run / 'made.json').read_text())
    wall = time.perf_counter() - started
    made = [m for ms in made_by.values() for m in ms]
    command = 'scripts/opted experiment table3 ' + shlex.join(argv if argv is not None
                                                                else sys.argv[2:])
    parts = [f'# Table III analogue: vectorized policies in the render-free simulator\n\n'
             f'Command: `{command.strip()}`  \nCommit: {_commit()}  \nWall time of this '
             f'invocation: {wall:.0f} s (2 CPU cores; finished rows are reused from '
             f'{root}; the commit and wall time of each row: {args.out}.json, rows_made_by; '
             f'all rows together took {sum(m["wall_s"] for m in made):.0f} s, commits '
             f'{", ".join(sorted({m["commit"] for m in made}))})  '
             f'\nFine-tuning scenes: {args.scenes}; OPTED '
             f'{args.opted_iterations} iterations of 32 episodes, RLFT {args.rlft_iterations} PPO '
             f'iterations of 256 x 32 steps; {args.seeds} training seed(s) per fine-tuned row '
             f'(mean ± std where more than one). Scene score '
             + ('without the corridor condition, as the paper\'s vectorized study.'
                if math.isinf(args.corridor_m) else f'with a {args.corridor_m} m corridor.')
             + ' W_lon / W_lat: Wasserstein-1 distance between the absolute longitudinal / '
             'lateral jerk of the policy and of the human logs of the same scenes.\n']
    for spec in eval_specs:
        rows = {}
        for label, per_seed in raw.items():
            runs = [r[spec] for r in per_seed]
            rows[label] = ({k: {'mean': v} for k, v in runs[0].items()} if len(runs) == 1
                           else metrics.aggregate_over_seeds(runs))
        parts.append(f'\n## Held-out {spec}\n\n' + metrics.markdown_table(rows, TABLE3_COLUMNS))
    text = ''.join(parts)
    args.results_dir.mkdir(parents=True, exist_ok=True)
    write_text_atomic(args.results_dir / f'{args.out}.md', text)
    metrics.write_json(args.results_dir / f'{args.out}.json',
                       {'command': command, 'commit': _commit(), 'wall_s': wall, 'rows': raw,
                        'rows_made_by': made_by})
    print(text)
    return 0


EXPERIMENTS = {'table1': table1, 'table3': table3, 'sample-efficiency': sample_efficiency,
               'teacher': teacher_experiment, 'controller': controller_experiment,
               'labels': labels_experiment, 'label-gap': label_gap_experiment}


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] not in EXPERIMENTS:
        print(f"opted experiment: name one of {sorted(EXPERIMENTS)}", file=sys.stderr)
        return 2
    return EXPERIMENTS[argv[0]](argv[1:])
