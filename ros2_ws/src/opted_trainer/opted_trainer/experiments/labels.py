"""What Lambda tells a student at the states it visits (`labels`), and how far its labels lie from
the log's own continuation (`label-gap`)."""
from __future__ import annotations

import argparse
import time

import torch

from opted_sim import metrics
from opted_sim.bank import pack_scenes
from opted_trainer.experiments.common import (SHIPPED_TEACHER, STUDENTS, checkpoint_names,
                                              write_table)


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
    from opted_control.mpc import MPCConfig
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
    write_table(args.out, "Lambda's labels at the student's own states, by distance to the goal",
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
    write_table(args.out, "Lambda's labels against the log's continuation at the log's states",
                 argv, 'label-gap', rows, started,
                 f"Waypoint times and alpha_k of the {args.student} student; every {args.stride}th "
                 "log step whose horizon stays in the log; the ego on its logged state. The "
                 "weighted L1 is Eq. 3's figure between the teacher's label and the log.",
                 columns, first='Scenes: teacher')
    return 0
