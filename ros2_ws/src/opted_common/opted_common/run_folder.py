"""Run folders of the training commands: the settings a run was started with, pinned in args.json
(a resumed run must match them), and figures written atomically beside the logs."""
from __future__ import annotations

import json
import os
import sys
from pathlib import Path

from opted_common.atomic import write_atomic, write_text_atomic


def pin_settings(run: str | os.PathLike, settings: dict, prog: str,
                 implied: dict | None = None) -> bool:
    """Create `run` and record `settings` in its args.json, or, where a run was started there
    before, check them against it. False (having said on stderr which setting differs) when they
    differ: resuming would mix two runs. `implied`: the value a setting had in runs recorded
    before it existed (so they stay resumable)."""
    run = Path(run)
    run.mkdir(parents=True, exist_ok=True)
    path = run / 'args.json'
    if not path.exists():
        write_text_atomic(path, json.dumps(settings, indent=1))
        return True
    before = json.loads(path.read_text())
    for key, value in settings.items():
        was = before.get(key, (implied or {}).get(key))
        if was != value:
            print(f'{prog}: {run} was started with {key}={was!r}, not {value!r}; '
                  'use another --run-dir', file=sys.stderr)
            return False
    return True


def save_figure(fig, png: str | os.PathLike, dpi: int = 90) -> None:
    """Write a matplotlib figure as PNG atomically, then close it."""
    import matplotlib.pyplot as plt
    write_atomic(png, lambda stream: fig.savefig(stream, format='png', dpi=dpi))
    plt.close(fig)
