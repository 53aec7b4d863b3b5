"""`scripts/opted ensemble-teacher`: one teacher checkpoint from several trained attention
teachers, acting as their average (`policy.TeacherEnsemble`): the mean action, log-std and value
of each step are the members' means. It loads, labels and is evaluated as any teacher.pt.

The members must share a network config and the simulator settings they were trained with
(observation sizes, route goal; `lambda_labeller.RECORDED_SIM_SETTINGS`): the ensemble is driven
with those settings, as each of them was.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from opted_teacher.lambda_labeller import recorded_sim_config, teacher_sim_config
from opted_teacher.policy import ensemble_of, load_teacher, save_teacher


def build(paths: list[Path]):
    """(the ensemble, its checkpoint's extra entries) of the teacher checkpoints at `paths`."""
    teachers, settings = [], []
    for path in paths:
        model, payload = load_teacher(path)
        teachers.append(model)
        settings.append(recorded_sim_config(teacher_sim_config(payload)))
        first, this = settings[0], settings[-1]
        differ = [k for k in first if first[k] != this[k]]
        if differ:
            raise ValueError(f'{path}: trained with sim_config.{differ[0]}={this[differ[0]]!r}, '
                             f'{paths[0]} with {first[differ[0]]!r}')
    extra = {'sim_config': settings[0], 'members': [str(p) for p in paths]}
    return ensemble_of(teachers, [str(p) for p in paths]), extra


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog='opted ensemble-teacher', description=__doc__.splitlines()[0])
    p.add_argument('--members', required=True,
                   help='comma-separated teacher.pt files (two or more attention teachers)')
    p.add_argument('--out', type=Path, required=True, help='the ensemble teacher.pt to write')
    args = p.parse_args(argv)
    paths = [Path(x) for x in args.members.split(',') if x]
    if len(paths) < 2:
        p.error('--members: needs two or more checkpoints')
    missing = [str(x) for x in paths if not x.is_file()]
    if missing:
        p.error(f'--members: no such file: {missing[0]}')
    try:
        ensemble, extra = build(paths)
    except ValueError as exc:
        print(f'opted ensemble-teacher: {exc}', file=sys.stderr)
        return 2
    save_teacher(args.out, ensemble, extra)
    params = sum(t.numel() for t in ensemble.parameters())
    print(f'{args.out}: {len(paths)} attention teachers, {params:,} parameters')
    return 0


if __name__ == '__main__':
    sys.exit(main())
