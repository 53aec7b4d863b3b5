"""The teacher labels with perceived objects instead of the log: the bank with substituted agents,
PerceivedAgents and constant-velocity tracks, Lambda on real WOMD states with ground-truth, noisy
and hand-made objects, and the label server in 'perception' mode with real ROS messages."""
import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from helpers import spin_until
from opted_sim.bank import AgentTracks, pack_scenes, with_agents
from opted_sim.scenes.womd import load_womd_file
from opted_sim.simulator import Simulator
from opted_teacher.labeller import StudentStates
from opted_teacher.lambda_labeller import Lambda, TeacherLabeller, lambda_from_checkpoint
from opted_teacher.perception import MAX_PERCEIVED_AGENTS, PerceivedAgents, PerceptionError

ROOT = Path(__file__).resolve().parents[1]
TEACHER = ROOT / 'checkpoints' / 'teacher-attention' / 'teacher.pt'
# A scene without and one with traffic lights; both are busy (81 and 100 agents).
SCENE_FILES = ('tfrecord-00000-of-01000_4.json.gz',
               'tfrecord-00000-of-00150_2af8a17d6cee3f8.json.gz')
TIMES = 0.5 * np.arange(1, 9)          # LTFv6's waypoint times, s


@pytest.fixture(scope='module')
def womd():
    """The two real scenes, their bank and Lambda with the shipped teacher (one torch thread)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    scenes = [load_womd_file(ROOT / 'data' / 'womd' / name)[0] for name in SCENE_FILES]
    bank = pack_scenes(scenes)
    yield scenes, bank, lambda_from_checkpoint(TEACHER, bank, 40)
    torch.set_num_threads(threads)


def ground_truth(scene, step, noise=None) -> PerceivedAgents:
    """The other agents of `scene` valid at `step`, as a perfect tracker (or, with noise =
    (rng, sigma_xy m, sigma_v m/s), a noisy one with matching covariances) reports them."""
    a = scene.agents
    seen = np.flatnonzero(a.valid[:, step] & (np.arange(a.num_agents) != scene.ego_index))
    n = len(seen)
    xy, vel = a.xy[seen, step].astype(float), a.velocity[seen, step].astype(float)
    sigma_xy = sigma_v = 0.0
    if noise is not None:
        rng, sigma_xy, sigma_v = noise
        xy, vel = xy + rng.normal(0, sigma_xy, xy.shape), vel + rng.normal(0, sigma_v, vel.shape)
    return PerceivedAgents(
        ids=a.ids[seen], types=a.types[seen], probability=np.ones(n), xy=xy,
        yaw=a.yaw[seen, step], velocity=vel, length=a.length[seen], width=a.width[seen],
        height=a.height[seen],
        pose_covariance=np.tile(np.diag([sigma_xy ** 2, sigma_xy ** 2, 0.0]), (n, 1, 1)),
        velocity_covariance=np.tile(sigma_v ** 2 * np.eye(2), (n, 1, 1)))


def constant_velocity_log(scene, step):
    """`scene` whose other agents, from `step` on, move at their velocity at `step` with their
    heading then (agents absent at `step` stay absent): the log a constant-velocity world writes."""
    a = scene.agents
    xy, yaw, vel, valid = a.xy.copy(), a.yaw.copy(), a.velocity.copy(), a.valid.copy()
    seconds = 0.1 * (np.arange(step, scene.num_steps) - step)
    for j in range(a.num_agents):
        if j == scene.ego_index:
            continue
        xy[j, step:] = a.xy[j, step].astype(float) + seconds[:, None] * a.velocity[j, step]
        yaw[j, step:], vel[j, step:], valid[j, step:] = a.yaw[j, step], a.velocity[j, step], \
            a.valid[j, step]
    logs = dataclasses.replace(a, xy=xy, yaw=yaw, velocity=vel, valid=valid)
    return dataclasses.replace(scene, scene_id=f'{scene.scene_id}@cv{step}', agents=logs)


def stopped_car(xy, yaw) -> PerceivedAgents:
    return PerceivedAgents(ids=[1], types=[1], probability=[1.0], xy=[xy], yaw=[yaw],
                           velocity=[[0.0, 0.0]], length=[4.5], width=[2.0], height=[1.5],
                           pose_covariance=np.zeros((1, 3, 3)),
                           velocity_covariance=np.zeros((1, 2, 2)))


def test_a_bank_with_the_logged_agents_as_tracks_simulates_like_the_original(womd):
    """with_agents copies roads, grid and lights per row (a scene may repeat): given each scene's
    own logs as tracks, every observation and measurement equals the original bank's."""
    _, bank, _ = womd
    rows = np.array([1, 0, 1])
    others = [[j for j in range(bank.agent_offset[s], bank.agent_offset[s + 1])
               if j != bank.ego_agent[s]] for s in rows]
    slots, steps = max(map(len, others)), bank.agent_xy.shape[1]

    def padded(values, tail, dtype):
        out = np.zeros((len(rows), slots) + tail, dtype)
        for b, agents in enumerate(others):
            out[b, :len(agents)] = values[agents]
        return out
    tracks = AgentTracks(
        padded(bank.agent_xy, (steps, 2), np.float32), padded(bank.agent_yaw, (steps,), np.float32),
        padded(bank.agent_vel, (steps, 2), np.float32), padded(bank.agent_valid, (steps,), bool),
        padded(bank.agent_size, (2,), np.float32), padded(bank.agent_type, (), np.int8))
    original = Simulator(bank, len(rows))
    substituted = Simulator(with_agents(bank, rows, tracks), len(rows))
    original.reset(rows, np.full(3, 10))
    substituted.reset(np.arange(3), np.full(3, 10))
    rng = np.random.default_rng(0)
    collided = np.zeros(3, bool)
    for _ in range(60):
        actions = rng.normal(size=(3, 2)) * [2.0, 0.1]
        original.step(actions)
        substituted.step(actions)
        for a, b in ((original.obs, substituted.obs),
                     (original.measurements, substituted.measurements)):
            for f in dataclasses.fields(a):
                np.testing.assert_array_equal(getattr(a, f.name), getattr(b, f.name), f.name)
        collided |= original.measurements.collision != 0
    assert collided.any()                     # the agents were there to be hit


