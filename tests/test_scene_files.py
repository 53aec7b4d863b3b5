"""Scene files from the user's disk: every WOMD JSON layout, `--scenes` paths, named sets and their
splits, the parse cache, bad files (--skip-bad) and the one-line command-line errors."""
import csv
import gzip
import json
import logging
import shutil

import numpy as np
import pytest

from opted_sim.scenes import files, splits, womd
from opted_sim.scenes.model import AgentType, NoEgoError, SceneFormatError
from opted_sim.scenes.sources import DATA_DIR, WOMD_DIR, load_scene_set

EXTRA = DATA_DIR / 'womd-extra'
NGSIM = DATA_DIR / 'ngsim-commonroad'
MANIFEST = {r['file']: r for r in csv.DictReader(open(EXTRA / 'MANIFEST.tsv'), delimiter='\t')}


def raw_json(name):
    with gzip.open(EXTRA / name, 'rt') as f:
        return json.load(f)


def wrap(angle):
    return np.angle(np.exp(1j * np.asarray(angle, np.float64)))


@pytest.mark.parametrize('layout', sorted({r['format'] for r in MANIFEST.values()}))
def test_every_womd_extra_layout_loads_with_the_manifests_heading_units(layout):
    """The heading units are inferred from the velocities; the manifest (written from the
    sources) says what they are. The loaded yaw is the raw value read in those units."""
    for name, row in MANIFEST.items():
        if row['format'] != layout:
            continue
        scenes = womd.load_womd_file(EXTRA / name)
        assert scenes and all(s.num_steps == int(row['steps']) for s in scenes)
        raw = raw_json(name)
        scene = scenes[0]
        degrees = row['heading_units'].startswith('degrees')
        for i, obj in enumerate(raw['objects'][:20]):
            valid = scene.agents.valid[i]
            heading = np.asarray(obj['heading'], np.float64)[valid]
            expected = np.deg2rad(heading) if degrees else heading
            np.testing.assert_allclose(wrap(scene.agents.yaw[i][valid] - expected), 0.0,
                                       atol=1e-5, err_msg=f'{name} object {i}')


def test_columnar_nocturne_positions_equal_the_files_columns():
    name = 'tfrecord-00754-of-01000_171.json.gz'
    assert MANIFEST[name]['format'] == 'nocturne-columnar'
    raw = raw_json(name)
    scene = womd.load_womd_file(EXTRA / name)[0]
    for i in (0, 5, 30):
        position = raw['objects'][i]['position']
        xy = np.stack([position['x'], position['y']], 1)
        valid = scene.agents.valid[i]
        assert valid.any()
        np.testing.assert_allclose(scene.agents.xy[i][valid] + scene.origin, xy[valid], atol=2e-3)


def test_zero_boxes_get_their_types_typical_box():
    name = 'tfrecord-00358-of-01000_65.json.gz'
    raw = raw_json(name)
    scene = womd.load_womd_file(EXTRA / name)[0]
    zero = [i for i, o in enumerate(raw['objects']) if o['length'] == 0 and o['width'] == 0]
    assert zero
    boxes = dict(zip((AgentType.VEHICLE, AgentType.PEDESTRIAN, AgentType.CYCLIST),
                     womd.WomdConfig().default_box_m))
    for i in zero:
        kind = AgentType(scene.agents.types[i])
        assert (scene.agents.length[i], scene.agents.width[i]) == pytest.approx(boxes[kind])
    others = [i for i in range(len(raw['objects'])) if i not in zero]
    np.testing.assert_allclose(scene.agents.length[others],
                               [raw['objects'][i]['length'] for i in others], rtol=1e-6)


def test_heading_units_are_said_at_debug_level(caplog):
    with caplog.at_level(logging.DEBUG, logger='opted.scenes'):
        womd.load_womd_file(EXTRA / 'tfrecord-00005-of-00150_2bd577a009790706.json.gz')
    lines = [r.getMessage() for r in caplog.records if 'heading in' in r.getMessage()]
    assert len(lines) == 1 and 'radians' in lines[0]


