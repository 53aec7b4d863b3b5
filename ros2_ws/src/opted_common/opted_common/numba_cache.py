"""Numba's on-disk cache, kept apart for every version of the project's jitted sources.

Numba checks a cached function against the timestamp of its own file only. A kernel compiled into
a caller in another file (`kernels.write_observation` inside `simulator._step_kernel`) stays in the
caller's cache after the kernel's file changes, and the stale code runs without a word. So the
cache lives in `cache/numba/<digest>`, the digest of every project source that uses numba: a
change to any of them starts a fresh folder. Folders unused for a day are removed. Where
NUMBA_CACHE_DIR is set already, it stands.
"""
from __future__ import annotations

import hashlib
import os
import shutil
import sys
import time
from pathlib import Path

KEEP_UNUSED_S = 86400.0


def source_digest(sources: Path) -> str:
    """Digest of the path and bytes of every project module under `sources` that uses numba."""
    digest = hashlib.sha1()
    for path in sorted(sources.glob('opted_*/opted_*/**/*.py')):
        text = path.read_bytes()
        if b'numba' in text:
            digest.update(str(path.relative_to(sources)).encode() + b'\0' + text)
    return digest.hexdigest()[:16]


def configure() -> Path | None:
    """Point numba's cache at this version's folder (before any cached function is compiled);
    returns it, or None where NUMBA_CACHE_DIR was set or the repository cannot be written."""
    if os.environ.get('NUMBA_CACHE_DIR'):
        return None
    from opted_common.paths import repo_root
    try:
        root = repo_root() / 'cache' / 'numba'
        folder = root / source_digest(Path(__file__).resolve().parents[2])
        folder.mkdir(parents=True, exist_ok=True)
        os.utime(folder)
        for old in root.iterdir():
            if old != folder and time.time() - old.stat().st_mtime > KEEP_UNUSED_S:
                shutil.rmtree(old, ignore_errors=True)
    except OSError:
        return None
    os.environ['NUMBA_CACHE_DIR'] = str(folder)
    if 'numba' in sys.modules:
        sys.modules['numba'].config.CACHE_DIR = str(folder)
    return folder
