"""OPTED fine-tuning through the ROS graph: the trainer node pairs every visited state with its
label (the teacher's LabelState service for opted, the logged continuation for bc / road), fills
the core's RolloutBuffer with exactly what the in-process `opted.collect` collects, updates the
decoder between episodes and the student node drives on with the published weights; a teacher
stopped mid-episode costs no pair; evaluation mode learns nothing; `opted graph --train`."""
import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

from helpers import log_replay_labeller, small_student, torch_threads, two_hand_scenes

from opted_common import json_io

pytestmark = pytest.mark.ros

STEPS = 31                 # hand scenes of 3 s: 30 states to label and the last (done) one
CONFIG = dict(scenes_per_iteration=1, updates_per_iteration=60, batch=64, lr=3e-3)


@pytest.fixture(autouse=True)
def _one_thread():
    with torch_threads(1):
        yield


def _scenes():
    return two_hand_scenes('trainer', STEPS)


def _graph(checkpoint, scenes, context, method='opted', run_dir=None, **parameters):
    from rclpy.parameter import Parameter

    from opted_trainer.opted import OptedConfig
    from opted_trainer.ros.graph import DrivingGraph
    config = OptedConfig(method=method, **CONFIG)
    return DrivingGraph(checkpoint, scenes, 0, log_replay_labeller(scenes) if method == 'opted' else None,
                        context=context, trainer=config, run_dir=run_dir,
                        trainer_parameters=[Parameter(k, value=v) for k, v in parameters.items()])


def _decoder(model):
    return {k: v.detach().clone() for k, v in model.state_dict().items()
            if not k.startswith('backbone.')}


def _collected(checkpoint, scene, method, **overrides):
    """What the in-process core collects on one scene with the untrained student."""
    from opted_sim.bank import pack_scenes
    from opted_sim.render.rasterizer import Rasterizer
    from opted_sim.simulator import Simulator
    from opted_student.driver import CameraStudentDriver
    from opted_student.models import load_student
    from opted_teacher.lambda_labeller import Lambda, LogReplayTeacher
    from opted_trainer.opted import OptedConfig, collect
    model, _ = load_student(checkpoint)
    bank = pack_scenes([scene])
    labeller = Lambda(Simulator(bank, 1), LogReplayTeacher(), 40)
    rollouts, stats = collect(CameraStudentDriver(model, Rasterizer([scene])), labeller, bank,
                              np.array([0]), OptedConfig(method=method, **CONFIG, **overrides))
    return rollouts[0], stats


def _assert_same_rollout(ours, reference):
    assert set(ours) == set(reference)
    for key in ('latent', 'speed', 'accel', 'command', 'valid'):
        assert torch.equal(ours[key], reference[key]), key
    # float64 labels in both, stored as float32: the same numbers
    torch.testing.assert_close(ours['target'], reference['target'], rtol=0, atol=1e-6)


