"""`scripts/opted bench scenes`: scene files parsed per second, per format, on one core.

Each format is timed on the shipped files of that format, parsed from disk with no cache
(`--repeat` passes over the files, the best pass reported, as the machine's speed moves), then
the same files read back from the parse cache. A scene is one logged scenario (a WOMD record or
file, a CommonRoad file) before ego selection; ego-episodes/s are printed beside it.
The loaders are single-threaded Python / numpy, so this is one core's rate.
JSON keys: `<format>_scenes_per_s`, `<format>_episodes_per_s`, `cached_scenes_per_s`.
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from opted_sim.scenes.files import FORMATS, SceneCache, load_scene_file
from opted_sim.scenes.model import NoEgoError
from opted_sim.scenes.sources import DATA_DIR, WOMD_DIR

# (key, format, files): the WOMD JSON layouts are timed apart from the TFRecord protos
SETS = (
    ('womd_json', 'json', lambda: sorted(WOMD_DIR.glob('*.json.gz')) +
     sorted((DATA_DIR / 'womd-extra').glob('*.json.gz'))),
    ('womd_tfrecord', 'tfrecord',
     lambda: [DATA_DIR / 'womd-tfrecord' / 'motion_data_one_scenario.tfrecord']),
    ('commonroad', 'commonroad', lambda: sorted((DATA_DIR / 'ngsim-commonroad').glob('*.xml.gz'))),
)


def _one_pass(files, fmt, cache=None) -> tuple[float, int]:
    start = time.perf_counter()
    episodes = 0
    for path in files:
        try:
            episodes += len(load_scene_file(path, fmt, cache))
        except NoEgoError:                       # parsed all the same
            pass
    return time.perf_counter() - start, episodes


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog='opted bench scenes', description=__doc__.splitlines()[0])
    parser.add_argument('--repeat', type=int, default=3, help='passes over each format\'s files')
    parser.add_argument('--min-scenes', type=int, default=20,
                        help='repeat a format\'s files within a pass until it parses this many')
    args = parser.parse_args(argv)
    result = {}
    for key, fmt, files_of in SETS:
        files = files_of()
        if not files:
            print(f'{key}: no shipped files, skipped')
            continue
        files = files * max(1, -(-args.min_scenes // len(files)))
        _one_pass(files[:1], fmt)                 # imports and JIT out of the timing
        best, episodes = min(_one_pass(files, fmt) for _ in range(max(1, args.repeat)))
        result[f'{key}_scenes_per_s'] = len(files) / best
        result[f'{key}_episodes_per_s'] = episodes / best
        print(f'{key:14s} {FORMATS[fmt].description}: {len(files) / best:7.1f} scenes/s, '
              f'{episodes / best:7.1f} ego-episodes/s ({len(files)} scenes in {best:.2f} s)')
    with tempfile.TemporaryDirectory() as folder:
        cache = SceneCache(Path(folder))
        files = [(p, fmt) for _, fmt, files_of in SETS for p in files_of()]
        for path, fmt in files:                   # fill the cache
            _one_pass([path], fmt, cache)
        start = time.perf_counter()
        for path, fmt in files:
            _one_pass([path], fmt, cache)
        cached = len(files) / (time.perf_counter() - start)
    result['cached_scenes_per_s'] = cached
    print(f'{"cached":14s} every shipped file read back from the parse cache: {cached:7.1f} '
          f'scenes/s')
    print(json.dumps(result))
    return 0
