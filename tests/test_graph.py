"""The closed-loop driving graph over ROS 2: simulator, student and controller nodes in lockstep
drive exactly as the in-process reference (closed_loop.drive with CameraStudentDriver), the
simulator steps only on the command of its current state, the controller refuses bad plans
with a safe command, and the student reloads its decoder from a topic (the decoder's bytes,
refused naming why when they do not fit)."""
import functools
import math

import numpy as np
import pytest
import torch

from helpers import interrupt_graph_while_driving, small_student, spin_until, torch_threads

pytestmark = pytest.mark.ros

SCENES = 'womd:test'
SCENE_INDEX = 1          # a held-out real scene whose ego drives ~90 m (8.7 m/s at the start)
# Both paths run the same deterministic arithmetic on the same numbers (float64 messages carry
# the state and the plan exactly), so the trajectories agree to round-off; measured: 0.0 m.
TOLERANCE_M = 1e-6


@pytest.fixture(autouse=True)
def _one_thread():
    with torch_threads(1):
        yield


_spin_until = functools.partial(spin_until, timeout_s=20.0)


def _stamp(step):
    from opted_common.ros.sync import time_from_ns
    return time_from_ns(step * 100_000_000)


def test_lockstep_graph_drives_exactly_like_the_in_process_driver(ros_context, checkpoint):
    from opted_sim.bank import pack_scenes
    from opted_sim.closed_loop import drive, evaluate
    from opted_control.mpc import ControlStatus
    from opted_sim.render.rasterizer import Rasterizer
    from opted_sim.scenes.sources import load_scene_set
    from opted_student.driver import CameraStudentDriver
    from opted_student.models import load_student
    from opted_trainer.ros.graph import DrivingGraph

    graph = DrivingGraph(checkpoint, SCENES, SCENE_INDEX, context=ros_context)
    try:
        recording = graph.run()
    finally:
        graph.close()
    scene = load_scene_set(SCENES)[SCENE_INDEX]
    bank = pack_scenes([scene])
    steps = int(bank.num_steps[0])
    assert graph.sim.bank.scene_ids == bank.scene_ids
    # The nodes really talked: every state reached the student, every command the simulator.
    assert recording.done and recording.steps == steps
    assert graph.sim.commands_applied == steps - 1
    assert graph.student.observations >= steps - 1
    assert graph.controller.counts[ControlStatus.OK] >= steps - 1
    assert len(recording.plans) >= steps - 1

    model, _ = load_student(checkpoint)
    reference = drive(bank, CameraStudentDriver(model, Rasterizer([scene])))
    ours = recording.driven(bank, graph.sim.sim.vehicle)
    travelled = np.linalg.norm(np.diff(reference.batch.ego_xy[0], axis=0), axis=1).sum()
    assert travelled > 50.0                       # a real drive, not a car standing still
    np.testing.assert_allclose(ours.batch.ego_xy, reference.batch.ego_xy, rtol=0,
                               atol=TOLERANCE_M)
    np.testing.assert_allclose(ours.batch.ego_yaw, reference.batch.ego_yaw, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(ours.batch.collision, reference.batch.collision)
    np.testing.assert_array_equal(ours.batch.offroad, reference.batch.offroad)
    assert evaluate(ours) == pytest.approx(evaluate(reference), abs=1e-9, nan_ok=True)


def test_sim_node_steps_only_on_the_command_for_its_current_state(ros_context):
    from opted_interfaces.msg import ControlCommand, EpisodeStatus, NavigationCommand
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import CameraInfo, Image
    from std_srvs.srv import Trigger

    from opted_sim.render.camera import CameraSpec, camera_info
    from opted_sim.ros.sim_node import SimNode
    from opted_common.ros.sync import LOCKSTEP_QOS, stamp_ns

    camera = CameraSpec(width_px=64, height_px=32)
    sim = SimNode(cameras=[camera], context=ros_context, parameter_overrides=[
        Parameter('scene_index', value=SCENE_INDEX), Parameter('autostart', value=False),
        Parameter('resend_s', value=0.0)])
    peer = Node('sim_peer', context=ros_context)
    got = {name: [] for name in ('image', 'info', 'status', 'command', 'clock')}
    for kind, topic, name in ((Image, '/sim/output/front/image', 'image'),
                              (CameraInfo, '/sim/output/front/camera_info', 'info'),
                              (EpisodeStatus, '/sim/output/episode_status', 'status'),
                              (NavigationCommand, '/sim/output/navigation_command', 'command'),
                              (Clock, '/clock', 'clock')):
        peer.create_subscription(kind, topic, got[name].append, LOCKSTEP_QOS)
    control = peer.create_publisher(ControlCommand, '/sim/input/control', LOCKSTEP_QOS)
    reset = peer.create_client(Trigger, '/sim/reset')
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(sim)
    executor.add_node(peer)
    try:
        assert reset.wait_for_service(timeout_sec=10.0)
        assert _spin_until(executor, lambda: sim.image_pubs[0].get_subscription_count() > 0
                           and sim.count_publishers('/sim/input/control') > 0)
        answer = reset.call_async(Trigger.Request())
        assert _spin_until(executor, lambda: answer.done() and got['status'])
        assert answer.result().success
        image, info, status = got['image'][0], got['info'][0], got['status'][0]
        assert (image.encoding, image.width, image.height) == ('rgb8', 64, 32)
        assert image.header.frame_id == info.header.frame_id == 'front_optical'
        np.testing.assert_allclose(info.k, camera_info(camera).k)
        frame = np.frombuffer(bytes(image.data), np.uint8).reshape(32, 64, 3)
        expected = sim.renderer.render(sim.bank, np.array([0]), np.array([0]),
                                       sim.sim.log_ego_state(np.array([0]), np.array([0])),
                                       [camera])[0, 0]
        np.testing.assert_array_equal(frame, expected)
        assert (status.step, status.done, stamp_ns(status.header.stamp)) == (0, False, 0)
        assert got['command'][0].command in (NavigationCommand.LEFT, NavigationCommand.STRAIGHT,
                                             NavigationCommand.RIGHT)
        assert stamp_ns(got['clock'][0].clock) == 0

        # A command for another state, or a non-finite one, does not move the simulator.
        for stamp, accel in ((_stamp(3), 0.0), (_stamp(0), math.nan)):
            control.publish(ControlCommand(header=_header(stamp), acceleration=accel))
        _spin_until(executor, lambda: len(got['status']) > 1, timeout_s=1.0)
        assert len(got['status']) == 1 and sim.commands_applied == 0
        control.publish(ControlCommand(header=_header(_stamp(0)), acceleration=1.0))
        assert _spin_until(executor, lambda: len(got['status']) == 2)
        status = got['status'][1]
        assert status.step == 1 and stamp_ns(status.header.stamp) == 100_000_000
        assert _spin_until(executor, lambda: len(got['clock']) == 2)
        assert stamp_ns(got['clock'][1].clock) == 100_000_000
        assert sim.sim.state.ego[0, 4] == pytest.approx(1.0)
    finally:
        executor.shutdown()
        sim.destroy_node()
        peer.destroy_node()


def _header(stamp, frame_id='base_link'):
    from std_msgs.msg import Header
    return Header(stamp=stamp, frame_id=frame_id)


def _vehicle_state(peer_pubs, stamp, speed=10.0, steer=0.1):
    from opted_common.ros.vehicle_topics import vehicle_messages
    from std_msgs.msg import Header
    ego = np.array([5.0, -3.0, 0.4, speed, 0.5, steer])
    for publisher, msg in zip(peer_pubs, vehicle_messages(Header(stamp=stamp, frame_id='map'),
                                                          ego, 2.85)):
        publisher.publish(msg)


def _plan(stamp, xy, frame_id='base_link'):
    from opted_interfaces.msg import Waypoint, WaypointPlan
    return WaypointPlan(header=_header(stamp, frame_id),
                        waypoints=[Waypoint(t=0.5 * (k + 1), x=float(x), y=float(y))
                                   for k, (x, y) in enumerate(xy)])


def test_controller_rejects_a_nan_plan_with_a_safe_braking_command(ros_context):
    from geometry_msgs.msg import AccelWithCovarianceStamped
    from nav_msgs.msg import Odometry
    from opted_interfaces.msg import ControlCommand, SteeringReport, WaypointPlan
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node

    from opted_control.ros.controller_node import ControllerNode
    from opted_common.ros.sync import LOCKSTEP_QOS, stamp_ns

    controller = ControllerNode(context=ros_context)
    peer = Node('controller_peer', context=ros_context)
    pubs = [peer.create_publisher(kind, f'/controller/input/{name}', LOCKSTEP_QOS)
            for kind, name in ((Odometry, 'odometry'), (AccelWithCovarianceStamped,
                                                        'acceleration'),
                               (SteeringReport, 'steering'))]
    plans = peer.create_publisher(WaypointPlan, '/controller/input/plan', LOCKSTEP_QOS)
    commands = []
    peer.create_subscription(ControlCommand, '/controller/output/control', commands.append,
                             LOCKSTEP_QOS)
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(controller)
    executor.add_node(peer)
    try:
        assert _spin_until(executor, lambda: all(p.get_subscription_count() for p in pubs)
                           and plans.get_subscription_count()
                           and controller.command_pub.get_subscription_count())
        cruise = [(10.0 * 0.5 * (k + 1), 0.0) for k in range(8)]
        bad = list(cruise)
        bad[3] = (math.nan, 0.0)
        # The plan may come before its state: it waits for the state at its stamp.
        plans.publish(_plan(_stamp(0), bad))
        _spin_until(executor, lambda: commands, timeout_s=0.5)
        assert not commands
        _vehicle_state(pubs, _stamp(0), steer=0.1)
        assert _spin_until(executor, lambda: commands)
        rejected = commands[0]
        assert rejected.status == ControlCommand.STATUS_REJECTED
        assert rejected.acceleration == controller.mpc.config.fallback_accel < 0.0
        assert rejected.steering_angle == pytest.approx(0.1)        # the wheel is kept
        assert stamp_ns(rejected.header.stamp) == 0

        _vehicle_state(pubs, _stamp(1))
        plans.publish(_plan(_stamp(1), cruise, frame_id='map'))
        assert _spin_until(executor, lambda: len(commands) == 2)
        assert commands[1].status == ControlCommand.STATUS_REJECTED

        _vehicle_state(pubs, _stamp(2))
        plans.publish(_plan(_stamp(2), cruise))
        assert _spin_until(executor, lambda: len(commands) == 3)
        ok = commands[2]
        assert ok.status == ControlCommand.STATUS_OK and math.isfinite(ok.acceleration)
        assert abs(ok.steering_angle) < 0.1      # a straight plan: the wheel comes back
    finally:
        executor.shutdown()
        controller.destroy_node()
        peer.destroy_node()


def test_student_node_plans_like_the_model_and_reloads_its_decoder(ros_context, checkpoint,
                                                                   capfd):
    from geometry_msgs.msg import AccelWithCovarianceStamped
    from nav_msgs.msg import Odometry
    from opted_interfaces.msg import DecoderWeights, NavigationCommand, WaypointPlan
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from sensor_msgs.msg import Image
    from std_msgs.msg import Header, String

    from opted_sim.ros.sim_node import image_message
    from opted_sim.render.camera import CameraSpec
    from opted_common.ros.sync import LATCHED_INPUT_QOS, LATCHED_QOS, LOCKSTEP_QOS
    from opted_common.ros.vehicle_topics import vehicle_messages
    from opted_student.models import (
        architecture_json, build_student, decoder_state_bytes, ltf_config,
        measurements_to_tensors, sha256_hex,
    )
    from opted_student.observation import CameraObservation
    from opted_student.ros.student_node import StudentNode

    other = small_student(seed=1)
    narrower = build_student(ltf_config(width=16, latent=32, hidden=32,
                                        camera=CameraSpec(width_px=64, height_px=32)))

    def weights(model, version, **fields):
        data = decoder_state_bytes(model)
        msg = DecoderWeights(version=version, student_config=architecture_json(model.config),
                             sha256=sha256_hex(data), data=data)
        for key, value in fields.items():
            setattr(msg, key, value)
        return msg

    student = StudentNode(context=ros_context, parameter_overrides=[
        Parameter('checkpoint', value=str(checkpoint))])
    peer = Node('student_peer', context=ros_context)
    image_pub = peer.create_publisher(Image, '/student/input/front/image', LOCKSTEP_QOS)
    odom_pub = peer.create_publisher(Odometry, '/student/input/odometry', LOCKSTEP_QOS)
    accel_pub = peer.create_publisher(AccelWithCovarianceStamped, '/student/input/acceleration',
                                      LOCKSTEP_QOS)
    command_pub = peer.create_publisher(NavigationCommand, '/student/input/navigation_command',
                                        LOCKSTEP_QOS)
    weights_pub = peer.create_publisher(DecoderWeights, '/student/input/decoder_weights',
                                        LATCHED_QOS)
    plans, loaded = [], []
    peer.create_subscription(WaypointPlan, '/student/output/plan', plans.append, LOCKSTEP_QOS)
    peer.create_subscription(String, '/student/output/decoder_weights_loaded', loaded.append,
                             LATCHED_INPUT_QOS)
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(student)
    executor.add_node(peer)
    frame = np.random.default_rng(0).integers(0, 256, (32, 64, 3), dtype=np.uint8)

    def observe(step, shape=(32, 64)):
        stamp = _stamp(step)
        odom, accel, _ = vehicle_messages(Header(stamp=stamp, frame_id='map'),
                                          np.array([0.0, 0.0, 0.0, 7.0, -0.5, 0.0]), 2.85)
        command_pub.publish(NavigationCommand(header=Header(stamp=stamp),
                                              command=NavigationCommand.LEFT))
        accel_pub.publish(accel)
        odom_pub.publish(odom)
        image_pub.publish(image_message(frame[:shape[0], :shape[1]], stamp, 'front_optical'))

    def expected(model):
        obs = CameraObservation(frame[None, None, None], np.array([7.0]), np.array([-0.5]),
                                np.array([0]))
        with torch.no_grad():
            return model.plan(model.encode(obs.frames), *measurements_to_tensors(obs)).double()[0]

    def xy(plan):
        return np.array([[w.x, w.y] for w in plan.waypoints])

    try:
        assert _spin_until(executor, lambda: all(p.get_subscription_count() for p in (
            image_pub, odom_pub, accel_pub, command_pub, weights_pub))
            and student.plan_pub.get_subscription_count())
        observe(0)
        assert _spin_until(executor, lambda: plans)
        assert plans[0].header.frame_id == 'base_link'
        assert [w.t for w in plans[0].waypoints] == pytest.approx(0.5 * np.arange(1, 9))
        np.testing.assert_array_equal(xy(plans[0]), expected(small_student()).numpy())

        # An image of the wrong size never reaches the model.
        observe(1, shape=(16, 64))
        _spin_until(executor, lambda: len(plans) > 1, timeout_s=0.5)
        assert len(plans) == 1

        # Refused, each naming why, and the student keeps its decoder: a payload whose sha256
        # is not the one sent, one of another architecture, and tensors of other shapes sent
        # as if for this student (latched, depth 1: one at a time).
        first = {k: v.clone() for k, v in student.model.state_dict().items()}
        good = weights(other, 7)
        bad = [weights(other, 4, sha256=sha256_hex(b'something else')),
               weights(narrower, 5),
               weights(narrower, 6, student_config=architecture_json(other.config))]
        for n, msg in enumerate(bad, 1):
            weights_pub.publish(msg)
            assert _spin_until(executor, lambda: student.decoder_refusals == n), n
        assert student.decoder_loads == 0 and not loaded
        assert all(torch.equal(v, first[k]) for k, v in student.model.state_dict().items())
        errors = capfd.readouterr().err
        for version, reason in ((4, 'sha256 mismatch'),
                                (5, 'a different student architecture: hidden 32 (this '
                                    'student: 64)'),
                                (6, 'tensor shapes differ: decoder.0.weight (32, 37)')):
            assert f'decoder weights version {version} (' in errors and reason in errors, \
                (version, errors)
        weights_pub.publish(good)
        assert _spin_until(executor, lambda: loaded)
        assert [m.data for m in loaded] == [good.sha256] and student.decoder_loads == 1
        assert student.decoder_version == 7
        observe(2)
        assert _spin_until(executor, lambda: len(plans) == 2)
        # The backbone stayed, the decoder is the other student's.
        mixed = small_student()
        mixed.decoder.load_state_dict(other.decoder.state_dict())
        np.testing.assert_allclose(xy(plans[1]), expected(mixed).numpy(), atol=1e-6)
        assert np.abs(xy(plans[1]) - xy(plans[0])).max() > 1e-3
    finally:
        executor.shutdown()
        student.destroy_node()
        peer.destroy_node()


def test_graph_command_runs_and_stops_cleanly_on_ctrl_c(checkpoint, tmp_path):
    """`opted graph` as a user runs it; Ctrl-C while it drives scores the part driven, exit 0."""
    import signal
    log = tmp_path / 'graph.log'
    code = interrupt_graph_while_driving(['--checkpoint', str(checkpoint), '--scene-index',
                                          str(SCENE_INDEX)], log, signal.SIGINT)
    assert code == 0, log.read_text()
    text = log.read_text()
    # the signal came while it drove (--realtime: 9 s of wall time): the part driven is reported
    assert 'Traceback' not in text, text
    assert 'driven over ROS (interrupted)' in text, text
