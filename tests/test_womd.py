"""Real WOMD scenes: loading, format quirks, errors, lane graph, and the simulator's log replay."""
import gzip
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from opted_sim.bank import pack_scenes
from opted_sim.log_replay import replay_report
from opted_sim.scenes.lane_graph import infer_lane_graph
from opted_sim.scenes.model import AgentType, RoadType, SceneFormatError
from opted_sim.scenes.womd import load_womd_dir, load_womd_file
from opted_sim.simulator import Simulator

DATA = Path(__file__).resolve().parents[1] / 'data' / 'womd'
NEW = DATA / 'tfrecord-00000-of-00150_2af8a17d6cee3f8.json.gz'    # radians, SDC, traffic lights
OLD = DATA / 'tfrecord-00105-of-01000_191.json.gz'                # degrees, no SDC


@pytest.fixture(scope='module')
def all_scenes():
    return load_womd_dir(DATA)


def test_new_file_has_one_sdc_episode_with_lights():
    scenes = load_womd_file(NEW)
    assert len(scenes) == 1
    s = scenes[0]
    assert s.agents.valid[s.ego_index].all() and len(s.lights.lanes) > 0
    assert (s.roads.types[s.lights.lanes] == RoadType.LANE).all()
    # Coordinates are shifted to a local origin (float32-safe), the offset kept in origin.
    assert np.abs(s.agents.xy[s.agents.valid]).max() < 1000 and np.abs(s.origin).max() > 100


@pytest.mark.parametrize('path', [NEW, OLD])
def test_headings_point_along_the_motion(path):
    # Degrees (old files) and radians (new) must both end up as radians along the velocity.
    s = load_womd_file(path)[0]
    a = s.agents
    speed = np.linalg.norm(a.velocity, axis=-1)
    moving = a.valid & (speed > 3.0) & (a.types == AgentType.VEHICLE)[:, None]
    direction = np.stack([np.cos(a.yaw), np.sin(a.yaw)], -1)
    cos = np.einsum('atk,atk->at', direction, a.velocity) / np.maximum(speed, 1e-6)
    assert moving.sum() > 50 and np.median(cos[moving]) > 0.99


def test_old_files_give_one_episode_per_moving_fully_valid_vehicle():
    scenes = load_womd_file(OLD)
    assert len(scenes) >= 2 and len({s.scene_id for s in scenes}) == len(scenes)
    for s in scenes:
        route = s.agents.xy[s.ego_index]
        assert s.agents.valid[s.ego_index].all()
        assert np.linalg.norm(route[-1] - route[0]) >= 5.0
        assert s.agents.types[s.ego_index] == AgentType.VEHICLE
    assert len({id(s.roads) for s in scenes}) == 1          # episodes share one map


def _corrupt(tmp_path, mutate):
    raw = json.load(gzip.open(NEW))
    mutate(raw)
    path = tmp_path / 'broken.json.gz'
    with gzip.open(path, 'wt') as f:
        json.dump(raw, f)
    return path


@pytest.mark.parametrize('mutate, expected', [
    (lambda r: r['objects'][3].pop('position'), r"objects\[3\]: missing field 'position'"),
    (lambda r: r['objects'][2]['heading'].pop(), r"objects\[2\]: field 'heading' has 90 entries"),
    (lambda r: r['objects'][1].update(width=-1.0), r"objects\[1\]: field 'width' must be positive"),
    (lambda r: r['roads'][5].update(type='tramway'), r"roads\[5\]: field 'type' has unknown value"),
    (lambda r: r['roads'][7].update(geometry=[]), r"roads\[7\]: field 'geometry' is empty"),
])
def test_malformed_files_name_file_element_and_field(tmp_path, mutate, expected):
    path = _corrupt(tmp_path, mutate)
    with pytest.raises(SceneFormatError, match=expected) as info:
        load_womd_file(path)
    assert str(path) in str(info.value)


def test_a_bad_file_does_not_affect_the_others(tmp_path):
    folder = tmp_path / 'scenes'
    folder.mkdir()
    shutil.copy(OLD, folder / OLD.name)
    (folder / 'truncated.json.gz').write_bytes(NEW.read_bytes()[:1000])
    with pytest.raises(SceneFormatError, match='truncated.json.gz'):
        load_womd_dir(folder)
    assert len(load_womd_dir(folder, names=[OLD.name])) >= 2


def test_lane_graph_from_geometry():
    x = np.linspace(0, 30, 16)
    lane_a = np.stack([x, np.zeros_like(x)], 1)
    lane_b = np.stack([x + 30.5, np.zeros_like(x)], 1)       # continues a after a 0.5 m gap
    lane_left = np.stack([x, np.full_like(x, 3.5)], 1)        # parallel, 3.5 m to the left
    lane_opposite = lane_left[::-1] + [0, 3.5]                # 7 m left, other direction
    lane_turn = np.stack([30 + 10 * np.sin(np.linspace(0, np.pi / 2, 10)),
                          -10 + 10 * np.cos(np.linspace(0, np.pi / 2, 10))], 1)  # starts at (30, 0)
    succ, left, right = infer_lane_graph([lane_a, lane_b, lane_left, lane_opposite, lane_turn])
    assert sorted(succ[0]) == [1, 4]
    assert left[0] == 2 and right[2] == 0 and left[2] == -1
    assert left[3] == -1 and right[3] == -1


