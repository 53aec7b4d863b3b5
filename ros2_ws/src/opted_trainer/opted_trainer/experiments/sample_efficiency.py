"""Scene score against closed-loop training episodes for OPTED and RLFT from the same BC action
student."""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

from opted_common import json_io
from opted_common.atomic import write_text_atomic
from opted_common.run_folder import save_figure
from opted_sim.bank import pack_scenes
from opted_trainer.experiments.common import REPO, SHIPPED_TEACHER, commit, results_path
from opted_trainer.experiments.vectorized import (action_opted, rlft_trainer, score_action_policy,
                                                  vector_study_teacher)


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
    from opted_common.runtime import keep_freed_memory
    torch.set_num_threads(1)
    keep_freed_memory()     # RLFT runs PPO updates (see opted_common.runtime.keep_freed_memory)
    started = time.perf_counter()
    refused = vector_study_teacher(args.teacher)
    if refused:
        print(f'opted experiment sample-efficiency: --teacher {refused}', file=sys.stderr)
        return 2
    student, payload = load_teacher(args.student)
    teacher, _ = load_teacher(args.teacher)
    sim_config = teacher_sim_config(payload, max_agents=32, max_roads=64)
    cells = sim_config.bank_config()
    bank = pack_scenes(load_scene_set(args.scenes, progress=True), cells)
    eval_bank = pack_scenes(load_scene_set(args.eval_scenes), cells)
    teacher_score = score_action_policy(teacher, eval_bank, sim_config)
    base_score = score_action_policy(student, eval_bank, sim_config)
    print(f'teacher {teacher_score:.3f}, BC student {base_score:.3f} on {args.eval_scenes}')
    # OPTED: the teacher labels the student's own states; all parameters updated (forward KL)
    model, _ = load_teacher(args.student)
    opted = action_opted(model, teacher, bank, sim_config, seed=0, updates=args.opted_updates)
    opted_curve = [(0, base_score)]
    for _ in range(args.opted_iterations):
        stats = opted.train_iteration()
        if opted.iteration % args.opted_eval_every == 0:
            opted_curve.append((opted.episodes, score_action_policy(model, eval_bank,
                                                                      sim_config)))
            print(f'OPTED {opted.episodes} episodes: score {opted_curve[-1][1]:.3f} '
                  f'(KL {stats["loss_last"]:.4f})')
    # RLFT: PPO continued from the same BC student with the teacher's configuration
    ppo = rlft_trainer(student, bank, sim_config, args.rlft_value_warmup,
                       not args.rlft_fixed_normalisation, seed=0)
    rlft_curve = [(0, base_score)]
    for _ in range(args.rlft_iterations):
        ppo.train_iteration()
        if ppo.iteration % args.rlft_eval_every == 0:
            rlft_curve.append((len(ppo.finished_returns),
                               score_action_policy(ppo.model, eval_bank, sim_config)))
            print(f'RLFT {rlft_curve[-1][0]} episodes ({ppo.env_steps:,} steps): score '
                  f'{rlft_curve[-1][1]:.3f}')
    bar = 0.95 * teacher_score
    reach = {'OPTED': _first_reaching(opted_curve, bar), 'RLFT': _first_reaching(rlft_curve, bar)}
    wall = time.perf_counter() - started
    _plot_curves(results_path(args.out, '.png'), {'OPTED': opted_curve, 'RLFT': rlft_curve},
                 teacher_score, bar)
    command = 'scripts/opted experiment sample-efficiency ' + ' '.join(
        argv if argv is not None else sys.argv[2:])
    lines = ['# Sample efficiency: OPTED vs RLFT from the same BC action student\n',
             f'Command: `{command.strip()}`  \nCommit: {commit()}  \nWall time: {wall:.0f} s '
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
    write_text_atomic(results_path(args.out, '.md'), text)
    json_io.write_json(results_path(args.out, '.json'), {
        'command': command, 'commit': commit(), 'wall_s': wall, 'teacher_score': teacher_score,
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
