"""Several rollout worker groups feed one teacher and one trainer: each group's simulator, student
and controller live in its own namespace (/group0, /group1), the trainer pairs every group's
states with labels of that group's states only, puts all rollouts into its one buffer (tagged
by group) and every group's student reloads the published weights; a group whose nodes run
elsewhere is driven over ROS (its simulator's parameter services and ~/reset), also from a real
second process (`opted graph --worker-group`) that shares no file with the run; `opted graph
--train ... --groups 2` from the command line."""
import csv
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

from helpers import log_replay_labeller, torch_threads, two_hand_scenes

pytestmark = pytest.mark.ros

STEPS = 31                 # hand scenes of 3 s
MAX_STEPS = 8              # each episode is done at step 8: 8 states to learn from
GROUPS = ('group0', 'group1')
CONFIG = dict(scenes_per_iteration=1, updates_per_iteration=5, batch=16, lr=3e-3)


@pytest.fixture(autouse=True)
def _one_thread():
    with torch_threads(1):
        yield


def _scenes():
    return two_hand_scenes('groups', STEPS)


def _decoder(model):
    return {k: v.detach().clone() for k, v in model.state_dict().items()
            if not k.startswith('backbone.')}


def _assert_rollout_is_its_groups(rollout, recording, labeller, times):
    """Every buffer entry pairs the state its own group drove with that state's sample and label:
    the measured speed is the recorded ego's, the label is the teacher's at the recorded state."""
    from opted_teacher.labeller import StudentStates
    assert len(rollout['latent']) == MAX_STEPS == recording.steps - 1
    for step in range(MAX_STEPS):
        state = recording.states[step]
        ego = state.ego
        assert rollout['speed'][step].item() == pytest.approx(ego.speed, abs=1e-5), step
        label = labeller.label(StudentStates(
            (state.scene_id,), np.array([step]), np.array([[
                ego.x, ego.y, ego.yaw, ego.speed, ego.acceleration, ego.steering_angle]])),
            times[None])
        valid = label.valid[0]
        assert torch.equal(rollout['valid'][step], torch.from_numpy(valid)), step
        np.testing.assert_allclose(rollout['target'][step].numpy()[valid],
                                   label.waypoints[0][valid], rtol=0, atol=1e-5)


@pytest.mark.parametrize('remote', [False, True], ids=['in-process', 'group1-over-ros'])
def test_two_worker_groups_feed_one_trainer_and_both_students_reload(ros_context, checkpoint,
                                                                     tmp_path, remote):
    from opted_trainer.opted import OptedConfig
    from opted_trainer.ros.graph import DrivingGraph, WorkerGroup
    scenes = _scenes()
    labeller = log_replay_labeller(scenes)
    graph = DrivingGraph(checkpoint, scenes, 0, labeller, context=ros_context,
                         trainer=OptedConfig(method='opted', **CONFIG), run_dir=tmp_path / 'run',
                         groups=GROUPS, remote_groups=('group1',) if remote else ())
    elsewhere = None
    if remote:
        # group1's nodes as `opted graph --worker-group group1` starts them; the graph holds
        # no handle on them and drives them through ROS only
        elsewhere = WorkerGroup('group1', checkpoint, scenes, context=ros_context,
                                method='opted')
        for node in elsewhere.nodes:
            graph.executor.add_node(node)
    students = [graph.workers[0].student] + [w.student for w in graph.workers[1:]] + (
        [elsewhere.student] if remote else [])
    trainer = graph.trainer
    rounds = [{'group0': 0, 'group1': 1}, {'group0': 1, 'group1': 0}]
    try:
        assert [n.get_fully_qualified_name() for n in students] == \
            ['/group0/student', '/group1/student']
        recorded = [graph.drive_groups(r, 'train', MAX_STEPS) for r in rounds]
    finally:
        graph.close()
        if elsewhere is not None:
            elsewhere.close()

    # One buffer, every group's rollouts, each tagged with its group, scene and episode.
    assert len(trainer.buffer) == 4 and trainer.episodes_trained == 4
    tags = [(t['group'], t['scene_id']) for t in trainer.buffer.tags]
    assert sorted(tags) == sorted([('group0', 'groups#a'), ('group1', 'groups#b'),
                                   ('group0', 'groups#b'), ('group1', 'groups#a')])
    assert trainer.trained == {'group0': 2, 'group1': 2}
    # ... and no state of one group was paired with a sample or label of the other.
    for rollout, tag in zip(trainer.buffer.rollouts, trainer.buffer.tags):
        k = next(i for i, r in enumerate(rounds)
                 if scenes[r[tag['group']]].scene_id == tag['scene_id'])
        recording = recorded[k][tag['group']]
        assert {s.scene_id for s in recording.states.values()} == {tag['scene_id']}
        _assert_rollout_is_its_groups(rollout, recording, labeller, trainer.times)
    # An update after every episode; every group's student loaded every published decoder.
    assert trainer.iteration == trainer.weights_published == 4
    assert [s.decoder_loads for s in students] == [4, 4]
    assert all(trainer.groups[g].loaded == 4 for g in GROUPS)
    final = _decoder(trainer.model)
    for student in students:
        assert all(torch.equal(_decoder(student.model)[k], v) for k, v in final.items())
    rows = (tmp_path / 'run' / 'log.csv').read_text().splitlines()
    assert len(rows) == 5 and sorted(r.rsplit(',', 1)[1] for r in rows[1:]) == \
        ['group0', 'group0', 'group1', 'group1']


