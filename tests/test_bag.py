"""MCAP capture and replay: `opted graph --bag` writes a rosbag2-layout MCAP bag that the
independent `mcap` reader and rosbags both read; `opted replay` rebuilds the episode from it alone
and reproduces the graph's metrics (and, with a teacher, its labels); a bag cut short replays up
to its last complete message with a warning; SIGTERM leaves a closed, readable bag. Also the
simulator's real-time mode and `opted bench graph`."""
import json
import os
import shutil
import signal
import sys
import time
import warnings
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from helpers import interrupt_graph_while_driving, small_student, torch_threads

from opted_common import json_io

pytestmark = pytest.mark.ros

SCENES = 'womd:test'
SCENE_INDEX = 1
STEPS = 20                           # the graph stops after step 20: 21 states
TEACHER = Path(__file__).resolve().parents[1] / 'checkpoints' / 'teacher-attention' / 'teacher.pt'


@pytest.fixture(scope='module')
def one_thread():
    with torch_threads(1):
        yield


@pytest.fixture(scope='module')
def checkpoint(tmp_path_factory):
    from opted_student.models import save_student
    path = tmp_path_factory.mktemp('student') / 'student.pt'
    save_student(path, small_student())
    return path


@pytest.fixture(scope='module')
def drive(checkpoint, tmp_path_factory, one_thread):
    """One short graph run recording a bag (with the teacher's label service where the
    shipped teacher exists): the bag, what the graph recorded, and the metrics it computed."""
    import rclpy

    from opted_sim.closed_loop import evaluate
    from opted_trainer.ros.graph import DrivingGraph
    bag = tmp_path_factory.mktemp('bags') / 'drive'
    context = rclpy.Context()
    rclpy.init(context=context)
    teacher = TEACHER if TEACHER.is_file() else None
    try:
        # No re-sends: on a fresh machine the first step compiles the rasterizer and can outlast
        # resend_s, and a re-sent step 0 would be recorded twice (correctly, but not what the
        # exact message counts below are about).
        from rclpy.parameter import Parameter
        graph = DrivingGraph(checkpoint, SCENES, SCENE_INDEX, teacher=teacher, context=context,
                             bag=bag, sim_parameters=[Parameter('resend_s', value=0.0)])
        try:
            recording = graph.run(STEPS)
            driven = recording.driven(graph.sim.bank, graph.sim.sim.vehicle,
                                      graph.sim.sim.config.warmup_steps)
            counts = dict(graph.bag.counts)
            answers = dict(graph.labels.answers) if graph.labels is not None else None
        finally:
            graph.close()
    finally:
        context.try_shutdown()
    return SimpleNamespace(bag=bag, recording=recording, scores=evaluate(driven),
                           counts=counts, answers=answers, scene_id=graph.sim.bank.scene_ids[0])


def _strict_read(path):
    """read_bag with any TruncatedBagWarning an error (a complete bag must not need it)."""
    from opted_trainer.bag import TruncatedBagWarning, read_bag
    with warnings.catch_warnings():
        warnings.simplefilter('error', TruncatedBagWarning)
        return read_bag(path)


def test_the_graph_recorded_every_state_of_its_run(drive):
    from opted_trainer.ros.recorder import DEFAULT_TOPICS
    assert drive.recording.steps == STEPS + 1
    assert set(drive.counts) == set(DEFAULT_TOPICS)
    # Every state's outputs, and the plan and command of every state (step 20's command is
    # sent too: the simulator ignores it because the run stops there).
    assert all(n == STEPS + 1 for n in drive.counts.values()), drive.counts
    assert sorted(p.name for p in drive.bag.iterdir()) == ['drive.mcap', 'metadata.yaml']