def test_womd_extra_sdc_less_files_make_an_episode_of_each_moving_full_log_vehicle():
    """Where the SDC index is missing (the manifest infers it: the last object), every vehicle
    valid at all steps that moves at least min_ego_travel_m is an ego, the SDC among them when
    it moves; with the index, only the SDC."""
    travel_m = womd.WomdConfig().min_ego_travel_m
    for name, row in MANIFEST.items():
        raw = raw_json(name)
        egos = [s.ego_index for s in womd.load_womd_file(EXTRA / name)]
        if not row['sdc_index_source'].startswith('inferred'):
            assert egos == [raw['metadata']['sdc_track_index']], name
            continue
        expected = []
        for i, obj in enumerate(raw['objects']):
            if obj['type'] == 'vehicle' and all(obj['valid']):
                position = obj['position']
                if isinstance(position, dict):                      # the columnar layout
                    start = (position['x'][0], position['y'][0])
                    end = (position['x'][-1], position['y'][-1])
                else:
                    start = (position[0]['x'], position[0]['y'])
                    end = (position[-1]['x'], position[-1]['y'])
                if np.hypot(end[0] - start[0], end[1] - start[1]) >= travel_m:
                    expected.append(i)
        assert egos == expected, name


def test_a_file_a_folder_a_glob_and_a_forced_format_load_the_same_episodes(tmp_path):
    a, b = sorted(EXTRA.glob('*.json.gz'))[:2]
    folder = tmp_path / 'mine' / 'deep'
    folder.mkdir(parents=True)
    shutil.copy(a, folder / a.name)
    shutil.copy(b, folder / b.name)
    (folder / 'README.md').write_text('not a scene')
    one = load_scene_set(str(folder / a.name), cache_dir=tmp_path / 'c')
    ids = lambda scenes: [s.scene_id for s in scenes]  # noqa: E731
    both = ids(womd.load_womd_file(a)) + ids(womd.load_womd_file(b))
    assert ids(one) == ids(womd.load_womd_file(a))
    assert ids(load_scene_set(str(tmp_path / 'mine'), cache_dir=tmp_path / 'c')) == both
    assert ids(load_scene_set(str(folder / '*.json.gz'), cache_dir=tmp_path / 'c')) == both
    assert ids(load_scene_set(f'json:{folder / a.name}', cache_dir=tmp_path / 'c')) == ids(one)
    joined = load_scene_set(f'{folder / a.name}+womd:test:2', cache_dir=tmp_path / 'c')
    assert ids(joined) == ids(one) + ids(load_scene_set('womd:test:2'))
    with pytest.raises(SceneFormatError, match=a.name):      # forced to the wrong format
        load_scene_set(f'commonroad:{folder / a.name}', cache_dir=tmp_path / 'c')
    with pytest.raises(ValueError, match='is in both'):
        load_scene_set(f'{folder / a.name}+{folder}', cache_dir=tmp_path / 'c')


def test_formats_are_detected_from_content_not_name(tmp_path):
    json_named_xml = tmp_path / 'scene.xml'
    json_named_xml.write_bytes(gzip.decompress((EXTRA / sorted(MANIFEST)[0]).read_bytes()))
    assert files.detect_format(json_named_xml) == 'json'
    assert files.detect_format(NGSIM / 'USA_US101-22_1_T-1.xml.gz') == 'commonroad'
    assert files.detect_format(DATA_DIR / 'womd-tfrecord' /
                               'motion_data_one_scenario.tfrecord') == 'tfrecord'
    junk = tmp_path / 'junk.bin'
    junk.write_bytes(b'\x00\x01 not a scene at all' * 10)
    with pytest.raises(SceneFormatError, match='junk.bin.*tfrecord:<path>'):
        files.detect_format(junk)


def test_unknown_specs_name_what_was_wrong(tmp_path):
    with pytest.raises(ValueError, match="'/no/such/place'.*no such file"):
        load_scene_set('/no/such/place')
    with pytest.raises(ValueError, match="'ngsim' has the splits"):
        load_scene_set('ngsim:fit')
    with pytest.raises(SceneFormatError, match='glob matches no file'):
        load_scene_set(str(tmp_path / '*.json.gz'))
    with pytest.raises(SceneFormatError, match='no scene files in this folder'):
        load_scene_set(str(tmp_path))


def test_bad_files_fail_by_name_or_are_listed_and_skipped(tmp_path, caplog):
    good = sorted(EXTRA.glob('*.json.gz'))[0]
    shutil.copy(good, tmp_path / good.name)
    (tmp_path / 'cut.json.gz').write_bytes(good.read_bytes()[:5000])     # truncated gzip
    broken = raw_json(good.name)
    del broken['objects'][3]['heading']
    (tmp_path / 'broken.json').write_text(json.dumps(broken))
    with pytest.raises(SceneFormatError, match=r"broken.json: objects\[3\]: missing field "
                                               r"'heading'"):
        load_scene_set(str(tmp_path), cache_dir=tmp_path / 'c')
    with caplog.at_level(logging.WARNING, logger='opted.scenes'):
        scenes = load_scene_set(str(tmp_path), cache_dir=tmp_path / 'c', skip_bad=True)
    assert [s.scene_id for s in scenes] == [s.scene_id for s in womd.load_womd_file(good)]
    message = ' '.join(r.getMessage() for r in caplog.records)
    assert 'skipped 2 bad scene files' in message and 'cut.json.gz' in message \
        and 'broken.json' in message


