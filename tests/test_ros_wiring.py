"""ROS wiring: real nodes exchange the project's custom messages and call its custom service."""
import math
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from helpers import spin_until

pytestmark = pytest.mark.ros

ROOT = Path(__file__).resolve().parents[1]
TIMES = [0.5 * (k + 1) for k in range(8)]


def _call(executor, client, request):
    future = client.call_async(request)
    assert spin_until(executor, future.done)
    return future.result()


def _scene_state(speed=12.0, acceleration=0.0):
    from opted_interfaces.msg import AgentState, SceneState
    msg = SceneState(scene_id='wiring#0', step=11)
    msg.header.frame_id = 'map'
    msg.header.stamp.sec = 1
    msg.header.stamp.nanosec = 100_000_000
    msg.ego.x, msg.ego.y, msg.ego.yaw = 3.0, -2.0, 0.25
    msg.ego.speed, msg.ego.acceleration = speed, acceleration
    msg.agents = [AgentState(id=7, type=AgentState.TYPE_PEDESTRIAN, valid=True, x=10.0, y=1.5,
                             yaw=math.pi / 2, vx=0.0, vy=1.2, length=0.8, width=0.8, height=1.8)]
    return msg


def test_scene_state_and_label_service_in_process(ros_context):
    from opted_interfaces.msg import SceneState
    from opted_interfaces.srv import LabelState
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node

    from opted_teacher.ros.label_server import LabelServer

    server = LabelServer(context=ros_context)
    peer = Node('wiring_peer', context=ros_context)
    received = []
    peer.create_subscription(SceneState, '/wiring/scene_state', received.append, 10)
    publisher = peer.create_publisher(SceneState, '/wiring/scene_state', 10)
    client = peer.create_client(LabelState, '/teacher/label_state')
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(server)
    executor.add_node(peer)
    assert client.wait_for_service(timeout_sec=10.0)

    state = _scene_state()
    assert spin_until(executor, lambda: publisher.get_subscription_count() > 0)
    publisher.publish(state)
    assert spin_until(executor, lambda: received)
    got = received[0]
    assert (got.scene_id, got.step, got.header.frame_id) == ('wiring#0', 11, 'map')
    assert (got.ego.x, got.ego.yaw, got.ego.speed) == (3.0, 0.25, 12.0)
    assert len(got.agents) == 1 and got.agents[0].id == 7
    assert got.agents[0].type == got.agents[0].TYPE_PEDESTRIAN and got.agents[0].vy == pytest.approx(1.2)

    ok = _call(executor, client, LabelState.Request(state=got, waypoint_times=TIMES))
    assert ok.status == LabelState.Response.STATUS_OK, ok.message
    assert ok.plan.header.frame_id == 'base_link'
    assert (ok.plan.header.stamp.sec, ok.plan.header.stamp.nanosec) == (1, 100_000_000)
    assert [w.t for w in ok.plan.waypoints] == TIMES
    assert [w.x for w in ok.plan.waypoints] == pytest.approx([12.0 * t for t in TIMES])
    assert ok.action.acceleration_std > 0.0

    bad_times = _call(executor, client, LabelState.Request(state=got, waypoint_times=[1.0, 0.5]))
    assert bad_times.status == LabelState.Response.STATUS_INVALID_REQUEST
    assert 'strictly increase' in bad_times.message and not bad_times.plan.waypoints

    got.ego.speed = float('nan')
    bad_state = _call(executor, client, LabelState.Request(state=got, waypoint_times=TIMES))
    assert bad_state.status == LabelState.Response.STATUS_INVALID_REQUEST
    assert 'state.ego.speed' in bad_state.message

    executor.shutdown()
    server.destroy_node()
    peer.destroy_node()