def test_graph_train_command_with_two_groups(checkpoint, tmp_path, monkeypatch):
    """`opted graph --train road --groups 2` (in process, as the command line calls it): the
    two groups share the episodes of the schedule and the evaluation scenes."""
    from opted_trainer.ros.graph import main
    monkeypatch.setenv('OPTED_CACHE_DIR', str(tmp_path / 'cache'))
    run = tmp_path / 'run'
    code = main(['--checkpoint', str(checkpoint), '--train', 'road', '--groups', '2',
                 '--scenes', 'gen:target:2', '--eval-scenes', 'gen:target:2:99',
                 '--episodes', '3', '--steps', '10', '--updates-per-iteration', '3',
                 '--batch', '16', '--run-dir', str(run)])
    assert code == 0
    rows = list(csv.DictReader(open(run / 'log.csv')))
    train = [r for r in rows if r['mode'] == 'train']
    # group0 drives episodes 0 and 2 of the schedule, group1 episode 1
    assert sorted(r['group'] for r in train) == ['group0', 'group0', 'group1']
    assert sorted(r['group'] for r in rows if r['mode'] == 'eval') == ['group0', 'group0',
                                                                       'group1', 'group1']
    scores = json.loads((run / 'eval.json').read_text())
    assert scores['episodes'] == 3 and scores['after']['states'] == 2 * 10
    with pytest.raises(SystemExit, match='group2'):
        main(['--checkpoint', str(checkpoint), '--train', 'road', '--groups', '2',
              '--remote-group', 'group2', '--run-dir', str(tmp_path / 'other')])


def test_a_worker_group_in_a_second_process_drives_its_episodes_with_the_sent_decoders(
        checkpoint, tmp_path, monkeypatch):
    """`opted graph --worker-group group1` in a process of its own, as on another machine: its
    own copy of the student checkpoint and its own scene cache, no access to the run folder (the
    decoders come as DecoderWeights bytes), and `opted graph --train road --groups 2
    --remote-group group1` here: both groups' episodes are trained on, group1's driven by the
    other process's simulator and student, which loads every update's decoder; Ctrl-C stops the
    worker cleanly, exit status 0. Both processes share this run's ROS domain and LOCALHOST
    discovery (conftest: the environment the worker inherits)."""
    from opted_trainer.ros.graph import main
    worker_dir = tmp_path / 'worker'
    worker_dir.mkdir()
    worker_checkpoint = shutil.copy(checkpoint, worker_dir / 'student.pt')
    monkeypatch.setenv('OPTED_CACHE_DIR', str(tmp_path / 'cache'))
    run = tmp_path / 'run'
    scenes = ['--scenes', 'gen:target:2']
    log = tmp_path / 'worker.log'
    started = time.perf_counter()
    with open(log, 'wb') as out:
        worker = subprocess.Popen(
            [sys.executable, '-m', 'opted_trainer.cli', 'graph', '--worker-group', 'group1',
             '--train', 'road', '--checkpoint', str(worker_checkpoint), *scenes],
            env={**os.environ, 'OPTED_CACHE_DIR': str(worker_dir / 'cache')}, cwd=worker_dir,
            stdout=out, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 120.0
        while 'waiting for `opted graph' not in log.read_text() and worker.poll() is None \
                and time.monotonic() < deadline:
            time.sleep(0.1)
        assert worker.poll() is None and 'waiting for' in log.read_text(), log.read_text()
        with torch_threads(1):
            code = main(['--checkpoint', str(checkpoint), '--train', 'road', '--groups', '2',
                         '--remote-group', 'group1', *scenes, '--episodes', '3',
                         '--steps', '10', '--scenes-per-iteration', '1',
                         '--updates-per-iteration', '3', '--batch', '16',
                         '--run-dir', str(run)])
        assert code == 0, log.read_text()
        assert worker.poll() is None, log.read_text()          # still serving
        worker.send_signal(signal.SIGINT)
        returncode = worker.wait(timeout=30)
    finally:
        if worker.poll() is None:
            worker.kill()
            worker.wait()
    wall = time.perf_counter() - started
    text = log.read_text()
    print(f'two processes, 3 episodes of 10 steps, 3 updates: {wall:.1f} s')
    assert returncode == 0 and 'Traceback' not in text, text

    rows = list(csv.DictReader(open(run / 'log.csv')))
    # group0 (here) drove episodes 0 and 2 of the schedule, group1 (the worker) episode 1
    assert sorted(r['group'] for r in rows if r['mode'] == 'train') == \
        ['group0', 'group0', 'group1']
    assert all(int(r['states']) == 10 for r in rows), rows
    assert [r['iteration'] for r in rows] == ['1', '2', '3']
    # ... its simulator applied the episode's 10 commands, and its student loaded the decoders
    # sent as bytes (the last one, update 3's, before the run ended: the trainer waits for it)
    report = re.search(r'worker group /group1: (\d+) commands applied in its last episode, '
                       r'decoder weights loaded (\d+) times \(last: version (\d+)\); stopped',
                       text)
    assert report, text
    commands, loads, version = map(int, report.groups())
    assert commands == 10 and version == 3 and 1 <= loads <= 3, text
    assert 'decoder weights version 3 loaded' in text and 'refused' not in text, text
    assert not (worker_dir / 'run').exists() and not list(worker_dir.glob('*/student.pt'))
