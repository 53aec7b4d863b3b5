"""`opted graph --train` resumes: a run stopped after episode k and started again with the same
run folder and settings ends exactly where the run that never stopped does (decoder, optimiser,
buffer, minibatch RNG, the episodes' losses, the evaluation after), logs each episode once, does
not score 'before' again, and refuses other settings naming the one that differs."""
import csv

import pytest
import torch

from helpers import torch_threads

pytestmark = pytest.mark.ros

# RoaD: the student's own plans drive (its states depend on the decoder it resumed with), no
# teacher checkpoint needed. Lockstep and one torch thread are deterministic: the same numbers.
ARGS = ['--train', 'road', '--scenes', 'gen:target:2', '--eval-scenes', 'gen:target:1:99',
        '--steps', '10', '--updates-per-iteration', '5', '--batch', '16',
        '--road-threshold-m', '0.5', '--scenes-per-iteration', '1']
# (an update after every episode: a run stopped by a smaller --episodes made the update of its
# last episode, as any run's end does, which an uninterrupted longer run makes too only then)


@pytest.fixture(autouse=True)
def _one_thread():
    with torch_threads(1):
        yield


def _train(checkpoint, run, episodes, *extra):
    from opted_trainer.ros.graph import main
    return main(['--checkpoint', str(checkpoint), *ARGS, '--episodes', str(episodes),
                 '--run-dir', str(run), *extra])


def _rows(run):
    return list(csv.DictReader(open(run / 'log.csv')))


def test_graph_training_stopped_after_one_episode_resumes_to_the_same_run(
        checkpoint, tmp_path, monkeypatch, capsys):
    from opted_common.json_io import read_json
    from opted_student.models import load_student
    monkeypatch.setenv('OPTED_CACHE_DIR', str(tmp_path / 'cache'))
    straight, stopped = tmp_path / 'straight', tmp_path / 'stopped'
    assert _train(checkpoint, straight, 3) == 0
    assert _train(checkpoint, stopped, 1) == 0
    before = read_json(stopped / 'eval.json')['before']
    # as if killed between the log row of an episode and the save after it: that row goes
    with open(stopped / 'log.csv') as f:
        last = f.read().splitlines()[-2]            # the one training episode's row
    with open(stopped / 'log.csv', 'a') as f:
        f.write(last + '\r\n')
    assert _train(checkpoint, stopped, 3) == 0
    assert 'resumed' in capsys.readouterr().out

    a = torch.load(straight / 'checkpoint.pt', weights_only=True)
    b = torch.load(stopped / 'checkpoint.pt', weights_only=True)
    # exactly equal (atol 0): the same deterministic arithmetic on the same numbers
    for key in ('model', 'optimiser'):
        torch.testing.assert_close(b[key], a[key], rtol=0, atol=0)
    assert b['rng'] == a['rng'] and b['trained'] == a['trained'] == {'': 3}
    assert len(b['buffer']['rollouts']) == 3
    torch.testing.assert_close(b['buffer']['rollouts'], a['buffer']['rollouts'], rtol=0, atol=0)
    assert [t['scene_id'] for t in b['buffer']['tags']] == \
        [t['scene_id'] for t in a['buffer']['tags']]
    saved = [load_student(run / 'student.pt')[0].state_dict() for run in (straight, stopped)]
    torch.testing.assert_close(saved[1], saved[0], rtol=0, atol=0)

    # log.csv: each training episode once, the same scenes and losses as the straight run
    train = [[r for r in _rows(run) if r['mode'] == 'train'] for run in (straight, stopped)]
    assert len(train[1]) == 3 and len({r['episode'] for r in train[1]}) == 3
    for key in ('scene_id', 'states', 'loss', 'buffer_loss_before', 'buffer_loss_after'):
        assert [r[key] for r in train[1]] == [r[key] for r in train[0]], key
    # 'before' scored once; 'after' again after episode 3 (the first run's was after episode 1)
    evals = [r for r in _rows(stopped) if r['mode'] == 'eval']
    assert len(evals) == 3
    scores = [read_json(run / 'eval.json') for run in (straight, stopped)]
    assert scores[1]['before'] == before and scores[1]['episodes'] == 3
    assert scores[1]['after'] == pytest.approx(scores[0]['after'], rel=0, abs=0, nan_ok=True)

    # other settings on the same run folder: refused, naming the setting
    assert _train(checkpoint, stopped, 3, '--lr', '0.01') == 2
    assert "started with lr=" in capsys.readouterr().err