def test_ground_truth_objects_label_like_a_constant_velocity_log(womd):
    """Perfectly perceived objects at a real WOMD state: (1) the very labels of a log in which
    the agents then move at constant velocity (the one thing Lambda assumes), for a batch that
    repeats a scene with different agents per row; (2) on the real log, the same action at the
    state (the teacher sees the same world) and the same 0.5 s waypoint to 5 cm, before the real
    traffic departs from constant velocity."""
    scenes, bank, labeller = womd
    states = [(0, 10), (0, 30), (1, 20)]
    rows, steps = np.array([s for s, _ in states]), np.array([t for _, t in states])
    ego = labeller.base.log_ego_state(rows, steps)
    perceived = labeller.label(rows, steps, ego, TIMES,
                               [ground_truth(scenes[s], t) for s, t in states])

    cv_bank = pack_scenes([constant_velocity_log(scenes[s], t) for s, t in states])
    cv_log = Lambda(Simulator(cv_bank, 1, labeller.base.config), labeller.teacher, 40)
    replayed = cv_log.label(np.arange(3), steps, ego, TIMES)
    np.testing.assert_allclose(perceived.waypoints, replayed.waypoints, atol=1e-6)
    np.testing.assert_allclose(perceived.action_mean, replayed.action_mean, atol=1e-6)
    np.testing.assert_array_equal(perceived.valid, replayed.valid)

    logged = labeller.label(rows, steps, ego, TIMES)
    np.testing.assert_allclose(perceived.action_mean, logged.action_mean, atol=1e-5)
    np.testing.assert_allclose(perceived.waypoints[:, 0], logged.waypoints[:, 0], atol=0.05)
    assert np.linalg.norm(perceived.waypoints[:, -1], axis=-1).min() > 5.0   # the ego drives


def test_noisy_objects_keep_labels_near_the_noise_free_ones(womd):
    """A tracker with sigma 0.2 m on positions and 0.2 m/s on velocities (each axis): over 4
    states x 5 draws the labels stay within 0.4 m of the noise-free perception labels on average
    and within 2 m at worst (plans of 7-42 m; measured 0.19 m and 1.04 m); the noise does reach
    the labels."""
    scenes, bank, labeller = womd
    states = [(0, 10), (0, 30), (1, 10), (1, 30)]
    rows, steps = np.array([s for s, _ in states]), np.array([t for _, t in states])
    ego = labeller.base.log_ego_state(rows, steps)
    clean = labeller.label(rows, steps, ego, TIMES, [ground_truth(scenes[s], t) for s, t in states])
    errors = []
    for seed in range(5):
        rng = np.random.default_rng(seed)
        noisy = labeller.label(rows, steps, ego, TIMES,
                               [ground_truth(scenes[s], t, (rng, 0.2, 0.2)) for s, t in states])
        errors.append(np.linalg.norm(noisy.waypoints - clean.waypoints, axis=-1))
    errors = np.array(errors)                                   # (draws, states, waypoints)
    assert errors.mean() < 0.4, errors.mean(axis=(0, 1))
    assert errors.max() < 2.0, errors.max(axis=(0, 2))
    assert errors.max() > 0.01


