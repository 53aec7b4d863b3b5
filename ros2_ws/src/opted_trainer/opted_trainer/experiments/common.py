"""What every experiment shares: the shipped checkpoints it starts from, the results table writer,
names."""
from __future__ import annotations

import re
import subprocess
import sys
import time
from pathlib import Path

from opted_common import json_io
from opted_common.atomic import write_text_atomic
from opted_common.paths import repo_root
from opted_sim import metrics


REPO = repo_root()
STUDENTS = {'ltf': REPO / 'checkpoints' / 'student-ltf' / 'student.pt',
            'vavam': REPO / 'checkpoints' / 'student-vavam' / 'student.pt'}
METHODS = ('base', 'bc', 'road', 'opted')
SHIPPED_TEACHER = REPO / 'checkpoints' / 'teacher-attention' / 'teacher.pt'   # the labeller


def commit() -> str:
    try:
        return subprocess.run(['git', 'rev-parse', '--short', 'HEAD'], cwd=REPO, text=True,
                              capture_output=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return 'unknown'


def results_path(out: str, suffix: str) -> Path:
    """Where an experiment's `--out` goes: `results/<out><suffix>` for a name (or a relative
    path, inside results/), the path itself for an absolute one (the folder is made)."""
    path = Path(out) if Path(out).is_absolute() else REPO / 'results' / out
    path = path.with_name(path.name + suffix)
    path.parent.mkdir(parents=True, exist_ok=True)
    return path


def write_table(out: str, title: str, argv, name: str, rows: dict, started: float, notes: str,
                columns=None, first: str = 'Method'):
    command = f'scripts/opted experiment {name} ' + ' '.join(argv if argv is not None
                                                               else sys.argv[2:])
    wall = time.perf_counter() - started
    table = metrics.markdown_table({k: {m: {'mean': v} for m, v in r.items()}
                                    for k, r in rows.items()}, columns, first)
    text = (f'# {title}\n\nCommand: `{command.strip()}`  \nCommit: {commit()}  \nWall time: '
            f'{wall:.0f} s (2 CPU cores)  \n{notes}\n\n{table}')
    write_text_atomic(results_path(out, '.md'), text)
    json_io.write_json(results_path(out, '.json'),
                       {'command': command, 'commit': commit(), 'wall_s': wall, 'rows': rows})
    print(text)


def checkpoint_names(paths: list[str]) -> list[str]:
    """Row names for checkpoints: each file's name, or its path as given where two share a
    name (every run folder's `teacher.pt`)."""
    names = [Path(p).name for p in paths]
    return [n if names.count(n) == 1 else p for n, p in zip(names, paths)]


def slug(name: str) -> str:
    return re.sub('[^a-z0-9]+', '-', name.lower()).strip('-')
