"""CommonRoad XML scenarios (NGSIM): counts, positions, lane graph, lights, episodes, errors."""
import csv
import gzip
from pathlib import Path
from xml.etree import ElementTree

import numpy as np
import pytest

from opted_sim.scenes.commonroad import CommonRoadConfig, load_commonroad_file
from opted_sim.scenes.model import AgentType, LightState, LineStyle, RoadType, SceneFormatError

DATA = Path(__file__).resolve().parents[1] / 'data' / 'ngsim-commonroad'
F2020A = DATA / 'USA_Peach-4_8_T-1.xml.gz'     # 2020a: lanelet types, 4 traffic lights
F2018B = DATA / 'USA_US101-4_2_T-1.xml.gz'     # 2018b: obstacle/role, speed limits
MANIFEST = {row['file']: row for row in csv.DictReader(open(DATA / 'MANIFEST.tsv'),
                                                      delimiter='\t')}


@pytest.fixture(scope='module')
def real():
    return {path: (load_commonroad_file(path),
                   ElementTree.fromstring(gzip.open(path).read())) for path in (F2020A, F2018B)}


def _obstacles(root):
    return root.findall('dynamicObstacle') + [o for o in root.findall('obstacle')
                                              if o.findtext('role') == 'dynamic']


def _states(obstacle):
    """{time step: (x, y)} of an obstacle, straight from the XML."""
    out = {}
    for s in [obstacle.find('initialState')] + obstacle.findall('trajectory/state'):
        out[int(s.findtext('time/exact'))] = (float(s.findtext('position/point/x')),
                                              float(s.findtext('position/point/y')))
    return out


@pytest.mark.parametrize('path', [F2020A, F2018B])
def test_counts_match_the_manifest(real, path):
    scenes, root = real[path]
    row = MANIFEST[path.name]
    assert row['format_version'] == root.get('commonRoadVersion')
    for s in scenes:
        assert s.agents.num_agents == int(row['dynamic_obstacles'])
        assert (s.roads.types == RoadType.LANE).sum() == int(row['lanelets'])
        assert s.source == 'ngsim' and s.dt == 0.1
    assert len({s.scene_id for s in scenes}) == len(scenes) >= 2
    assert len({id(s.roads) for s in scenes}) == 1            # the episodes share one map


@pytest.mark.parametrize('path', [F2020A, F2018B])
def test_positions_equal_the_xml_and_episodes_start_at_the_ego(real, path):
    scenes, root = real[path]
    tracks = {int(o.get('id')): _states(o) for o in _obstacles(root)}
    for s in scenes[:3]:
        a = s.agents
        ego_id = int(s.scene_id.split('#')[1])
        assert s.scene_id == f"{path.name[:-len('.xml.gz')]}#{ego_id}"
        assert a.ids[s.ego_index] == ego_id and a.types[s.ego_index] == AgentType.VEHICLE
        start = min(tracks[ego_id])
        assert a.valid[s.ego_index].all() and s.num_steps == len(tracks[ego_id])
        checked = 0
        for i in range(0, a.num_agents, 3):
            for t, (x, y) in tracks[int(a.ids[i])].items():
                k = t - start
                if 0 <= k < s.num_steps:
                    assert a.valid[i, k]
                    np.testing.assert_allclose(a.xy[i, k] + s.origin, (x, y), atol=2e-3)
                    checked += 1
            steps = [t - start for t in tracks[int(a.ids[i])]]
            outside = np.ones(s.num_steps, bool)
            outside[[k for k in steps if 0 <= k < s.num_steps]] = False
            assert not a.valid[i, outside].any() and (a.xy[i, outside] == 0).all()
        assert checked > 50
        assert np.abs(a.xy[a.valid]).max() < 500 and np.all(s.origin == np.round(s.origin))


def test_every_ego_is_valid_over_its_episode_and_qualifies(real):
    for scenes, _ in real.values():
        for s in scenes:
            a, e = s.agents, s.ego_index
            assert a.valid[e].all() and (s.num_steps - 1) * s.dt >= 3.0 - 1e-6
            assert np.linalg.norm(a.xy[e, -1] - a.xy[e, 0]) >= 5.0
            assert np.all(np.abs(a.yaw[a.valid]) <= np.pi)       # wrapped as womd.py wraps


