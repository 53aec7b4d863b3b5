"""The VaVAM-like student before and after OPTED, with and without the MPC friction circle."""
from __future__ import annotations

import argparse
import time

import torch

from opted_sim.bank import pack_scenes
from opted_trainer.experiments.common import REPO, STUDENTS, write_table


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
    from opted_control.mpc import MPCConfig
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
    write_table(args.out, f'Controller ablation on {args.scenes}', argv, 'controller', rows,
                 started, f'Before: {args.before}; after: {args.after}.')
    return 0