def test_a_file_without_an_ego_is_an_error_alone_and_listed_in_a_set(tmp_path, caplog):
    no_ego = WOMD_DIR / 'tfrecord-00075-of-01000_392.json.gz'
    with pytest.raises(NoEgoError, match='no usable ego'):
        load_scene_set(str(no_ego), cache_dir=tmp_path)
    shutil.copy(no_ego, tmp_path / no_ego.name)
    other = sorted(EXTRA.glob('*.json.gz'))[0]
    shutil.copy(other, tmp_path / other.name)
    with caplog.at_level(logging.INFO, logger='opted.scenes'):
        scenes = load_scene_set(str(tmp_path), cache_dir=tmp_path / 'c')
    assert scenes and all(s.scene_id.startswith(other.name.split('.json')[0]) for s in scenes)
    assert any('1 scene files have no usable ego' in r.getMessage() for r in caplog.records)


def test_the_parse_cache_returns_the_parsed_scenes_without_parsing_again(tmp_path, monkeypatch):
    source = sorted(EXTRA.glob('*.json.gz'))[1]
    path = tmp_path / source.name
    shutil.copy(source, path)
    cache = files.SceneCache(tmp_path / 'cache')
    parsed = files.load_scene_file(path, cache=cache)
    assert len(list((tmp_path / 'cache').glob('*.npz'))) == 1

    def refuse(*_):
        raise AssertionError('parsed again')
    monkeypatch.setattr(womd, 'load_womd_file', refuse)
    cached = files.load_scene_file(path, cache=cache)
    assert [s.scene_id for s in cached] == [s.scene_id for s in parsed]
    for a, b in zip(parsed, cached):
        np.testing.assert_array_equal(a.agents.xy, b.agents.xy)
        np.testing.assert_array_equal(a.roads.points, b.roads.points)
        np.testing.assert_array_equal(a.lights.states, b.lights.states)
        assert a.ego_index == b.ego_index
    # new content under the same name is parsed again
    path.write_bytes(gzip.compress(json.dumps(raw_json(sorted(MANIFEST)[0])).encode()))
    with pytest.raises(AssertionError, match='parsed again'):
        files.load_scene_file(path, cache=cache)


