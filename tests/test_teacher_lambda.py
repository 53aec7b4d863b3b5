"""Lambda, the labelling function: the teacher's rollouts from a student's state, its inference paths and batching."""
import os
from pathlib import Path

import numpy as np
import pytest
import torch
from hand_scenes import scene_with

from opted_sim.bank import pack_scenes
from opted_sim.scenes.womd import load_womd_file
from opted_sim.simulator import SimConfig, Simulator
from opted_teacher.labeller import LabelRequestError
from opted_teacher.lambda_labeller import Lambda, LogReplayTeacher, TorchTeacher
from opted_teacher.policy import ACTION_SCALE, TeacherConfig, build_teacher, load_teacher
from opted_teacher.ppo import obs_to_torch

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / 'data' / 'womd'
SHIPPED_TEACHER = ROOT / 'checkpoints' / 'teacher-attention' / 'teacher.pt'

from teacher_helpers import accelerating_scene, randomised


def test_lambda_with_a_log_replaying_teacher_returns_the_logged_future():
    scenes = load_womd_file(DATA / 'tfrecord-00000-of-01000_4.json.gz')
    bank = pack_scenes(scenes)
    sim = Simulator(bank, 1)
    labeller = Lambda(sim, LogReplayTeacher(), horizon_steps=40)
    steps = np.array([5, 20, 60])
    ego = sim.log_ego_state(np.zeros(3, np.int64), steps)
    times = 0.5 * np.arange(1, 9)
    labels = labeller.label(np.zeros(3, np.int64), steps, ego, times)
    # Expected: the logged rear-axle positions 0.5..4 s later, in base_link at the state.
    j = bank.ego_agent[0]
    for b, t0 in enumerate(steps):
        for h, dt in enumerate(times):
            k = t0 + int(round(dt * 10))
            if k >= bank.num_steps[0]:
                assert not labels.valid[b, h]
                continue
            yaw = bank.agent_yaw[j, k]
            rear = bank.agent_xy[j, k] - 1.425 * np.array([np.cos(yaw), np.sin(yaw)])
            x0, y0, yaw0 = ego[b, :3]
            d = rear - [x0, y0]
            local = [np.cos(yaw0) * d[0] + np.sin(yaw0) * d[1],
                     -np.sin(yaw0) * d[0] + np.cos(yaw0) * d[1]]
            assert labels.valid[b, h]
            np.testing.assert_allclose(labels.waypoints[b, h], local, atol=0.3)
    assert labels.valid[0].all() and not labels.valid[2, -1]        # step 60 + 4 s > 9 s log
    np.testing.assert_allclose(labels.action_mean, sim.expert_actions[0, steps])


def test_lambda_is_deterministic_and_validates_requests():
    bank = pack_scenes([scene_with([(40.0, 0.0, 0.0, 4.0, 2.0)])])
    sim = Simulator(bank, 1, SimConfig(max_agents=8, max_roads=16))
    model = build_teacher(TeacherConfig(width=16, heads=2))
    labeller = Lambda(sim, TorchTeacher(model), horizon_steps=20)
    ego = sim.log_ego_state(np.zeros(2, np.int64), np.array([0, 10]))
    first = labeller.label(np.zeros(2, np.int64), np.array([0, 10]), ego, [0.5, 1.0, 2.0])
    second = labeller.label(np.zeros(2, np.int64), np.array([0, 10]), ego, [0.5, 1.0, 2.0])
    np.testing.assert_array_equal(first.waypoints, second.waypoints)
    with pytest.raises(LabelRequestError, match=r'\(0, 2.0\]'):
        labeller.label(np.zeros(1, np.int64), np.array([0]), ego[:1], [1.0, 2.5])
    with pytest.raises(LabelRequestError, match='scenes'):
        labeller.label(np.array([3]), np.array([0]), ego[:1], [1.0])


def test_the_inference_gelu_matches_torch_to_float32_rounding():
    from opted_teacher.fused import _gelu
    x = np.concatenate([np.linspace(-12, 12, 4801), [-1e4, -6.0, 0.0, 1e-6, 6.0, 1e4]])
    fast = np.array([_gelu(np.float32(v)) for v in x], np.float64)
    exact = torch.nn.functional.gelu(torch.from_numpy(x)).numpy()          # float64 erf
    # erf within 4.3e-7 of the truth: GELU within |x| 2.2e-7 (+ rounding); the tails are x or 0.
    assert np.all(np.abs(fast - exact) <= 2.5e-7 * np.abs(x) + 1e-7)
    assert list(fast[[-6, -5, -4, -2, -1]]) == [0.0, 0.0, 0.0, 6.0, 1e4]


