"""The vectorized study's waypoint student: its targets are the log's future in base_link, it
starts as a constant-velocity planner, behaviour cloning fits the logs, it drives through the
MPC, and one OPTED iteration lowers its loss on its own buffer."""
import copy

import numpy as np
import pytest
import torch

from hand_scenes import scene_with
from helpers import torch_threads


def _small(seed=0):
    from opted_student.vector_waypoint import VectorWaypointConfig, VectorWaypointStudent
    torch.manual_seed(seed)
    return VectorWaypointStudent(VectorWaypointConfig(width=16, heads=2))


def _sim(scenes, envs):
    from opted_sim.bank import BankConfig, pack_scenes
    from opted_sim.simulator import SimConfig, Simulator
    return Simulator(pack_scenes(scenes, BankConfig(cell_segments=64)), envs,
                     SimConfig(max_agents=32, max_roads=64))


def test_targets_are_the_logged_future_and_the_untrained_student_plans_constant_velocity():
    from opted_student.vector_waypoint import logged_waypoint_dataset
    model = _small()
    sim = _sim([scene_with([], ego_speed=8.0, steps=60)], 1)
    obs, targets = logged_waypoint_dataset(sim, model.config.times, stride=5)
    # states 0, 5, ..., up to the last whose 4 s future is logged (t + 40 <= 59)
    assert len(targets) == 4
    expected = np.zeros((8, 2))
    expected[:, 0] = 8.0 * model.config.times
    np.testing.assert_allclose(targets.numpy(), np.broadcast_to(expected, targets.shape),
                               atol=1e-3)
    with torch.no_grad():
        plan = model(obs)       # zero-initialised head: straight ahead at the observed speed
    np.testing.assert_allclose(plan.numpy(), targets.numpy(), atol=1e-3)


def test_behaviour_cloning_fits_the_logs_and_the_student_drives_through_the_mpc():
    from opted_sim.metrics import MetricsConfig
    from opted_sim.simulator import SimConfig
    from opted_student.vector_waypoint import (behaviour_clone, logged_waypoint_dataset,
                                               open_loop_ade, score_waypoint_student)
    from opted_sim.scenes.sources import load_scene_set
    model = _small()
    sim = _sim(load_scene_set('gen:pretrain:6:1'), 6)
    obs, targets = logged_waypoint_dataset(sim, model.config.times)
    before = open_loop_ade(model, obs, targets)
    with torch_threads(1):
        losses = behaviour_clone(model, obs, targets, epochs=30, batch=128, lr=3e-3)
    after = open_loop_ade(model, obs, targets)
    assert losses[-1] < 0.8 * losses[0]
    assert after < 0.8 * before, (before, after)
    out = score_waypoint_student(model.eval(), sim.bank, SimConfig(max_agents=32, max_roads=64),
                                 MetricsConfig())
    assert 0.0 <= out['scene_score'] <= 1.0 and out['plans_rejected'] == 0


def test_checkpoint_round_trip_and_bad_file(tmp_path):
    from opted_student.vector_waypoint import load_waypoint_student, save_waypoint_student
    model = _small(3)
    with torch.no_grad():
        model.head.bias.add_(0.1)
    save_waypoint_student(tmp_path / 's.pt', model, {'role': 'waypoint-student'})
    loaded, payload = load_waypoint_student(tmp_path / 's.pt')
    assert payload['role'] == 'waypoint-student'
    for k, v in model.state_dict().items():
        assert torch.equal(v, loaded.state_dict()[k]), k
    torch.save({'format': 'something-else'}, tmp_path / 'other.pt')
    with pytest.raises(ValueError, match="other.pt: not an OPTED vectorized waypoint student checkpoint"):
        load_waypoint_student(tmp_path / 'other.pt')


def test_one_opted_iteration_lowers_the_loss_on_its_own_buffer():
    from opted_sim.simulator import SimConfig, Simulator
    from opted_teacher.lambda_labeller import Lambda, LogReplayTeacher
    from opted_trainer.opted import OptedConfig
    from opted_trainer.opted_waypoint import WaypointOptedTrainer
    from opted_sim.scenes.sources import load_scene_set
    model = _small(1)
    with torch.no_grad():       # a student that plans away from the log: something to learn
        model.head.bias.copy_(torch.tensor([0.0, 0.3] * 8))
    sim = _sim(load_scene_set('gen:target:3:1'), 1)
    config = SimConfig(max_agents=32, max_roads=64)
    labeller = Lambda(Simulator(sim.bank, 1, config), LogReplayTeacher(), 40)
    trainer = WaypointOptedTrainer(model, labeller, sim.bank, OptedConfig(
        scenes_per_iteration=3, updates_per_iteration=30, batch=64, lr=3e-3, epochs=1), config)
    untrained = copy.deepcopy(model)
    with torch_threads(1):
        stats = trainer.train_iteration()
    assert stats['episodes'] == 3 and len(trainer.buffer) == 3
    assert stats['states'] == trainer.buffer.states
    rows = {f: torch.cat([r[f] for r in trainer.buffer.rollouts]) for f in trainer.buffer.FIELDS}
    assert rows['valid'].any() and not rows['valid'].all()   # labels stop at each log's end
    with torch.no_grad():
        after = trainer.loss(rows).item()
        trainer.student = untrained
        before = trainer.loss(rows).item()
    assert after < 0.7 * before, (before, after)