def test_the_new_splits_are_fixed_and_keep_overlap_groups_together():
    test_files = splits.womd_extra_files(EXTRA, 'test')
    assert test_files == [
        'tfrecord-00000-of-00150_238786b3cccc4a0e.json.gz',
        'tfrecord-00000-of-00150_6d2a107f2e8390a.json.gz',
        'tfrecord-00000-of-00150_b065dcb23730589b.json.gz',
        'tfrecord-00001-of-00150_c9bbd79edc48bbcb.json.gz',
        'tfrecord-00004-of-00150_74e892ddfe3b9b8.json.gz',
        'tfrecord-00005-of-00150_a87cb50c40761580.json.gz',
        'tfrecord-00007-of-00150_d1c413df5470bfe6.json.gz',
        'tfrecord-00009-of-00150_6ece5198f531a353.json.gz',
        'tfrecord-00012-of-00150_204.json.gz',
        'tfrecord-00015-of-00150_a898cbc905050656.json.gz',
        'tfrecord-00031-of-01000_123.json.gz',
        'tfrecord-00031-of-01000_45.json.gz',
        'tfrecord-00051-of-00150_641ead285b0c7516.json.gz',
        'tfrecord-00094-of-00150_48b0814dee9301a0.json.gz',
        'tfrecord-00358-of-01000_280.json.gz',
        'tfrecord-00358-of-01000_65.json.gz',
        'tfrecord-00754-of-01000_171.json.gz',
        'tfrecord-ab2a72c63f8fd589.json.gz',
        'training.tfrecord-00000-of-01000_8a346109094cd5aa.json.gz',
        'training_20s.tfrecord-00000-of-01000_903f0fd7bf4a17cb.json.gz']
    # womd-v2: the old womd:test (spent on choosing) becomes val; test holds only unseen maps
    v2 = {s: splits.womd_v2_files(WOMD_DIR, EXTRA, s) for s in splits.THREE_WAY}
    assert [len(v2[s]) for s in splits.THREE_WAY] == [36, 22, 20]
    assert [p.name for p in v2['test']] == test_files
    assert {p.name for p in v2['val']} >= set(splits.womd_files(WOMD_DIR, 'test'))
    assert len({p.name for p in sum(v2.values(), [])}) == 78
    parts = {s: splits.womd_extra_files(EXTRA, s) for s in splits.THREE_WAY}
    assert sorted(sum(parts.values(), [])) == sorted(MANIFEST)
    groups = {r['file']: r['overlap_group']
              for r in csv.DictReader(open(NGSIM / 'MANIFEST.tsv'), delimiter='\t')}
    ngsim = {s: splits.ngsim_files(NGSIM, s) for s in splits.THREE_WAY}
    assert sorted(sum(ngsim.values(), [])) == sorted(groups)
    for split, names in ngsim.items():
        for other, other_names in ngsim.items():
            if other != split:
                assert not {groups[n] for n in names} & {groups[n] for n in other_names}
    assert [len(ngsim[s]) for s in splits.THREE_WAY] == [37, 15, 13]
    assert ngsim['test'] == [
        'USA_Lanker-1_17_T-1.xml.gz', 'USA_Lanker-1_2_T-1.xml.gz', 'USA_Lanker-2_4_T-1.xml.gz',
        'USA_Lanker-2_6_T-1.xml.gz', 'USA_Peach-4_8_T-1.xml.gz', 'USA_US101-17_1_T-1.xml.gz',
        'USA_US101-19_1_T-1.xml.gz', 'USA_US101-1_1_T-1.xml.gz', 'USA_US101-20_1_T-1.xml.gz',
        'USA_US101-25_1_T-1.xml.gz', 'USA_US101-4_2_T-1.xml.gz', 'USA_US101-6_1_T-1.xml.gz',
        'USA_US101-7_1_T-1.xml.gz']


def test_the_command_line_prints_one_line_for_a_bad_scene_file(tmp_path, capsys):
    from opted_trainer import cli
    bad = tmp_path / 'bad.json'
    bad.write_text('{"objects": [], "roads": []}')
    assert cli.main(['evaluate', '--policy', 'log', '--scenes', str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "bad.json: top level: field 'objects' is empty" in err[0] \
        and 'Traceback' not in err[0]
    with pytest.raises(SceneFormatError):
        cli.main(['evaluate', '--policy', 'log', '--scenes', str(bad), '--debug'])


def test_scenes_command_reports_each_source_and_draws_a_sheet(tmp_path, capsys):
    from opted_sim.scenes import report
    png = tmp_path / 'sheet.png'
    assert report.main(['womd-extra:test:3+womd:test:2', '--png', str(png), '--count', '4',
                        '--json']) == 0
    out = capsys.readouterr().out
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary['all']['episodes'] == 5 and summary['womd']['episodes'] == 5
    assert summary['all']['duration_s']['min'] == pytest.approx(9.0)
    import cv2
    image = cv2.imread(str(png))
    assert image is not None and image.shape[1] == 4 * 320 and image.std() > 10


def test_evaluate_on_a_test_split_writes_a_ledger_row(tmp_path, monkeypatch, capsys):
    from opted_trainer import evaluate, ledger
    path = tmp_path / 'ledger.md'
    monkeypatch.setenv('OPTED_LEDGER', str(path))
    assert ledger.test_parts('gen:target:2+womd-v2:test:1+ngsim:val') == ['womd-v2:test:1']
    assert ledger.test_parts('womd:fit+ngsim:all') == ['ngsim:all']
    assert evaluate.main(['--policy', 'log', '--scenes', 'womd-extra:val:1']) == 0
    assert not path.exists()                     # val: no row
    assert evaluate.main(['--policy', 'log', '--scenes', 'womd-v2:test:2']) == 0
    lines = path.read_text().splitlines()
    assert lines[0] == '# Held-out ledger' and len([x for x in lines if x.startswith('| 20')]) == 1
    row = lines[-1].split(' | ')
    assert 'womd-v2:test:2' in row[1] and row[2] == '-' and row[3] == '2'
    out = capsys.readouterr().out
    score = float(out.split('| log | ')[1].split(' |')[0])
    assert row[4] == f'{score:.1f} %'
    assert evaluate.main(['--policy', 'log', '--scenes', 'womd-v2:test:1']) == 0
    assert len([x for x in path.read_text().splitlines() if x.startswith('| 20')]) == 2
