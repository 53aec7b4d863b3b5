"""The OPTED loop's core: FIFO buffer, loss weights, RoaD-recovery targets, one real iteration."""
import dataclasses

import numpy as np
import pytest
import torch

from hand_scenes import scene_with
from opted_sim.bank import pack_scenes
from opted_sim.render.camera import CameraSpec
from opted_sim.render.rasterizer import Rasterizer
from opted_sim.simulator import Simulator
from opted_student.driver import CameraStudentDriver
from opted_student.models import build_student, ltf_config, vavam_config, weighted_l1
from opted_teacher.lambda_labeller import Lambda, LogReplayTeacher
from opted_trainer.opted import (OptedConfig, OptedTrainer, RolloutBuffer, buffer_loss,
                                 decoder_loss, horizon_weights, recovery_targets)


def _rollout(tag: float, n: int = 3, k: int = 8, latent: int = 4):
    return {'latent': torch.full((n, latent), tag), 'speed': torch.zeros(n),
            'accel': torch.zeros(n), 'command': torch.ones(n, dtype=torch.int64),
            'target': torch.zeros(n, k, 2), 'valid': torch.ones(n, k, dtype=torch.bool)}


def test_buffer_evicts_oldest_first_and_round_trips():
    buf = RolloutBuffer(capacity=3)
    for tag in range(5):
        buf.add(_rollout(float(tag)), {'episode': tag})
    assert len(buf) == 3 and buf.added == 5 and buf.states == 9
    assert [float(r['latent'][0, 0]) for r in buf.rollouts] == [2.0, 3.0, 4.0]
    assert buf.tags == [{'episode': 2}, {'episode': 3}, {'episode': 4}]    # evicted together
    sample = buf.sample(64, np.random.default_rng(0))
    assert set(sample['latent'][:, 0].tolist()) <= {2.0, 3.0, 4.0}
    again = RolloutBuffer(1)
    again.load_state_dict(buf.state_dict())
    assert again.capacity == 3 and [float(r['latent'][0, 0]) for r in again.rollouts] == [2, 3, 4]
    assert again.tags == buf.tags
    with pytest.raises(ValueError, match='lacks'):
        buf.add({'latent': torch.zeros(2, 4)})


def test_horizon_weights_and_their_use_in_the_loss():
    times = 0.5 * np.arange(1, 9)
    w = horizon_weights(times, consumed_s=2.0, consumed_weight=2.0)
    # four consumed waypoints at weight 2, four later ones at 1: 2 / 12 and 1 / 12
    assert w == pytest.approx([2 / 12] * 4 + [1 / 12] * 4)
    pred = torch.zeros(1, 8, 2)
    target = torch.zeros(1, 8, 2)
    target[0, 0] = torch.tensor([3.0, 4.0])     # L1 error 7 on the first waypoint only
    assert float(weighted_l1(pred, target, torch.as_tensor(w))) == pytest.approx(7 * 2 / 12)
    # an invalid waypoint gets weight 0 and the row renormalises over the rest
    valid = torch.ones(1, 8)
    valid[0, 0] = 0.0
    assert float(weighted_l1(pred, target, torch.as_tensor(w)[None] * valid)) == 0.0


