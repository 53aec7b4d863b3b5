"""Where the repository is: the folder holding requirements.lock, above this package's sources."""
from __future__ import annotations

from pathlib import Path


def repo_root() -> Path:
    for folder in Path(__file__).resolve().parents:
        if (folder / 'requirements.lock').is_file():
            return folder
    raise FileNotFoundError('no repository root (a folder with requirements.lock) above '
                            f'{Path(__file__).resolve()}')
