"""The held-out ledger: every look at a test split, on record (`results/heldout-ledger.md`).

`scripts/opted evaluate` appends one row whenever its scene set includes a test split (a named
set's `test` or `all` part, e.g. `womd-v2:test`, `ngsim:all`, `womd:test`): the UTC date, the command,
the sha256 of the checkpoint scored, and the figures. A shipped checkpoint is scored on test
once, after it was chosen on val, and the row shows that it was. The file is rewritten
atomically (read, append, replace), so a crash leaves the previous ledger whole.
"""
from __future__ import annotations

import os
import shlex
import sys
import time
from pathlib import Path

from opted_common.atomic import write_text_atomic
from opted_common.paths import repo_root
from opted_sim.scenes.files import file_digest

HEADER = ('# Held-out ledger\n\nOne row per `scripts/opted evaluate` on a set that includes a test '
          'split (written by the command itself; opted_trainer/ledger.py).\n\n'
          '| UTC date | command | checkpoint sha256 | episodes | scene score | km/infr. | '
          'at-fault coll. | off-road | slow |\n|---|---|---|---:|---:|---:|---:|---:|---:|\n')


def ledger_path() -> Path:
    return Path(os.environ.get('OPTED_LEDGER', repo_root() / 'results' / 'heldout-ledger.md'))


def test_parts(spec: str) -> list[str]:
    """The parts of a scene set spec that hold a named set's test split: `<set>:test` and
    `<set>:all` (which contains it; `womd:all` too)."""
    from opted_sim.scenes.sources import NAMED_SETS
    parts = []
    for part in spec.split('+'):
        fields = part.strip().split(':')
        if fields[0] in NAMED_SETS and len(fields) in (2, 3) and fields[1] in ('test', 'all'):
            parts.append(part.strip())
    return parts


def sha256_of(path: str | os.PathLike | None) -> str:
    """The first 16 hex digits of a checkpoint's sha256, '-' where none was scored."""
    return file_digest(path)[:16] if path else '-'


def record(spec: str, checkpoint: str | None, metrics: dict, episodes: int,
           slow: int | None = None, argv: list[str] | None = None,
           path: str | os.PathLike | None = None) -> bool:
    """Append a row if `spec` includes a test split; True when it did."""
    if not test_parts(spec):
        return False
    path = Path(path or ledger_path())
    command = 'scripts/opted ' + shlex.join(sys.argv[1:] if argv is None else argv)

    def pct(key):
        value = metrics.get(key)
        return '-' if value is None else f'{100 * value:.1f} %'
    km = metrics.get('km_per_infraction')
    row = (f"| {time.strftime('%Y-%m-%d %H:%M', time.gmtime())} | `{command.replace('|', '/')}` | "
           f"{sha256_of(checkpoint)} | {episodes} | {pct('scene_score')} | "
           f"{'-' if km is None else f'{km:.2f}'} | {pct('collision_at_fault_rate')} | "
           f"{pct('offroad_rate')} | {'-' if slow is None else slow} |\n")
    text = path.read_text() if path.is_file() else HEADER
    path.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(path, text + row)
    return True