def test_real_scene_lanes_have_successors_and_neighbours(all_scenes):
    s = all_scenes[0]
    lanes = np.nonzero(s.roads.types == RoadType.LANE)[0]
    with_succ = [r for r in lanes if len(s.roads.successors_of(r))]
    assert len(with_succ) > 0.6 * len(lanes)
    for r in with_succ:
        for q in s.roads.successors_of(r):
            assert np.linalg.norm(s.roads.polyline(q)[0] - s.roads.polyline(r)[-1]) <= 1.5


def test_replaying_the_logs_through_the_simulator(all_scenes):
    """Issue criteria: inverse-dynamics replay within 0.5 m ADE, and log replay free of at-fault
    collisions and off-road, each on at least 95 % of the real ego-episodes."""
    bank = pack_scenes(all_scenes)
    report = replay_report(Simulator(bank, bank.num_scenes)).summary()
    assert report['episodes'] == len(all_scenes) >= 150
    assert report['inverse_ade_below_threshold'] >= 0.95, report
    assert report['log_replay_clean'] >= 0.95, report


def test_held_out_split_is_fixed_and_disjoint():
    from opted_sim.scenes.splits import womd_files, womd_split
    train, test = womd_files(DATA, 'train'), womd_files(DATA, 'test')
    assert set(train).isdisjoint(test) and len(train) + len(test) == len(list(DATA.glob('*.json.gz')))
    assert 0.15 < len(test) / (len(train) + len(test)) < 0.45
    # The names themselves: a change of the split rule moves a file and fails here.
    assert test == ['tfrecord-00000-of-01000_222.json.gz', 'tfrecord-00001-of-01000_307.json.gz',
                    'tfrecord-00001-of-01000_49.json.gz', 'tfrecord-00003-of-01000_109.json.gz',
                    'tfrecord-00004-of-01000_157.json.gz', 'tfrecord-00004-of-01000_61.json.gz',
                    'tfrecord-00068-of-01000_277.json.gz', 'tfrecord-00070-of-01000_251.json.gz',
                    'tfrecord-00072-of-01000_212.json.gz', 'tfrecord-00072-of-01000_379.json.gz',
                    'tfrecord-00075-of-01000_392.json.gz', 'tfrecord-00080-of-01000_386.json.gz',
                    'tfrecord-00083-of-01000_455.json.gz', 'tfrecord-00104-of-01000_31.json.gz']
    assert all(womd_split('/elsewhere/' + name) == 'test' for name in test)   # by name only
    with pytest.raises(ValueError, match='split must be one of'):
        womd_files(DATA, 'validation')


def test_fit_and_val_divide_the_train_split_by_map():
    from opted_sim.scenes.sources import load_scene_set
    from opted_sim.scenes.splits import womd_files, womd_train_part
    fit, val = womd_files(DATA, 'fit'), womd_files(DATA, 'val')
    assert set(fit).isdisjoint(val) and sorted(fit + val) == womd_files(DATA, 'train')
    assert 0.1 < len(val) / len(fit + val) < 0.4
    with pytest.raises(ValueError, match='in the test split'):
        womd_train_part(womd_files(DATA, 'test')[0])
    maps = {part: {s.scene_id.split('#')[0] for s in load_scene_set(f'womd:{part}')}
            for part in ('fit', 'val', 'test')}
    assert not (maps['fit'] & maps['val'] or maps['val'] & maps['test'])
    every = {s.scene_id for s in load_scene_set('womd:train')}
    assert {s.scene_id for s in load_scene_set('womd:fit+womd:val')} == every


def test_a_split_subset_is_evenly_spaced_fixed_and_checked():
    from opted_sim.scenes.sources import load_scene_set
    every = [s.scene_id for s in load_scene_set('womd:test')]
    four = [s.scene_id for s in load_scene_set('womd:test:4')]
    n = len(every)
    assert four == [every[0], every[round((n - 1) / 3)], every[round(2 * (n - 1) / 3)], every[-1]]
    assert [s.scene_id for s in load_scene_set('womd:test:1')] == every[:1]
    assert [s.scene_id for s in load_scene_set(f'womd:test:{n}')] == every
    for bad, why in (('womd:test:0', 'outside 1..'), (f'womd:test:{n + 1}', 'outside 1..'),
                     ('womd:test:few', "'few' is not an integer")):
        with pytest.raises(ValueError, match=why):
            load_scene_set(bad)