def test_recovery_target_is_the_hand_computed_interpolation():
    times = 0.5 * np.arange(1, 9)
    log = np.stack([10.0 * times, np.zeros(8)], -1)[None].repeat(2, 0)
    plan = log.copy()
    plan[0, :, 1] = 4.0            # 4 m to the left of the log: a recovery (> 3 m)
    plan[1, :, 1] = 1.0            # 1 m: follow the log
    target, recovering = recovery_targets(plan, log, times, threshold_m=3.0, blend_s=2.0)
    assert recovering.tolist() == [True, False]
    # w(t) = min(t / 2, 1): at 0.5 s a quarter of the way onto the log, from 2 s on the log
    assert target[0, :, 1] == pytest.approx([3.0, 2.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    assert target[0, :, 0] == pytest.approx(log[0, :, 0])
    assert target[1] == pytest.approx(log[1])


def test_one_small_iteration_improves_the_decoder_on_its_own_buffer():
    torch.manual_seed(0)
    scenes = [dataclasses.replace(scene_with([(30.0, 3.5, 0.0, 4.5, 2.0)], ego_speed=8.0,
                                             steps=31), scene_id='opted#a'),
              dataclasses.replace(scene_with([], ego_speed=5.0, steps=31), scene_id='opted#b')]
    bank = pack_scenes(scenes)
    cam = CameraSpec(width_px=64, height_px=32)
    model = build_student(ltf_config(width=8, latent=32, hidden=64, camera=cam))
    labeller = Lambda(Simulator(bank, 1), LogReplayTeacher(), horizon_steps=40)
    config = OptedConfig(scenes_per_iteration=2, updates_per_iteration=60, batch=64, lr=3e-3,
                         epochs=1)
    trainer = OptedTrainer(model, CameraStudentDriver(model, Rasterizer(scenes)), labeller, bank,
                           config)
    backbone = [p.clone() for p in model.backbone.parameters()]
    stats = trainer.train_iteration()
    # the buffer holds both episodes; re-score the loss on all of it after the update, then
    # compare with the untrained decoder on the same buffer
    assert len(trainer.buffer) == 2 and stats['states'] == trainer.buffer.states > 0
    after = buffer_loss(model, trainer.buffer, config)
    before = buffer_loss(_initial_decoder(model, cam), trainer.buffer, config)
    assert after < 0.6 * before, (before, after)
    # the backbone stayed frozen: only the decoder learned
    assert all(torch.equal(a, b) for a, b in zip(backbone, model.backbone.parameters()))
    # labels are the teacher's (here the log's actions) from the student's state: at the first
    # step the student is still on its log at 8 m/s, so the first waypoint lies 4 m ahead
    assert float(trainer.buffer.rollouts[0]['target'][0, 0, 0]) == pytest.approx(4.0, abs=0.2)
    assert float(trainer.buffer.rollouts[0]['speed'][0]) == pytest.approx(8.0, abs=0.1)


def test_train_backbone_keeps_the_frames_and_trains_every_parameter(tmp_path):
    """With `train_backbone` the buffer keeps each state's rendered frames, the backbone moves,
    and the loss on the buffer (re-encoded) falls; a restart from the checkpoint keeps them."""
    torch.manual_seed(0)
    scenes = [dataclasses.replace(scene_with([], ego_speed=s, steps=21), scene_id=f'bb#{s}')
              for s in (4.0, 8.0)]
    bank = pack_scenes(scenes)
    cam = CameraSpec(width_px=64, height_px=32)
    model = build_student(ltf_config(width=8, latent=32, hidden=64, camera=cam))
    labeller = Lambda(Simulator(bank, 1), LogReplayTeacher(), horizon_steps=40)
    config = OptedConfig(scenes_per_iteration=2, updates_per_iteration=40, batch=32, lr=3e-3,
                         epochs=1, train_backbone=True)
    trainer = OptedTrainer(model, CameraStudentDriver(model, Rasterizer(scenes)), labeller, bank,
                           config)
    backbone = [p.clone() for p in model.backbone.parameters()]
    trainer.train_iteration()
    frames = trainer.buffer.rollouts[0]['frames']
    assert frames.dtype == torch.uint8 and frames.shape[1:] == (1, 1, 32, 64, 3)
    assert len(frames) == len(trainer.buffer.rollouts[0]['latent'])
    assert not all(torch.equal(a, b) for a, b in zip(backbone, model.backbone.parameters()))
    assert all(p.requires_grad for p in model.parameters())
    torch.manual_seed(0)
    untrained = build_student(ltf_config(width=8, latent=32, hidden=64, camera=cam))
    assert buffer_loss(model, trainer.buffer, config) < 0.6 * buffer_loss(untrained,
                                                                          trainer.buffer, config)
    trainer.save(tmp_path / 'checkpoint.pt')
    resumed = OptedTrainer(untrained, CameraStudentDriver(untrained, Rasterizer(scenes)),
                           labeller, bank, config)
    resumed.restore(tmp_path / 'checkpoint.pt')
    assert torch.equal(resumed.buffer.rollouts[0]['frames'], frames)
    assert all(torch.equal(a, b) for a, b in zip(untrained.parameters(), model.parameters()))


def _initial_decoder(trained, cam):
    """The same student as before any update (seed 0), with the trained (frozen) backbone."""
    torch.manual_seed(0)
    model = build_student(ltf_config(width=8, latent=32, hidden=64, camera=cam))
    model.backbone.load_state_dict(trained.backbone.state_dict())
    return model


def test_forward_kl_matches_hand_computed_values():
    from opted_trainer.opted_action import forward_kl
    zero = torch.zeros(1, 2)
    assert float(forward_kl(zero, zero, zero, zero)) == 0.0
    # unit variances, means 1 apart in both dims: 0.5 per dimension
    assert float(forward_kl(zero, zero, torch.ones(1, 2), zero)) == pytest.approx(1.0)
    # same mean, student std 2, teacher std 1: log 2 + 1/8 - 1/2 per dimension
    expected = 2 * (np.log(2.0) + 1 / 8 - 0.5)
    assert float(forward_kl(zero, zero, zero, torch.full((1, 2), np.log(2.0)))) == \
        pytest.approx(expected)


def test_action_opted_iteration_moves_the_student_towards_the_teacher():
    from opted_teacher.policy import TeacherConfig, build_teacher
    from opted_trainer.opted_action import ActionOptedTrainer, forward_kl, _policy, OBS_KEYS
    from opted_sim.simulator import SimConfig
    torch.manual_seed(0)
    scenes = [dataclasses.replace(scene_with([(30.0, 3.5, 0.0, 4.5, 2.0)], ego_speed=8.0,
                                             steps=31), scene_id='act#a'),
              dataclasses.replace(scene_with([], ego_speed=5.0, steps=31), scene_id='act#b')]
    bank = pack_scenes(scenes)
    teacher = build_teacher(TeacherConfig(width=16, init_log_std=-0.5))
    with torch.no_grad():   # a teacher whose actions depend on the state (the head is zero-init)
        torch.nn.init.normal_(teacher.mean.weight, std=0.5)
        teacher.mean.bias.copy_(torch.tensor([0.5, -0.3]))
    student = build_teacher(TeacherConfig(width=16, init_log_std=-0.5))
    config = OptedConfig(scenes_per_iteration=2, updates_per_iteration=80, batch=64, lr=3e-3,
                         epochs=1)
    trainer = ActionOptedTrainer(student, teacher, bank, config,
                                 SimConfig(max_agents=8, max_roads=16))
    rollouts, stats = trainer.collect(np.array([0, 1]))
    for r in rollouts:
        trainer.buffer.add(r)

    def buffer_kl():
        cat = {f: torch.cat([r[f] for r in trainer.buffer.rollouts]) for f in trainer.buffer.FIELDS}
        with torch.no_grad():
            mean, log_std = _policy(student, {k: cat['obs.' + k] for k in OBS_KEYS})
            return float(forward_kl(cat['teacher_mean'], cat['teacher_log_std'], mean,
                                    log_std).mean())

    before = buffer_kl()
    trainer.update()
    assert stats['states'] == 2 * 30 and buffer_kl() < 0.3 * before


def test_the_scored_label_window_ends_at_the_first_collision():
    """label_window 'scored' keeps the states up to the one where the scoring window ends (here
    the student drives into a car parked in its lane), 'episode' every visited state; the kept
    states are the same pairs."""
    from helpers import parked_car_loop
    from opted_trainer.opted import collect
    scene, bank, model, labeller = parked_car_loop()
    rollouts = {}
    for window in ('episode', 'scored'):
        driver = CameraStudentDriver(model, Rasterizer([scene]))
        rollouts[window], _ = collect(driver, labeller, bank, np.array([0]),
                                      OptedConfig(label_window=window))
    # where the window ends, found by driving the same student again step by step
    driver = CameraStudentDriver(model, Rasterizer([scene]))
    sim = Simulator(bank, 1)
    sim.reset(np.array([0]))
    driver.reset(1)
    end = None
    for t in range(30):
        actions, _ = driver.control(sim, driver.plan(sim).plan)
        sim.step(actions)
        m = sim.measurements
        if m.collision[0] != 0 or m.offroad[0] or m.route_distance[0] >= 4.0:
            end = t + 1                      # the state reached by this step is the last kept
            break
    assert end is not None and end < 25, 'the student should hit the parked car'
    full, scored = rollouts['episode'][0], rollouts['scored'][0]
    assert len(full['latent']) == 30 and len(scored['latent']) == end + 1
    for key in ('latent', 'speed', 'target', 'valid'):
        assert torch.equal(scored[key], full[key][:end + 1]), key
    with pytest.raises(ValueError, match='label_window'):
        OptedConfig(label_window='sometimes')


def test_the_decoder_loss_is_eq3_on_the_plan_the_student_drives_for_vavam_too():
    """A flow-matching student is fine-tuned on the L1 (metres) of its deterministic plan by
    default; 'own' keeps its pre-training loss. Hand case: a plan 1 m short on every waypoint."""
    torch.manual_seed(0)
    cam = CameraSpec(width_px=64, height_px=32)
    model = build_student(vavam_config(width=8, latent=16, hidden=32, camera=cam)).eval()
    latent = torch.randn(3, model.latent_size)
    command = torch.tensor([0, 1, 2])
    with torch.no_grad():
        plan = model.plan(latent, None, None, command)
        target = plan.clone()
        target[..., 0] += 1.0
        w = torch.as_tensor(horizon_weights(model.config.times, 2.0, 2.0), dtype=torch.float32)
        assert float(decoder_loss(model, OptedConfig())(latent, torch.zeros(3), torch.zeros(3),
                                                        command, target, w)) == pytest.approx(1.0)
    assert decoder_loss(model, OptedConfig(decoder_loss='own')) == model.loss
    with pytest.raises(ValueError, match="decoder_loss: 'l2'"):
        OptedConfig(decoder_loss='l2')


def test_a_run_recorded_before_train_backbone_existed_still_resumes(tmp_path):
    scenes = [dataclasses.replace(scene_with([], ego_speed=6.0, steps=21), scene_id='old#a')]
    bank = pack_scenes(scenes)
    model = build_student(ltf_config(width=8, latent=32, hidden=64,
                                     camera=CameraSpec(width_px=64, height_px=32)))
    labeller = Lambda(Simulator(bank, 1), LogReplayTeacher(), horizon_steps=40)

    def trainer(config):
        return OptedTrainer(model, CameraStudentDriver(model, Rasterizer(scenes)), labeller,
                            bank, config)
    trainer(OptedConfig(epochs=1)).save(tmp_path / 'checkpoint.pt')
    state = torch.load(tmp_path / 'checkpoint.pt', weights_only=True)
    del state['config']['train_backbone']                 # as a run of an earlier commit
    torch.save(state, tmp_path / 'old.pt')
    trainer(OptedConfig(epochs=1)).restore(tmp_path / 'old.pt')
    with pytest.raises(ValueError, match='another OptedConfig'):
        trainer(OptedConfig(epochs=1, train_backbone=True)).restore(tmp_path / 'old.pt')


def test_finetune_teacher_log_labels_with_the_logged_actions_and_a_checkpoint_with_its_teacher():
    from pathlib import Path

    from opted_teacher.lambda_labeller import TorchTeacher
    from opted_trainer.finetune import DEFAULT_TEACHER, _labeller
    scene = scene_with([], ego_speed=6.0, steps=81)
    bank = pack_scenes([scene])
    config = OptedConfig(label_horizon_steps=20)
    log = _labeller(Path('log'), bank, config)
    assert isinstance(log.teacher, LogReplayTeacher) and log.horizon_steps == 20
    # At a logged state its plan is the log's own continuation (6 m/s straight ahead).
    sim = Simulator(bank, 1)
    labels = log.label(np.zeros(2, np.int64), np.array([10, 30]),
                       sim.log_ego_state(np.zeros(2, np.int64), np.array([10, 30])),
                       np.array([0.5, 1.0, 2.0]))
    np.testing.assert_allclose(labels.waypoints[:, :, 0], [[3.0, 6.0, 12.0]] * 2, atol=0.05)
    np.testing.assert_allclose(labels.waypoints[:, :, 1], 0.0, atol=0.05)
    learned = _labeller(DEFAULT_TEACHER, bank, config)
    assert isinstance(learned.teacher, TorchTeacher) and learned.horizon_steps == 20
