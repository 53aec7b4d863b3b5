"""Camera students' behaviour-cloning pre-training: a few steps learn (LTF, VaVAM), VaVAM reads its
speed off the video, the evaluator, and the pretrain-student command."""
import json

import numpy as np
import pytest
import torch
from helpers import torch_threads
from student_helpers import SMALL

from opted_sim.bank import pack_scenes
from opted_sim.render.rasterizer import Rasterizer
from opted_student.data import LogSamples
from opted_student.models import (build_student, frames_to_tensor, ltf_config,
                                  measurements_to_tensors, vavam_config)


@pytest.fixture(autouse=True)
def _one_thread():
    with torch_threads(1):
        yield


@pytest.fixture(scope='module')
def generated(tmp_path_factory):
    """Three generated pretrain-domain scenes (a private cache), their bank and a rasterizer."""
    from opted_sim.scenes.sources import load_scene_set
    scenes = load_scene_set('gen:pretrain:3:0', cache_dir=tmp_path_factory.mktemp('scenes'))
    return pack_scenes(scenes), Rasterizer(scenes)


def fixed_batch(generated, config, count=64):
    bank, renderer = generated
    samples = LogSamples(bank, config)
    rows = np.linspace(0, len(samples) - 1, count).astype(np.int64)
    obs, target = samples.batch(rows, renderer)
    return obs, torch.as_tensor(target, dtype=torch.float32)


def fit(model, obs, target, steps, lr, evaluate):
    x, measured = frames_to_tensor(obs.frames), measurements_to_tensors(obs)
    model.train()
    optim = torch.optim.Adam(model.parameters(), lr=lr)
    before = evaluate(model, x, measured)
    for _ in range(steps):
        loss = model.loss(model.encode(x), *measured, target)
        optim.zero_grad()
        loss.backward()
        optim.step()
    return before, evaluate(model, x, measured)


def test_ltf_behaviour_cloning_reduces_the_loss(generated):
    obs, target = fixed_batch(generated, ltf_config(**SMALL))
    assert target[:, -1, 0].std() > 1.0                 # the logs are not all one plan

    def evaluate(model, x, measured):
        with torch.no_grad():
            return model.loss(model.encode(x), *measured, target).item()

    torch.manual_seed(0)
    before, after = fit(build_student(ltf_config(**SMALL)), obs, target, 40, 1e-3, evaluate)
    assert after < 0.5 * before


def test_vavam_flow_matching_reduces_the_loss(generated):
    obs, target = fixed_batch(generated, vavam_config(**SMALL))

    def evaluate(model, x, measured):
        # The flow-matching loss draws noise and times: the same draws before and after.
        state = torch.get_rng_state()
        torch.manual_seed(123)
        with torch.no_grad():
            value = np.mean([model.loss(model.encode(x), *measured, target).item()
                             for _ in range(4)])
        torch.set_rng_state(state)
        return value

    torch.manual_seed(0)
    before, after = fit(build_student(vavam_config(**SMALL)), obs, target, 60, 3e-3, evaluate)
    assert after < 0.6 * before


def test_vavam_reads_its_speed_off_the_video_without_being_told(generated):
    """The ego-motion head learns the measured speed as a target; planning never reads it."""
    obs, target = fixed_batch(generated, vavam_config(**SMALL))
    speed = torch.as_tensor(obs.speed, dtype=torch.float32)
    assert speed.std() > 0.5                                # the batch holds several speeds

    def evaluate(model, x, measured):
        with torch.no_grad():
            return (model.estimate_speed(model.encode(x)) - speed).abs().mean().item()

    torch.manual_seed(0)
    model = build_student(vavam_config(**SMALL))
    before, after = fit(model, obs, target, 60, 3e-3, evaluate)
    assert after < 0.5 * before
    # The plan starts from the estimate, not from the measurement the observation carries.
    model.eval()
    with torch.no_grad():
        latent = model.encode(obs.frames)
        told = model.plan(latent, speed, None, torch.as_tensor(obs.command))
        blind = model.plan(latent, None, None, torch.as_tensor(obs.command))
    assert torch.equal(told, blind)


def test_evaluator_speed_error_hand_computed_and_refused_for_ltf(generated, monkeypatch):
    from opted_student.bc import Evaluator
    bank, renderer = generated
    config = vavam_config(**SMALL)
    evaluator = Evaluator(LogSamples(bank, config), renderer, 48)
    model = build_student(config)
    truth = torch.as_tensor(evaluator.obs.speed, dtype=torch.float32)
    # An estimate 0.5 m/s fast on every sample, in the evaluator's sample order: MAE 0.5, r = 1.
    calls = iter(range(0, evaluator.obs.batch, 128))
    monkeypatch.setattr(model, 'estimate_speed',
                        lambda latent: truth[next(calls):][:len(latent)] + 0.5)
    mae, corr = evaluator.speed_error(model)
    assert mae == pytest.approx(0.5, abs=1e-5) and corr == pytest.approx(1.0, abs=1e-6)
    with pytest.raises(ValueError, match='ego_motion'):
        evaluator.speed_error(build_student(ltf_config(**SMALL)))


def test_pretrain_student_vavam_defaults_to_odometry_on_a_textured_road_and_resumes(tmp_path,
                                                                                      capsys):
    from opted_student.bc import main
    from opted_student.models import load_student
    run = tmp_path / 'bc'
    small = ['--run-dir', str(run), '--scenes', 'gen:pretrain:3', '--eval-scenes',
             'gen:pretrain:2:1000', '--target-scenes', 'gen:target:2:1000', '--batch', '4',
             '--eval-every', '2', '--eval-samples', '8', '--threads', '1']
    assert main(['--student', 'vavam', '--steps', '2'] + small) == 0
    args = json.loads((run / 'args.json').read_text())
    assert args['odometry'] == 1 and args['ground_texture'] == 0.15
    model, payload = load_student(run / 'student.pt')
    assert model.config.odometry and model.config.camera.ground_texture == 0.15
    log = (run / 'log.csv').read_text().splitlines()
    assert log[0].endswith(',speed_mae_pretrain')
    # the logged speed error is the evaluator's on the saved student, recomputed here
    from opted_sim.bank import pack_scenes
    from opted_sim.render.rasterizer import Rasterizer
    from opted_sim.scenes.sources import load_scene_set
    from opted_student.bc import Evaluator
    from opted_student.data import LogSamples
    held_out = load_scene_set('gen:pretrain:2:1000')
    evaluator = Evaluator(LogSamples(pack_scenes(held_out), model.config), Rasterizer(
        load_scene_set('gen:pretrain:3') + held_out + load_scene_set('gen:target:2:1000')), 8)
    assert float(log[-1].split(',')[-1]) == pytest.approx(evaluator.speed_error(model)[0],
                                                          rel=1e-4)
    # The same command with more steps resumes; another setting is refused by name.
    assert main(['--student', 'vavam', '--steps', '4'] + small) == 0
    assert 'resumed' in capsys.readouterr().out
    assert load_student(run / 'student.pt')[1]['steps'] == 4
    assert main(['--student', 'vavam', '--steps', '4', '--odometry', '0', '--ground-texture',
                 '0.15'] + small) == 2
    assert 'odometry=1, not 0' in capsys.readouterr().err
    assert main(['--student', 'ltf', '--odometry', '1'] + small[:2]) == 2
    assert 'for the vavam student' in capsys.readouterr().err
