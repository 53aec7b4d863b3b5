"""`opted bench iteration`: wall time of one OPTED iteration, broken down as the paper's
"Computational cost" paragraph: collection (rendering, student inference, MPC, simulation),
labelling (Lambda with the frozen teacher), decoder updates."""
from __future__ import annotations

import argparse
import json
import time

import torch

from opted_sim.bank import pack_scenes
from opted_sim.render.rasterizer import Rasterizer
from opted_sim.scenes.sources import load_scene_set
from opted_student.driver import CameraStudentDriver
from opted_student.models import build_student, load_student, ltf_config
from opted_teacher.lambda_labeller import lambda_from_checkpoint
from opted_trainer.finetune import DEFAULT_STUDENT, DEFAULT_TEACHER
from opted_trainer.opted import OptedConfig, OptedTrainer


def iteration(argv=None) -> int:
    p = argparse.ArgumentParser(prog='opted bench iteration', description=__doc__.splitlines()[0])
    p.add_argument('--scenes', default='womd:all', help='scene set (the first --count are used)')
    p.add_argument('--count', type=int, default=32, help='scenes in the iteration')
    p.add_argument('--student', default=str(DEFAULT_STUDENT))
    p.add_argument('--teacher', default=str(DEFAULT_TEACHER))
    p.add_argument('--threads', type=int, default=1,
                   help='torch threads (1: the networks of the loop run small batches; a second '
                        'thread gains little and, while the other core is busy, costs ~10x)')
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    scenes = load_scene_set(args.scenes)[:args.count]
    bank = pack_scenes(scenes)
    try:
        model, _ = load_student(args.student)
        source = args.student
    except ValueError:
        model, source = build_student(ltf_config()), 'untrained ltf_config()'
    print(f'student: {source}; teacher: {args.teacher}; {len(scenes)} scenes of {args.scenes}')
    config = OptedConfig(scenes_per_iteration=len(scenes))
    trainer = OptedTrainer(model, CameraStudentDriver(model, Rasterizer(scenes)),
                           lambda_from_checkpoint(args.teacher, bank, config.label_horizon_steps), bank,
                           config)
    started = time.perf_counter()
    stats = trainer.train_iteration()
    total = time.perf_counter() - started
    out = {'collect_s': round(stats['collect_s'], 2), 'label_s': round(stats['label_s'], 2),
           'update_s': round(stats['update_s'], 2), 'total_s': round(total, 2),
           'states': stats['states'], 'labels_per_s': round(stats['states'] / stats['label_s'], 1),
           'scenes': len(scenes), 'updates': config.updates_per_iteration,
           'batch': config.batch, 'threads': args.threads}
    print(f"collect {out['collect_s']} s (render, student, MPC, sim), label {out['label_s']} s "
          f"({out['labels_per_s']} labels/s), update {out['update_s']} s; total {out['total_s']} s "
          f"for {out['states']} states")
    print(json.dumps(out))
    return 0
