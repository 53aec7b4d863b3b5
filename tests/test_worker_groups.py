"""Several rollout worker groups feed one teacher and one trainer: each group's simulator, student
and controller live in its own namespace (/group0, /group1), the trainer pairs every group's
states with labels of that group's states only, puts all rollouts into its one buffer (tagged
by group) and every group's student reloads the published weights; a group whose nodes run
elsewhere is driven over ROS (its simulator's parameter services and ~/reset); `opted graph
--train ... --groups 2` from the command line."""
import csv
import json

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
