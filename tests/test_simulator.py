"""The simulator's per-step measurements and observations on hand-built scenes."""
import numpy as np
import pytest
from hand_scenes import EGO_LENGTH, scene_with, straight_road

from opted_sim.bank import pack_scenes
from opted_sim.dynamics import VehicleParams
from opted_sim.kernels import FRONT, LATERAL, NONE, REAR
from opted_sim.simulator import SimConfig, Simulator

PARAMS = VehicleParams()


def place(sim, centre_x, centre_y, yaw=0.0, speed=0.0, step=0, env=0):
    """Put env's ego box centre at (centre_x, centre_y) and return its measurements."""
    off = PARAMS.rear_axle_offset
    ego = np.array([[centre_x - off * np.cos(yaw), centre_y - off * np.sin(yaw), yaw, speed, 0, 0]])
    sim.set_ego_state(np.array([env]), np.array([0]), np.array([step]), ego)
    return sim.measurements


def sim_for(agents=(), **kwargs):
    return Simulator(pack_scenes([scene_with(list(agents), **kwargs)]), 1)


@pytest.mark.parametrize('agent, kind', [
    ((EGO_LENGTH / 2 + 1.5, 0.0, 0.0, 4.0, 2.0), FRONT),     # box ahead overlapping the front bumper
    ((-EGO_LENGTH / 2 - 1.5, 0.0, 0.0, 4.0, 2.0), REAR),     # box behind, overlapping the rear bumper
    ((0.0, 1.8, 0.0, 2.0, 2.0), LATERAL),                    # short box beside, between the bumpers
    ((0.0, 2.2, 0.0, 2.0, 2.0), NONE),                       # 0.2 m gap beside
    ((EGO_LENGTH / 2 + 2.05, 0.0, 0.0, 4.0, 2.0), NONE),     # 0.05 m gap ahead
    ((EGO_LENGTH / 2 + 0.5, 0.0, np.pi / 2, 4.0, 2.0), FRONT),  # crossing in front
])
def test_collision_is_classified_against_the_bumpers(agent, kind):
    sim = sim_for([agent])
    assert place(sim, 0.0, 0.0).collision[0] == kind


def test_front_collision_takes_precedence_over_rear():
    sim = sim_for([(EGO_LENGTH / 2 + 1.5, 0.0, 0.0, 4.0, 2.0), (-EGO_LENGTH / 2 - 1.5, 0.0, 0.0, 4.0, 2.0)])
    assert place(sim, 0.0, 0.0).collision[0] == FRONT


def test_driving_into_a_parked_car_collides_at_the_front():
    sim = sim_for([(30.0, 0.0, 0.0, 4.5, 1.9)])
    place(sim, 0.0, 0.0, speed=10.0)
    kinds = []
    for _ in range(40):
        kinds.append(sim.step(np.zeros((1, 2)))[1].collision[0])
    first = next(k for k in kinds if k != NONE)
    assert first == FRONT
    # Gap 30 - 2.4 - 2.25 = 25.35 m (less 2 % shrink) at 10 m/s: contact during the 26th step.
    assert kinds.index(first) == 25


@pytest.mark.parametrize('centre_y, yaw, offroad', [
    (0.0, 0.0, False),      # centred in the lane
    (1.9, 0.0, False),      # corners within 2.0 m + ... of the lane? y=2.9 corner is 2.9 m away: kerb not touched
    (2.1, 0.0, True),       # the left side touches the kerb at y = 3
    (1.0, 0.6, True),       # turned towards the kerb: the front-left corner crosses it
    (10.0, 0.0, False),     # wholly beyond the kerb, not touching it (AlpaSim's rule)
])
def test_offroad_at_a_kerb(centre_y, yaw, offroad):
    sim = sim_for()
    assert bool(place(sim, 20.0, centre_y, yaw).offroad[0]) == offroad


def test_inside_the_union_of_lanes_is_never_offroad():
    # Two lanes 3.5 m apart: straddling the line between them keeps every corner within 2 m of a
    # lane centreline, even though a (mis-drawn) kerb runs between them.
    roads = straight_road(lanes_y=(0.0, 3.5), edges_y=(1.75,))
    sim = Simulator(pack_scenes([scene_with([], roads=roads)]), 1)
    assert not place(sim, 20.0, 1.75).offroad[0]
    assert not place(sim, 20.0, 1.75, yaw=np.pi / 2).offroad[0]   # corners 0.6 m from a lane
    # A corner 1.85 m from every lane (over the half-width) and the kerb touched: off-road.
    assert place(sim, 20.0, 0.5, yaw=np.pi / 2).offroad[0]


