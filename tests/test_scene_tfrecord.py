"""Real WOMD Scenario records in TFRecord files: framing, CRCs, gzip, the protobuf schema, scenes.

The expected values come from data/womd-tfrecord/README.md and from a small protobuf wire decoder
written here, independent of the loader's runtime-built message classes.
"""
import collections
import gzip
import struct
from pathlib import Path

import google_crc32c
import numpy as np
import pytest

from opted_sim.scenes.model import AgentType, NoEgoError, RoadType, SceneFormatError
from opted_sim.scenes.tfrecord import TFRecordError, is_tfrecord, iter_records
from opted_sim.scenes.womd_proto import load_tfrecord_file, scenario_classes

DATA = Path(__file__).resolve().parents[1] / 'data' / 'womd-tfrecord'
SCENARIO = DATA / 'motion_data_one_scenario.tfrecord'
EXAMPLE = DATA / 'motion_data_one_example.tfrecord'


# --- an independent TFRecord writer and protobuf wire decoder -------------------------------------

def _masked(data: bytes) -> int:
    c = google_crc32c.value(data)
    return ((((c >> 15) | (c << 17)) & 0xFFFFFFFF) + 0xA282EAD8) & 0xFFFFFFFF


def _frame(*records: bytes) -> bytes:
    out = b''
    for data in records:
        length = struct.pack('<Q', len(data))
        out += length + struct.pack('<I', _masked(length)) + data + struct.pack('<I', _masked(data))
    return out