def test_a_stopped_car_in_the_path_makes_the_teacher_brake(womd):
    """A hand-made stopped car on the ego's logged path 1.5 s ahead (12 m at 7.7 m/s): the
    teacher brakes at once and its plan ends behind the car, instead of driving on 25 m."""
    _, bank, labeller = womd
    rows, steps = np.array([1]), np.array([30])
    ego = labeller.base.log_ego_state(rows, steps)
    j = bank.ego_agent[1]
    car = stopped_car(bank.agent_xy[j, 45].astype(float), float(bank.agent_yaw[j, 45]))
    free = labeller.label(rows, steps, ego, TIMES, [PerceivedAgents.empty()])
    blocked = labeller.label(rows, steps, ego, TIMES, [car])
    yaw = ego[0, 2]
    car_ahead = np.dot(car.xy[0] - ego[0, :2], [math.cos(yaw), math.sin(yaw)])
    assert free.waypoints[0, -1, 0] > 20.0
    assert blocked.waypoints[0, -1, 0] < car_ahead - 0.5 * car.length[0]
    assert blocked.action_mean[0, 0] < -1.0 < free.action_mean[0, 0]


def _objects(**change):
    fields = dict(ids=[4, 5], types=[1, 2], probability=[0.9, 0.6], xy=[[10.0, 0.0], [5.0, 3.0]],
                  yaw=[0.0, 1.5], velocity=[[8.0, 0.0], [0.0, 1.0]], length=[4.5, 0.8],
                  width=[2.0, 0.8], height=[1.6, 1.8], pose_covariance=np.zeros((2, 3, 3)),
                  velocity_covariance=np.zeros((2, 2, 2)))
    return PerceivedAgents(**{**fields, **change})


@pytest.mark.parametrize('change, message', [
    (dict(xy=[[10.0, 0.0], [np.nan, 3.0]]), r'xy\[1\]: not finite \(\[nan, 3.0\]\)'),
    (dict(velocity=[[np.inf, 0.0], [0.0, 1.0]]), r'velocity\[0\]: not finite'),
    (dict(length=[4.5, -0.8]), r'length\[1\]: outside \(0, 50.0\] m \(-0.8\)'),
    (dict(width=[0.0, 0.8]), r'width\[0\]: outside'),
    (dict(types=[1, 7]), r'types\[1\]: not an AgentType .* \(7\)'),
    (dict(ids=[4, 4]), r'ids\[1\]: duplicate track id \(4\)'),
    (dict(probability=[0.9, 1.5]), r'probability\[1\]: outside \[0, 1\]'),
    (dict(velocity_covariance=np.array([np.eye(2), [[1.0, 0.5], [0.0, 1.0]]])),
     r'velocity_covariance\[1\]: not symmetric'),
    (dict(yaw=[0.0]), r'yaw: expected shape \(2,\), got \(1,\)'),
])
def test_malformed_objects_are_refused_naming_the_field(change, message):
    with pytest.raises(PerceptionError, match=message):
        _objects(**change)


def test_too_many_objects_are_refused_and_objects_move_at_constant_velocity():
    many = MAX_PERCEIVED_AGENTS + 1
    with pytest.raises(PerceptionError, match=f'{many} objects exceed the cap'):
        PerceivedAgents(**{f.name: np.repeat(getattr(_objects(), f.name)[:1], many, axis=0)
                           for f in dataclasses.fields(PerceivedAgents)})
    np.testing.assert_allclose(_objects().propagated(0.5).xy, [[14.0, 0.0], [5.0, 3.5]])