def test_bag_reads_back_with_the_independent_mcap_reader(drive):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from ruamel.yaml import YAML

    with open(drive.bag / 'drive.mcap', 'rb') as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == 'ros2'
        summary = reader.get_summary()
        assert {c.topic for c in summary.channels.values()} == set(drive.counts)
        for channel in summary.channels.values():
            schema = summary.schemas[channel.schema_id]
            assert schema.encoding == 'ros2msg' and schema.data
            assert channel.message_encoding == 'cdr'
            offered = YAML(typ='safe').load(channel.metadata['offered_qos_profiles'])
            assert len(offered) == 1, channel.topic               # one publisher per topic
            assert offered[0]['reliability'] == 1 and offered[0]['durability'] == 2   # as sent
        by_topic = {c.id: c.topic for c in summary.channels.values()}
        assert {by_topic[i]: n for i, n in summary.statistics.channel_message_counts.items()} \
            == drive.counts
        # The schemas are complete enough for another decoder: the ego poses come back exact.
        seen = {}
        for _, _, _, msg in reader.iter_decoded_messages(topics=['/sim/output/scene_state']):
            seen[msg.step] = np.array([msg.ego.x, msg.ego.y, msg.ego.yaw])
    assert sorted(seen) == list(range(STEPS + 1))
    for step, pose in seen.items():
        np.testing.assert_array_equal(pose, drive.recording.ego[step])

    info = YAML(typ='safe').load((drive.bag / 'metadata.yaml').read_text())
    info = info['rosbag2_bagfile_information']
    assert (info['version'], info['storage_identifier']) == (8, 'mcap')
    assert info['message_count'] == sum(drive.counts.values())
    assert info['custom_data']['opted.scenes'] == SCENES
    assert info['custom_data']['opted.scene_id'] == drive.scene_id
    share = Path(sys.prefix) / 'share'
    for entry in info['topics_with_message_count']:
        meta = entry['topic_metadata']
        assert meta['offered_qos_profiles']
        package, _, name = meta['type'].split('/')
        described = share / package / 'msg' / f'{name}.json'
        if described.is_file():          # the hash rosidl generated for the type
            hashes = json.loads(described.read_text())['type_hashes']
            assert meta['type_description_hash'] == hashes[0]['hash_string'], meta['type']


def test_bag_reads_back_with_rosbags(drive):
    from rosbags.highlevel import AnyReader
    with AnyReader([drive.bag]) as reader:
        assert {c.topic: c.msgcount for c in reader.connections} == drive.counts
        states = [reader.deserialize(raw, c.msgtype) for c, _, raw in
                  reader.messages(connections=[c for c in reader.connections
                                               if c.topic == '/sim/output/scene_state'])]
    assert [s.step for s in states] == list(range(STEPS + 1))
    assert all(s.scene_id == drive.scene_id for s in states)
    bag = _strict_read(drive.bag)
    assert bag.complete and len(bag.messages) == sum(drive.counts.values())


def test_replay_reproduces_the_metrics_the_graph_computed(drive, tmp_path, capsys):
    import cv2

    from opted_sim import metrics
    from opted_trainer import replay
    from opted_trainer.bag import TruncatedBagWarning
    with warnings.catch_warnings():
        warnings.simplefilter('error', TruncatedBagWarning)
        result = replay.replay(drive.bag, tmp_path / 'out')
    assert result.bag.complete and not result.warnings
    assert result.recording.steps == STEPS + 1
    assert set(result.metrics) == set(drive.scores)
    assert result.metrics == pytest.approx(drive.scores, abs=1e-9, nan_ok=True)
    np.testing.assert_array_equal(result.recording.rear_axle(), drive.recording.rear_axle())
    png = cv2.imread(str(result.files['summary']))
    assert png is not None and png.shape[0] > 200 and png.shape[1] > 200
    video = cv2.VideoCapture(str(result.files['video']))
    assert int(video.get(cv2.CAP_PROP_FRAME_COUNT)) == STEPS + 1
    video.release()
    saved = json_io.read_json(result.files['metrics'])
    assert saved['metrics'] == pytest.approx(drive.scores, abs=1e-9, nan_ok=True)

    # The command prints the graph's table, digit for digit.
    assert replay.main([str(drive.bag), '--out', str(tmp_path / 'cli'), '--no-video']) == 0
    table = metrics.markdown_table({'student': {
        k: {'mean': v} for k, v in drive.scores.items() if isinstance(v, (int, float))}})
    printed = capsys.readouterr().out
    assert table in printed and f'{STEPS + 1} states ({STEPS} steps) replayed' in printed
    assert not (tmp_path / 'cli' / 'bev.mp4').exists()


@pytest.mark.skipif(not TEACHER.is_file(), reason='no shipped teacher checkpoint')
def test_replay_relabels_the_states_as_the_graphs_label_service(drive):
    from opted_interfaces.srv import LabelState

    from opted_trainer import replay
    result = replay.replay(drive.bag, relabel=TEACHER, video=False)
    ok = {s: a for s, a in drive.answers.items()
          if a.status == LabelState.Response.STATUS_OK}
    relabel = result.relabel
    assert relabel['labelled'] == len(ok) == STEPS + 1      # all 21 states: > 4 s of log left
    for step, answer in ok.items():
        label = np.array([[w.x, w.y] for w in answer.plan.waypoints])
        expected = np.linalg.norm(drive.recording.plans[step] - label, axis=1).mean()
        # The same Lambda on the same state: the same label.
        assert relabel['per_step_m'][step] == pytest.approx(expected, abs=1e-9)
    assert relabel['mean_label_displacement_m'] > 0.0