@pytest.mark.parametrize('path', [F2020A, F2018B])
def test_lane_graph_follows_the_lanelets(real, path):
    scenes, root = real[path]
    r = scenes[0].roads
    lanes = np.nonzero(r.types == RoadType.LANE)[0]
    by_id = {int(la.get('id')): la for la in root.findall('lanelet')}
    lane_of = {int(r.source_ids[k]): k for k in lanes}
    for k in lanes:
        lanelet = by_id[int(r.source_ids[k])]
        expected = {int(s.get('ref')) for s in lanelet.findall('successor')}
        assert {int(r.source_ids[j]) for j in r.successors_of(k)} == expected
        left = lanelet.find('adjacentLeft')
        if left is not None and left.get('drivingDir') == 'same':
            assert r.left_neighbour[k] == lane_of[int(left.get('ref'))]
        else:
            assert r.left_neighbour[k] == -1
        # The centre line is the mean of the two bounds.
        bounds = [np.array([[float(p.findtext('x')), float(p.findtext('y'))]
                            for p in lanelet.find(side).findall('point')])
                  for side in ('leftBound', 'rightBound')]
        if len(bounds[0]) == len(bounds[1]):
            np.testing.assert_allclose(r.polyline(k) + scenes[0].origin,
                                       0.5 * (bounds[0] + bounds[1]), atol=2e-3)
    assert (r.types == RoadType.ROAD_LINE).sum() > 0 and (r.types == RoadType.ROAD_EDGE).sum() > 0
    if path == F2020A:          # its bounds carry line markings: dashed and solid both occur
        styles = set(r.line_style[r.types == RoadType.ROAD_LINE])
        assert {LineStyle.BROKEN, LineStyle.SOLID} <= styles


def test_traffic_lights_follow_their_cycle(real):
    scenes, root = real[F2020A]
    lights = {}
    for tl in root.findall('trafficLight'):
        cycle = [(int(e.findtext('duration')), e.findtext('color'))
                 for e in tl.findall('cycle/cycleElement')]
        lights[int(tl.get('id'))] = (cycle, int(tl.findtext('cycle/timeOffset') or 0))
    colours = {'green': LightState.GO, 'yellow': LightState.CAUTION, 'red': LightState.STOP}

    def state(light_id, t):
        cycle, offset = lights[light_id]
        u = (t - offset) % sum(d for d, _ in cycle)
        for duration, colour in cycle:
            if u < duration:
                return colours[colour]
            u -= duration

    controlled = {int(la.get('id')): {int(ref.get('ref')) for ref in la.findall('trafficLightRef')}
                  for la in root.findall('lanelet') if la.findall('trafficLightRef')}
    tracks = {int(o.get('id')): _states(o) for o in _obstacles(root)}
    for s in scenes:
        r, lt = s.roads, s.lights
        assert len(lt.lanes) == len(controlled) and (r.types[lt.lanes] == RoadType.LANE).all()
        start = min(tracks[int(s.scene_id.split('#')[1])])
        for k, lane in enumerate(lt.lanes):
            (light_id,) = controlled[int(r.source_ids[lane])]       # one light per lanelet here
            assert [state(light_id, start + t) for t in range(s.num_steps)] == list(lt.states[k])
            # It waits at the lanelet's end (its stop line).
            assert np.linalg.norm(lt.stop_points[k] - r.polyline(lane)[-1]) < 0.5
    assert len({tuple(row) for s in scenes for row in s.lights.states}) >= 2


# ------------------------------------------------------------------------------------------------
# A hand-written scenario: two lanelets in a row, one car driving along both.

def _point(x, y):
    return f'<point><x>{x}</x><y>{y}</y></point>'


def _state(tag, x, y, t, v, seconds=False):
    time = f'{t * 0.1:.1f}' if seconds else str(t)
    return (f'<{tag}><position><point><x>{x}</x><y>{y}</y></point></position>'
            f'<orientation><exact>0.0</exact></orientation><time><exact>{time}</exact></time>'
            f'<velocity><exact>{v}</exact></velocity>'
            f'<acceleration><exact>0.0</exact></acceleration></{tag}>')


def tiny_xml(version='2018b', dt='0.1', steps=61, speed=10.0, x0=5.0, drop=None):
    lanelets = []
    for lid, (a, b) in ((1, (0.0, 50.0)), (2, (50.0, 100.0))):
        xs = np.linspace(a, b, 6)
        link = '<successor ref="2"/>' if lid == 1 else '<predecessor ref="1"/>'
        lanelets.append(
            f'<lanelet id="{lid}"><leftBound>{"".join(_point(x, 1.75) for x in xs)}'
            '<lineMarking>solid</lineMarking></leftBound>'
            f'<rightBound>{"".join(_point(x, -1.75) for x in xs)}</rightBound>{link}</lanelet>')
    xs = [x0 + speed * 0.1 * t for t in range(steps)]
    seconds = version in ('2017a', '2018a')
    if seconds:
        states = ''.join(_state('state', x, 0.0, t, speed, True) for t, x in enumerate(xs))
        body = '<role>dynamic</role><type>car</type>'
        initial = ''
    else:
        states = ''.join(_state('state', x, 0.0, t + 1, speed) for t, x in enumerate(xs[1:]))
        body = '<role>dynamic</role><type>car</type>' if version != '2020a' else '<type>car</type>'
        initial = _state('initialState', xs[0], 0.0, 0, speed)
    tag = 'dynamicObstacle' if version == '2020a' else 'obstacle'
    obstacle = (f'<{tag} id="7">{body}<shape><rectangle><length>4.5</length><width>1.8</width>'
                f'</rectangle></shape>{initial}<trajectory>{states}</trajectory></{tag}>')
    # A planning problem the loader ignores (its ego has no trajectory).
    problem = '<planningProblem id="99"><initialState/></planningProblem>'
    text = (f'<?xml version="1.0" encoding="UTF-8"?><commonRoad commonRoadVersion="{version}" '
            f'benchmarkID="ZAM_Tiny-1_1_T-1" timeStepSize="{dt}" author="test" affiliation="t" '
            f'source="hand-written">{"".join(lanelets)}{obstacle}{problem}</commonRoad>')
    if drop:
        text = text.replace(drop, '', 1)
    return text


