"""CSV training logs: one row per iteration or step, appended; a resumed run first drops the rows a
killed run wrote after its last checkpoint."""
from __future__ import annotations

import csv
import io
from pathlib import Path

from opted_common.atomic import write_text_atomic


def truncate_log(path: Path, iteration: int) -> int:
    """Drop the log rows after `iteration` (those a killed run wrote after its last checkpoint,
    which the resumed run writes again), atomically; returns how many were dropped."""
    if not path.exists():
        return 0
    with open(path, newline='') as f:
        rows = list(csv.DictReader(f))
    keep = [r for r in rows if int(r['iteration']) <= iteration]
    if len(keep) == len(rows):
        return 0
    rewrite_log(path, keep, list(rows[0]))
    return len(rows) - len(keep)


def rewrite_log(path: Path, rows: list[dict], fieldnames: list[str]):
    """Write the CSV log at `path` anew, atomically: the header, then `rows`."""
    out = io.StringIO()
    writer = csv.DictWriter(out, fieldnames=fieldnames)
    writer.writeheader()
    writer.writerows(rows)
    write_text_atomic(path, out.getvalue())


def write_log_row(path: Path, row: dict):
    """Append `row` to the CSV log at `path` (its keys are the header, written with the first row)."""
    new = not path.exists()
    with open(path, 'a', newline='') as f:
        writer = csv.DictWriter(f, fieldnames=list(row))
        if new:
            writer.writeheader()
        writer.writerow(row)