def _truncated_copy(src: Path, dst: Path, keep: float) -> Path:
    shutil.copytree(src, dst)
    mcap = dst / f'{src.name}.mcap'
    os.truncate(mcap, int(mcap.stat().st_size * keep))
    return dst


def test_a_truncated_bag_replays_up_to_its_last_complete_message(drive, tmp_path):
    from opted_sim.bank import pack_scenes
    from opted_sim.closed_loop import evaluate
    from opted_sim.scenes.sources import load_scene_set
    from opted_sim.simulator import SimConfig
    from opted_trainer import replay
    from opted_trainer.bag import TruncatedBagWarning
    from opted_trainer.episode import Recording

    full = _strict_read(drive.bag)
    cut = _truncated_copy(drive.bag, tmp_path / 'drive', 0.6)
    with pytest.warns(TruncatedBagWarning, match='last complete'):
        result = replay.replay(cut, tmp_path / 'out')
    bag = result.bag
    assert not bag.complete
    assert 0 < len(bag.messages) < len(full.messages)
    # Exactly the first messages of the bag, nothing garbled.
    for got, want in zip(bag.messages, full.messages):
        assert (got.topic, got.log_time_ns) == (want.topic, want.log_time_ns)
    assert bag.custom_data['opted.scenes'] == SCENES               # metadata.yaml was kept
    n = result.recording.steps
    assert 0 < n < STEPS + 1
    # Its metrics are those of the episode's first n states.
    prefix = Recording()
    for m in full.messages:
        if m.msgtype.endswith('SceneState') and m.msg.step < n:
            prefix.add_scene_state(m.msg)
        elif m.msgtype.endswith('EpisodeStatus') and m.msg.step < n:
            prefix.add_episode_status(m.msg)
    assert prefix.steps == n
    bank = pack_scenes([s for s in load_scene_set(SCENES) if s.scene_id == drive.scene_id])
    try:
        expected = evaluate(prefix.driven(bank, SimConfig().vehicle))
    except ValueError:
        assert result.metrics is None and result.not_scored
    else:
        assert result.metrics == pytest.approx(expected, abs=1e-9, nan_ok=True)

    # Without metadata.yaml (a recorder killed before it could close): the same messages.
    (cut / 'metadata.yaml').unlink()
    with pytest.warns(TruncatedBagWarning):
        again = replay.replay(cut, scenes=SCENES, video=False)
    assert len(again.bag.messages) == len(bag.messages)