def test_label_server_entry_point_answers_across_processes(ros_context, tmp_path):
    """The installed console script runs as its own process and serves the test process."""
    from opted_interfaces.srv import LabelState
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node

    script = Path(sys.prefix) / 'lib' / 'opted_teacher' / 'label_server'
    assert script.is_file(), f'entry point not installed at {script}'
    # The node's output goes to a file, not a pipe: a pipe nobody drains can block the node.
    log = tmp_path / 'label_server.log'
    with open(log, 'wb') as out:
        proc = subprocess.Popen([str(script), '--ros-args', '-p', 'max_horizon_s:=3.0'],
                                env=dict(os.environ), stdout=out, stderr=subprocess.STDOUT)
    try:
        node = Node('wiring_remote_client', context=ros_context)
        client = node.create_client(LabelState, '/teacher/label_state')
        if not client.wait_for_service(timeout_sec=30.0):
            pytest.fail('label_server process did not come up: ' + log.read_text())
        executor = SingleThreadedExecutor(context=ros_context)
        executor.add_node(node)
        future = client.call_async(LabelState.Request(state=_scene_state(5.0, -1.0),
                                                      waypoint_times=[1.0, 2.0, 3.0]))
        assert spin_until(executor, future.done, 20.0)
        answer = future.result()
        assert answer.status == LabelState.Response.STATUS_OK, answer.message
        assert [w.x for w in answer.plan.waypoints] == pytest.approx([4.5, 8.0, 10.5])
        # The ROS parameter reached the core: 4 s exceeds the 3 s horizon set on the command line.
        future = client.call_async(LabelState.Request(state=_scene_state(), waypoint_times=[4.0]))
        assert spin_until(executor, future.done, 20.0)
        assert future.result().status == LabelState.Response.STATUS_INVALID_REQUEST
        executor.shutdown()
        node.destroy_node()
        # Stopped the way `ros2 launch` stops it: SIGINT, then SIGTERM if the process is still
        # there (launch escalates after a timeout); either is a clean exit, not a traceback. (One
        # CI run of the whole suite on a loaded 2-core machine saw the process outlive 60 s of
        # SIGINT; it did not recur in 11 runs of this test alone, 3 of its file and 1 of the
        # suite; the cause is not known.)
        for sig in (signal.SIGINT, signal.SIGTERM):
            proc.send_signal(sig)
            try:
                code = proc.wait(timeout=30)
                break
            except subprocess.TimeoutExpired:
                continue
        else:
            pytest.fail('label_server outlived 30 s of SIGINT and 30 s of SIGTERM: '
                        + log.read_text())
        assert code == 0, f'exit status {code} after {sig.name}: ' + log.read_text()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_lambda_label_service_on_a_log_replay_source(ros_context):
    """The demo graph's nodes: scene source -> SceneState -> LabelState served by Lambda."""
    import numpy as np
    from hand_scenes import scene_with
    from opted_interfaces.msg import SceneState
    from opted_interfaces.srv import LabelState
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node

    from opted_sim.bank import pack_scenes
    from opted_sim.ros.log_replay_source import LogReplaySource
    from opted_sim.simulator import SimConfig, Simulator
    from opted_teacher.lambda_labeller import Lambda, LogReplayTeacher, TeacherLabeller
    from opted_teacher.ros.label_server import LabelServer

    bank = pack_scenes([scene_with([(30.0, 3.5, 0.0, 4.0, 2.0)])])
    config = SimConfig(max_agents=4, max_roads=8)
    labeller = TeacherLabeller(Lambda(Simulator(bank, 1, config), LogReplayTeacher(), 40))
    source = LogReplaySource(Simulator(bank, 1, config), scene=0, context=ros_context)
    server = LabelServer(labeller, context=ros_context)
    peer = Node('wiring_student', context=ros_context)
    states = []
    peer.create_subscription(SceneState, '/scene_source/output/scene_state', states.append, 10)
    client = peer.create_client(LabelState, '/teacher/label_state')
    executor = SingleThreadedExecutor(context=ros_context)
    for node in (source, server, peer):
        executor.add_node(node)
    assert client.wait_for_service(timeout_sec=10.0)
    assert spin_until(executor, lambda: source.state_pub.get_subscription_count() > 0)
    source.publish_step(20)
    assert spin_until(executor, lambda: states)
    msg = states[0]
    assert msg.scene_id == 'hand#0' and msg.step == 20 and len(msg.agents) == 1
    assert msg.agents[0].valid and msg.agents[0].y == pytest.approx(3.5)
    assert msg.header.stamp.sec == 2 and msg.ego.speed == pytest.approx(10.0)

    answer = _call(executor, client, LabelState.Request(state=msg, waypoint_times=TIMES))
    assert answer.status == LabelState.Response.STATUS_OK, answer.message
    # The log drives straight on at 10 m/s: the label is 10 t ahead in base_link.
    np.testing.assert_allclose([w.x for w in answer.plan.waypoints], [10.0 * t for t in TIMES],
                               atol=0.05)
    np.testing.assert_allclose([w.y for w in answer.plan.waypoints], 0.0, atol=0.05)
    msg.scene_id = 'elsewhere#1'
    unknown = _call(executor, client, LabelState.Request(state=msg, waypoint_times=TIMES))
    assert unknown.status == LabelState.Response.STATUS_UNKNOWN_SCENE
    assert 'elsewhere#1' in unknown.message
    msg.scene_id, msg.step = 'hand#0', 80            # only 1 s of log left for a 4 s plan
    late = _call(executor, client, LabelState.Request(state=msg, waypoint_times=TIMES))
    assert late.status == LabelState.Response.STATUS_INVALID_REQUEST
    assert 'log ends' in late.message

    # The batch service: each state gets what the one-state service answers it, in one call.
    import copy
    from opted_interfaces.srv import LabelStates
    batch_client = peer.create_client(LabelStates, '/teacher/label_states')
    assert batch_client.wait_for_service(timeout_sec=10.0)
    good, unknown_state, late_state, nan_state = (copy.deepcopy(msg) for _ in range(4))
    good.step, late_state.step = 20, 80
    unknown_state.scene_id, unknown_state.step = 'elsewhere#1', 20
    nan_state.step, nan_state.ego.yaw = 20, float('nan')
    shifted = copy.deepcopy(good)
    shifted.step, shifted.ego.x = 30, shifted.ego.x + 1.0
    batch = [good, unknown_state, late_state, nan_state, shifted]
    several = _call(executor, batch_client, LabelStates.Request(states=batch, waypoint_times=TIMES))
    assert several.status == LabelStates.Response.STATUS_OK and len(several.labels) == 5
    for state, label in zip(batch, several.labels):
        single = _call(executor, client, LabelState.Request(state=state, waypoint_times=TIMES))
        assert (label.status, label.message) == (single.status, single.message)
        np.testing.assert_allclose([(w.t, w.x, w.y) for w in label.plan.waypoints],
                                   [(w.t, w.x, w.y) for w in single.plan.waypoints], atol=1e-9)
        assert list(label.valid) == list(single.valid)
    assert [label.status for label in several.labels] == [
        0, LabelState.Response.STATUS_UNKNOWN_SCENE, LabelState.Response.STATUS_INVALID_REQUEST,
        LabelState.Response.STATUS_INVALID_REQUEST, 0]
    assert 'state.ego.yaw' in several.labels[3].message
    partial = _call(executor, batch_client, LabelStates.Request(
        states=[late_state], waypoint_times=TIMES, allow_partial=True)).labels[0]
    assert partial.status == 0 and not all(partial.valid) and any(partial.valid)
    refused = _call(executor, batch_client, LabelStates.Request(states=batch,
                                                                waypoint_times=[1.0, 0.5]))
    assert refused.status == LabelStates.Response.STATUS_INVALID_REQUEST and not refused.labels
    assert 'strictly increase' in refused.message
    executor.shutdown()
    for node in (source, server, peer):
        node.destroy_node()