def test_pufferdrive_event_rules_count_any_road_edge_contact_and_shrink_the_other_boxes():
    # PufferDrive's off-road rule has no lane exemption: the mis-drawn kerb between two lanes
    # counts. Its collision check shrinks the other agents' boxes to 0.7x.
    roads = straight_road(lanes_y=(0.0, 3.5), edges_y=(1.75,))
    scene = pack_scenes([scene_with([(0.0, 1.8, 0.0, 2.0, 2.0)], roads=roads)])
    alpasim = Simulator(scene, 1, SimConfig().with_events('alpasim'))
    puffer = Simulator(scene, 1, SimConfig().with_events('pufferdrive'))
    assert puffer.config.agent_box_scale == 0.7 and puffer.config.offroad_rule == 'edges'
    assert not place(alpasim, 20.0, 1.75).offroad[0] and place(puffer, 20.0, 1.75).offroad[0]
    # Off the kerb, wholly inside a lane, neither rule is off-road.
    assert not place(alpasim, 20.0, 0.0).offroad[0] and not place(puffer, 20.0, 0.0).offroad[0]
    # The box beside the ego (0.2 m overlap at full size) is clear of it at 0.7x.
    assert place(alpasim, 0.0, 0.0).collision[0] == LATERAL
    assert place(puffer, 0.0, 0.0).collision[0] == NONE
    with pytest.raises(ValueError, match="offroad_rule.*'kerbs'"):
        SimConfig(offroad_rule='kerbs')
    with pytest.raises(ValueError, match="event rules 'carla'"):
        SimConfig().with_events('carla')


def test_route_distance_progress_and_running_completion():
    sim = sim_for()
    # The logged route runs from x = 0 to x = 90 along y = 0.
    m = place(sim, 45.0, 3.0)
    assert m.route_distance[0] == pytest.approx(3.0, abs=1e-4)
    assert m.progress[0] == pytest.approx(0.5, abs=1e-4)
    m = place(sim, 9.0, 0.0, speed=10.0)
    assert sim.state.rc[0] == pytest.approx(0.1, abs=1e-4) and m.rc_delta[0] == 0.0
    total = 0.0
    for _ in range(10):
        total += sim.step(np.zeros((1, 2)))[1].rc_delta[0]
    assert total == pytest.approx(10.0 / 90.0, abs=1e-3)    # 10 m of progress along 90 m
    assert sim.state.rc[0] == pytest.approx(19.0 / 90.0, abs=1e-3)
    # Driving back never lowers the running maximum; off the route (> 4 m) nothing is earned.
    off = PARAMS.rear_axle_offset
    sim.set_ego_state(np.array([0]), np.array([0]), sim.state.t.copy(),
                      np.array([[5.0 - off, 0, 0, 0, 0, 0]]), reset_episode=False)
    assert sim.measurements.rc_delta[0] == 0.0 and sim.state.rc[0] == pytest.approx(19 / 90, abs=1e-3)
    sim.set_ego_state(np.array([0]), np.array([0]), sim.state.t.copy(),
                      np.array([[60.0 - off, 5.0, 0, 0, 0, 0]]), reset_episode=False)
    assert sim.measurements.rc_delta[0] == 0.0
    sim.set_ego_state(np.array([0]), np.array([0]), sim.state.t.copy(),
                      np.array([[60.0 - off, 3.0, 0, 0, 0, 0]]), reset_episode=False)
    assert sim.measurements.rc_delta[0] == pytest.approx(60 / 90 - 19 / 90, abs=1e-3)


def test_lane_alignment():
    m = place(sim_for(), 20.0, 0.7, yaw=0.2)
    assert m.lane_distance[0] == pytest.approx(0.7, abs=1e-4)
    assert m.lane_heading_error[0] == pytest.approx(0.2, abs=1e-5)