def _write(tmp_path, text, name='tiny.xml'):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_tiny_scenario_gives_lanes_edges_and_one_ego(tmp_path):
    (s,) = load_commonroad_file(_write(tmp_path, tiny_xml()))
    assert s.scene_id == 'tiny#7' and s.source == 'commonroad' and s.num_steps == 61
    r, a = s.roads, s.agents
    lanes = np.nonzero(r.types == RoadType.LANE)[0]
    assert list(r.source_ids[lanes]) == [1, 2]
    assert list(r.successors_of(lanes[0])) == [lanes[1]] and len(r.successors_of(lanes[1])) == 0
    np.testing.assert_allclose(r.polyline(lanes[0]) + s.origin,
                               np.stack([np.linspace(0, 50, 6), np.zeros(6)], 1), atol=1e-4)
    # Road edges: the kerbs on both sides of the lanes' union, 0.5 m beyond the outer bounds,
    # and no edge across the road where the map ends.
    edges = [r.polyline(k) + s.origin for k in np.nonzero(r.types == RoadType.ROAD_EDGE)[0]]
    assert len(edges) == 2
    ys = sorted(float(np.mean(e[:, 1])) for e in edges)
    np.testing.assert_allclose(ys, [-2.25, 2.25], atol=1e-3)
    for e in edges:
        assert np.ptp(e[:, 1]) < 1e-3 and e[:, 0].min() < 2.0 and e[:, 0].max() > 98.0
    lane_points = np.concatenate([r.polyline(k) + s.origin for k in lanes])
    assert np.all((lane_points[:, 1] > ys[0]) & (lane_points[:, 1] < ys[1]))
    # Lanelets in a row share no side bound: no road line.
    assert (r.types == RoadType.ROAD_LINE).sum() == 0
    assert a.num_agents == 1 and s.ego_index == 0 and a.valid.all()
    np.testing.assert_allclose(a.velocity[0, :, 0], 10.0, atol=1e-5)
    np.testing.assert_allclose(a.xy[0, -1] + s.origin, (65.0, 0.0), atol=1e-4)
    assert (a.length[0], a.width[0]) == pytest.approx((4.5, 1.8))
    with_caps = load_commonroad_file(_write(tmp_path, tiny_xml(), 'caps.xml'),
                                     CommonRoadConfig(kerb_offset_m=0.0))[0].roads
    ring = [with_caps.polyline(k) for k in np.nonzero(with_caps.types == RoadType.ROAD_EDGE)[0]]
    assert len(ring) == 2 and all(np.ptp(e[:, 1]) < 1e-3 for e in ring)


def test_tiny_scenario_replays_clean(tmp_path):
    from opted_sim.bank import pack_scenes
    from opted_sim.log_replay import replay_report
    from opted_sim.simulator import Simulator
    bank = pack_scenes(load_commonroad_file(_write(tmp_path, tiny_xml())))
    report = replay_report(Simulator(bank, 1))
    assert not report.offroad.any() and not report.at_fault_collision.any()
    assert report.inverse_ade_m[0] < 0.05


@pytest.mark.parametrize('version', ['2020a', '2018a', '2017a'])
def test_other_layouts_load_the_same(tmp_path, version):
    (base,) = load_commonroad_file(_write(tmp_path, tiny_xml(), 'base.xml'))
    (s,) = load_commonroad_file(_write(tmp_path, tiny_xml(version), f'{version}.xml'))
    for field in ('xy', 'yaw', 'velocity', 'valid', 'ids'):
        np.testing.assert_array_equal(getattr(s.agents, field), getattr(base.agents, field))
    np.testing.assert_array_equal(s.roads.points, base.roads.points)