def _tracked_objects(agents: PerceivedAgents, stamp_ns: int):
    """PerceivedAgents -> TrackedObjects as a tracker publishes them (twist in the object frame)."""
    from opted_interfaces.msg import TrackedObject, TrackedObjects
    msg = TrackedObjects()
    msg.header.frame_id = 'map'
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
    for i in range(len(agents)):
        o = TrackedObject(track_id=int(agents.ids[i]), classification=int(agents.types[i]),
                          classification_probability=float(agents.probability[i]))
        yaw = float(agents.yaw[i])
        o.pose.pose.position.x, o.pose.pose.position.y = map(float, agents.xy[i])
        o.pose.pose.orientation.z, o.pose.pose.orientation.w = math.sin(yaw / 2), math.cos(yaw / 2)
        vx, vy = agents.velocity[i]
        o.twist.twist.linear.x = float(math.cos(yaw) * vx + math.sin(yaw) * vy)
        o.twist.twist.linear.y = float(-math.sin(yaw) * vx + math.cos(yaw) * vy)
        o.dimensions.x, o.dimensions.y = float(agents.length[i]), float(agents.width[i])
        o.dimensions.z = float(agents.height[i])
        msg.objects.append(o)
    return msg


def _scene_state(bank, labeller, scene, step, stamp_ns):
    from opted_interfaces.msg import SceneState
    msg = SceneState(scene_id=bank.scene_ids[scene], step=step)
    msg.header.frame_id = 'map'
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
    x, y, yaw, speed, accel, steer = labeller.base.log_ego_state(np.array([scene]),
                                                                 np.array([step]))[0]
    msg.ego.x, msg.ego.y, msg.ego.yaw, msg.ego.speed = float(x), float(y), float(yaw), float(speed)
    msg.ego.acceleration, msg.ego.steering_angle = float(accel), float(steer)
    return msg


def _call(executor, client, request):
    future = client.call_async(request)
    assert spin_until(executor, future.done, 30.0)
    return future.result()


@pytest.mark.ros
def test_label_server_labels_with_the_objects_on_its_topic(ros_context, womd):
    """'perception' mode over real messages: the objects published 40 ms before the state are
    matched by stamp, moved to the state's time and give the core's labels with those objects;
    a state with no objects near its stamp, or with malformed ones, is refused saying why."""
    from opted_interfaces.msg import TrackedObjects
    from opted_interfaces.srv import LabelState
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.parameter import Parameter

    from opted_teacher.ros.label_server import LabelServer
    scenes, bank, labeller = womd
    teacher = TeacherLabeller(labeller)
    server = LabelServer(teacher, context=ros_context, parameter_overrides=[
        Parameter('agents_source', value='perception')])
    peer = Node('perception_peer', context=ros_context)
    publisher = peer.create_publisher(TrackedObjects, '/teacher/input/objects', 10)
    client = peer.create_client(LabelState, '/teacher/label_state')
    executor = SingleThreadedExecutor(context=ros_context)
    for node in (server, peer):
        executor.add_node(node)
    assert client.wait_for_service(timeout_sec=10.0)
    assert spin_until(executor, lambda: publisher.get_subscription_count() > 0)

    step, lag_s = 20, 0.04
    truth = ground_truth(scenes[0], step)
    stamp_ns = step * 100_000_000
    publisher.publish(_tracked_objects(truth.propagated(-lag_s), stamp_ns - int(lag_s * 1e9)))
    broken = _tracked_objects(truth, 3_000_000_000)
    broken.objects[2].pose.pose.position.y = math.nan
    publisher.publish(broken)
    assert spin_until(executor, lambda: len(server._objects) == 2)

    state = _scene_state(bank, labeller, 0, step, stamp_ns)
    answer = _call(executor, client, LabelState.Request(state=state, waypoint_times=TIMES))
    assert answer.status == LabelState.Response.STATUS_OK, answer.message
    ego = labeller.base.log_ego_state(np.array([0]), np.array([step]))
    expected = teacher.label(StudentStates((bank.scene_ids[0],), np.array([step]), ego, (truth,)),
                             TIMES[None])
    got = np.array([[w.x, w.y] for w in answer.plan.waypoints])
    np.testing.assert_allclose(got, expected.waypoints[0], atol=1e-3)
    assert answer.action.acceleration_mean == pytest.approx(expected.action_mean[0, 0], abs=1e-4)
    logged = teacher.label(StudentStates((bank.scene_ids[0],), np.array([step]), ego), TIMES[None])
    assert np.abs(got - logged.waypoints[0]).max() > 1e-3      # the objects, not the log

    far = _scene_state(bank, labeller, 0, 50, 5_000_000_000)
    refused = _call(executor, client, LabelState.Request(state=far, waypoint_times=TIMES))
    assert refused.status == LabelState.Response.STATUS_INVALID_REQUEST
    assert 'state.header.stamp' in refused.message and 'within 0.05 s of 5.000 s' in refused.message
    nan_state = _scene_state(bank, labeller, 0, 30, 3_000_000_000)
    refused = _call(executor, client, LabelState.Request(state=nan_state, waypoint_times=TIMES))
    assert refused.status == LabelState.Response.STATUS_INVALID_REQUEST
    assert 'objects[2].pose.pose.position: not finite' in refused.message, refused.message
    executor.shutdown()
    for node in (server, peer):
        node.destroy_node()