def test_goal_is_the_end_of_a_short_log_and_resampled_on_long_ones():
    short = sim_for()
    place(short, 89.0, 0.0, step=0)
    assert short.state.goal_step[0] == 90 and short.measurements.goal_reached[0]
    long_sim = sim_for(steps=201)           # 20 s: goals every 4 s
    place(long_sim, 0.0, 0.0, speed=10.0, step=0)
    assert long_sim.state.goal_step[0] == 40
    for _ in range(40):
        long_sim.step(np.zeros((1, 2)))
    # Keeping the log's pace reaches each goal as it comes due, and the next one is 4 s later.
    assert long_sim.state.goal_step[0] == 80
    # A new goal has not been reached yet; staying at the last one of a log reports it first once.
    assert not long_sim.state.goal_hit[0]
    place(short, 88.0, 0.0, speed=0.0, step=0)
    assert short.measurements.goal_first[0] and short.state.goal_hit[0]
    short.step(np.zeros((1, 2)))
    assert short.measurements.goal_reached[0] and not short.measurements.goal_first[0]


def test_goal_beyond_the_end_moves_only_the_last_goal():
    """SimConfig.goal_beyond_end_m: the goal at the log's end (90, 0), heading 0, moves on by that
    many metres; the intermediate goals of a long log stay on the log."""
    from opted_sim.kernels import POS_SCALE
    moved = Simulator(pack_scenes([scene_with([])]), 1, SimConfig(goal_beyond_end_m=30.0))
    m = place(moved, 89.0, 0.0, step=0)
    rear_x = 89.0 - PARAMS.rear_axle_offset
    assert moved.obs.ego[0, 0] * POS_SCALE == pytest.approx(120.0 - rear_x, abs=1e-3)
    assert moved.obs.ego[0, 1] * POS_SCALE == pytest.approx(0.0, abs=1e-3)
    assert not m.goal_reached[0]                      # the end of the log is passed by, not a stop
    plain = sim_for()
    place(plain, 89.0, 0.0, step=0)
    assert plain.obs.ego[0, 0] * POS_SCALE == pytest.approx(90.0 - rear_x, abs=1e-3)
    long_moved = Simulator(pack_scenes([scene_with([], steps=201)]), 1,
                           SimConfig(goal_beyond_end_m=30.0))
    long_plain = sim_for(steps=201)
    for sim in (long_moved, long_plain):
        place(sim, 0.0, 0.0, speed=10.0, step=0)
    assert long_moved.state.goal_step[0] == 40
    np.testing.assert_allclose(long_moved.obs.ego, long_plain.obs.ego)


def test_the_command_observation_is_the_students_navigation_command():
    """SimConfig.goal_observation 'command': the goal features hold a point 40 m straight ahead,
    left or right (the camera students' navigation command), not the route goal; hand case on
    the straight log along +x, and agreement with `navigation_command` at off-log states of real
    scenes."""
    from opted_sim.kernels import POS_SCALE
    from opted_sim.navigation import Command, navigation_command
    from opted_sim.scenes.sources import load_scene_set
    sim = Simulator(pack_scenes([scene_with([])]), 1, SimConfig(goal_observation='command'))
    place(sim, 10.0, 0.0)                                     # on the log, facing along it
    np.testing.assert_allclose(sim.obs.ego[0, :2] * POS_SCALE, [40.0, 0.0], atol=1e-4)
    place(sim, 10.0, 0.0, yaw=np.pi / 2)                      # facing +y: the route is right
    np.testing.assert_allclose(sim.obs.ego[0, :2] * POS_SCALE, [0.0, -40.0], atol=1e-4)
    place(sim, 10.0, 0.0, yaw=-np.pi / 2)
    np.testing.assert_allclose(sim.obs.ego[0, :2] * POS_SCALE, [0.0, 40.0], atol=1e-4)
    with pytest.raises(ValueError, match='goal_observation'):
        SimConfig(goal_observation='route')

    bank = pack_scenes(load_scene_set('womd:train:6'))
    sim = Simulator(bank, 200, SimConfig(goal_observation='command'))
    rng = np.random.default_rng(0)
    scenes = rng.integers(0, bank.num_scenes, 200)
    steps = np.minimum(rng.integers(0, 80, 200), bank.num_steps[scenes] - 2)
    ego = sim.log_ego_state(scenes, steps)
    ego[:, :2] += rng.normal(0.0, 2.0, (200, 2))
    ego[:, 2] += rng.normal(0.0, 0.5, 200)
    sim.set_ego_state(np.arange(200), scenes, steps, ego)
    for _ in range(2):
        angle = np.arctan2(sim.obs.ego[:, 1], sim.obs.ego[:, 0])
        seen = np.where(angle > 1.0, Command.LEFT, np.where(angle < -1.0, Command.RIGHT,
                                                             Command.STRAIGHT))
        expected = navigation_command(bank, sim.state.scene, sim.state.ego)
        assert len(set(expected.tolist())) == 3                # every command occurs
        np.testing.assert_array_equal(seen, expected)
        sim.step(np.tile([[1.0, 0.05]], (200, 1)))


