"""The procedural scene generator and its driver model: determinism, plausibility, domains.

Geometry checks use shapely, independently of the generator's own overlap test.
"""
import dataclasses
import re

import numpy as np
import pytest
import shapely

from opted_sim.dynamics import VehicleParams, centre_to_rear_axle, inverse_actions
from opted_sim.scenes import generator as gen
from opted_sim.scenes.generator import DOMAINS, GeneratorConfig, Layout
from opted_sim.scenes.model import AgentType, LightState, LineColour, LineStyle, RoadType

LAYOUT_CASES = [(layout, highway) for layout in Layout for highway in (False, True)
                if not (highway and layout in (Layout.FOUR_WAY, Layout.T_JUNCTION))
                and not (layout == Layout.ON_RAMP and not highway)]
SEEDS = (0, 1, 2)


def single_layout(layout: Layout, highway: bool, **changes) -> GeneratorConfig:
    weights = tuple(float(k == layout) for k in Layout)
    road_only = tuple(float(k == Layout.STRAIGHT) for k in Layout)
    return dataclasses.replace(
        DOMAINS['target'], highway_fraction=float(highway),
        highway_layout_weights=weights if highway else road_only,
        urban_layout_weights=road_only if highway else weights, **changes)


@pytest.fixture(scope='module')
def layout_scenes():
    """(layout, highway) -> scenes of that layout, every layout of both speed classes."""
    return {case: [gen.generate_scene(single_layout(*case), seed) for seed in SEEDS]
            for case in LAYOUT_CASES}


@pytest.fixture(scope='module')
def all_scenes(layout_scenes):
    return [s for scenes in layout_scenes.values() for s in scenes]


@pytest.fixture(scope='module')
def signalised_scenes():
    config = single_layout(Layout.FOUR_WAY, False, stop_sign_fraction=0.0,
                           crossing_pedestrians=4.0)
    return [gen.generate_scene(config, seed) for seed in range(6)]


@pytest.fixture(scope='module')
def domain_samples():
    return {name: [gen.generate_scene(DOMAINS[name], 11, i) for i in range(200)]
            for name in ('pretrain', 'target')}


def arrays(scene):
    out = {'origin': scene.origin}
    for part in ('roads', 'agents', 'lights'):
        obj = getattr(scene, part)
        for f in dataclasses.fields(obj):
            out[f'{part}.{f.name}'] = getattr(obj, f.name)
    return out


def boxes(scene, agent, steps):
    a = scene.agents
    c, s = np.cos(a.yaw[agent, steps]), np.sin(a.yaw[agent, steps])
    hl, hw = 0.5 * a.length[agent], 0.5 * a.width[agent]
    local = np.array([[hl, hw], [hl, -hw], [-hl, -hw], [-hl, hw]])
    rot = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)      # (T, 2, 2)
    corners = a.xy[agent, steps][:, None, :] + np.einsum('tij,kj->tki', rot, local)
    return shapely.polygons(corners.astype(np.float64))


def polylines_of(scene, kind):
    r = scene.roads
    return [r.polyline(i).astype(np.float64) for i in range(r.num_polylines) if r.types[i] == kind]


def moving(scene):
    speed = np.hypot(*scene.agents.velocity.transpose(2, 0, 1))
    return (speed > 0.5).any(1)


# --- determinism and identity -------------------------------------------------------------------
def test_same_seed_same_arrays_and_different_seed_different():
    config = DOMAINS['target']
    first, again, other = (gen.generate_scene(config, seed, 3) for seed in (5, 5, 6))
    assert first.scene_id == again.scene_id
    for name, value in arrays(first).items():
        np.testing.assert_array_equal(value, arrays(again)[name], err_msg=name)
        assert value.dtype == arrays(again)[name].dtype
    assert first.agents.xy.shape != other.agents.xy.shape or not np.array_equal(
        first.agents.xy, other.agents.xy)


