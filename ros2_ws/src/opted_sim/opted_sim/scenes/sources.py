"""Scene sets, so every command takes the same `--scenes` specification.

Named sets of the shipped data (fixed splits, splits.py; docs/scenes.md):
  womd:train | womd:test | womd:all     data/womd (42 WOMD files), the project's first split
  womd:fit | womd:val                   the two map-disjoint parts of womd:train
  womd-extra:train | val | test | all   data/womd-extra (36 more WOMD files, five JSON layouts)
  womd-v2:train | val | test | all      all 78 real WOMD files, the split to choose and report on
  ngsim:train | val | test | all        data/ngsim-commonroad (65 CommonRoad NGSIM scenarios),
                                         split by overlap group
  <named set>:<count>                    `count` ego-episodes of it, evenly spaced over its
                                         sorted episodes (a fixed subset for short runs)
  gen:<domain>:<count>[:<seed>]         a generated corpus (cached under the scene cache)
A user's own files:
  <path>                                 a scene file, a folder (searched recursively for
                                         *.json[.gz], *.xml[.gz], *.tfrecord*) or a glob
  json:<path> | tfrecord:<path> | commonroad:<path>   the same, format forced (else detected
                                         from each file's content)

Several sets join with '+', e.g. `gen:target:2000:1+womd:train+~/waymo/validation/*`.
Held-out generated scenes use a seed no training set uses (seeds >= 1000 are evaluation seeds).

Bad files: a file that cannot be read fails the whole set with its name, record and field. With
`skip_bad` (the command line's `--skip-bad`, or OPTED_SKIP_BAD=1) it is listed and left out and
the rest of the set loads. A well-formed file in which no agent can be the ego is an error when
it is named on its own and is listed and left out when it is one of a folder, glob or named set.
"""
from __future__ import annotations

import glob
import logging
import os
from pathlib import Path

from opted_common.paths import repo_root
from opted_sim.scenes import splits
from opted_sim.scenes.files import FORMATS, SceneCache, is_scene_file_name, load_scene_file
from opted_sim.scenes.model import NoEgoError, Scene, SceneFormatError

REPO = repo_root()
WOMD_DIR = Path(os.environ.get('OPTED_WOMD_DIR', REPO / 'data' / 'womd'))
DATA_DIR = REPO / 'data'
LOG = logging.getLogger('opted.scenes')

# name -> (the function listing the paths of a split, the splits it has)
NAMED_SETS = {
    'womd': (lambda split: [WOMD_DIR / n for n in splits.womd_files(WOMD_DIR, split)]
             if split != 'all' else sorted(WOMD_DIR.glob('*.json.gz')), (*splits.SPLITS, 'all')),
    'womd-extra': (lambda split: [DATA_DIR / 'womd-extra' / n for n in
                                  splits.womd_extra_files(DATA_DIR / 'womd-extra', split)],
                   (*splits.THREE_WAY, 'all')),
    'womd-v2': (lambda split: splits.womd_v2_files(WOMD_DIR, DATA_DIR / 'womd-extra', split),
                (*splits.THREE_WAY, 'all')),
    'ngsim': (lambda split: [DATA_DIR / 'ngsim-commonroad' / n for n in
                             splits.ngsim_files(DATA_DIR / 'ngsim-commonroad', split)],
              (*splits.THREE_WAY, 'all')),
}


def skip_bad_default() -> bool:
    return os.environ.get('OPTED_SKIP_BAD', '') not in ('', '0')