@pytest.mark.ros
def test_label_server_refuses_malformed_requests_and_parameters(ros_context):
    """Every request is checked before the core, and each refusal names the field and value;
    bad parameters stop the node at start-up, naming the parameter."""
    from opted_interfaces.msg import AgentState, SceneState
    from opted_interfaces.srv import LabelState
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.parameter import Parameter

    from opted_teacher.ros.label_server import LabelServer, perceived_agents
    for name, value, message in (('objects_stamp_tolerance_s', 0.0, 'must be finite and > 0'),
                                 ('agents_source', 'lidar', "'lidar' is not one of"),
                                 ('max_waypoints', 0, 'must be >= 1')):
        with pytest.raises(ValueError, match=f'parameter {name}: {message}'):
            LabelServer(context=ros_context, parameter_overrides=[Parameter(name, value=value)])

    server = LabelServer(context=ros_context)
    peer = Node('malformed_peer', context=ros_context)
    client = peer.create_client(LabelState, '/teacher/label_state')
    executor = SingleThreadedExecutor(context=ros_context)
    for node in (server, peer):
        executor.add_node(node)
    assert client.wait_for_service(timeout_sec=10.0)

    def request(times=(1.0, 2.0), agents=1, **ego):
        state = SceneState(scene_id='any#0', step=3)
        state.ego.speed = 5.0
        for name, value in ego.items():
            setattr(state.ego, name, value)
        state.agents = [AgentState(id=k, valid=True, length=4.0, width=2.0) for k in range(agents)]
        return LabelState.Request(state=state, waypoint_times=list(times))
    ok = _call(executor, client, request())
    assert ok.status == LabelState.Response.STATUS_OK, ok.message
    bad_agent = request()
    bad_agent.state.agents[0].vx = math.inf
    for req, message in (
            (request(speed=math.nan), 'state.ego.speed: not finite (nan)'),
            (request(rear_overhang=math.inf), 'state.ego.rear_overhang: not finite (inf)'),
            (bad_agent, 'state.agents[0].vx: not finite (inf)'),
            (request(agents=MAX_PERCEIVED_AGENTS + 1), '257 agents exceed the cap of 256'),
            (request(times=0.1 * np.arange(1, 66)), 'waypoint_times: 65 times exceed the cap'),
            (request(times=(1.0, 1.0)), 'strictly increase, got 1.0 then 1.0 at index 1'),
            (request(times=(0.0, 1.0)), 'waypoint_times: times must lie in (0, 8.0] s'),
            (request(times=(1.0, 9.0)), 'got [1.000, 9.000]'),
            (request(times=(1.0, math.nan)), 'waypoint_times: non-finite value nan at index 1'),
            (request(times=()), 'waypoint_times: expected shape')):
        answer = _call(executor, client, req)
        assert answer.status == LabelState.Response.STATUS_INVALID_REQUEST, message
        assert message in answer.message, (message, answer.message)

    # The message-side checks of TrackedObjects, before the core's (fields named as in the msg).
    objects = _tracked_objects(_objects(), 0)
    objects.objects[1].dimensions.x = -0.8
    with pytest.raises(ValueError, match=r'objects\[1\].dimensions.x: outside \(0, 50.0\] m'):
        perceived_agents(objects)
    objects = _tracked_objects(_objects(), 0)
    objects.objects[0].pose.pose.orientation.w = 2.0
    with pytest.raises(ValueError, match=r'objects\[0\].pose.pose.orientation: not a unit'):
        perceived_agents(objects)
    objects.header.frame_id = 'base_link'
    with pytest.raises(ValueError, match=r"header.frame_id: 'base_link', expected 'map'"):
        perceived_agents(objects)
    round_trip = perceived_agents(_tracked_objects(_objects(), 0))
    np.testing.assert_allclose(round_trip.velocity, _objects().velocity, atol=1e-12)
    np.testing.assert_allclose(round_trip.yaw, _objects().yaw, atol=1e-12)
    executor.shutdown()
    for node in (server, peer):
        node.destroy_node()