def test_attention_inference_equals_the_module_forward():
    import copy
    from opted_teacher.inference import AttentionInference
    model = randomised(build_teacher(TeacherConfig(width=32, heads=4))).eval()
    torch.manual_seed(2)
    agent_mask = torch.rand(64, 5) < 0.5
    agent_mask[0], agent_mask[1] = True, False
    road_mask = torch.rand(64, 7) < 0.7
    road_mask[1:3] = False
    road_type = torch.randint(-1, 10, (64, 7)).to(torch.int8)     # out of range: clamped
    obs = {'ego': torch.randn(64, 9), 'agents': torch.randn(64, 5, 7), 'agent_mask': agent_mask,
           'roads': torch.randn(64, 7, 7), 'road_type': road_type, 'road_mask': road_mask}
    fast = AttentionInference(model)
    fast_mean, fast_log_std = fast(obs)
    with torch.no_grad():
        mean, log_std, value, _ = model(obs)
        double = {k: v.double() if v.is_floating_point() else v for k, v in obs.items()}
        _, _, exact_value, _ = copy.deepcopy(model).double()(double)
        exact = copy.deepcopy(model).double()(double)[0]
    # Float32 rounding: as close to the float64 forward as the module's own float32 forward.
    bound = 2 * (mean.double() - exact).abs().max() + 1e-6 * exact.abs().max()
    assert (fast_mean.double() - exact).abs().max() <= bound
    torch.testing.assert_close(fast_log_std, log_std)
    both_mean, fast_value = fast.mean_and_value(obs)
    assert torch.equal(both_mean, fast_mean)
    value_bound = 2 * (value.double() - exact_value).abs().max() + 1e-6 * exact_value.abs().max()
    assert (fast_value.double() - exact_value).abs().max() <= value_bound
    # New input statistics refolded into the snapshot: what a fresh snapshot computes.
    with torch.no_grad():
        for norm in (model.ego_norm, model.agent_norm, model.road_norm):
            norm.mean.add_(0.3)
            norm.var.mul_(1.7)
    fast.fold_normalisation(model)
    fresh_mean, fresh_value = AttentionInference(model).mean_and_value(obs)
    refolded_mean, refolded_value = fast.mean_and_value(obs)
    assert torch.equal(refolded_mean, fresh_mean) and torch.equal(refolded_value, fresh_value)
    assert not torch.allclose(refolded_mean, fast_mean, atol=1e-3)


def test_folded_and_fused_attention_equal_the_reference_forward_and_its_gradients():
    import copy
    model = randomised(build_teacher(TeacherConfig(width=32, heads=4)))
    torch.manual_seed(3)
    agent_mask = torch.rand(64, 5) < 0.5
    agent_mask[0], agent_mask[1] = True, False
    road_mask = torch.rand(64, 7) < 0.7
    road_mask[1:3] = False
    obs = {'ego': torch.randn(64, 9), 'agents': torch.randn(64, 5, 7), 'agent_mask': agent_mask,
           'roads': torch.randn(64, 7, 7), 'road_type': torch.randint(-1, 10, (64, 7)),
           'road_mask': road_mask}
    obs['agents'][:32, :, 2] = 0.0                   # (the fused kernel skips zero inputs)
    exact_model = copy.deepcopy(model).double()
    exact_obs = {k: v.double() if v.is_floating_point() else v for k, v in obs.items()}

    def outputs_and_gradients(module, inputs, path):
        mean, _, value, _ = module(inputs, None, path)
        loss = (mean * torch.linspace(-1, 1, 2, dtype=mean.dtype)).sum() + value.square().sum()
        return [mean, value] + list(torch.autograd.grad(loss, list(module.parameters()),
                                                        allow_unused=True))

    exact = outputs_and_gradients(exact_model, exact_obs, 'reference')
    reference = outputs_and_gradients(model, obs, 'reference')
    for path in ('folded', 'fused'):
        for e, r, f in zip(exact, reference, outputs_and_gradients(model, obs, path)):
            if e is None:                                # log_std: not in this loss
                assert r is None and f is None
                continue
            # Float32 rounding: as close to the float64 reference as the float32 reference is.
            bound = 2 * (r.double() - e).abs().max() + 1e-6 * e.abs().max()
            assert (f.double() - e).abs().max() <= bound, path
    with pytest.raises(ValueError, match="path must be one of .* got 'fast'"):
        model(obs, None, 'fast')