def _varint(buf: bytes, i: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        b = buf[i]
        value |= (b & 0x7F) << shift
        i += 1
        if b < 0x80:
            return value, i
        shift += 7


def _fields(buf: bytes):
    """(field number, wire type, value): int for varints, bytes for fixed and length-delimited."""
    i = 0
    while i < len(buf):
        key, i = _varint(buf, i)
        number, wire = key >> 3, key & 7
        if wire == 0:
            value, i = _varint(buf, i)
        elif wire == 1:
            value, i = buf[i:i + 8], i + 8
        elif wire == 5:
            value, i = buf[i:i + 4], i + 4
        elif wire == 2:
            n, i = _varint(buf, i)
            value, i = buf[i:i + n], i + n
        else:
            raise AssertionError(f'unexpected wire type {wire}')
        yield number, wire, value


def _ints(wire: int, value) -> list[int]:
    """A repeated integer field's entries, packed or not."""
    if wire == 0:
        return [value]
    out, i = [], 0
    while i < len(value):
        v, i = _varint(value, i)
        out.append(v)
    return out


def _decode_track(buf: bytes) -> dict:
    track = {'id': 0, 'type': 0, 'x': [], 'y': [], 'heading': [], 'valid': []}
    for number, wire, value in _fields(buf):
        if number == 1:
            track['id'] = value
        elif number == 2:
            track['type'] = value
        elif number == 3:
            state = {2: 0.0, 3: 0.0, 8: 0.0, 11: 0}
            for n, w, v in _fields(value):
                if n in (2, 3):
                    state[n] = struct.unpack('<d', v)[0]
                elif n == 8:
                    state[n] = struct.unpack('<f', v)[0]
                elif n == 11:
                    state[n] = v
            track['x'].append(state[2])
            track['y'].append(state[3])
            track['heading'].append(state[8])
            track['valid'].append(bool(state[11]))
    return track


@pytest.fixture(scope='module')
def wire():
    """The shipped Scenario, decoded by hand from its wire bytes."""
    (_, data), = list(iter_records(SCENARIO))
    out = {'tracks': [], 'features': [], 'predict': [], 'sdc': None, 'id': None}
    for number, wire_type, value in _fields(data):
        if number == 2:
            out['tracks'].append(_decode_track(value))
        elif number == 5:
            out['id'] = value.decode()
        elif number == 6:
            out['sdc'] = value
        elif number == 10:
            out['current'] = value
        elif number == 11:
            out['predict'] += [v for n, _, v in _fields(value) if n == 1]
        elif number == 7:       # DynamicMapState.lane_states: {lane = 1, state = 2}
            out.setdefault('signals', []).append(
                [{n: v for n, _, v in _fields(s) if n in (1, 2)} for _, _, s in _fields(value)])
        elif number == 8:
            feature = {'id': None, 'kind': None, 'exit': [], 'left': []}
            for n, w, v in _fields(value):
                if n == 1:
                    feature['id'] = v
                elif n in (3, 4, 5, 7, 8, 9, 10):
                    feature['kind'] = n
                    if n == 3:      # LaneCenter: exit_lanes = 10, left_neighbors = 11
                        for ln, lw, lv in _fields(v):
                            if ln == 10:
                                feature['exit'] += _ints(lw, lv)
                            elif ln == 11:
                                feature['left'].append(
                                    next(x for k, _, x in _fields(lv) if k == 1))
            out['features'].append(feature)
    return out


@pytest.fixture(scope='module')
def scene():
    scenes = load_tfrecord_file(SCENARIO)
    assert len(scenes) == 1
    return scenes[0]


# --- the shipped Scenario -------------------------------------------------------------------------

def test_counts_match_the_readme(scene, wire):
    a = scene.agents
    assert scene.scene_id == f'637f20cafde22ff8#{a.ids[82]}' and scene.source == 'womd'
    assert wire['id'] == '637f20cafde22ff8' and wire['current'] == 10
    assert a.num_agents == 83 and scene.num_steps == 91
    assert collections.Counter(AgentType(t).name for t in a.types) == {
        'VEHICLE': 70, 'PEDESTRIAN': 10, 'CYCLIST': 3}
    assert collections.Counter(RoadType(t).name for t in scene.roads.types) == {
        'LANE': 199, 'ROAD_LINE': 59, 'ROAD_EDGE': 28, 'STOP_SIGN': 8, 'CROSSWALK': 4,
        'SPEED_BUMP': 3}
    # The same counts from the wire (MapFeature oneof numbers 3 lane, 4 road line, 5 road edge,
    # 7 stop sign, 8 crosswalk, 9 speed bump), and the ids kept in order.
    assert collections.Counter(f['kind'] for f in wire['features']) == {
        3: 199, 4: 59, 5: 28, 7: 8, 8: 4, 9: 3}
    assert scene.roads.source_ids.tolist() == [f['id'] for f in wire['features']]
    assert a.ids.tolist() == [t['id'] for t in wire['tracks']]
    assert scene.tracks_to_predict.tolist() == wire['predict'] and len(wire['predict']) > 0
    assert len(scene.lights.lanes) > 0
    assert (scene.roads.types[scene.lights.lanes] == RoadType.LANE).all()
    scene.validate()


def test_signal_states_follow_the_dynamic_map_states(scene, wire):
    lights, ids = scene.lights, scene.roads.source_ids
    assert len(wire['signals']) == 91
    expected = {1: 1, 4: 1, 7: 1, 2: 2, 5: 2, 8: 2, 3: 3, 6: 3}     # to LightState STOP/CAUTION/GO
    rows = {int(ids[lane]): k for k, lane in enumerate(lights.lanes)}
    seen = set()
    for t, frame in enumerate(wire['signals']):
        for entry in frame:
            lane, state = entry.get(1, 0), entry.get(2, 0)
            seen.add(lane)
            assert lights.states[rows[lane], t] == expected.get(state, 0)
    assert seen == set(rows) and len(rows) == 12
    assert (lights.states == 1).any()               # red lights in this log
    for k, lane in enumerate(lights.lanes):         # stop points: where the lanes start
        np.testing.assert_allclose(lights.stop_points[k], scene.roads.polyline(lane)[0], atol=1e-3)


def test_the_ego_is_the_sdc_valid_throughout(scene, wire):
    assert wire['sdc'] == 82 and scene.ego_index == 82
    assert scene.agents.valid[82].all() and all(wire['tracks'][82]['valid'])
    assert scene.agents.types[82] == AgentType.VEHICLE


def test_positions_and_headings_equal_the_wire_values(scene, wire):
    a = scene.agents
    for i in (0, 17, 40, 63, 82):
        t = wire['tracks'][i]
        valid = np.array(t['valid'])
        assert (a.valid[i] == valid).all()
        xy = np.stack([t['x'], t['y']], 1) - scene.origin
        np.testing.assert_allclose(a.xy[i][valid], xy[valid], atol=1e-3)
        assert (a.xy[i][~valid] == 0).all() and (a.yaw[i][~valid] == 0).all()
        dyaw = np.angle(np.exp(1j * (a.yaw[i][valid] - np.array(t['heading'])[valid])))
        assert np.abs(dyaw).max() < 1e-5
    pi = np.float32(np.pi)
    assert (a.yaw >= -pi).all() and (a.yaw < pi).all()
    # Origin: the rounded mean of the valid positions; the frame is float32-friendly.
    allxy = np.array([[x, y] for t in wire['tracks'] for x, y, v in zip(t['x'], t['y'], t['valid'])
                      if v])
    assert (scene.origin == np.round(allxy.mean(0))).all()
    assert np.abs(a.xy).max() < 1000 and np.abs(scene.origin).max() > 1000


def test_headings_point_along_the_motion(scene):
    a = scene.agents
    speed = np.linalg.norm(a.velocity, axis=-1)
    moving = a.valid & (speed > 3.0) & (a.types == AgentType.VEHICLE)[:, None]
    assert moving.sum() > 500
    direction = np.arctan2(a.velocity[..., 1], a.velocity[..., 0])
    diff = np.angle(np.exp(1j * (direction - a.yaw)))[moving]
    assert np.median(np.abs(diff)) < 0.05


def test_sizes_are_medians_over_valid_steps(scene):
    C = scenario_classes()
    proto = C.Scenario()
    proto.ParseFromString(next(iter_records(SCENARIO))[1])
    for i in (0, 15, 82):
        values = [(s.length, s.width, s.height) for s in proto.tracks[i].states if s.valid]
        np.testing.assert_allclose(
            [scene.agents.length[i], scene.agents.width[i], scene.agents.height[i]],
            np.median(values, 0), rtol=1e-6)
    assert (scene.agents.length[scene.agents.valid.any(1)] > 0).all()


def test_lane_graph_comes_from_the_proto(scene, wire):
    r = scene.roads
    index = {int(i): k for k, i in enumerate(r.source_ids)}
    lanes = [f for f in wire['features'] if f['kind'] == 3]
    with_exits = 0
    for f in lanes:
        k = index[f['id']]
        expected = [index[e] for e in dict.fromkeys(f['exit'])
                    if e in index and r.types[index[e]] == RoadType.LANE]
        assert r.successors_of(k).tolist() == expected
        with_exits += bool(expected)
        left = [index[n] for n in f['left'] if n in index]
        assert r.left_neighbour[k] == (left[0] if left else -1)
    assert with_exits > 150
    assert (r.left_neighbour >= 0).sum() > 50 and (r.right_neighbour >= 0).sum() > 50
    others = r.types != RoadType.LANE
    assert (np.diff(r.successor_offsets)[others] == 0).all()
    assert (r.left_neighbour[others] == -1).all() and (r.right_neighbour[others] == -1).all()


def test_polygons_are_closed_and_stop_signs_are_points(scene):
    r = scene.roads
    for k in np.nonzero(np.isin(r.types, [RoadType.CROSSWALK, RoadType.SPEED_BUMP]))[0]:
        p = r.polyline(k)
        assert len(p) >= 4 and (p[0] == p[-1]).all()
    for k in np.nonzero(r.types == RoadType.STOP_SIGN)[0]:
        assert len(r.polyline(k)) == 1
    lines = r.types == RoadType.ROAD_LINE
    assert (r.line_colour[lines] > 0).any() and (r.line_style[lines] > 0).any()


def test_log_replay_of_the_humans_is_clean(tmp_path, scene):
    # The SDC stands still (red light) for all 9 s, so also replay every moving vehicle that is
    # valid throughout as ego (the no-SDC rule): wrong headings, sizes or road edges would show as
    # collisions or off-road here.
    from opted_sim.bank import pack_scenes
    from opted_sim.log_replay import replay_report
    from opted_sim.simulator import Simulator
    proto = _proto()
    proto.ClearField('sdc_track_index')
    movers = load_tfrecord_file(_corrupt(tmp_path, _frame(proto.SerializeToString())))
    assert len(movers) >= 5
    bank = pack_scenes([scene] + movers)
    summary = replay_report(Simulator(bank, bank.num_scenes)).summary()
    assert summary['log_replay_clean'] == 1.0 and summary['inverse_ade_median_m'] < 0.05


# --- refusals and the framing ---------------------------------------------------------------------

def test_a_tf_example_is_refused():
    with pytest.raises(SceneFormatError) as err:
        load_tfrecord_file(EXAMPLE)
    message = str(err.value)
    assert str(EXAMPLE) in message and 'record 0' in message
    assert 'tf.train.Example' in message and 'waymo.open_dataset.Scenario' in message
    assert '72 features' in message and "'scenario/id'" in message and "'state/" in message


def _corrupt(tmp_path, data: bytes, name='bad.tfrecord') -> Path:
    path = tmp_path / name
    path.write_bytes(data)
    return path


def test_a_flipped_data_byte_fails_the_data_crc(tmp_path):
    raw = bytearray(SCENARIO.read_bytes())
    raw[12 + 5000] ^= 0x01
    path = _corrupt(tmp_path, bytes(raw))
    with pytest.raises(TFRecordError, match=r'record 0: bad data CRC.*byte offset 0') as err:
        load_tfrecord_file(path)
    assert str(path) in str(err.value)


def test_a_flipped_length_byte_fails_the_length_crc(tmp_path):
    raw = bytearray(SCENARIO.read_bytes())
    raw[2] ^= 0x10
    with pytest.raises(TFRecordError, match=r'record 0: bad length CRC'):
        list(iter_records(_corrupt(tmp_path, bytes(raw))))


@pytest.mark.parametrize('cut, expected', [
    (7, r'record 0: file truncated inside the record header \(7 of 12 bytes\)'),
    (12 + 1000, r'record 0: file truncated inside the data \(1000 of 952947 bytes\)'),
    (12 + 952947 + 2, r'record 0: file truncated inside the data CRC'),
])
def test_a_truncated_file_names_the_truncation(tmp_path, cut, expected):
    path = _corrupt(tmp_path, SCENARIO.read_bytes()[:cut])
    with pytest.raises(TFRecordError, match=expected) as err:
        load_tfrecord_file(path)
    assert str(path) in str(err.value)


def test_hand_built_records_come_back_in_order_with_offsets_in_errors(tmp_path):
    records = [b'first record', b'', bytes(range(256)) * 3]
    path = _corrupt(tmp_path, _frame(*records), 'three.tfrecord')
    assert list(iter_records(path)) == list(enumerate(records))
    assert is_tfrecord(path.read_bytes()[:12]) and is_tfrecord(SCENARIO.read_bytes()[:12])
    assert not is_tfrecord(b'\x1f\x8b' + bytes(10)) and not is_tfrecord(b'{"objects": []}')
    assert not is_tfrecord(path.read_bytes()[:11])
    # A cut in the third record's header names record 2 and its offset.
    second_end = len(_frame(*records[:2]))
    cut = _corrupt(tmp_path, path.read_bytes()[:second_end + 5], 'cut.tfrecord')
    with pytest.raises(TFRecordError, match=rf'record 2: .*header.*byte offset {second_end}\)'):
        list(iter_records(cut))
    # The CRC underneath is CRC-32C: its standard check value.
    assert google_crc32c.value(b'123456789') == 0xE3069283


def test_gzip_compressed_records_load_the_same_scene(tmp_path, scene):
    packed = gzip.compress(SCENARIO.read_bytes(), compresslevel=1)
    for name in ('scenario.tfrecord.gz', 'scenario.tfrecord'):    # by suffix, and by magic
        path = _corrupt(tmp_path, packed, name)
        (other,) = load_tfrecord_file(path)
        assert other.scene_id == scene.scene_id and (other.origin == scene.origin).all()
        for field in ('xy', 'yaw', 'velocity', 'valid', 'length', 'ids'):
            assert np.array_equal(getattr(other.agents, field), getattr(scene.agents, field))
        assert np.array_equal(other.roads.points, scene.roads.points)
        assert np.array_equal(other.lights.states, scene.lights.states)
    with pytest.raises(TFRecordError, match=r'record 0: .*\(decompressed\)'):
        list(iter_records(_corrupt(tmp_path, packed[:len(packed) // 2], 'cut.tfrecord.gz')))


# --- malformed Scenarios --------------------------------------------------------------------------

def _proto():
    proto = scenario_classes().Scenario()
    proto.ParseFromString(next(iter_records(SCENARIO))[1])
    return proto


def test_a_track_with_the_wrong_number_of_states_is_named(tmp_path):
    good, bad = _proto(), _proto()
    del bad.tracks[5].states[-1]
    path = _corrupt(tmp_path, _frame(good.SerializeToString(), bad.SerializeToString()))
    with pytest.raises(SceneFormatError,
                       match=rf"record 1, tracks\[5\] \(id {bad.tracks[5].id}\): field 'states' "
                             r"has 90 entries, expected 91"):
        load_tfrecord_file(path)


def test_a_scenario_without_tracks_is_named(tmp_path):
    proto = _proto()
    del proto.tracks[:]
    path = _corrupt(tmp_path, _frame(proto.SerializeToString()))
    with pytest.raises(SceneFormatError, match=r"record 0: field 'tracks' is empty"):
        load_tfrecord_file(path)


def test_without_a_usable_sdc_every_moving_full_vehicle_is_an_ego(tmp_path):
    proto = _proto()
    proto.ClearField('sdc_track_index')
    proto.scenario_id = 'nosdc'
    broken = _proto()
    broken.sdc_track_index = 500
    path = _corrupt(tmp_path, _frame(proto.SerializeToString(), broken.SerializeToString()))
    scenes = load_tfrecord_file(path)
    first = [s for s in scenes if s.scene_id.startswith('nosdc#')]
    assert len(first) > 1 and len(scenes) == 2 * len(first)
    a = first[0].agents
    travel = np.linalg.norm(a.xy[:, -1] - a.xy[:, 0], axis=1)
    rule = a.valid.all(1) & (a.types == AgentType.VEHICLE) & (travel >= 5.0)
    assert [s.ego_index for s in first] == np.nonzero(rule)[0].tolist()
    assert 82 not in [s.ego_index for s in first]   # the SDC waits at a red light all 9 s
    for s in first:
        a = s.agents
        assert a.valid[s.ego_index].all() and a.types[s.ego_index] == AgentType.VEHICLE
        assert np.linalg.norm(a.xy[s.ego_index, -1] - a.xy[s.ego_index, 0]) >= 5.0
        assert s.roads is first[0].roads            # ego-episodes share their arrays
    # No vehicle qualifies: the failure names the record and the SDC field.
    for track in proto.tracks:
        track.object_type = 2
    path = _corrupt(tmp_path, _frame(proto.SerializeToString()), 'peds.tfrecord')
    with pytest.raises(NoEgoError, match=r"record 0: no usable ego: field "
                                               r"'sdc_track_index' is unset"):
        load_tfrecord_file(path)


def test_the_schema_is_built_once_and_keeps_the_public_field_numbers():
    assert scenario_classes() is scenario_classes()
    C = scenario_classes()
    assert C.Scenario.DESCRIPTOR.full_name == 'waymo.open_dataset.Scenario'
    assert C.MapFeature.DESCRIPTOR.fields_by_name['driveway'].number == 10
    assert C.LaneCenter.DESCRIPTOR.fields_by_name['exit_lanes'].number == 10
    assert SCENARIO.stat().st_size == 952963 and EXAMPLE.stat().st_size == 1182920
