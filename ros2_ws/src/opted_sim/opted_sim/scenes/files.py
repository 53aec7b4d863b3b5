"""Scene files on disk, whatever their format: detection by content, loading, and the parse cache.

Formats (`FORMATS`; a spec's `fmt:` prefix forces one):
  json        GPUDrive / Nocturne WOMD JSON, every layout of data/womd and data/womd-extra
              (womd.py)
  tfrecord    WOMD `waymo.open_dataset.Scenario` records in a TFRecord file, plain or gzip
              (womd_proto.py); `tf.Example` records are refused
  commonroad  CommonRoad XML 2017a-2020a, plain or gzip (commonroad.py)

The format is read from the first bytes (gzip is looked through), not from the name: a TFRecord
header whose length CRC checks out, an XML document with a `<commonRoad` root, or a JSON object.

Parsed scenes are cached by content (`SceneCache`): the key is the sha256 of the file's bytes,
the format and its loader's version, so a second run reads a small npz shard instead of parsing
again, a changed file is parsed again, and a renamed or copied file is not.
"""
from __future__ import annotations

import gzip
import hashlib
import importlib
import logging
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from opted_sim.scenes import store
from opted_sim.scenes.model import Scene, SceneFormatError

LOG = logging.getLogger('opted.scenes')


@dataclass(frozen=True)
class FileFormat:
    name: str
    loader: str        # 'module:function', imported when first used
    config: str        # 'module:Class', the loader's frozen config (its defaults key the cache)
    version: int       # bump when the loader's output for the same bytes and config changes
    description: str

    def load(self, path: str | os.PathLike) -> list[Scene]:
        load: Callable[[str], list[Scene]] = _attribute(self.loader)
        return load(str(path))

    def key(self) -> str:
        """Loader version and a digest of its default config, for the cache."""
        config = repr(_attribute(self.config)())
        return f'{self.name}-v{self.version}-{hashlib.sha256(config.encode()).hexdigest()[:8]}'


def _attribute(target: str):
    module, name = target.split(':')
    return getattr(importlib.import_module(module), name)


FORMATS: dict[str, FileFormat] = {f.name: f for f in (
    FileFormat('json', 'opted_sim.scenes.womd:load_womd_file', 'opted_sim.scenes.womd:WomdConfig',
               1, 'GPUDrive / Nocturne WOMD JSON (.json, .json.gz)'),
    FileFormat('tfrecord', 'opted_sim.scenes.womd_proto:load_tfrecord_file',
               'opted_sim.scenes.womd:WomdConfig', 1,
               'WOMD Scenario protos in a TFRecord file (plain or gzip)'),
    FileFormat('commonroad', 'opted_sim.scenes.commonroad:load_commonroad_file',
               'opted_sim.scenes.commonroad:CommonRoadConfig', 1, 'CommonRoad XML (.xml, .xml.gz)'),
)}

# What a folder is searched for (a glob or a file named on its own is taken whatever its name):
# WOMD's own TFRecord files carry no extension ('training.tfrecord-00000-of-01000').
_FOLDER_SUFFIXES = ('.json', '.json.gz', '.xml', '.xml.gz', '.tfrecord', '.tfrecord.gz')


def _head(path: Path, size: int = 4096) -> bytes:
    with open(path, 'rb') as f:
        head = f.read(size)
    if head[:2] == b'\x1f\x8b':
        try:
            with gzip.open(path, 'rb') as f:
                head = f.read(size)
        except (OSError, EOFError) as error:
            raise SceneFormatError(f'{path}: a gzip file that does not decompress ({error})'
                                   ) from error
    return head


def detect_format(path: str | os.PathLike) -> str:
    """The FORMATS name of a scene file, from its content."""
    path = Path(path)
    head = _head(path)
    from opted_sim.scenes.tfrecord import is_tfrecord
    if is_tfrecord(head):
        return 'tfrecord'
    text = head.lstrip(b'\xef\xbb\xbf \t\r\n')
    if text.startswith(b'{'):
        return 'json'
    if text.startswith(b'<') and b'<commonRoad' in head:
        return 'commonroad'
    raise SceneFormatError(
        f'{path}: not a scene file this project reads (first bytes {head[:16]!r}); expected '
        f"{'; '.join(f.description for f in FORMATS.values())}. Force a format with a prefix: "
        f"{', '.join(f'{name}:<path>' for name in FORMATS)}")


def is_scene_file_name(path: Path) -> bool:
    name = path.name.lower()
    return name.endswith(_FOLDER_SUFFIXES) or '.tfrecord-' in name


def file_digest(path: str | os.PathLike) -> str:
    digest = hashlib.sha256()
    with open(path, 'rb') as f:
        for block in iter(lambda: f.read(1 << 20), b''):
            digest.update(block)
    return digest.hexdigest()


class SceneCache:
    """Parsed scene files as npz shards under `<scene cache>/files/`, keyed by content."""

    def __init__(self, folder: str | os.PathLike | None = None):
        self.folder = Path(folder) if folder is not None else store.default_cache_dir() / 'files'

    def path(self, digest: str, fmt: FileFormat) -> Path:
        return self.folder / f'{fmt.key()}-s{store.FORMAT_VERSION}-{digest[:40]}.npz'

    def load(self, path: str | os.PathLike, fmt: FileFormat) -> list[Scene]:
        cached = self.path(file_digest(path), fmt)
        if cached.is_file():
            try:
                return store.load_scenes(cached)
            except SceneFormatError as error:      # a damaged cache entry is parsed again
                LOG.debug('%s: cache entry unreadable (%s); parsing %s again', cached, error, path)
        scenes = fmt.load(path)
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
            store.save_scenes(cached, scenes)
        except OSError as error:                   # a read-only cache costs speed, not results
            LOG.debug('%s: not cached (%s)', path, error)
        return scenes


def load_scene_file(path: str | os.PathLike, fmt: str | None = None,
                    cache: SceneCache | None = None) -> list[Scene]:
    """The ego-episodes of one scene file; `fmt` None detects it; `cache` None parses afresh."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f'{path}: no such scene file')
    name = fmt or detect_format(path)
    if name not in FORMATS:
        raise ValueError(f"{path}: unknown scene format '{name}' (one of {', '.join(FORMATS)})")
    return cache.load(path, FORMATS[name]) if cache else FORMATS[name].load(path)