def test_opted_through_the_graph_pairs_every_state_learns_and_the_student_reloads(
        ros_context, checkpoint, tmp_path):
    from opted_student.models import load_student
    from opted_trainer.opted import buffer_loss
    scenes = _scenes()
    run = tmp_path / 'run'
    graph = _graph(checkpoint, scenes, ros_context, run_dir=run)
    trainer, student = graph.trainer, graph.student
    initial = _decoder(student.model)
    backbone = {k: v.clone() for k, v in student.model.state_dict().items()
                if k.startswith('backbone.')}
    try:
        started = time.perf_counter()
        first = graph.drive(0, 'train')
        first_s = time.perf_counter() - started
        after_first = _decoder(student.model)
        trainer_first = _decoder(trainer.model)
        second = graph.drive(1, 'train')
    finally:
        graph.close()
    print(f'one 31-state OPTED episode through the graph (labels, update, reload): {first_s:.2f} s')

    # One pair per visited state: every state but the last (done) one, in both episodes.
    assert first.done and second.done and first.steps == second.steps == STEPS
    assert len(trainer.buffer) == 2
    assert [len(r['latent']) for r in trainer.buffer.rollouts] == [STEPS - 1, STEPS - 1]
    assert trainer.buffer.states == 2 * (STEPS - 1)
    assert [h['unlabelled'] for h in trainer.history] == [0, 0]
    # ... and exactly the pairs the in-process core collects on the same scene (same student,
    # same teacher): the student's latent and measurements with the teacher's label at that state.
    reference, _ = _collected(checkpoint, scenes[0], 'opted')
    _assert_same_rollout(trainer.buffer.rollouts[0], reference)
    # near the log's end the teacher cannot reach the late waypoints: partial labels, as in process
    assert not trainer.buffer.rollouts[0]['valid'][-1].all()

    # The update lowered the decoder's loss on the buffer (the trainer measured it around the
    # update; recomputed here for the last one against the untrained decoder).
    h = trainer.history[0]
    assert h['iteration'] == 1 and h['buffer_loss_after'] < 0.5 * h['buffer_loss_before'], h
    untrained = small_student()
    assert buffer_loss(trainer.model, trainer.buffer, trainer.config) < \
        0.5 * buffer_loss(untrained, trainer.buffer, trainer.config)

    # The student really loaded each published decoder, and only the decoder.
    assert trainer.weights_published == trainer.weights_loaded == student.decoder_loads == 2
    for key, value in after_first.items():
        torch.testing.assert_close(value, trainer_first[key], rtol=0, atol=0)
    assert any(not torch.equal(after_first[k], initial[k]) for k in initial)
    final = _decoder(student.model)
    assert all(torch.equal(final[k], v) for k, v in _decoder(trainer.model).items())
    assert all(torch.equal(student.model.state_dict()[k], v) for k, v in backbone.items())
    # The run folder holds the published weights and a log row per episode.
    saved, payload = load_student(run / 'student.pt')
    assert all(torch.equal(_decoder(saved)[k], v) for k, v in final.items())
    assert payload['method'] == 'opted' and payload['episodes'] == 2
    rows = (run / 'log.csv').read_text().splitlines()
    assert len(rows) == 3 and rows[0].startswith('episode,mode,scene_id,states')


def test_with_the_shipped_teacher_and_student_a_real_episode_collects_what_the_core_does(
        ros_context, tmp_path):
    """The hand-scene tests use a log-replay teacher that ignores its observation; here the
    shipped attention teacher labels a real WOMD ego-episode through the label service (its
    observation rebuilt from the SceneState message, labels batched over time steps) and the
    shipped LTF student drives it: the buffer holds what the in-process core collects with the
    same checkpoints (one scene, so the same network batch sizes in the student)."""
    from pathlib import Path

    from opted_sim.scenes.womd import load_womd_file
    from opted_trainer.opted import OptedConfig
    from opted_trainer.ros.graph import DEFAULT_TEACHER, DrivingGraph
    root = Path(__file__).resolve().parents[1]
    student = root / 'checkpoints' / 'student-ltf' / 'student.pt'
    scene = load_womd_file(root / 'data' / 'womd' / 'tfrecord-00000-of-01000_4.json.gz')[0]
    config = OptedConfig(method='opted')
    graph = DrivingGraph(student, [scene], 0, DEFAULT_TEACHER, context=ros_context,
                         trainer=config, run_dir=tmp_path / 'run')
    try:
        recording = graph.drive(0, 'train')
    finally:
        graph.close()
    assert recording.done and graph.trainer.history[0]['unlabelled'] == 0

    from opted_sim.bank import pack_scenes
    from opted_sim.render.rasterizer import Rasterizer
    from opted_student.driver import CameraStudentDriver
    from opted_student.models import load_student
    from opted_teacher.lambda_labeller import lambda_from_checkpoint
    from opted_trainer.opted import collect
    model, _ = load_student(student)
    bank = pack_scenes([scene])
    rollouts, _ = collect(CameraStudentDriver(model, Rasterizer([scene])),
                          lambda_from_checkpoint(DEFAULT_TEACHER, bank, config.label_horizon_steps),
                          bank, np.array([0]), config)
    ours, reference = graph.trainer.buffer.rollouts[0], rollouts[0]
    assert len(ours['latent']) == len(reference['latent']) == recording.steps - 1
    for key in ('latent', 'speed', 'accel', 'command', 'valid'):
        assert torch.equal(ours[key], reference[key]), key
    # the teacher's network on 128 states at once vs one: float32 rounding through 40 steps
    torch.testing.assert_close(ours['target'], reference['target'], rtol=0, atol=1e-3)
    assert float(reference['target'].abs().max()) > 10.0          # the car really moves