def test_the_fused_gelu_derivative_is_the_derivative_of_its_gelu():
    from opted_teacher.fused import _gelu, _gelu_and_grad
    x = np.concatenate([np.linspace(-7, 7, 2801), [-6.0, 6.0]]).astype(np.float32)
    value, slope = np.array([_gelu_and_grad(v) for v in x]).T
    assert np.array_equal(value, [_gelu(v) for v in x])
    v = torch.from_numpy(x).double()
    exact = (0.5 * (1 + torch.erf(v / np.sqrt(2))) + v * torch.exp(-v ** 2 / 2)
             / np.sqrt(2 * np.pi)).numpy()
    assert np.abs(slope - exact).max() < 3e-6
    assert list(slope[-2:]) == [0.0, 1.0]


class _ModuleTeacher:
    """A teacher module's own forward (TorchTeacher before its inference path), batch at once."""

    def __init__(self, model):
        self.model = model

    def act(self, sim):
        with torch.no_grad():
            mean, log_std, _, _ = self.model(obs_to_torch(sim.obs))
            scale = torch.tensor(ACTION_SCALE)
            std = (log_std.exp() * scale).expand_as(mean)
            return (mean * scale).double().numpy(), std.double().numpy()


def test_lambda_labels_do_not_depend_on_the_batch_split():
    scenes = load_womd_file(DATA / 'tfrecord-00004-of-01000_157.json.gz')     # 5 ego-episodes
    bank = pack_scenes(scenes)
    sim = Simulator(bank, 1, SimConfig(max_agents=8, max_roads=16))
    model = randomised(build_teacher(TeacherConfig(width=16, heads=2)))
    with torch.no_grad():
        model.mean.weight.mul_(0.01)          # actions that vary, within the bounds
        model.mean.bias.zero_()
    states = np.repeat(np.arange(bank.num_scenes), 3)
    steps = np.tile([0, 30, 60], bank.num_scenes)
    ego = sim.log_ego_state(states, steps)
    times = 0.5 * np.arange(1, 9)

    reference = Lambda(sim, _ModuleTeacher(model), 40).label(states, steps, ego, times)
    assert np.ptp(reference.action_mean, 0).min() > 0.02            # the actions vary
    teacher = TorchTeacher(model)
    assert teacher.concurrent
    for workers in (1, 2, 5):
        labels = Lambda(sim, teacher, 40, workers=workers).label(states, steps, ego, times)
        np.testing.assert_allclose(labels.waypoints, reference.waypoints, atol=1e-5)
        np.testing.assert_allclose(labels.rollout, reference.rollout, atol=1e-5)
        np.testing.assert_array_equal(labels.valid, reference.valid)
        np.testing.assert_allclose(labels.action_mean, reference.action_mean, atol=1e-5)
        np.testing.assert_allclose(labels.action_std, reference.action_std, rtol=1e-6)
    empty = Lambda(sim, teacher, 40).label(states[:0], steps[:0], ego[:0], times)
    assert empty.waypoints.shape == (0, 8, 2) and empty.action_mean.shape == (0, 2)
    # The inference path follows the weights: changed in place, the actions change with them.
    with torch.no_grad():
        model.mean.bias.add_(0.1)
    moved = Lambda(sim, teacher, 40, workers=2).label(states, steps, ego, times)
    assert np.abs(moved.action_mean - reference.action_mean).min() > 1e-3


class _Stateful:
    """A teacher wrapper that records how many states each act call saw; not declared
    stateless, so Lambda drives every state all K steps."""

    def __init__(self, teacher):
        self.teacher, self.sizes = teacher, []

    def act(self, sim):
        self.sizes.append(sim.num_envs)
        return self.teacher.act(sim)


