"""`scripts/opted`: the user-facing command line of OPTED-ROS.

Every command is a `main(argv) -> int` with its own argparse (so `--help` works on each), named
here by module path and imported only when run: `opted --help` stays instant.

Two options work with every command, anywhere on the line:
  --skip-bad   list and leave out scene files that cannot be read instead of stopping on the
               first (sets OPTED_SKIP_BAD=1, so processes the command starts do the same)
  --debug      debug-level logs (what a loader inferred, per file) and, on an error, the traceback
An error in what the user gave (a bad scene file, a refused checkpoint, a bad value) prints one
line naming the file and field and exits with status 2.
"""
from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys

COMMANDS: dict[str, tuple[str, str]] = {
    'demo': ('opted_trainer.ros.main_job:main',
             'the main job: OPTED fine-tuning of the shipped student through the ROS 2 graph on '
             'shipped real scenes, scored before and after; bag, table and plots'),
    'label-demo': ('opted_trainer.ros.demo_graph:main',
                   'the shipped teacher labels a shipped real scene over ROS 2 (scene source, '
                   'Lambda label service, student-side client)'),
    'graph': ('opted_trainer.ros.graph:main',
              'the closed-loop driving graph over ROS 2 on one scene in lockstep (simulator, '
              'camera student, MPC controller; --teacher adds the label service) and its metrics'),
    'generate': ('opted_sim.scenes.generator:main',
                 'generate a procedural scene corpus into the scene cache'),
    'log-replay': ('opted_sim.log_replay:main',
                   'replay the real WOMD logs through the simulator and report the exceptions'),
    'train-teacher': ('opted_teacher.train:main',
                      'PPO training of the privileged teacher (resumable run folder)'),
    'teacher-curves': ('opted_teacher.train:curves_main',
                       'the learning curves of several train-teacher runs in one PNG'),
    'ensemble-teacher': ('opted_teacher.ensemble:main',
                         'one teacher checkpoint acting as the average of several trained '
                         'attention teachers'),
    'pretrain-student': ('opted_student.bc:main',
                         'behaviour-cloning pre-training of a camera student on rendered logs '
                         '(resumable run folder)'),
    'finetune': ('opted_trainer.finetune:main',
                 'closed-loop post-training of a camera student: OPTED, or the BC / RoaD '
                 'baselines (resumable run folder)'),
    'experiment': ('opted_trainer.experiments:main',
                   "the paper's experiments: `opted experiment table1 --help`"),
    'evaluate': ('opted_trainer.evaluate:main',
                 'closed-loop metrics of a policy on a scene set (JSON + Markdown table)'),
    'replay': ('opted_trainer.replay:main',
               'score a bag of `opted graph --bag` again without ROS: metrics, summary PNG, '
               "bird's-eye MP4; --relabel labels its states with a teacher"),
    'scenes': ('opted_sim.scenes.report:main',
               'what a scene set holds (files, ego-episodes, durations, agents per source) and '
               "--png a bird's-eye sheet: check your own data before training on it"),
    'contact-sheet': ('opted_sim.render.contact_sheet:main',
                      'PNG of camera frames next to bird\'s-eye views of the same states'),
    'bench': ('opted_trainer.cli:bench', 'benchmarks: `opted bench <name> --help`'),
}

BENCHES: dict[str, tuple[str, str]] = {
    'sim': ('opted_sim.bench:main', 'simulator agent-steps/s, forks, vs highway-env'),
    'scenes': ('opted_sim.scenes.bench:main', 'scene files parsed per second, per format, one core'),
    'render': ('opted_sim.render.bench:main', 'camera frames/s at 256x128 and 512x320, one core'),
    'mpc': ('opted_control.bench:main', 'MPC solve time per step, per solver'),
    'ppo': ('opted_teacher.bench:ppo', 'end-to-end PPO environment steps/s'),
    'label': ('opted_teacher.bench:label', 'Lambda labels/s at K = 40'),
    'teacher': ('opted_teacher.bench:teacher',
                'teacher parameters and forward time per batch of 512, per checkpoint'),
    'iteration': ('opted_trainer.bench:iteration',
                  'one OPTED iteration (32 scenes): collect, label, update seconds'),
    'graph': ('opted_trainer.ros.bench:main',
              'the ROS graph: lockstep steps/s, per-hop latency, real-time missed deadlines'),
    'student': ('opted_student.bench:main',
                'camera students: planning latency per step, batch 1, CPU'),
}


def _load(target: str):
    module, function = target.split(':')
    return getattr(importlib.import_module(module), function)


def _dispatch(prog: str, description: str, table: dict, argv: list[str]) -> int:
    epilog = '\n'.join(f'  {name:12s} {text}' for name, (_, text) in table.items())
    parser = argparse.ArgumentParser(prog=prog, description=description, epilog=epilog,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('command', choices=sorted(table), metavar='<command>',
                        help='one of the commands below')
    parser.add_argument('args', nargs=argparse.REMAINDER, help='arguments of the command')
    args = parser.parse_args(argv)
    return int(_load(table[args.command][0])(args.args) or 0)


def bench(argv: list[str]) -> int:
    return _dispatch('opted bench', 'Benchmarks; each prints readable lines and, last, one JSON '
                     'object with its figures.', BENCHES, argv)


# What a user can get wrong and a command reports in one line: ValueError covers the scene
# loaders' SceneFormatError, refused checkpoints and bad option values.
USER_ERRORS = (ValueError, FileNotFoundError, IsADirectoryError, NotADirectoryError,
               PermissionError)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = '--debug' in argv
    if '--skip-bad' in argv:
        os.environ['OPTED_SKIP_BAD'] = '1'
    argv = [a for a in argv if a not in ('--debug', '--skip-bad')]
    logging.basicConfig(level=logging.WARNING, format='%(name)s: %(levelname)s: %(message)s')
    logging.getLogger('opted').setLevel(logging.DEBUG if debug else logging.INFO)
    try:
        return _dispatch('opted', 'OPTED-ROS: closed-loop post-training of driving policies with '
                         'a render-free teacher.', COMMANDS, argv)
    except USER_ERRORS as error:
        if debug:
            raise
        prog = ' '.join(['opted', *[a for a in argv[:1] if a in COMMANDS]])
        print(f'{prog}: error: {error} (--debug shows the traceback)', file=sys.stderr)
        return 2


if __name__ == '__main__':
    sys.exit(main())