@pytest.mark.parametrize('method', ['bc', 'road'])
def test_baselines_through_the_graph_collect_what_the_core_collects(ros_context, checkpoint,
                                                                    tmp_path, method):
    """bc drives the logged states (the simulator follows its log), road executes its recovery
    plans (the controller tracks the trainer's plan): the buffer equals opted.collect's."""
    scenes = _scenes()
    graph = _graph(checkpoint, scenes, ros_context, method=method, run_dir=tmp_path / 'run',
                   **{'opted.road_threshold_m': 0.5})
    try:
        recording = graph.drive(0, 'train')
    finally:
        graph.close()
    reference, stats = _collected(checkpoint, scenes[0], method, road_threshold_m=0.5)
    if method == 'road':
        assert stats['recovering_fraction'] > 0.0          # recoveries were executed
    assert recording.steps == STEPS
    _assert_same_rollout(graph.trainer.buffer.rollouts[0], reference)
    assert graph.trainer.history[0]['recovering_fraction'] == pytest.approx(
        stats['recovering_fraction'])


def test_a_teacher_stopped_mid_episode_costs_no_pair(ros_context, checkpoint, tmp_path):
    from opted_teacher.labeller import StudentStates
    from opted_teacher.ros.label_server import LabelServer
    scenes = _scenes()
    graph = _graph(checkpoint, scenes, ros_context, run_dir=tmp_path / 'run',
                   label_timeout_s=0.3)
    trainer = graph.trainer
    fault = {}

    def watch(recording):
        now = time.monotonic()
        if 'stopped' not in fault and recording.steps >= 8 and trainer.in_flight:
            # a call is on its way to the teacher: the teacher goes away with it
            graph.executor.remove_node(graph.teacher)
            graph.nodes.remove(graph.teacher)
            graph.teacher.destroy_node()
            fault['stopped'], fault['in_flight'] = now, trainer.in_flight
            fault['step'] = recording.steps
        elif 'stopped' in fault and 'restarted' not in fault and now - fault['stopped'] >= 1.0:
            graph.teacher = LabelServer(graph.labeller, context=ros_context)
            graph.nodes.append(graph.teacher)
            graph.executor.add_node(graph.teacher)
            fault['restarted'] = now

    try:
        recording = graph.drive(0, 'train', watch=watch)
    finally:
        graph.close()
    assert 'restarted' in fault and fault['in_flight'] >= 1, fault
    assert recording.done and recording.steps == STEPS
    # The lost call timed out and went out again; every state got its label all the same.
    assert trainer.label_timeouts >= 1
    assert trainer.history[0]['states'] == STEPS - 1 and trainer.history[0]['unlabelled'] == 0
    rollout = trainer.buffer.rollouts[0]
    assert len(rollout['latent']) == STEPS - 1
    labeller, times = graph.labeller, trainer.times
    for step in range(STEPS - 1):
        ego = recording.states[step].ego
        label = labeller.label(StudentStates(
            ('trainer#a',), np.array([step]), np.array([[ego.x, ego.y, ego.yaw, ego.speed,
                                                         ego.acceleration,
                                                         ego.steering_angle]])), times[None])
        valid = label.valid[0]
        assert torch.equal(rollout['valid'][step], torch.from_numpy(valid)), step
        np.testing.assert_allclose(rollout['target'][step].numpy()[valid],
                                   label.waypoints[0][valid], rtol=0, atol=1e-5)
    assert trainer.iteration == 1 and graph.student.decoder_loads == 1