def test_observation_is_egocentric_and_masked():
    sim = sim_for([(30.0, 5.0, np.pi / 2, 4.0, 2.0), (200.0, 0.0, 0.0, 4.0, 2.0)])
    place(sim, 10.0, 0.0, yaw=np.pi / 2, speed=5.0)
    o = sim.obs
    rear_x, rear_y = 10.0, -PARAMS.rear_axle_offset
    # The ego faces +y, so the agent at (30, 5) is 5 - rear_y ahead and 20 m to the right.
    assert o.agent_mask[0].sum() == 1                       # the far agent is beyond 50 m
    assert o.agents[0, 0, 0] == pytest.approx((5.0 - rear_y) / 50.0, abs=1e-5)
    assert o.agents[0, 0, 1] == pytest.approx(-(30.0 - rear_x) / 50.0, abs=1e-5)
    assert o.agents[0, 0, 4] == pytest.approx(1.0, abs=1e-6)   # same heading
    assert o.ego[0, 2] == pytest.approx(5.0 / 30.0)
    assert o.road_mask[0].sum() == 3 and set(o.road_type[0][o.road_mask[0]]) == {1, 2}
    assert not o.agent_mask[0, 1:].any() and (o.agents[0, 1:] == 0).all()


def test_a_limited_view_observes_only_what_lies_ahead_of_the_camera():
    """SimConfig.view_fov_deg 90: partners and road-segment midpoints more than 45 deg off the
    heading, seen from the view origin (1.9 m ahead of the rear axle), are left out, and the road
    slots fill with the nearest segments in view; 360 (the default) observes all round."""
    from opted_sim.kernels import POS_SCALE
    from opted_sim.scenes.model import RoadGraph, RoadType
    # rear axle at x = 10 - offset, so the view origin is at x = 10 - offset + 1.9 ~ 10.5
    agents = [(30.0, 0.0, 0.0, 4.0, 2.0),        # straight ahead: in view
              (-10.0, 0.0, 0.0, 4.0, 2.0),       # behind
              (14.0, 12.0, 0.0, 4.0, 2.0),       # ~74 deg to the left: out
              (20.0, -8.0, 0.0, 4.0, 2.0)]       # ~40 deg to the right: in view
    pieces = [np.array([[x, y], [x + 5.0, y]]) for x in range(-50, 100, 5) for y in (0.0, 6.0)]
    roads = RoadGraph.from_polylines(pieces, [RoadType.LANE] * len(pieces))     # 5 m segments
    bank = pack_scenes([scene_with(agents, roads=roads)])
    seen = {}
    for fov in (360.0, 90.0):
        sim = Simulator(bank, 1, SimConfig(max_roads=8, view_fov_deg=fov))
        place(sim, 10.0, 0.0)
        o = sim.obs
        xy = o.agents[0, o.agent_mask[0], :2] * POS_SCALE + [10.0 - PARAMS.rear_axle_offset, 0.0]
        seen[fov] = sorted(np.round(xy, 3).tolist())
        roads = o.roads[0, o.road_mask[0], :2] * POS_SCALE
        ahead = roads[:, 0] - SimConfig().view_origin_m       # ego frame -> view origin
        in_view = ahead >= np.cos(np.pi / 4) * np.hypot(ahead, roads[:, 1]) - 1e-6
        assert o.road_mask[0].sum() == 8                    # the slots are full either way
        assert in_view.all() == (fov == 90.0)               # all round: some lie behind
        assert not o.agent_mask[0, len(seen[fov]):].any()
    assert seen[360.0] == sorted([[a[0], a[1]] for a in agents])
    assert seen[90.0] == [[20.0, -8.0], [30.0, 0.0]]
    with pytest.raises(ValueError, match='view_fov_deg'):
        SimConfig(view_fov_deg=0.0)