class _Counting(_Stateful):
    """The same, declared stateless (`concurrent`)."""

    concurrent = True


def test_lambda_acts_only_for_states_whose_log_has_steps_left():
    scenes = load_womd_file(DATA / 'tfrecord-00000-of-01000_4.json.gz')
    bank = pack_scenes(scenes)
    sim = Simulator(bank, 1)
    last = int(bank.num_steps[0]) - 1
    steps = np.array([last - 10, 5, last - 25, 30, last - 1])          # 10, 40, 25, 40, 1 left
    ego = sim.log_ego_state(np.zeros(5, np.int64), steps)
    times = 0.5 * np.arange(1, 9)
    counting = _Counting(LogReplayTeacher())
    labels = Lambda(sim, counting, 40, workers=1).label(np.zeros(5, np.int64), steps, ego, times)
    # One call at the states, then before step k + 1 for the states with more than k steps left.
    left = np.array([10, 40, 25, 40, 1])
    assert counting.sizes == [5] + [int(np.sum(left > k)) for k in range(1, 40)
                                    if np.sum(left > k)]
    # The same labels as driving every state all K steps: a teacher without `concurrent`.
    stateful = _Stateful(LogReplayTeacher())
    whole = Lambda(sim, stateful, 40).label(np.zeros(5, np.int64), steps, ego, times)
    assert stateful.sizes == [5] * 40
    for name in ('waypoints', 'valid', 'rollout', 'action_mean'):
        np.testing.assert_array_equal(getattr(labels, name), getattr(whole, name), err_msg=name)
    assert labels.valid[1].all() and labels.valid[0].sum() == 2 and not labels.valid[4].any()


def test_lambda_with_the_shipped_teacher_labels_as_its_module_does():
    from opted_teacher.lambda_labeller import teacher_sim_config
    model, payload = load_teacher(SHIPPED_TEACHER)
    bank = pack_scenes(load_womd_file(DATA / 'tfrecord-00004-of-01000_157.json.gz'))
    sim = Simulator(bank, 1, teacher_sim_config(payload))
    states = np.repeat(np.arange(bank.num_scenes), 30)
    steps = np.tile(np.arange(0, 90, 3), bank.num_scenes)
    ego = sim.log_ego_state(states, steps)
    times = 0.5 * np.arange(1, 9)
    reference = Lambda(sim, _ModuleTeacher(model), 40).label(states, steps, ego, times)
    labeller = Lambda(sim, TorchTeacher(model), 40)
    assert labeller._parts(len(states)) == (2 if (os.cpu_count() or 1) >= 2 else 1)
    labels = labeller.label(states, steps, ego, times)
    np.testing.assert_array_equal(labels.valid, reference.valid)
    np.testing.assert_allclose(labels.action_mean, reference.action_mean, atol=1e-4)
    # Float32 rounding moves the rollouts by micrometres, except where one passes that close to
    # an edge of the map's grid cells: the road-segment list of the observation changes there (1
    # of these 150 states, from 3.3 s on).
    error = np.abs(labels.waypoints - reference.waypoints).max((1, 2))
    assert np.mean(error > 1e-4) <= 0.02 and np.median(error) < 1e-5


def test_plan_following_teacher_tracks_the_log_through_the_mpc():
    from opted_sim.closed_loop import drive, evaluate
    from opted_teacher.plan_following import PlanFollowingTeacher
    bank = pack_scenes([scene_with([]), accelerating_scene()])
    config = SimConfig(max_agents=4, max_roads=8)
    policy = PlanFollowingTeacher(Lambda(Simulator(bank, 1, config), LogReplayTeacher(), 40))
    driven = drive(bank, policy, config)
    result = evaluate(driven)
    assert result['scene_score'] == 1.0 and result['offroad_rate'] == 0.0
    assert policy.fallbacks == 0
    err = np.linalg.norm(driven.batch.ego_xy - driven.batch.log_xy, axis=-1)
    assert err[0][driven.batch.alive[0]].max() < 0.05            # constant speed: on the log
    # Accelerating at 2 m/s^2: AlpaSim's cost (tracking only from 1 s, acceleration penalised)
    # front-loads the acceleration and, re-planned every step, runs ahead of the plan.
    assert err[1, 30] < 2.0 and err[1, -1] > err[1, 30]
