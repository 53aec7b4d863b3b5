"""The action student of the vectorized study (paper Section IV-B): a Gaussian policy over
(acceleration, steering) that reads the simulator's vectorized observation, as the teacher does.

It has the teacher's attention architecture (`opted_teacher.policy`, so PPO fine-tuning, RLFT,
and every evaluation take it as they take a teacher) but starts from behaviour cloning on the
logged human actions of the pretrain domain, not from RL: the student the paper post-trains.
"""
from __future__ import annotations

import time

import numpy as np
import torch

from opted_sim.bank import BankConfig, pack_scenes
from opted_sim.closed_loop import drive, evaluate
from opted_sim.scenes.sources import load_scene_set
from opted_sim.simulator import SimConfig, Simulator
from opted_teacher.bc_init import behaviour_clone, logged_dataset
from opted_teacher.lambda_labeller import TorchTeacher
from opted_teacher.policy import TeacherConfig, build_teacher, save_teacher

ROLE = 'action-student'
MAX_AGENTS, MAX_ROADS = 32, 64      # the teacher's observation size


def pretrain_action_student(args) -> int:
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    started = time.perf_counter()
    sim_config = SimConfig(max_agents=MAX_AGENTS, max_roads=MAX_ROADS)
    bank = pack_scenes(load_scene_set(args.scenes, progress=True),
                       BankConfig(cell_segments=MAX_ROADS))
    obs, actions = logged_dataset(Simulator(bank, 256, sim_config), stride=2,
                                  rng=np.random.default_rng(args.seed))
    model = build_teacher(TeacherConfig(kind='attention', width=args.width))
    losses = behaviour_clone(model, obs, actions, args.epochs, lr=args.lr, seed=args.seed)
    print(f'behaviour cloning on {len(actions):,} logged states: loss per epoch '
          + ', '.join(f'{x:.4f}' for x in losses))
    del obs, actions
    results = {}
    for name, spec in (('pretrain', args.eval_scenes), ('target', args.target_scenes)):
        eval_bank = pack_scenes(load_scene_set(spec), BankConfig(cell_segments=MAX_ROADS))
        results[name] = evaluate(drive(eval_bank, TorchTeacher(model.eval()), sim_config))
        print(f"{name} ({spec}): score {results[name]['scene_score']:.3f}, km/infr "
              f"{results[name]['km_per_infraction']:.2f}")
    run = args.run_dir
    run.mkdir(parents=True, exist_ok=True)
    save_teacher(run / 'student.pt', model, {
        'role': ROLE, 'sim_config': {'max_agents': MAX_AGENTS, 'max_roads': MAX_ROADS},
        'trained_on': args.scenes, 'bc_epochs': args.epochs, 'bc_losses': losses,
        'eval': {k: {m: float(v) for m, v in r.items() if isinstance(v, (int, float))}
                 for k, r in results.items()}})
    print(f'{time.perf_counter() - started:.0f} s; student: {run / "student.pt"}')
    return 0
