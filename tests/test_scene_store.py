"""Scene shards and the corpus cache: exact round trips, clear errors, atomic writes."""
import dataclasses
import json
import os

import numpy as np
import pytest

from opted_sim.scenes import store
from opted_sim.scenes.generator import DOMAINS, generate_scene
from opted_sim.scenes.model import SceneFormatError


@pytest.fixture(scope='module')
def scenes():
    """Generated scenes of both domains: roads and intersections, with and without lights."""
    drawn = [generate_scene(DOMAINS[name], 21, i) for name in ('pretrain', 'target')
             for i in range(3)]
    assert any(len(s.lights.lanes) for s in drawn) and any(not len(s.lights.lanes) for s in drawn)
    return drawn


def assert_same(a, b):
    assert (a.scene_id, a.source, a.ego_index, a.dt) == (b.scene_id, b.source, b.ego_index, b.dt)
    np.testing.assert_array_equal(a.origin, b.origin)
    for part in ('roads', 'agents', 'lights'):
        for f in dataclasses.fields(getattr(a, part)):
            x, y = getattr(getattr(a, part), f.name), getattr(getattr(b, part), f.name)
            assert x.dtype == y.dtype and x.shape == y.shape, f'{part}.{f.name}'
            np.testing.assert_array_equal(x, y, err_msg=f'{part}.{f.name}')


def key(count, seed=1):
    return store.CorpusKey(domain='target', seed=seed, count=count, version=1, config_digest='abc')


def test_shard_round_trip_is_exact(tmp_path, scenes):
    path = tmp_path / 'shard.npz'
    store.save_scenes(path, scenes)
    loaded = store.load_scenes(path)
    assert len(loaded) == len(scenes)
    for a, b in zip(scenes, loaded):
        assert_same(a, b)
    assert sorted(os.listdir(tmp_path)) == ['shard.npz']      # no temporary file left


@pytest.mark.parametrize('damage', ['truncate', 'garble', 'drop_field'])
def test_damaged_shard_names_the_file(tmp_path, scenes, damage):
    path = tmp_path / 'shard.npz'
    store.save_scenes(path, scenes[:2])
    data = path.read_bytes()
    if damage == 'truncate':
        path.write_bytes(data[:len(data) // 2])
    elif damage == 'garble':
        middle = len(data) // 2
        path.write_bytes(data[:middle] + bytes(b ^ 0xFF for b in data[middle:middle + 64])
                         + data[middle + 64:])
    else:
        with np.load(path) as archive:
            payload = {k: archive[k] for k in archive.files if k != 'agents.xy'}
        np.savez(path, **payload)
    with pytest.raises(SceneFormatError, match=str(path)):
        store.load_scenes(path)


def test_a_crash_mid_write_leaves_no_half_file(tmp_path, scenes, monkeypatch):
    path = tmp_path / 'shard.npz'
    store.save_scenes(path, scenes[:1])
    before = path.read_bytes()

    def crash(stream, **payload):
        stream.write(b'PK\x03\x04 half a zip')
        raise KeyboardInterrupt('killed mid-write')

    monkeypatch.setattr(np, 'savez_compressed', crash)
    with pytest.raises(KeyboardInterrupt):
        store.save_scenes(path, scenes[1:3])
    assert path.read_bytes() == before                          # the old shard is intact
    assert sorted(os.listdir(tmp_path)) == ['shard.npz']        # the partial write is gone
    with pytest.raises(KeyboardInterrupt):
        store.save_scenes(tmp_path / 'new.npz', scenes[1:3])
    assert not (tmp_path / 'new.npz').exists()


def test_corpus_shards_and_manifest(tmp_path, scenes):
    folder = store.corpus_folder(tmp_path, key(len(scenes)))
    assert folder == tmp_path / 'target-seed1-n6-v1-abc'
    assert not store.corpus_complete(folder)
    store.write_corpus(folder, iter(scenes), key(len(scenes)), shard_size=4)
    assert store.corpus_complete(folder)
    manifest = json.loads((folder / store.MANIFEST).read_text())
    assert [s['scenes'] for s in manifest['shards']] == [4, 2]
    assert manifest['key']['count'] == 6
    for a, b in zip(scenes, store.read_corpus(folder)):
        assert_same(a, b)


def test_corpus_errors_are_clear(tmp_path, scenes):
    folder = tmp_path / 'corpus'
    with pytest.raises(ValueError, match='promises 5'):
        store.write_corpus(folder, scenes[:2], key(5))
    assert not store.corpus_complete(folder)                    # no manifest for a short corpus
    store.write_corpus(folder, scenes[:3], key(3), shard_size=2)
    shard = folder / 'shard-00001.npz'
    shard.write_bytes(shard.read_bytes()[:100])
    with pytest.raises(SceneFormatError, match='shard-00001.npz'):
        store.read_corpus(folder)
    (folder / store.MANIFEST).write_text('{"shards": [')
    with pytest.raises(SceneFormatError, match=store.MANIFEST):
        store.read_corpus(folder)


def test_default_cache_dir(monkeypatch, tmp_path):
    monkeypatch.setenv('OPTED_CACHE_DIR', str(tmp_path))
    assert store.default_cache_dir() == tmp_path / 'scenes'
    monkeypatch.delenv('OPTED_CACHE_DIR')
    default = store.default_cache_dir()
    assert default.parts[-2:] == ('cache', 'scenes')
    assert (default.parent.parent / 'requirements.lock').is_file()