def load_scene_set(spec: str, cache_dir: str | os.PathLike | None = None,
                   progress: bool = False, skip_bad: bool | None = None) -> list[Scene]:
    """The ego-episodes of a scene set spec (module docstring), in spec order."""
    skip_bad = skip_bad_default() if skip_bad is None else skip_bad
    from opted_sim.scenes import store
    cache = SceneCache(Path(cache_dir or store.default_cache_dir()) / 'files')
    scenes: list[Scene] = []
    owner: dict[str, str] = {}
    for part in spec.split('+'):
        part = part.strip()
        fields = part.split(':')
        if fields[0] in NAMED_SETS and len(fields) in (2, 3):
            episodes = _named_set(part, fields, cache, skip_bad)
        elif fields[0] == 'gen' and len(fields) in (3, 4):
            from opted_sim.scenes import generator
            try:
                count, seed = int(fields[2]), int(fields[3]) if len(fields) == 4 else 0
            except ValueError:
                raise ValueError(f"scene set '{part}': count and seed must be integers") from None
            episodes = generator.generate_corpus(fields[1], count, seed,
                                                 cache_dir or store.default_cache_dir(), progress)
        else:
            fmt, _, rest = part.partition(':')
            fmt, path = (fmt, rest) if fmt in FORMATS and rest else (None, part)
            files, single = _expand(path, part)
            episodes = _load_files(files, fmt, cache, skip_bad, single)
        for scene in episodes:
            if scene.scene_id in owner and owner[scene.scene_id] != part:
                raise ValueError(f"scene set '{spec}': ego-episode '{scene.scene_id}' is in both "
                                 f"'{owner[scene.scene_id]}' and '{part}'")
            owner[scene.scene_id] = part
        scenes += episodes
    if not scenes:
        raise ValueError(f"scene set '{spec}' is empty")
    return scenes


def _named_set(part: str, fields: list[str], cache: SceneCache, skip_bad: bool) -> list[Scene]:
    paths_of, allowed = NAMED_SETS[fields[0]]
    if fields[1] not in allowed:
        raise ValueError(f"scene set '{part}': '{fields[0]}' has the splits "
                         f"{' | '.join(allowed)}, not '{fields[1]}'")
    paths = paths_of(fields[1])
    if not paths:
        raise SceneFormatError(f"scene set '{part}': no scene files (is data/ complete?)")
    # a shipped file without an ego is known and documented (docs/scenes.md): said at debug level
    episodes = _load_files(paths, None, cache, skip_bad, single=False, no_ego_level=logging.DEBUG)
    return _evenly_spaced(episodes, fields[2], part) if len(fields) == 3 else episodes


def _expand(path: str, part: str) -> tuple[list[Path], bool]:
    """(files, whether the part named one file) of a path, folder or glob."""
    expanded = os.path.expanduser(path)
    if os.path.isfile(expanded):
        return [Path(expanded)], True
    if os.path.isdir(expanded):
        files = sorted(p for p in Path(expanded).rglob('*') if p.is_file() and
                       is_scene_file_name(p))
        if not files:
            raise SceneFormatError(f"{expanded}: no scene files in this folder (searched "
                                   f"recursively for *.json[.gz], *.xml[.gz], *.tfrecord*)")
        return files, False
    if glob.has_magic(expanded):
        files = sorted(Path(p) for p in glob.glob(expanded, recursive=True) if os.path.isfile(p))
        if not files:
            raise SceneFormatError(f"scene set '{part}': the glob matches no file")
        return files, False
    names = ', '.join(f'{name}:<split>' for name in NAMED_SETS)
    raise ValueError(f"scene set '{part}': no such file, folder or glob, and not a named set "
                     f"({names}, gen:<domain>:<count>[:<seed>]; see docs/scenes.md)")


def _load_files(files: list[Path], fmt: str | None, cache: SceneCache, skip_bad: bool,
                single: bool, no_ego_level: int = logging.INFO) -> list[Scene]:
    scenes: list[Scene] = []
    bad: list[str] = []
    no_ego: list[str] = []
    seen: set[Path] = set()
    for path in files:
        if path.resolve() in seen:
            continue
        seen.add(path.resolve())
        try:
            scenes += load_scene_file(path, fmt, cache)
        except NoEgoError as error:
            if single and not skip_bad:
                raise
            no_ego.append(str(error))
        except (SceneFormatError, OSError) as error:
            if not skip_bad:
                raise
            bad.append(str(error))
    if no_ego:
        LOG.log(no_ego_level, '%d scene files have no usable ego and add no episode:\n  %s',
                len(no_ego), '\n  '.join(no_ego))
    if bad:
        LOG.warning('skipped %d bad scene files (--skip-bad):\n  %s', len(bad), '\n  '.join(bad))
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