def test_gzipped_and_plain_files_load_alike(tmp_path):
    plain = tmp_path / 'USA_US101-4_2_T-1.xml'
    plain.write_bytes(gzip.open(F2018B).read())
    a, b = load_commonroad_file(plain), load_commonroad_file(F2018B)
    assert [s.scene_id for s in a] == [s.scene_id for s in b]
    np.testing.assert_array_equal(a[0].agents.xy, b[0].agents.xy)


def test_bounds_with_different_point_counts_are_resampled(tmp_path):
    # Lanelet 1's right bound with 3 points instead of 6: same straight line, centre unchanged.
    text = tiny_xml()
    right = ''.join(_point(x, -1.75) for x in np.linspace(0.0, 50.0, 6))
    text = text.replace(right, ''.join(_point(x, -1.75) for x in (0.0, 20.0, 50.0)), 1)
    (s,) = load_commonroad_file(_write(tmp_path, text))
    lane = s.roads.polyline(0) + s.origin
    np.testing.assert_allclose(lane[:, 1], 0.0, atol=1e-4)
    assert lane[0, 0] == pytest.approx(0.0) and lane[-1, 0] == pytest.approx(50.0)


@pytest.mark.parametrize('kwargs, expected', [
    ({'dt': '0.04'}, r"commonRoad: attribute 'timeStepSize' is 0.04 s, expected 0.1 s"),
    ({'drop': '<orientation><exact>0.0</exact></orientation>'},
     r"obstacle 7: initialState: missing field 'orientation'"),
    ({'drop': '<length>4.5</length>'}, r"obstacle 7: shape: rectangle: missing field 'length'"),
    ({'drop': '<x>0.0</x>'}, r"lanelet 1: leftBound: point 0: missing field 'x'"),
    ({'version': '2019x'}, r"attribute 'commonRoadVersion' is '2019x'"),
])
def test_malformed_files_name_file_element_and_field(tmp_path, kwargs, expected):
    path = _write(tmp_path, tiny_xml(**kwargs))
    with pytest.raises(SceneFormatError, match=expected) as info:
        load_commonroad_file(path)
    assert str(path) in str(info.value)


def test_missing_state_field_names_the_state(tmp_path):
    text = tiny_xml()
    state = _state('state', 5.0 + 3.0, 0.0, 3, 10.0)
    assert state in text
    path = _write(tmp_path, text.replace(state, state.replace(
        '<position><point><x>8.0</x><y>0.0</y></point></position>', ''), 1))
    with pytest.raises(SceneFormatError, match=r"obstacle 7: trajectory: state 2: missing field "
                                               r"'position'") as info:
        load_commonroad_file(path)
    assert str(path) in str(info.value)


@pytest.mark.parametrize('kwargs', [{'steps': 25}, {'speed': 0.5}])
def test_file_without_suitable_ego_is_refused(tmp_path, kwargs):
    # 2.4 s of states, or 6 s moving 3 m: no vehicle qualifies.
    path = _write(tmp_path, tiny_xml(**kwargs))
    with pytest.raises(SceneFormatError, match=r'no suitable ego: no vehicle has contiguous '
                                               r'states spanning at least 3.0 s') as info:
        load_commonroad_file(path)
    assert str(path) in str(info.value)


def test_config_is_checked():
    with pytest.raises(ValueError, match='smooth_window_steps'):
        CommonRoadConfig(smooth_window_steps=4)


def test_stop_signs_and_static_obstacles(tmp_path):
    text = tiny_xml('2020a').replace('<predecessor ref="1"/>',
                                     '<predecessor ref="1"/><trafficSignRef ref="20"/>')
    extra = ('<trafficSign id="20"><trafficSignElement><trafficSignID>206</trafficSignID>'
             '</trafficSignElement><position><point><x>99.0</x><y>-2.5</y></point></position>'
             '</trafficSign>'
             '<staticObstacle id="8"><type>parkedVehicle</type><shape><rectangle><length>4.0'
             '</length><width>2.0</width></rectangle></shape><initialState><position><point>'
             '<x>30.0</x><y>5.0</y></point></position><orientation><exact>0.5</exact>'
             '</orientation><time><exact>0</exact></time></initialState></staticObstacle>')
    text = text.replace('<dynamicObstacle', extra + '<dynamicObstacle', 1)
    (s,) = load_commonroad_file(_write(tmp_path, text))
    r, a = s.roads, s.agents
    (stop,) = np.nonzero(r.types == RoadType.STOP_SIGN)[0]
    np.testing.assert_allclose(r.polyline(stop)[0] + s.origin, (99.0, -2.5), atol=1e-4)
    parked = list(a.ids).index(8)
    assert a.types[parked] == AgentType.VEHICLE and a.valid[parked].all()
    np.testing.assert_allclose(a.xy[parked] + s.origin, np.tile([30.0, 5.0], (s.num_steps, 1)),
                               atol=1e-4)
    assert (a.velocity[parked] == 0).all() and s.agents.ids[s.ego_index] == 7
