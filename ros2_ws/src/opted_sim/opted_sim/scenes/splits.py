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
never straddles two splits). The first byte of the key's sha256, modulo 10, below `test_tenths`
is test, below `test_tenths + val_tenths` val, else train: NGSIM 3 + 2 (nominally 30 / 20 / 50 %);
womd-extra 6 + 1 (20 / 8 / 8 of its 36 files), because its files are the only WOMD maps no
teacher or student was ever trained, chosen or scored on, so the test split of all real WOMD
(`womd-v2`) is made of them alone.

womd-v2 splits all 78 real WOMD files: train = womd:train + womd-extra:train (36 files),
val = womd:test + womd-extra:val (22; womd:test was used to choose teachers for many sessions,
so it can measure nothing held out any more, but it still serves to choose), test =
womd-extra:test (20). Choose on val; score a chosen artefact on test once (the ledger,
results/heldout-ledger.md, records every look).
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


def three_way_split(key: str, test_tenths: int = 3, val_tenths: int = 2) -> str:
    """'train', 'val' or 'test' for a split key (a file name or an overlap group)."""
    byte = hashlib.sha256(key.encode()).digest()[0] % 10
    return 'test' if byte < test_tenths else 'val' if byte < test_tenths + val_tenths else 'train'


def _three_way_files(keys: dict[str, str], split: str, test_tenths: int = 3,
                     val_tenths: int = 2) -> list[str]:
    if split not in (*THREE_WAY, 'all'):
        raise ValueError(f"split must be one of {THREE_WAY} or 'all', got '{split}'")
    return sorted(name for name, key in keys.items()
                  if split == 'all' or three_way_split(key, test_tenths, val_tenths) == split)


def womd_extra_files(folder: str | Path, split: str) -> list[str]:
    """Names of the `*.json.gz` files of data/womd-extra in `split`, by file name."""
    return _three_way_files({p.name: p.name for p in Path(folder).glob('*.json.gz')}, split,
                            test_tenths=6, val_tenths=1)


def womd_v2_files(womd_folder: str | Path, extra_folder: str | Path, split: str) -> list[Path]:
    """Paths of the files of `split` of womd-v2 (module docstring) over both folders."""
    if split not in (*THREE_WAY, 'all'):
        raise ValueError(f"split must be one of {THREE_WAY} or 'all', got '{split}'")
    old = {'train': ['train'], 'val': ['test'], 'test': [], 'all': ['train', 'test']}[split]
    return ([Path(womd_folder) / n for part in old for n in womd_files(womd_folder, part)] +
            [Path(extra_folder) / n for n in womd_extra_files(extra_folder, split)])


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