def test_the_weights_are_the_decoders_bytes_and_acknowledged_once_by_sha256(ros_context,
                                                                          checkpoint, tmp_path):
    """publish_weights sends the decoder itself (no path: a worker on another machine loads it)
    and keeps student.pt for the run folder; a group's echo counts once per publication, one of
    weights this trainer never sent (a previous run's, latched by a worker that outlived it) not
    at all, and only the latest publication's echo ends `weights_pending`."""
    from rclpy.parameter import Parameter
    from std_msgs.msg import String

    from opted_student.models import (
        architecture_json, decoder_state_bytes, load_decoder_bytes, load_student,
    )
    from opted_trainer.ros.trainer_node import TrainerNode
    sent = []
    trainer = TrainerNode(context=ros_context, parameter_overrides=[
        Parameter('checkpoint', value=str(checkpoint)),
        Parameter('run_dir', value=str(tmp_path / 'run')),
        Parameter('groups', value=['group0', 'group1'])])
    trainer.weights_pub.publish = sent.append
    try:
        assert not trainer.weights_pending
        trainer.iteration = 1
        trainer.publish_weights()
        msg = sent[0]
        assert msg.version == 1 and msg.student_config == architecture_json(trainer.model.config)
        assert bytes(msg.data) == decoder_state_bytes(trainer.model)
        student, _ = load_student(checkpoint)
        load_decoder_bytes(student, msg.data, msg.sha256, msg.student_config)
        assert (tmp_path / 'run' / 'student.pt').is_file() and trainer.weights_pending
        g0, g1 = trainer.groups['group0'], trainer.groups['group1']
        trainer._on_loaded(g0, String(data='0' * 64))           # not this trainer's
        trainer._on_loaded(g0, String(data=msg.sha256))
        trainer._on_loaded(g0, String(data=msg.sha256))         # again: counts once
        assert g0.loaded == 1 and trainer.weights_pending       # group1 has not confirmed
        trainer._on_loaded(g1, String(data=msg.sha256))
        assert not trainer.weights_pending and trainer.weights_loaded == 1
        # two quick updates: a student that only took the second confirms the latest
        with torch.no_grad():
            trainer.model.decoder[0].bias.add_(1.0)
        trainer.iteration = 2
        trainer.publish_weights()
        with torch.no_grad():
            trainer.model.decoder[0].bias.add_(1.0)
        trainer.iteration = 3
        trainer.publish_weights()
        assert [m.version for m in sent] == [1, 2, 3] and len({m.sha256 for m in sent}) == 3
        trainer._on_loaded(g0, String(data=sent[2].sha256))      # group0 skipped update 2
        trainer._on_loaded(g1, String(data=sent[1].sha256))
        assert trainer.weights_pending                           # group1 is one behind
        trainer._on_loaded(g1, String(data=sent[2].sha256))
        assert not trainer.weights_pending and trainer.weights_published == 3
        assert (g0.loaded, g1.loaded, trainer.weights_loaded) == (2, 3, 2)
    finally:
        trainer.destroy_node()


def test_the_trainer_node_refuses_to_train_the_backbone(ros_context, checkpoint, tmp_path):
    """It publishes decoder weights only: a trained backbone would never reach the workers."""
    from rclpy.parameter import Parameter

    from opted_trainer.ros.trainer_node import TrainerNode
    with pytest.raises(ValueError, match='opted.train_backbone'):
        TrainerNode(context=ros_context, parameter_overrides=[
            Parameter('checkpoint', value=str(checkpoint)),
            Parameter('run_dir', value=str(tmp_path / 'run')),
            Parameter('opted.train_backbone', value=True)])


