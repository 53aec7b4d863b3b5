"""Fixed train / held-out test splits. Tune nothing on `test`.

WOMD: a file belongs to the test split when the first byte of the sha256 of its name, modulo 10, is
below 4 (nominally 40 % of the files; 14 of the 42 shipped ones), independent of their order, so every
ego-episode of one map stays in one split.

The train split divides again, by the second byte of the same digest, into `fit` and `val`
(byte modulo 10 below 2: `val`, nominally 20 % of the train files; 9 of the 28 shipped ones, 39
of their 108 ego-episodes). `val` is where the camera fine-tunes' settings (labeller, schedule)
are chosen: fine-tune on `fit`, score on `val`, both disjoint from `test` and from each other by
map. Scoring a fine-tune on its own training episodes favours whatever fits those episodes best.

womd-extra and ngsim split three ways, train / val / test, by `three_way_split` of a key: the
file name for WOMD (every ego-episode of one map in one split), the manifest's `overlap_group`
for NGSIM (CommonRoad cut several scenarios from overlapping windows of one recording; a group
never straddles two splits). The first byte of the key's sha256, modulo 10: below 3 test, below
5 val, else train (nominally 30 / 20 / 50 %).
"""
from __future__ import annotations

import csv
import hashlib
from pathlib import Path

SPLITS = ('train', 'test', 'fit', 'val')
THREE_WAY = ('train', 'val', 'test')


def _digest(file_name: str) -> bytes:
    return hashlib.sha256(Path(file_name).name.encode()).digest()


def womd_split(file_name: str) -> str:
    """'train' or 'test', by the file's name only."""
    return 'test' if _digest(file_name)[0] % 10 < 4 else 'train'


def womd_train_part(file_name: str) -> str:
    """'fit' or 'val' for a file of the train split."""
    if womd_split(file_name) != 'train':
        raise ValueError(f"'{Path(file_name).name}' is in the test split, not in fit or val")
    return 'val' if _digest(file_name)[1] % 10 < 2 else 'fit'


def womd_files(folder: str | Path, split: str) -> list[str]:
    """Names of the `*.json.gz` files of `folder` in `split` (fit, val: parts of train), sorted."""
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got '{split}'")
    names = sorted(p.name for p in Path(folder).glob('*.json.gz'))
    if split in ('fit', 'val'):
        return [n for n in names if womd_split(n) == 'train' and womd_train_part(n) == split]
    return [n for n in names if womd_split(n) == split]


def three_way_split(key: str) -> str:
    """'train', 'val' or 'test' for a split key (a file name or an overlap group)."""
    byte = hashlib.sha256(key.encode()).digest()[0] % 10
    return 'test' if byte < 3 else 'val' if byte < 5 else 'train'


def _three_way_files(keys: dict[str, str], split: str) -> list[str]:
    if split not in (*THREE_WAY, 'all'):
        raise ValueError(f"split must be one of {THREE_WAY} or 'all', got '{split}'")
    return sorted(name for name, key in keys.items()
                  if split == 'all' or three_way_split(key) == split)


def womd_extra_files(folder: str | Path, split: str) -> list[str]:
    """Names of the `*.json.gz` files of data/womd-extra in `split`, by file name."""
    return _three_way_files({p.name: p.name for p in Path(folder).glob('*.json.gz')}, split)


def ngsim_files(folder: str | Path, split: str) -> list[str]:
    """Names of the CommonRoad files of data/ngsim-commonroad in `split`, by the overlap group
    its MANIFEST.tsv gives each file."""
    manifest = Path(folder) / 'MANIFEST.tsv'
    try:
        with open(manifest, newline='') as f:
            groups = {row['file']: row['overlap_group'] for row in csv.DictReader(f, delimiter='\t')}
    except (OSError, KeyError) as error:
        raise ValueError(f'{manifest}: cannot read the overlap groups ({error})') from error
    missing = sorted(p.name for p in Path(folder).glob('*.xml.gz') if p.name not in groups)
    if missing:
        raise ValueError(f'{manifest}: no overlap_group for {", ".join(missing)}')
    return _three_way_files(groups, split)
