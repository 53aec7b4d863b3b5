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

import sys

from opted_trainer.experiments.controller import controller_experiment
from opted_trainer.experiments.labels import label_gap_experiment, labels_experiment
from opted_trainer.experiments.sample_efficiency import sample_efficiency
from opted_trainer.experiments.table1 import table1
from opted_trainer.experiments.table3 import table3
from opted_trainer.experiments.teacher import teacher_experiment


EXPERIMENTS = {'table1': table1, 'table3': table3, 'sample-efficiency': sample_efficiency,
               'teacher': teacher_experiment, 'controller': controller_experiment,
               'labels': labels_experiment, 'label-gap': label_gap_experiment}


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] not in EXPERIMENTS:
        print(f"opted experiment: name one of {sorted(EXPERIMENTS)}", file=sys.stderr)
        return 2
    return EXPERIMENTS[argv[0]](argv[1:])
