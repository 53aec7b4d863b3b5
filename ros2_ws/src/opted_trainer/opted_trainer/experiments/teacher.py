"""The teacher's labels driven through Lambda + MPC against its native actions."""
from __future__ import annotations

import argparse
import time

import torch

from opted_sim.bank import pack_scenes
from opted_trainer.experiments.common import SHIPPED_TEACHER, write_table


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
    from opted_control.mpc import MPCConfig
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
    write_table(args.out, 'Teacher evaluation: native actions vs labels through Lambda and the MPC',
                 argv, 'teacher', rows, started,
                 f'Teacher: {args.teacher}; plans of 8 waypoints at 0.5 s re-planned every step.')
    return 0
