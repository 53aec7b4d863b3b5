"""Fixed train / held-out test splits. Tune nothing on `test`.

WOMD: a file belongs to the test split when the first byte of the sha256 of its name, modulo 10, is
below 4 (nominally 40 % of the files; 14 of the 42 shipped ones), independent of their order, so every
ego-episode of one map stays in one split.
"""
from __future__ import annotations

import hashlib
from pathlib import Path

SPLITS = ('train', 'test')


def womd_split(file_name: str) -> str:
    digest = hashlib.sha256(Path(file_name).name.encode()).digest()
    return 'test' if digest[0] % 10 < 4 else 'train'


def womd_files(folder: str | Path, split: str) -> list[str]:
    """Names of the `*.json.gz` files of `folder` in `split`, sorted."""
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got '{split}'")
    names = sorted(p.name for p in Path(folder).glob('*.json.gz'))
    return [n for n in names if womd_split(n) == split]
