"""`scripts/opted`: the user-facing command line of OPTED-ROS.

Each command lives in its own module and registers an `add_arguments(parser)` and a
`run(args) -> int`; this file only dispatches, so `--help` works on every command.
"""
from __future__ import annotations

import argparse
import sys
from typing import Callable


def _demo(parser: argparse.ArgumentParser) -> Callable[[argparse.Namespace], int]:
    parser.add_argument('--steps', type=int, default=50, help='scene states to run (10 Hz)')
    parser.add_argument('--speed', type=float, default=10.0, help='ego speed, m/s')

    def run(args: argparse.Namespace) -> int:
        from opted_trainer.ros import smoke_graph
        return smoke_graph.main(['--steps', str(args.steps), '--speed', str(args.speed)])
    return run


COMMANDS: dict[str, tuple[str, Callable[[argparse.ArgumentParser], Callable]]] = {
    'demo': ('run the main job: for now the smoke graph (scene source, teacher label service, '
             'labelling client on one executor)', _demo),
}


def build_parser() -> tuple[argparse.ArgumentParser, dict[str, Callable]]:
    parser = argparse.ArgumentParser(
        prog='opted', description='OPTED-ROS: closed-loop post-training of driving policies.')
    sub = parser.add_subparsers(dest='command', metavar='<command>', required=True)
    runners = {}
    for name, (help_text, register) in COMMANDS.items():
        runners[name] = register(sub.add_parser(name, help=help_text, description=help_text))
    return parser, runners


def main(argv: list[str] | None = None) -> int:
    parser, runners = build_parser()
    args = parser.parse_args(argv)
    return runners[args.command](args)


if __name__ == '__main__':
    sys.exit(main())