def test_corpus_is_indexed_scenes_of_its_seed():
    corpus = gen.generate_corpus('pretrain', 3, seed=4)
    assert [s.scene_id.split('#')[0] for s in corpus] == [
        f'gen-pretrain-4-{i}' for i in range(3)]
    np.testing.assert_array_equal(corpus[2].agents.xy,
                                  gen.generate_scene(DOMAINS['pretrain'], 4, 2).agents.xy)


def test_scene_identity_and_format(all_scenes):
    for scene in all_scenes:
        scene.validate()
        name = scene.source.split(':')[1]
        assert scene.source == f'generated:{name}'
        match = re.fullmatch(rf'gen-{name}-(\d+)-(\d+)#(\d+)', scene.scene_id)
        assert match and int(match[3]) == scene.agents.ids[scene.ego_index]
        np.testing.assert_array_equal(scene.origin, np.zeros(2))
        assert scene.num_steps == 91 and scene.dt == pytest.approx(0.1)
        assert len(np.unique(scene.agents.ids)) == scene.agents.num_agents
        a = scene.agents
        assert not np.any(a.xy[~a.valid]) and not np.any(a.velocity[~a.valid])
        assert scene.agents.num_agents <= DOMAINS['target'].max_agents


def test_config_validation():
    with pytest.raises(ValueError, match='urban only'):
        GeneratorConfig(highway_layout_weights=(0.0, 0.0, 1.0, 0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match='6 non-negative'):
        GeneratorConfig(urban_layout_weights=(1.0, 0.0))
    with pytest.raises(ValueError, match='urban_speed_limit'):
        GeneratorConfig(urban_speed_limit=(15.0, 5.0))
    with pytest.raises(KeyError, match='unknown scene domain'):
        gen.generate_corpus('nuplan', 1, 0)
    assert DOMAINS['pretrain'].digest() != DOMAINS['target'].digest()


# --- the road graph ------------------------------------------------------------------------------
def test_road_graph_elements(layout_scenes):
    for (layout, highway), scenes in layout_scenes.items():
        for scene in scenes:
            r = scene.roads
            kinds = set(r.types.tolist())
            assert {RoadType.LANE, RoadType.ROAD_EDGE, RoadType.ROAD_LINE} <= kinds
            lines = r.types == RoadType.ROAD_LINE
            assert np.all(r.line_style[lines] != LineStyle.UNKNOWN)
            assert np.all(r.line_colour[lines] != LineColour.UNKNOWN)
            assert np.any(r.line_colour[lines] == LineColour.YELLOW)    # two-way roads
            for i in np.nonzero(r.types == RoadType.CROSSWALK)[0]:
                assert len(r.polyline(i)) == 4 and shapely.Polygon(r.polyline(i)).area > 20.0
            for i in np.nonzero(r.types == RoadType.STOP_SIGN)[0]:
                assert len(r.polyline(i)) == 1
            spacing = np.hypot(*np.diff(r.polyline(int(np.argmax(r.types == RoadType.LANE))),
                                        axis=0).T)
            assert spacing.max() <= DOMAINS['target'].map_spacing + 1e-3
            if layout in (Layout.FOUR_WAY, Layout.T_JUNCTION):
                assert RoadType.CROSSWALK in kinds
                assert len(scene.lights.lanes) > 0 or RoadType.STOP_SIGN in kinds


def test_lane_graph_successors_continue_their_lanes(all_scenes):
    for scene in all_scenes:
        r = scene.roads
        for lane in np.nonzero(r.types == RoadType.LANE)[0]:
            end = r.polyline(lane)
            heading_end = np.arctan2(*(end[-1] - end[-2])[::-1])
            for nxt in r.successors_of(lane):
                assert r.types[nxt] == RoadType.LANE
                start = r.polyline(nxt)
                assert np.hypot(*(start[0] - end[-1])) < 0.05
                heading_start = np.arctan2(*(start[1] - start[0])[::-1])
                assert abs(np.angle(np.exp(1j * (heading_start - heading_end)))) < 0.1


def test_lane_neighbours_are_parallel_a_lane_width_apart(all_scenes):
    checked = 0
    for scene in all_scenes:
        r = scene.roads
        for lane in np.nonzero(r.types == RoadType.LANE)[0]:
            for other, side in ((r.left_neighbour[lane], 1.0), (r.right_neighbour[lane], -1.0)):
                if other < 0:
                    continue
                pts, neighbour = r.polyline(lane).astype(float), r.polyline(other).astype(float)
                line = shapely.LineString(neighbour)
                along = shapely.line_locate_point(line, shapely.points(pts))
                inner = (along > 1.0) & (along < line.length - 1.0)
                if inner.sum() < 2:
                    continue
                distance = shapely.distance(line, shapely.points(pts[inner]))
                np.testing.assert_allclose(distance, 3.5, atol=0.1)
                direction = np.gradient(pts, axis=0)[inner]
                nearest = shapely.get_coordinates(
                    shapely.line_interpolate_point(line, along[inner]))
                offset = nearest - pts[inner]
                cross = direction[:, 0] * offset[:, 1] - direction[:, 1] * offset[:, 0]
                assert np.all(np.sign(cross) == side)           # left is left, right is right
                other_dir = np.gradient(neighbour, axis=0)
                d_near = other_dir[np.argmin(np.hypot(*(neighbour[:, None] - nearest[None])
                                                      .transpose(2, 0, 1)), axis=0)]
                cosine = np.sum(direction * d_near, 1) / (np.hypot(*direction.T)
                                                          * np.hypot(*d_near.T))
                assert np.all(cosine > np.cos(0.1))
                checked += 1
    assert checked > 20


def test_traffic_lights_cycle_and_stop_at_lane_ends(signalised_scenes):
    seen = set()
    for scene in signalised_scenes:
        lights, r = scene.lights, scene.roads
        assert lights.states.shape == (len(lights.lanes), scene.num_steps)
        for k, lane in enumerate(lights.lanes):
            assert r.types[lane] == RoadType.LANE and len(r.successors_of(lane)) > 0
            np.testing.assert_allclose(lights.stop_points[k], r.polyline(lane)[-1], atol=1e-3)
        seen |= set(np.unique(lights.states).tolist())
    assert {LightState.GO, LightState.CAUTION, LightState.STOP} <= seen


# --- the logs ------------------------------------------------------------------------------------
def test_logs_are_collision_free(all_scenes, signalised_scenes, domain_samples):
    scenes = all_scenes + signalised_scenes + domain_samples['target'][:40] + \
        domain_samples['pretrain'][:40]
    for scene in scenes:
        a = scene.agents
        vehicle = a.types == AgentType.VEHICLE
        polys = np.empty((a.num_agents, scene.num_steps), object)
        for i in range(a.num_agents):
            polys[i] = boxes(scene, i, np.arange(scene.num_steps))
        for t in range(scene.num_steps):
            ids = np.nonzero(a.valid[:, t])[0]
            tree = shapely.STRtree(polys[ids, t])
            i, j = tree.query(polys[ids, t], predicate='intersects')
            pairs = [(ids[x], ids[y]) for x, y in zip(i, j) if x < y]
            # pedestrians may pass each other; no one may touch a vehicle
            hits = [(x, y) for x, y in pairs if vehicle[x] or vehicle[y]]
            assert not hits, f'{scene.scene_id}: agents {hits[:3]} overlap at step {t}'


def test_vehicles_stay_on_the_road(all_scenes, signalised_scenes):
    for scene in all_scenes + signalised_scenes:
        a = scene.agents
        edges = shapely.STRtree([shapely.LineString(p)
                                 for p in polylines_of(scene, RoadType.ROAD_EDGE)])
        lanes = shapely.MultiLineString(polylines_of(scene, RoadType.LANE))
        drives = moving(scene)
        for i in np.nonzero(a.types == AgentType.VEHICLE)[0]:
            steps = np.nonzero(a.valid[i])[0]
            hits = edges.query(boxes(scene, i, steps), predicate='intersects')
            assert hits.size == 0, f'{scene.scene_id}: vehicle {i} touches a road edge'
            if drives[i]:
                # moving vehicles keep their centre within their lane (3.5 m wide)
                off = shapely.distance(lanes, shapely.points(a.xy[i, steps].astype(float)))
                assert off.max() < 1.75, f'{scene.scene_id}: vehicle {i} leaves the lanes'


def test_pedestrians_walk_beside_the_road_and_cross_only_on_red(all_scenes, signalised_scenes):
    crossed = 0
    for scene in all_scenes + signalised_scenes:
        a = scene.agents
        lanes = shapely.MultiLineString(polylines_of(scene, RoadType.LANE))
        walks = [shapely.Polygon(p) for p in polylines_of(scene, RoadType.CROSSWALK)]
        for i in np.nonzero(a.types == AgentType.PEDESTRIAN)[0]:
            points = shapely.points(a.xy[i].astype(float))
            on_lane = shapely.distance(lanes, points) < 1.75
            if not on_lane.any():
                continue
            on_walk = np.any([shapely.contains(w, points) for w in walks], axis=0)
            assert np.all(on_walk[on_lane]), f'{scene.scene_id}: pedestrian {i} off crosswalks'
            assert np.all(scene.lights.states[:, on_lane] == LightState.STOP)
            crossed += 1
    assert crossed > 0


def test_parked_cars_stand_at_the_kerb(layout_scenes):
    parked = 0
    for (layout, highway), scenes in layout_scenes.items():
        for scene in scenes:
            a = scene.agents
            lanes = shapely.MultiLineString(polylines_of(scene, RoadType.LANE))
            standing = (a.types == AgentType.VEHICLE) & ~moving(scene) & a.valid.all(1)
            for i in np.nonzero(standing)[0]:
                if np.ptp(a.xy[i], axis=0).max() > 0 or shapely.distance(
                        lanes, shapely.Point(*a.xy[i, 0])) < 1.75:
                    continue            # queued traffic, not a parked car
                parked += 1
                assert not highway
                assert 2.0 < shapely.distance(lanes, shapely.Point(*a.xy[i, 0])) < 3.6
    assert parked > 0


def test_the_ego_drives_its_route_among_traffic(all_scenes):
    params = VehicleParams()
    for scene in all_scenes:
        a, e = scene.agents, scene.ego_index
        assert a.types[e] == AgentType.VEHICLE and a.valid[e].all() and a.length[e] < 6.0
        assert np.hypot(*(a.xy[e, -1] - a.xy[e, 0])) >= DOMAINS['target'].min_ego_travel
        others = (a.types == AgentType.VEHICLE) & a.valid[:, 0] & moving(scene)
        others[e] = False
        assert (np.hypot(*(a.xy[others, 0] - a.xy[e, 0]).T) < 40.0).any()
        # the log is a kinematic-bicycle trajectory within the simulator's bounds
        rear = centre_to_rear_axle(a.xy[e].astype(float), a.yaw[e].astype(float), params)
        _, within = inverse_actions(rear, a.yaw[e].astype(float), a.valid[e],
                                    float(np.hypot(*a.velocity[e, 0])), scene.dt, params)
        assert within.mean() > 0.97, scene.scene_id


def test_headings_and_speeds_are_smooth(all_scenes):
    for scene in all_scenes:
        a = scene.agents
        for i in np.nonzero((a.types == AgentType.VEHICLE) & moving(scene))[0]:
            steps = a.valid[i]
            speed = np.hypot(*a.velocity[i, steps].T)
            yaw = np.unwrap(a.yaw[i, steps])
            assert np.all(np.abs(np.diff(speed)) / scene.dt < 8.5)
            assert np.all(np.abs(np.diff(yaw)) < 0.15)           # rad per 0.1 s
            heading = np.stack([np.cos(a.yaw[i, steps]), np.sin(a.yaw[i, steps])], 1)
            along = np.sum(a.velocity[i, steps] * heading, 1)
            assert np.all(along > -0.05)                          # nobody reverses


def test_vehicles_do_not_cross_a_stop_line_on_red(signalised_scenes):
    waited = 0
    for scene in signalised_scenes:
        a, lights = scene.agents, scene.lights
        for k, lane in enumerate(lights.lanes):
            pts = scene.roads.polyline(lane).astype(float)
            tangent = (pts[-1] - pts[-2]) / np.hypot(*(pts[-1] - pts[-2]))
            normal = np.array([-tangent[1], tangent[0]])
            stop = lights.stop_points[k].astype(float)
            red = lights.states[k] == LightState.STOP
            for i in np.nonzero(a.types == AgentType.VEHICLE)[0]:
                yaw = a.yaw[i].astype(float)
                heading = np.stack([np.cos(yaw), np.sin(yaw)], 1)
                front = a.xy[i] + 0.5 * a.length[i] * heading
                ahead = (front - stop) @ tangent
                in_lane = a.valid[i] & (np.abs((a.xy[i] - stop) @ normal) < 1.75) & (
                    heading @ tangent > 0.8)
                crossing = in_lane[1:] & in_lane[:-1] & (ahead[:-1] < 0) & (ahead[1:] >= 0)
                assert not np.any(crossing & red[1:]), f'{scene.scene_id}: vehicle {i} ran a red'
                waited += np.any(in_lane & red & (ahead > -8.0) & (ahead < 0)
                                 & (np.hypot(*a.velocity[i].T) < 0.1))
    assert waited > 0


def test_all_way_stops_are_entered_after_a_halt():
    config = single_layout(Layout.FOUR_WAY, False, stop_sign_fraction=1.0)
    entered = 0
    for seed in range(4):
        scene = gen.generate_scene(config, seed)
        r, a = scene.roads, scene.agents
        assert np.sum(r.types == RoadType.STOP_SIGN) == 4 and len(scene.lights.lanes) == 0
        has_predecessor = np.zeros(r.num_polylines, bool)
        has_predecessor[r.successors] = True
        approaches = [k for k in np.nonzero(r.types == RoadType.LANE)[0]
                      if len(r.successors_of(k)) and not has_predecessor[k]]
        for lane in approaches:
            pts = r.polyline(lane).astype(float)
            tangent = (pts[-1] - pts[-2]) / np.hypot(*(pts[-1] - pts[-2]))
            normal = np.array([-tangent[1], tangent[0]])
            for i in np.nonzero(a.types == AgentType.VEHICLE)[0]:
                heading = np.stack([np.cos(a.yaw[i]), np.sin(a.yaw[i])], 1)
                front = a.xy[i] + 0.5 * a.length[i] * heading
                ahead = (front - pts[-1]) @ tangent
                in_lane = a.valid[i] & (np.abs((a.xy[i] - pts[-1]) @ normal) < 1.75)
                cross = np.nonzero(in_lane[1:] & in_lane[:-1] & (ahead[:-1] < 0)
                                   & (ahead[1:] >= 0))[0]
                for t in cross[cross >= 30]:        # the halt may lie before the log
                    assert np.hypot(*a.velocity[i, t - 30:t + 1].T).min() < 0.3
                    entered += 1
    assert entered > 0


def test_ending_lanes_are_merged_out_of(layout_scenes):
    changes = 0
    for case in ((Layout.LANE_DROP, True), (Layout.LANE_DROP, False), (Layout.ON_RAMP, True)):
        for scene in layout_scenes[case]:
            r, a = scene.roads, scene.agents
            lanes = np.nonzero(r.types == RoadType.LANE)[0]
            lines = [shapely.LineString(r.polyline(k)) for k in lanes]
            for i in np.nonzero((a.types == AgentType.VEHICLE) & moving(scene))[0]:
                pts = shapely.points(a.xy[i, a.valid[i]][::5].astype(float))
                nearest = lanes[np.argmin([shapely.distance(line, pts) for line in lines], 0)]
                for p, q in zip(nearest[:-1], nearest[1:]):
                    if q in (r.left_neighbour[p], r.right_neighbour[p]):
                        changes += 1
    assert changes > 0


def test_speed_classes(layout_scenes):
    for (layout, highway), scenes in layout_scenes.items():
        for scene in scenes:
            a = scene.agents
            speed = np.hypot(*a.velocity.transpose(2, 0, 1))
            vehicles = a.types == AgentType.VEHICLE
            if highway:
                assert 12.0 < speed[scene.ego_index].mean() < 36.0
            else:
                assert speed[vehicles].max() < 16.0


# --- domains ------------------------------------------------------------------------------------
def test_target_has_many_more_high_speed_scenes_than_pretrain(domain_samples):
    fast = {name: np.mean([np.hypot(*s.agents.velocity[s.ego_index].T).mean() > 13.9
                           for s in scenes]) for name, scenes in domain_samples.items()}
    assert fast['pretrain'] < 0.05
    assert 0.12 < fast['target'] < 0.35
    # and a different layout mix: the students' pre-training is intersection-heavy
    junction = {name: np.mean([np.any(s.roads.types == RoadType.CROSSWALK) for s in scenes])
                for name, scenes in domain_samples.items()}
    assert junction['pretrain'] > junction['target'] + 0.15


# --- corpus cache and command line ------------------------------------------------------------
def test_corpus_cache_is_reused(tmp_path, monkeypatch):
    first = gen.generate_corpus('target', 3, 8, cache_dir=tmp_path)

    def refuse(*args, **kwargs):
        raise AssertionError('the cached corpus was regenerated')

    monkeypatch.setattr(gen, 'generate_scene', refuse)
    second = gen.generate_corpus('target', 3, 8, cache_dir=tmp_path)
    assert [s.scene_id for s in first] == [s.scene_id for s in second]
    for a, b in zip(first, second):
        for name, value in arrays(a).items():
            np.testing.assert_array_equal(value, arrays(b)[name], err_msg=name)


def test_command_line_generates_then_loads(tmp_path, capsys):
    argv = ['--domain', 'pretrain', '--count', '2', '--seed', '3', '--out', str(tmp_path)]
    assert gen.main(argv) == 0
    out = capsys.readouterr().out
    assert '2 pretrain scenes (seed 3) generated' in out and 'scenes/s' in out
    assert str(tmp_path) in out
    assert gen.main(argv) == 0
    assert 'loaded from cache' in capsys.readouterr().out
    assert gen.main(['--count', '0', '--out', str(tmp_path)]) == 2


def test_overlap_helper_separating_axis():
    xy = np.array([[[0.0, 0.0]], [[4.0, 0.0]], [[0.0, 5.0]]])
    yaw = np.array([[0.0], [0.3], [np.pi / 4]])
    valid = np.ones((3, 1), bool)
    length, width = np.array([4.5, 4.5, 4.5]), np.array([1.9, 1.9, 1.9])
    hits = gen.overlapping_boxes(xy, yaw, valid, length, width, np.ones((3, 3), bool))
    np.testing.assert_array_equal(hits, [[0, 1, 0]])
    # box corners just apart along a rotated axis: centres close, no overlap
    xy[1, 0] = [4.5 + 0.01, 0.0]
    yaw[1, 0] = 0.0
    assert len(gen.overlapping_boxes(xy, yaw, valid, length, width, np.ones((3, 3), bool))) == 0