def test_fork_copies_state_and_leaves_the_parent_alone():
    sim = Simulator(pack_scenes([scene_with([(60.0, 0.0, 0.0, 4.0, 2.0)])]), 3)
    sim.reset(np.zeros(3, np.int64))
    for _ in range(5):
        sim.step(np.array([[1.0, 0.0], [0.0, 0.05], [-1.0, 0.0]]))
    before = sim.state.copy()
    child = sim.fork(np.array([2, 0, 0, 1]))
    np.testing.assert_array_equal(child.state.ego, before.ego[[2, 0, 0, 1]])
    np.testing.assert_array_equal(child.obs.ego, sim.obs.ego[[2, 0, 0, 1]])
    for _ in range(40):
        child.step(np.tile([0.5, 0.01], (4, 1)))
    np.testing.assert_array_equal(sim.state.ego, before.ego)
    assert child.state.t[0] == before.t[2] + 40
    np.testing.assert_allclose(child.state.ego[1], child.state.ego[2])


def test_shards_stepped_in_threads_write_what_the_whole_simulator_would():
    from concurrent.futures import ThreadPoolExecutor
    bank = pack_scenes([scene_with([(60.0, 0.0, 0.0, 4.0, 2.0)]),
                        scene_with([(20.0, 3.0, 0.1, 4.0, 2.0)], steps=30)])
    whole, sharded = Simulator(bank, 6), Simulator(bank, 6)
    actions = np.random.default_rng(0).uniform(-1, 1, (50, 6, 2)) * [2.0, 0.1]
    ends = np.zeros((50, 6), bool)
    for sim in (whole, sharded):
        sim.reset(np.array([0, 1, 0, 1, 1, 0]))
    for t in range(50):
        _, _, _, truncated = whole.step(actions[t])
        whole.reset(np.zeros(truncated.sum(), np.int64), envs=np.nonzero(truncated)[0])
        ends[t] = truncated
    parts = [sharded.shard(0, 2), sharded.shard(2, 6)]

    def drive(part, lo):
        for t in range(50):
            _, _, _, truncated = part.step(actions[t, lo:lo + part.num_envs])
            assert np.array_equal(truncated, ends[t, lo:lo + part.num_envs])
            part.reset(np.zeros(truncated.sum(), np.int64), envs=np.nonzero(truncated)[0])
    with ThreadPoolExecutor(2) as pool:
        [f.result() for f in [pool.submit(drive, p, lo) for p, lo in zip(parts, (0, 2))]]
    assert ends.any()                                   # the short scene's episodes were reset
    for name in ('ego', 't', 'scene', 'rc', 'start'):
        np.testing.assert_array_equal(getattr(sharded.state, name), getattr(whole.state, name))
    np.testing.assert_array_equal(sharded.obs.roads, whole.obs.roads)
    np.testing.assert_array_equal(sharded.measurements.progress, whole.measurements.progress)
    with pytest.raises(ValueError, match='rows 4..7'):
        whole.shard(4, 7)


def test_truncation_at_the_end_of_the_log_and_no_termination():
    sim = sim_for([(EGO_LENGTH / 2 + 1.5, 0.0, 0.0, 4.0, 2.0)])
    place(sim, 0.0, 0.0, step=88)
    _, m, terminated, truncated = sim.step(np.zeros((1, 2)))
    assert m.collision[0] == FRONT and not terminated[0] and not truncated[0]
    _, _, terminated, truncated = sim.step(np.zeros((1, 2)))
    assert truncated[0] and not terminated[0] and sim.state.t[0] == 90
    sim.step(np.zeros((1, 2)))
    assert sim.state.t[0] == 90


def test_warmup_follows_the_log():
    sim = Simulator(pack_scenes([scene_with([])]), 1, SimConfig(warmup_steps=5))
    sim.reset(np.zeros(1, np.int64))
    for _ in range(5):
        sim.step(np.array([[-8.0, 0.5]]))                  # ignored during the warm-up
    assert sim.measurements.ego_centre[0, 0] == pytest.approx(5.0, abs=1e-4)
    sim.step(np.array([[-8.0, 0.0]]))
    assert sim.state.ego[0, 3] == pytest.approx(10.0 - 0.8, abs=1e-6)


