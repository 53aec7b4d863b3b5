"""Scenes on disk: npz shards of many scenes, written atomically, and the corpus cache.

A shard holds, for every array field of Scene (roads.*, agents.*, lights.*, origin), the
concatenation of each scene's flattened array (`<field>`) and each scene's shape
(`<field>.shape`, (S, ndim) int64), plus the per-scene scalars. Arrays keep their dtypes and
load without pickle. Every file is written to a temporary file in the same folder and moved over
the final name with os.replace, so a reader (or a crash) never sees half a file under that name.

A corpus folder holds its shards and, written last, `manifest.json`; a folder without a manifest
is an interrupted write and is regenerated.
"""
from __future__ import annotations

import dataclasses
import json
import os
import zipfile
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from opted_common.atomic import write_atomic
from opted_common.paths import repo_root
from opted_sim.scenes.model import AgentLogs, RoadGraph, Scene, SceneFormatError, TrafficLights

FORMAT_VERSION = 1
MANIFEST = 'manifest.json'

_PARTS = (('roads', RoadGraph), ('agents', AgentLogs), ('lights', TrafficLights))
_ARRAY_FIELDS = tuple(f'{part}.{f.name}' for part, kind in _PARTS
                      for f in dataclasses.fields(kind)) + ('origin', 'tracks_to_predict')
# Fields a shard written before they existed may lack; they load as their empty default.
_OPTIONAL_FIELDS = {'tracks_to_predict': np.zeros(0, np.int64)}


def _array(scene: Scene, name: str) -> np.ndarray:
    value = scene
    for attribute in name.split('.'):
        value = getattr(value, attribute)
    return np.asarray(value)


def save_scenes(path: str | os.PathLike, scenes: list[Scene]) -> None:
    """Write scenes into one compressed npz shard at `path`, atomically."""
    if not scenes:
        raise ValueError(f'{path}: no scenes to save')
    payload = {
        'format_version': np.array(FORMAT_VERSION),
        'scene_id': np.array([s.scene_id for s in scenes]),
        'source': np.array([s.source for s in scenes]),
        'ego_index': np.array([s.ego_index for s in scenes], np.int64),
        'dt': np.array([s.dt for s in scenes], np.float64),
    }
    for name in _ARRAY_FIELDS:
        arrays = [_array(s, name) for s in scenes]
        dtype = arrays[0].dtype
        for scene, a in zip(scenes, arrays):
            if a.dtype != dtype:
                raise ValueError(f'{path}: {scene.scene_id}: {name} has dtype {a.dtype}, the '
                                 f'shard stores {dtype}')
        payload[name] = np.concatenate([a.ravel() for a in arrays])
        payload[f'{name}.shape'] = np.array([a.shape for a in arrays], np.int64).reshape(
            len(arrays), arrays[0].ndim)
    write_atomic(path, lambda stream: np.savez_compressed(stream, **payload))


def load_scenes(path: str | os.PathLike) -> list[Scene]:
    """Read a shard written by save_scenes; any damage raises SceneFormatError naming the file."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as archive:
            data = {key: archive[key] for key in archive.files}
    except FileNotFoundError:
        raise
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile) as error:
        raise SceneFormatError(f'{path}: unreadable scene shard ({error})') from error
    try:
        if int(data['format_version']) != FORMAT_VERSION:
            raise SceneFormatError(f'{path}: shard format {int(data["format_version"])}, this '
                                   f'code reads {FORMAT_VERSION}')
        count = len(data['scene_id'])
        fields = {}
        for name in _ARRAY_FIELDS:
            if name in _OPTIONAL_FIELDS and name not in data:
                fields[name] = [_OPTIONAL_FIELDS[name]] * count
                continue
            shapes = data[f'{name}.shape']
            sizes = np.prod(shapes, axis=1)
            if shapes.shape[0] != count or sizes.sum() != data[name].size:
                raise SceneFormatError(f'{path}: field {name} does not match its shapes')
            pieces = np.split(data[name], np.cumsum(sizes)[:-1])
            fields[name] = [p.reshape(tuple(s)) for p, s in zip(pieces, shapes)]
    except KeyError as error:
        raise SceneFormatError(f'{path}: missing field {error}') from error
    scenes = []
    for i in range(count):
        parts = {part: kind(**{f.name: fields[f'{part}.{f.name}'][i]
                               for f in dataclasses.fields(kind)}) for part, kind in _PARTS}
        scene = Scene(scene_id=str(data['scene_id'][i]), source=str(data['source'][i]),
                      origin=fields['origin'][i], ego_index=int(data['ego_index'][i]),
                      tracks_to_predict=fields['tracks_to_predict'][i].astype(np.int64),
                      dt=float(data['dt'][i]), **parts)
        scenes.append(scene.validate(f'{path}: scene {i} ({scene.scene_id})'))
    return scenes


@dataclass(frozen=True)
class CorpusKey:
    """What identifies a generated corpus: same key, same scenes."""

    domain: str
    seed: int
    count: int
    version: int
    config_digest: str

    @property
    def folder_name(self) -> str:
        return (f'{self.domain}-seed{self.seed}-n{self.count}-v{self.version}'
                f'-{self.config_digest}')


def default_cache_dir() -> Path:
    """The scene cache: $OPTED_CACHE_DIR/scenes where the project cache root is set, else
    <repository root>/cache/scenes (the root is the folder holding requirements.lock)."""
    if os.environ.get('OPTED_CACHE_DIR'):
        return Path(os.environ['OPTED_CACHE_DIR']) / 'scenes'
    return repo_root() / 'cache' / 'scenes'


def corpus_folder(cache_dir: str | os.PathLike, key: CorpusKey) -> Path:
    return Path(cache_dir) / key.folder_name


def corpus_complete(folder: str | os.PathLike) -> bool:
    return (Path(folder) / MANIFEST).is_file()


def write_corpus(folder: str | os.PathLike, scenes: Iterable[Scene], key: CorpusKey,
                 shard_size: int = 256) -> Path:
    """Stream scenes into shards of `shard_size`, then write the manifest that completes it."""
    folder = Path(folder)
    shards, batch, total = [], [], 0

    def flush():
        name = f'shard-{len(shards):05d}.npz'
        save_scenes(folder / name, batch)
        shards.append({'file': name, 'scenes': len(batch)})

    for scene in scenes:
        batch.append(scene)
        total += 1
        if len(batch) == shard_size:
            flush()
            batch = []
    if batch:
        flush()
    if total != key.count:
        raise ValueError(f'{folder}: got {total} scenes, the key promises {key.count}')
    manifest = {'format_version': FORMAT_VERSION, 'key': dataclasses.asdict(key),
                'shards': shards}
    text = json.dumps(manifest, indent=2) + '\n'
    write_atomic(folder / MANIFEST, lambda stream: stream.write(text.encode()))
    return folder


def read_corpus(folder: str | os.PathLike) -> list[Scene]:
    """Every scene of a complete corpus folder, in order."""
    folder = Path(folder)
    path = folder / MANIFEST
    try:
        manifest = json.loads(path.read_text())
        shards = [(entry['file'], int(entry['scenes'])) for entry in manifest['shards']]
    except FileNotFoundError:
        raise
    except (OSError, ValueError, KeyError, TypeError) as error:
        raise SceneFormatError(f'{path}: unreadable corpus manifest ({error})') from error
    scenes = []
    for name, expected in shards:
        loaded = load_scenes(folder / name)
        if len(loaded) != expected:
            raise SceneFormatError(f'{folder / name}: {len(loaded)} scenes, the manifest '
                                   f'lists {expected}')
        scenes += loaded
    return scenes