def test_a_chunk_cut_short_gives_its_complete_messages(tmp_path):
    """Bags of other writers hold many messages per chunk: the tolerant reader keeps the
    complete ones of a chunk cut short."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    from opted_trainer.bag import TruncatedBagWarning, read_bag, typestore
    store = typestore()
    Clock = store.types['rosgraph_msgs/msg/Clock']
    Time = store.types['builtin_interfaces/msg/Time']
    path = tmp_path / 'one_chunk'
    with Writer(path, version=8, storage_plugin=StoragePlugin.MCAP) as writer:
        connection = writer.add_connection('/clock', 'rosgraph_msgs/msg/Clock', typestore=store)
        for k in range(50):
            writer.write(connection, 1000 + k, store.serialize_cdr(
                Clock(clock=Time(sec=k, nanosec=0)), 'rosgraph_msgs/msg/Clock'))
    whole = read_bag(path)
    assert [m.msg.clock.sec for m in whole.messages] == list(range(50))
    mcap = path / 'one_chunk.mcap'
    size = mcap.stat().st_size
    os.truncate(mcap, size // 2)
    with pytest.warns(TruncatedBagWarning):
        bag = read_bag(path)
    secs = [m.msg.clock.sec for m in bag.messages]
    assert 0 < len(secs) < 50 and secs == list(range(len(secs)))
    assert any('inside a record' in w for w in bag.warnings)


def test_sigterm_to_the_graph_leaves_a_readable_bag(checkpoint, tmp_path):
    from mcap.reader import make_reader
    bag = tmp_path / 'killed'
    log = tmp_path / 'graph.log'
    code = interrupt_graph_while_driving(['--checkpoint', str(checkpoint), '--scene-index',
                                          str(SCENE_INDEX), '--bag', str(bag)], log,
                                         signal.SIGTERM)
    assert code == 0, log.read_text()
    text = log.read_text()
    assert 'Traceback' not in text, text
    assert 'bag closed' in text and 'driven over ROS (interrupted)' in text, text
    read = _strict_read(bag)                          # summary and metadata.yaml were written
    assert read.complete and read.of('/sim/output/scene_state')
    with open(bag / 'killed.mcap', 'rb') as stream:
        summary = make_reader(stream).get_summary()
    assert summary.statistics.message_count == len(read.messages)


def test_sim_node_realtime_mode_steps_on_the_wall_clock_and_counts_missed_commands(
        ros_context):
    from opted_interfaces.msg import ControlCommand, EpisodeStatus
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from std_msgs.msg import Header

    from opted_sim.render.camera import CameraSpec
    from opted_sim.ros.sim_node import SimNode
    from opted_common.ros.sync import LOCKSTEP_QOS

    sim = SimNode(cameras=[CameraSpec(width_px=64, height_px=32)], context=ros_context,
                  parameter_overrides=[Parameter('scene_index', value=SCENE_INDEX),
                                       Parameter('autostart', value=False),
                                       Parameter('mode', value='realtime')])
    peer = Node('realtime_peer', context=ros_context)
    answer = {'on': False}
    control = peer.create_publisher(ControlCommand, '/sim/input/control', LOCKSTEP_QOS)

    def on_status(msg):
        if answer['on'] and not msg.done:
            control.publish(ControlCommand(header=Header(stamp=msg.header.stamp),
                                           acceleration=1.0))
    peer.create_subscription(EpisodeStatus, '/sim/output/episode_status', on_status,
                             LOCKSTEP_QOS)
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(sim)
    executor.add_node(peer)

    def spin_for(seconds):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            executor.spin_once(timeout_sec=0.01)
    try:
        deadline = time.monotonic() + 20.0
        while (sim.status_pub.get_subscription_count() < 1
               or sim.control_sub.get_publisher_count() < 1) and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.02)
        sim.start_episode()
        spin_for(0.45)                           # nobody answers: it steps anyway, all missed
        assert sim.commands_applied >= 3
        assert sim.missed_steps == sim.commands_applied
        assert sim.sim.state.t[0] == sim.commands_applied
        speed = float(sim.sim.state.ego[0, 3])
        answer['on'] = True
        before_steps, before_missed = sim.commands_applied, sim.missed_steps
        spin_for(0.55)
        assert sim.commands_applied - before_steps >= 4
        # Only the step that was already waiting when the peer woke up can miss its command.
        assert sim.missed_steps - before_missed <= 1
        assert float(sim.sim.state.ego[0, 3]) > speed            # its 1 m/s^2 was applied
    finally:
        executor.shutdown()
        sim.destroy_node()
        peer.destroy_node()


def test_bench_graph_prints_its_figures_as_one_json_line(checkpoint, capsys, one_thread):
    from opted_trainer.ros import bench as bench_graph
    assert bench_graph.main(['--checkpoint', str(checkpoint), '--steps', '5',
                             '--realtime-s', '1']) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    report = json.loads(lines[-1])
    hops = report['hop_latency_ms']
    assert set(hops) == {'image_to_plan', 'plan_to_command', 'command_to_next_step', 'step'}
    # every hop measured on each of the 5 steps followed by another, one sample of times each
    assert all(h['n'] == 5 for h in hops.values())
    assert all(0 <= h['p50'] <= h['p95'] <= h['max'] and h['mean'] <= h['max']
               for h in hops.values())
    # a step is the time from its state to the next: the rate is its inverse, and it holds the
    # three hops after the image (the render before them is the rest)
    assert report['lockstep_hz'] * hops['step']['mean'] == pytest.approx(1000.0, rel=1e-9)
    assert hops['image_to_plan']['mean'] + hops['plan_to_command']['mean'] + \
        hops['command_to_next_step']['mean'] <= hops['step']['mean'] * (1 + 1e-9)
    # 1 s at 10 Hz wall time: 10 commands applied; how many missed their deadline depends on
    # the machine, at most all of them
    assert report['realtime_steps'] == 10 and isinstance(report['realtime_missed'], int)
    assert 0 <= report['realtime_missed'] <= report['realtime_steps']
