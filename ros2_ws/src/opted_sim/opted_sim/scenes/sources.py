"""Named scene sets, so every command takes the same `--scenes` specification.

  womd:train | womd:test | womd:all     the shipped real scenes (data/womd), by the fixed split
  womd:fit | womd:val                   the two map-disjoint parts of womd:train (choose settings
                                         by fine-tuning on fit and scoring on val; see splits.py)
  womd:<split>:<count>                   `count` ego-episodes of the split, evenly spaced over its
                                         sorted episodes (a fixed subset for short runs)
  gen:<domain>:<count>[:<seed>]         a generated corpus (cached under the scene cache)

Several sets join with '+', e.g. `gen:target:2000:1+womd:train`. Held-out generated scenes use a
seed no training set uses (by convention seeds >= 1000 are evaluation seeds).
"""
from __future__ import annotations

import os
from pathlib import Path

from opted_sim.paths import repo_root
from opted_sim.scenes.model import Scene
from opted_sim.scenes.splits import SPLITS, womd_files
from opted_sim.scenes.womd import load_womd_dir

REPO = repo_root()
WOMD_DIR = Path(os.environ.get('OPTED_WOMD_DIR', REPO / 'data' / 'womd'))


def load_scene_set(spec: str, cache_dir: str | os.PathLike | None = None,
                   progress: bool = False) -> list[Scene]:
    scenes: list[Scene] = []
    for part in spec.split('+'):
        fields = part.strip().split(':')
        if fields[0] == 'womd' and len(fields) in (2, 3) and fields[1] in (*SPLITS, 'all'):
            names = None if fields[1] == 'all' else womd_files(WOMD_DIR, fields[1])
            episodes = load_womd_dir(WOMD_DIR, names=names)
            if len(fields) == 3:
                episodes = _evenly_spaced(episodes, fields[2], part)
            scenes += episodes
        elif fields[0] == 'gen' and len(fields) in (3, 4):
            from opted_sim.scenes import generator, store
            try:
                count, seed = int(fields[2]), int(fields[3]) if len(fields) == 4 else 0
            except ValueError:
                raise ValueError(f"scene set '{part}': count and seed must be integers") from None
            scenes += generator.generate_corpus(fields[1], count, seed,
                                                cache_dir or store.default_cache_dir(), progress)
        else:
            raise ValueError(f"scene set '{part}': expected womd:train|test|fit|val|all[:<count>]"
                             f" or gen:<domain>:<count>[:<seed>]")
    if not scenes:
        raise ValueError(f"scene set '{spec}' is empty")
    return scenes


def _evenly_spaced(episodes: list[Scene], count: str, part: str) -> list[Scene]:
    try:
        n = int(count)
    except ValueError:
        raise ValueError(f"scene set '{part}': count '{count}' is not an integer") from None
    if not 1 <= n <= len(episodes):
        raise ValueError(f"scene set '{part}': count {n} is outside 1..{len(episodes)} "
                         f"(the split's ego-episodes)")
    picks = sorted({round(i * (len(episodes) - 1) / max(n - 1, 1)) for i in range(n)})
    return [episodes[i] for i in picks]