def test_evaluation_mode_scores_and_learns_nothing(ros_context, checkpoint, tmp_path):
    scenes = _scenes()
    run = tmp_path / 'run'
    graph = _graph(checkpoint, scenes, ros_context, run_dir=run)
    trainer, student = graph.trainer, graph.student
    initial = _decoder(student.model)
    try:
        recording = graph.drive(0, 'eval')
        scores = graph.evaluate_scenes([1])
    finally:
        graph.close()
    assert recording.steps == STEPS
    assert [h['mode'] for h in trainer.history] == ['eval', 'eval']
    assert [h['states'] for h in trainer.history] == [STEPS - 1, STEPS - 1]
    assert np.isfinite(trainer.history[0]['loss']) and trainer.history[0]['iteration'] == ''
    assert len(trainer.buffer) == 0 and trainer.iteration == 0
    assert trainer.weights_published == 0 and student.decoder_loads == 0
    for model in (trainer.model, student.model):
        assert all(torch.equal(v, initial[k]) for k, v in _decoder(model).items())
    assert not (run / 'student.pt').exists()
    assert scores['states'] == STEPS - 1 and np.isfinite(scores['label_loss'])
    # the graph scores the scene as the in-process closed loop drives and scores it
    from opted_sim.bank import pack_scenes
    from opted_sim.closed_loop import drive, evaluate
    from opted_sim.render.rasterizer import Rasterizer
    from opted_student.driver import CameraStudentDriver
    from opted_student.models import load_student
    reference = evaluate(drive(pack_scenes([scenes[1]]), CameraStudentDriver(
        load_student(checkpoint)[0], Rasterizer([scenes[1]]))))
    for key in ('scene_score', 'progress', 'collision_at_fault_rate', 'offroad_rate',
                'distance_km'):
        assert scores[key] == pytest.approx(reference[key], abs=1e-9), key


def test_graph_train_command_writes_its_run_folder(checkpoint, tmp_path):
    """`opted graph --train` as a user runs it, on two generated scenes, short episodes."""
    run = tmp_path / 'run'
    started = time.perf_counter()
    result = subprocess.run(
        [sys.executable, '-m', 'opted_trainer.cli', 'graph', '--checkpoint', str(checkpoint),
         '--train', 'bc', '--scenes', 'gen:target:2', '--eval-scenes', 'gen:target:1:99',
         '--episodes', '2', '--steps', '15', '--updates-per-iteration', '5', '--batch', '16',
         '--run-dir', str(run)], capture_output=True, text=True, timeout=300,
        env={**os.environ, 'OPTED_CACHE_DIR': str(tmp_path / 'cache')})
    wall = time.perf_counter() - started
    assert result.returncode == 0, result.stdout + result.stderr
    print(f'opted graph --train bc, 2 episodes of 15 steps + 2 evaluations: {wall:.1f} s')
    assert 'Traceback' not in result.stderr
    scores = json.loads((run / 'eval.json').read_text())
    assert {'before', 'after', 'episodes'} <= set(scores) and scores['episodes'] == 2
    assert scores['before']['states'] == scores['after']['states'] == 15
    rows = (run / 'log.csv').read_text().splitlines()
    assert len(rows) == 1 + 4                     # eval, two training episodes, eval
    assert (run / 'student.pt').is_file() and (run / 'args.json').is_file()
    assert '2 training episodes' in result.stdout