def test_bad_synchronisation_requests_are_rejected():
    sim = sim_for()
    with pytest.raises(ValueError, match='non-finite'):
        sim.set_ego_state(np.array([0]), np.array([0]), np.array([0]), np.full((1, 6), np.nan))
    with pytest.raises(ValueError, match='step outside'):
        sim.set_ego_state(np.array([0]), np.array([0]), np.array([91]), np.zeros((1, 6)))


def test_the_numba_cache_folder_follows_every_jitted_source(tmp_path):
    """numba_cache.source_digest changes with the bytes of any module that uses numba (a callee's
    file included), and not with a module that does not."""
    from opted_common.numba_cache import source_digest
    package = tmp_path / 'opted_x' / 'opted_x'
    package.mkdir(parents=True)
    (package / 'kernels.py').write_text('import numba\nSCALE = 1.0\n')
    (package / 'cli.py').write_text('print("hi")\n')
    first = source_digest(tmp_path)
    (package / 'cli.py').write_text('print("hello")\n')
    assert source_digest(tmp_path) == first
    (package / 'kernels.py').write_text('import numba\nSCALE = 2.0\n')
    assert source_digest(tmp_path) != first


def test_route_tokens_are_the_logged_route_ahead_in_the_ego_frame_masked_past_its_end():
    """SimConfig.route_tokens: hand case on the straight log along +x from 0 to 90 m. The ego's
    box centre at (80, 1) projects to 80 m along the route; tokens every 4 m from there (80, 84,
    88; 92 lies past the route's end, so it and the rest are masked), in the frame of the rear
    axle; turned to face +y the same points appear on the ego's right, pointing right. The map's
    slots hold what a simulator without route tokens holds."""
    from opted_sim.kernels import LENGTH_SCALE, POS_SCALE, ROUTE_TOKEN_TYPE
    config = SimConfig(max_roads=16, route_tokens=5, route_spacing_m=4.0)
    sim = Simulator(pack_scenes([scene_with([])], config.bank_config()), 1, config)
    assert sim.obs.roads.shape == (1, 21, 7)
    off = PARAMS.rear_axle_offset
    place(sim, 80.0, 1.0)
    route = slice(16, 21)
    np.testing.assert_array_equal(sim.obs.road_mask[0, route], [True, True, True, False, False])
    np.testing.assert_array_equal(sim.obs.road_type[0, route], [ROUTE_TOKEN_TYPE] * 3 + [0, 0])
    tokens = sim.obs.roads[0, route]
    np.testing.assert_allclose(tokens[:3, 0] * POS_SCALE, [off, off + 4.0, off + 8.0], atol=1e-4)
    np.testing.assert_allclose(tokens[:3, 1] * POS_SCALE, -1.0, atol=1e-4)
    np.testing.assert_allclose(tokens[:3, 2] * LENGTH_SCALE, 2.0, atol=1e-6)
    np.testing.assert_allclose(tokens[:3, 3:5], [[1.0, 0.0]] * 3, atol=1e-6)
    np.testing.assert_array_equal(tokens[3:], 0.0)

    place(sim, 80.0, 1.0, yaw=np.pi / 2)
    tokens = sim.obs.roads[0, route]
    np.testing.assert_allclose(tokens[:3, 0] * POS_SCALE, off - 1.0, atol=1e-4)
    np.testing.assert_allclose(tokens[:3, 1] * POS_SCALE, [0.0, -4.0, -8.0], atol=1e-4)
    np.testing.assert_allclose(tokens[:3, 3:5], [[0.0, -1.0]] * 3, atol=1e-6)

    plain_config = SimConfig(max_roads=16)
    plain = Simulator(pack_scenes([scene_with([])], plain_config.bank_config()), 1, plain_config)
    place(plain, 80.0, 1.0, yaw=np.pi / 2)
    np.testing.assert_array_equal(sim.obs.roads[0, :16], plain.obs.roads[0])
    np.testing.assert_array_equal(sim.obs.road_mask[0, :16], plain.obs.road_mask[0])
    np.testing.assert_array_equal(sim.obs.ego, plain.obs.ego)