def test_discovery_stays_on_this_host_unless_asked_and_bad_settings_are_named():
    import rclpy
    from opted_common.ros import network
    from opted_common.ros.network import NetworkConfig
    # Nothing exported: local host, no peers, domain 0.
    env = {}
    assert network.apply(NetworkConfig(), env) == {
        'discovery': 'LOCALHOST', 'static_peers': '', 'domain_id': 0}
    assert env == {'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST'}
    # What the user exported is respected; an explicit flag wins over it.
    env = {'ROS_AUTOMATIC_DISCOVERY_RANGE': 'subnet', 'ROS_DOMAIN_ID': '17',
           'ROS_STATIC_PEERS': 'robot1'}
    assert network.resolve(NetworkConfig(), env) == {
        'discovery': 'SUBNET', 'static_peers': 'robot1', 'domain_id': 17}
    assert network.apply(NetworkConfig(discovery='localhost', static_peers='', domain_id=3),
                         env)['discovery'] == 'LOCALHOST'
    assert env['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST' and 'ROS_STATIC_PEERS' not in env
    for bad, match in ((dict(discovery='internet'), "discovery: 'internet'"),
                       (dict(domain_id=233), 'domain_id: 233'),
                       (dict(static_peers='a b'), 'static_peers')):
        with pytest.raises(ValueError, match=match):
            NetworkConfig(**bad)
    for env, match in (({'ROS_DOMAIN_ID': 'seven'}, "ROS_DOMAIN_ID: 'seven'"),
                       ({'ROS_DOMAIN_ID': '300'}, 'ROS_DOMAIN_ID: 300'),
                       ({'ROS_AUTOMATIC_DISCOVERY_RANGE': 'WIDE'}, 'ROS_AUTOMATIC_DISCOVERY')):
        with pytest.raises(ValueError, match=match):
            network.resolve(NetworkConfig(), env)
    # The domain id reaches the context.
    context = rclpy.Context()
    saved = dict(os.environ)
    try:
        settings = network.init(NetworkConfig(domain_id=42), context=context)
        assert context.get_domain_id() == 42 and settings['domain_id'] == 42
    finally:
        context.try_shutdown()
        os.environ.clear()
        os.environ.update(saved)