def test_main_job_fine_tunes_through_the_graph_and_its_bag_replays_the_scores(tmp_path):
    """`scripts/opted demo` on a tiny budget: shipped student and teacher, 2 real training
    episodes, scored through the graph before and after and in process; the multi-episode bag
    alone gives the graph's before / after scores again."""
    from opted_trainer.replay import replay_run
    from opted_trainer.ros.main_job import main
    out = tmp_path / 'demo'
    with torch_threads(1):
        assert main(['--scenes', 'womd:train:2', '--heldout', 'womd:test:1', '--epochs', '1',
                     '--scenes-per-iteration', '1', '--graph-eval', 'womd:train:2',
                     '--out', str(out)]) == 0
    for name in ('summary.md', 'scores.png', 'curve.png', 'student.pt', 'log.csv', 'eval.json',
                 'scores.json'):
        assert (out / name).is_file(), name
    summary = (out / 'summary.md').read_text()
    assert 'Training episodes: 2' in summary and 'decoder updates: 2' in summary
    assert summary.count('| + OPTED |') == 3           # graph, training and held-out tables
    scored = json_io.read_json(out / 'scores.json')
    assert set(scored) == {'womd:train:2', 'womd:test:1'}
    assert all(set(v) == {'base', '+ OPTED'} for v in scored.values())
    # In process and through the graph, the base student scores the same on the same scenes.
    graph = json_io.read_json(out / 'eval.json')
    # (base: equal to 1e-9; fine-tuned: measured 3e-7 apart, a float32-level difference in the
    # decoder's plans that was not traced further)
    for name, key, tol in (('base', 'before', 1e-9), ('+ OPTED', 'after', 1e-5)):
        assert scored['womd:train:2'][name]['scene_score'] == pytest.approx(
            graph[key]['scene_score'], abs=tol), name
    replayed = replay_run(out / 'bag')
    assert list(replayed['phases']) == ['eval', 'train', 'eval 2']
    assert [p['episodes'] for p in replayed['phases'].values()] == [2, 2, 2]
    for phase, key in (('eval', 'before'), ('eval 2', 'after')):
        for metric in ('scene_score', 'progress', 'collision_at_fault_rate', 'offroad_rate'):
            assert replayed['phases'][phase]['metrics'][metric] == pytest.approx(
                graph[key][metric], abs=1e-9), (phase, metric)
    # The same command again (how an interrupted run resumes): nothing is trained twice, the
    # session's bag goes into bag-2/ and the first bag stays as it was.
    bag_files = {p.name: p.stat().st_size for p in (out / 'bag').iterdir()}
    log_rows = (out / 'log.csv').read_text()
    with torch_threads(1):
        assert main(['--scenes', 'womd:train:2', '--heldout', 'womd:test:1', '--epochs', '1',
                     '--scenes-per-iteration', '1', '--graph-eval', 'womd:train:2',
                     '--out', str(out)]) == 0
    assert (out / 'bag-2').is_dir()
    assert {p.name: p.stat().st_size for p in (out / 'bag').iterdir()} == bag_files
    assert (out / 'log.csv').read_text() == log_rows           # no episode driven again
    rescored = json_io.read_json(out / 'scores.json')
    for spec, methods in scored.items():
        for name, result in methods.items():
            assert rescored[spec][name]['scene_score'] == pytest.approx(
                result['scene_score'], abs=1e-9), (spec, name)
    again = (out / 'summary.md').read_text()
    assert 'Training episodes: 2' in again and '`bag/`, `bag-2/`' in again


def test_the_last_episode_of_a_run_ends_its_iteration(checkpoint, tmp_path, monkeypatch):
    """3 episodes, 2 per iteration: updates after episodes 2 and 3 (as `opted finetune`'s shorter
    last iteration), so no labelled episode is left out of training."""
    import csv
    from opted_trainer.ros import graph
    monkeypatch.setenv('OPTED_CACHE_DIR', str(tmp_path / 'cache'))
    run = tmp_path / 'run'
    with torch_threads(1):
        assert graph.main(['--checkpoint', str(checkpoint), '--train', 'bc', '--scenes',
                           'gen:target:2', '--episodes', '3', '--steps', '12',
                           '--scenes-per-iteration', '2', '--updates-per-iteration', '3',
                           '--batch', '16', '--run-dir', str(run)]) == 0
    with open(run / 'log.csv', newline='') as f:
        rows = list(csv.DictReader(f))
    assert [r['iteration'] for r in rows] == ['', '1', '2']
    assert [int(r['buffer_rollouts']) for r in rows[1:]] == [2, 3]
