"""Teacher core: GAE, policies, PPO learning and resuming, and Lambda."""
import dataclasses
import os
from pathlib import Path

import numpy as np
import pytest
import torch
from hand_scenes import scene_with

from opted_sim.bank import pack_scenes
from opted_sim.rewards import DenseRouteReward
from opted_sim.scenes.model import AgentLogs
from opted_sim.scenes.womd import load_womd_file
from opted_sim.simulator import SimConfig, Simulator
from opted_teacher.bc_init import logged_demonstrations
from opted_teacher.labeller import LabelRequestError
from opted_teacher.lambda_labeller import Lambda, LogReplayTeacher, TorchTeacher
from opted_teacher.policy import ACTION_SCALE, TeacherConfig, build_teacher, load_teacher
from opted_teacher.ppo import PPOConfig, PPOTrainer, gae, obs_to_torch, resolve_device

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / 'data' / 'womd'
SHIPPED_TEACHER = ROOT / 'checkpoints' / 'teacher-attention' / 'teacher.pt'


def test_gae_matches_a_hand_computed_case():
    # Two steps, one env; the episode is truncated after step 1 and bootstrapped with V = 4.
    rewards = torch.tensor([[1.0], [2.0]])
    values = torch.tensor([[0.5], [1.0]])
    next_values = torch.tensor([[1.0], [4.0]])
    end = torch.tensor([[0.0], [1.0]])
    adv, ret = gae(rewards, values, next_values, end, gamma=0.9, lam=0.8)
    d1 = 2.0 + 0.9 * 4.0 - 1.0                      # 4.6
    d0 = 1.0 + 0.9 * 1.0 - 0.5                      # 1.4
    assert adv[1, 0].item() == pytest.approx(d1)
    assert adv[0, 0].item() == pytest.approx(d0 + 0.9 * 0.8 * d1)
    assert ret[0, 0].item() == pytest.approx(d0 + 0.72 * d1 + 0.5)
    # A reset stops the recursion: the step before an episode end sees nothing after it.
    adv2, _ = gae(rewards, values, next_values, torch.tensor([[1.0], [1.0]]), 0.9, 0.8)
    assert adv2[0, 0].item() == pytest.approx(d0)


@pytest.mark.parametrize('kind', ['attention', 'puffer'])
def test_policies_handle_empty_scenes_and_round_trip(tmp_path, kind):
    model = build_teacher(TeacherConfig(kind=kind))
    obs = {'ego': torch.randn(3, 9), 'agents': torch.randn(3, 5, 7),
           'agent_mask': torch.tensor([[True] * 5, [False] * 5, [True, False, True, False, False]]),
           'roads': torch.randn(3, 6, 7), 'road_type': torch.randint(0, 8, (3, 6)),
           'road_mask': torch.zeros(3, 6, dtype=torch.bool)}
    mean, log_std, value, state = model(obs, model.initial_state(3))
    assert mean.shape == (3, 2) and value.shape == (3,) and torch.isfinite(mean).all()
    path = tmp_path / 'teacher.pt'
    from opted_teacher.policy import save_teacher
    save_teacher(path, model)
    loaded, payload = load_teacher(path)
    again = loaded(obs, loaded.initial_state(3))
    torch.testing.assert_close(again[0], mean)
    (tmp_path / 'bad.pt').write_bytes(b'not a checkpoint')
    with pytest.raises(ValueError, match='bad.pt'):
        load_teacher(tmp_path / 'bad.pt')


def _accelerating_scene():
    """The log starts at rest and accelerates at 2 m/s^2 along a straight road."""
    scene = scene_with([], ego_speed=0.0)
    t = np.arange(scene.num_steps) * 0.1
    a = scene.agents
    xy = a.xy.copy()
    vel = a.velocity.copy()
    xy[0, :, 0] = t ** 2
    vel[0, :, 0] = 2.0 * t
    agents = AgentLogs(xy=xy, yaw=a.yaw, velocity=vel, valid=a.valid, length=a.length,
                       width=a.width, height=a.height, types=a.types, ids=a.ids)
    return type(scene)(scene_id='accelerate#0', source='test', origin=scene.origin,
                       roads=scene.roads, agents=agents, lights=scene.lights, ego_index=0)


def test_ppo_learns_to_drive_along_the_route():
    torch.set_num_threads(1)
    bank = pack_scenes([_accelerating_scene()])
    sim = Simulator(bank, 16, SimConfig(max_agents=4, max_roads=8))
    trainer = PPOTrainer(sim, DenseRouteReward(), PPOConfig(num_envs=16, rollout_steps=90,
                                                            lr=3e-3, epochs=4, seed=1),
                         TeacherConfig(width=32, heads=2))
    returns = []
    for _ in range(30):
        trainer.train_iteration()
        returns.append(np.mean(trainer.finished_returns[-16:]))   # one episode per env
    # Standing still earns nothing; following the log earns the whole route (return ~1).
    assert returns[0] < 0.3
    assert max(returns[-5:]) > 0.7, returns


def test_resumed_training_matches_uninterrupted_training(tmp_path):
    torch.set_num_threads(1)
    bank = pack_scenes([_accelerating_scene(), scene_with([(40.0, 0.0, 0.0, 4.0, 2.0)])])
    config = PPOConfig(num_envs=4, rollout_steps=16, minibatches=2, seed=3)
    teacher = TeacherConfig(width=16, heads=2)

    def fresh():
        return PPOTrainer(Simulator(bank, 4, SimConfig(max_agents=4, max_roads=8)),
                          DenseRouteReward(), config, teacher)
    straight = fresh()
    for _ in range(3):
        straight.train_iteration()
    interrupted = fresh()
    interrupted.train_iteration()
    interrupted.save(tmp_path / 'ckpt.pt')
    resumed = fresh()
    resumed.restore(tmp_path / 'ckpt.pt')
    for _ in range(2):
        resumed.train_iteration()
    for a, b in zip(straight.model.state_dict().values(), resumed.model.state_dict().values()):
        torch.testing.assert_close(a, b)
    np.testing.assert_array_equal(straight.sim.state.ego, resumed.sim.state.ego)


def test_devices_are_resolved_or_refused_by_name():
    assert resolve_device('cpu') == torch.device('cpu')
    assert resolve_device('auto').type == ('cuda' if torch.cuda.is_available() else 'cpu')
    with pytest.raises(ValueError, match="device 'gpu0'"):
        resolve_device('gpu0')
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="device 'cuda': torch sees no CUDA GPU"):
            resolve_device('cuda')


@pytest.mark.skipif(not torch.cuda.is_available(), reason='needs a CUDA GPU')
@pytest.mark.parametrize('kind', ['attention', 'puffer'])
def test_ppo_on_cuda_collects_as_on_the_cpu_and_resumes_there(tmp_path, kind):
    # Same seed and draws: the first rollout on the GPU is the CPU's up to float rounding;
    # a GPU checkpoint resumes on the CPU.
    torch.set_num_threads(1)
    bank = pack_scenes([_accelerating_scene(), scene_with([(40.0, 0.0, 0.0, 4.0, 2.0)])])
    config = PPOConfig(num_envs=4, rollout_steps=16, minibatches=2, seed=3, bptt_steps=4,
                       bc_coef=0.1)
    demos = logged_demonstrations(Simulator(bank, 2, SimConfig(max_agents=4, max_roads=8)))
    trainers, rollouts = [], []
    for device in ('cpu', 'cuda'):              # (each seeds torch's generator, then draws)
        trainers.append(PPOTrainer(Simulator(bank, 4, SimConfig(max_agents=4, max_roads=8)),
                                   DenseRouteReward(), config,
                                   TeacherConfig(kind=kind, width=16, heads=2), device=device))
        trainers[-1].set_demonstrations(*demos)
        rollouts.append(trainers[-1].collect())
    for name in ('actions', 'values', 'rewards', 'next_values'):
        torch.testing.assert_close(getattr(rollouts[0], name), getattr(rollouts[1], name),
                                   rtol=1e-3, atol=1e-3, msg=name)
    stats = trainers[1].update(rollouts[1])
    assert np.isfinite(stats['value_loss']) and np.isfinite(stats['bc_loss'])
    trainers[1].train_iteration()
    trainers[1].save(tmp_path / 'ckpt.pt')
    trainers[0].restore(tmp_path / 'ckpt.pt')
    trainers[0].train_iteration()


def test_running_norm_tracks_the_statistics_of_every_valid_token_seen():
    from opted_teacher.policy import RunningNorm
    rng = np.random.default_rng(4)
    norm = RunningNorm(3)
    seen = []
    for _ in range(3):
        x = rng.normal([5.0, -40.0, 0.0], [2.0, 30.0, 1e-3], (16, 8, 3)).astype(np.float32)
        mask = rng.random((16, 8)) < 0.4
        norm.update(torch.from_numpy(x), torch.from_numpy(mask))
        seen.append(x[mask])
    norm.update(torch.zeros(4, 8, 3), torch.zeros(4, 8, dtype=torch.bool))   # nothing valid
    everything = np.concatenate(seen).astype(np.float64)
    # Chan et al.'s combination is exact: all valid rows at once, after the prior (count 1e-4,
    # mean 0, variance 1) the norm starts from.
    n0, n = 1e-4, len(everything)
    mean = everything.mean(0) * n / (n + n0)
    var = (n0 + n * everything.var(0) + everything.mean(0) ** 2 * n0 * n / (n + n0)) / (n + n0)
    np.testing.assert_allclose(norm.mean.numpy(), mean, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(norm.var.numpy(), var, rtol=1e-4)
    assert norm.count.item() == pytest.approx(n, abs=1e-3)


def test_annealed_learning_rate_falls_linearly_to_zero_and_resumes_on_schedule(tmp_path):
    torch.set_num_threads(1)
    bank = pack_scenes([_accelerating_scene()])
    config = PPOConfig(num_envs=4, rollout_steps=8, minibatches=2, lr=1e-3, seed=3,
                       anneal_iterations=4)

    def fresh():
        return PPOTrainer(Simulator(bank, 4, SimConfig(max_agents=4, max_roads=8)),
                          DenseRouteReward(), config, TeacherConfig(width=16, heads=2))
    trainer = fresh()
    rates = [trainer.train_iteration()['lr'] for _ in range(5)]
    assert rates == pytest.approx([1e-3, 7.5e-4, 5e-4, 2.5e-4, 0.0])
    start = {k: v.clone() for k, v in trainer.model.state_dict().items()}
    trainer.train_iteration()                          # lr 0: Adam moves nothing
    for k, v in trainer.model.state_dict().items():
        if 'norm' not in k:                            # (input statistics still update)
            torch.testing.assert_close(v, start[k], rtol=0, atol=0)
    interrupted = fresh()
    interrupted.train_iteration()
    interrupted.save(tmp_path / 'ckpt.pt')
    resumed = fresh()
    resumed.restore(tmp_path / 'ckpt.pt')
    assert resumed.train_iteration()['lr'] == pytest.approx(7.5e-4)
    constant = PPOTrainer(Simulator(bank, 4, SimConfig(max_agents=4, max_roads=8)),
                          DenseRouteReward(), dataclasses.replace(config, anneal_iterations=0),
                          TeacherConfig(width=16, heads=2))
    assert 'lr' not in constant.train_iteration()            # (old runs' logs keep their columns)
    assert constant.optimiser.param_groups[0]['lr'] == 1e-3


def test_update_gradients_do_not_depend_on_the_chunk_split_or_the_worker_shards():
    # PPOTrainer.chunk only splits each minibatch's forward and backward passes, and with two
    # torch threads each pass runs in row shards on the worker threads (fused token kernels
    # there, torch's folded path in the collecting thread), the human-regularisation term too.
    # (The rollouts run through the inference path, in one shard of 4 rows here.)
    bank = pack_scenes([_accelerating_scene(), scene_with([(40.0, 0.0, 0.0, 4.0, 2.0)])])
    config = PPOConfig(num_envs=4, rollout_steps=16, minibatches=2, seed=3, bc_coef=0.5,
                       bc_batch=16)
    demo_sim = Simulator(bank, 4, SimConfig(max_agents=4, max_roads=8))
    demo_obs = {k: v.clone() for k, v in obs_to_torch(demo_sim.obs).items()}
    demo_actions = torch.linspace(-1, 1, 8).reshape(4, 2)
    runs = []
    # whole minibatches of 32 rows; 5+5+...+2; whole, in 2 shards of 16 rows
    for chunk, threads in ((10 ** 9, 1), (5, 1), (10 ** 9, 2)):
        torch.set_num_threads(threads)
        trainer = PPOTrainer(Simulator(bank, 4, SimConfig(max_agents=4, max_roads=8)),
                             DenseRouteReward(), config, TeacherConfig(width=16, heads=2))
        trainer.chunk, trainer.min_shard_rows = chunk, 4
        trainer.set_demonstrations(demo_obs, demo_actions)
        assert len(trainer._shards(torch.arange(32), 1)) == threads
        runs.append((trainer, [trainer.train_iteration() for _ in range(2)]))
    torch.set_num_threads(1)
    (whole, whole_stats), *others = runs
    for split, split_stats in others:
        for a, b in zip(whole.model.state_dict().values(), split.model.state_dict().values()):
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
        for key in ('approx_kl', 'clipfrac', 'policy_loss', 'value_loss', 'entropy', 'bc_loss'):
            assert split_stats[-1][key] == pytest.approx(whole_stats[-1][key], rel=1e-4,
                                                         abs=1e-7)


@pytest.mark.parametrize('seed', [1, 2, 3])
def test_the_fast_rollout_collects_what_the_module_would_in_any_number_of_shards(seed):
    # PPOTrainer.collect: the envs in row shards on two worker threads (each a Simulator.shard,
    # stepped and reset by its thread), the attention teacher through AttentionInference
    # (_rollout_policy). Every draw is made per env before the rollout, so the same seed gives
    # the same rollout as the module's forward on one thread, up to float32 rounding. The
    # weights are drawn at the scale of an initialised layer (0.25 = 1/sqrt(width)); at twice
    # that the network saturates and a rounding difference can flip a step of a 96-step rollout,
    # which is chaos of the closed loop, not a difference of the two paths.
    bank = pack_scenes([_accelerating_scene(), scene_with([(40.0, 0.0, 0.0, 4.0, 2.0)])])
    rollouts = []
    for fast, threads in ((False, 1), (True, 2), (False, 2)):
        torch.set_num_threads(threads)
        trainer = PPOTrainer(Simulator(bank, 8, SimConfig(max_agents=4, max_roads=8)),
                             DenseRouteReward(), PPOConfig(num_envs=8, rollout_steps=96, seed=5),
                             TeacherConfig(width=16, heads=2))
        _randomised(trainer.model, seed, scale=0.25)
        trainer.fast_rollout, trainer.min_shard_rows = fast, 4
        assert len(trainer._shards(torch.arange(8), 1)) == threads
        rollouts.append((trainer, trainer.collect(), trainer.sim.state.copy()))
    torch.set_num_threads(1)
    (module, slow, end_state), *others = rollouts
    assert module._rollout_policy() is module.model
    assert others[0][0]._rollout_policy() is not others[0][0].model
    assert slow.ends.sum() > 0                         # truncations and their bootstraps
    for trainer, quick, state in others:
        for name in ('actions', 'log_probs', 'values', 'rewards', 'next_values', 'ends'):
            torch.testing.assert_close(getattr(slow, name), getattr(quick, name), rtol=1e-4,
                                       atol=1e-4, msg=name)
        for key, value in slow.obs.items():
            torch.testing.assert_close(value, quick.obs[key], rtol=1e-4, atol=1e-4, msg=key)
        np.testing.assert_array_equal(state.scene, end_state.scene)    # the same resets
        np.testing.assert_allclose(state.ego, end_state.ego, rtol=1e-4, atol=1e-4)
        assert trainer.finished_returns == pytest.approx(module.finished_returns, rel=1e-4)
        for a, b in zip(module.model.state_dict().values(), trainer.model.state_dict().values()):
            torch.testing.assert_close(a, b)              # the same running statistics


def _observed_steps(envs: int, steps: int):
    """obs_to_torch of `steps` consecutive observations of `envs` envs, stacked (envs, steps)."""
    bank = pack_scenes([_accelerating_scene(), scene_with([(40.0, 0.0, 0.0, 4.0, 2.0)])])
    sim = Simulator(bank, envs, SimConfig(max_agents=4, max_roads=8))
    sim.reset(np.arange(envs) % 2)
    seen = []
    for _ in range(steps):
        seen.append(obs_to_torch(sim.obs))
        sim.step(np.tile([1.0, 0.05], (envs, 1)))
    return {k: torch.stack([o[k] for o in seen], 1) for k in seen[0]}


def test_lstm_unroll_equals_stepping_and_back_propagates_until_a_reset():
    torch.manual_seed(0)
    model = build_teacher(TeacherConfig(kind='puffer', width=16, hidden=8))
    obs = _observed_steps(3, 5)
    state = tuple(torch.randn(3, 8) for _ in range(2))
    resets = torch.zeros(3, 5, dtype=torch.bool)
    resets[1, 2] = True                           # sequence 1: an episode ended after step 1
    mean, _, value, last = model.unroll(obs, state, resets)
    h = state
    for j in range(5):
        keep = (~resets[:, j]).float()[:, None]
        m_j, _, v_j, h = model({k: v[:, j] for k, v in obs.items()},
                               tuple(s * keep for s in h))
        torch.testing.assert_close(mean[:, j], m_j)
        torch.testing.assert_close(value[:, j], v_j)
    torch.testing.assert_close(last[0], h[0])
    # The last value depends on the first step's inputs through the LSTM state, except across
    # a reset; the state a sequence starts from gets a gradient the same way.
    ego = obs['ego'].clone().requires_grad_(True)
    start = tuple(s.clone().requires_grad_(True) for s in state)
    _, _, value, _ = model.unroll({**obs, 'ego': ego}, start, resets)
    value[:, -1].sum().backward()
    first = ego.grad[:, 0].abs().sum(-1)
    assert first[0] > 0 and first[2] > 0 and first[1] == 0
    assert start[0].grad[1].abs().sum() == 0 and start[0].grad[0].abs().sum() > 0


def test_sequence_bptt_ppo_trains_and_checks_its_length():
    torch.set_num_threads(1)
    bank = pack_scenes([_accelerating_scene(), scene_with([(40.0, 0.0, 0.0, 4.0, 2.0)])])
    teacher = TeacherConfig(kind='puffer', width=16, hidden=8)

    def trainer(**kw):
        return PPOTrainer(Simulator(bank, 4, SimConfig(max_agents=4, max_roads=8)),
                          DenseRouteReward(), PPOConfig(num_envs=4, rollout_steps=16,
                                                        minibatches=2, seed=3, **kw), teacher)
    one = trainer()                   # (each trainer seeds torch's global generator)
    one_stats = [one.train_iteration() for _ in range(2)]
    seq = trainer(bptt_steps=8)
    start = {k: v.clone() for k, v in seq.model.state_dict().items()}
    stats = list(zip(one_stats, [seq.train_iteration() for _ in range(2)]))
    for _, b in stats:
        assert all(np.isfinite(b[k]) for k in ('approx_kl', 'policy_loss', 'value_loss'))
    # Both collect the same first rollout; their updates differ (the gradient crosses steps).
    assert stats[0][0]['mean_reward'] == stats[0][1]['mean_reward']
    assert stats[0][0]['policy_loss'] != stats[0][1]['policy_loss']
    assert any(not torch.equal(start[k], v) for k, v in seq.model.state_dict().items())
    with pytest.raises(ValueError, match='bptt_steps=5 must be >= 1 and divide rollout_steps=16'):
        trainer(bptt_steps=5)


def test_random_starts_spread_over_the_log_and_keep_its_last_seconds():
    bank = pack_scenes([_accelerating_scene(), scene_with([(40.0, 0.0, 0.0, 4.0, 2.0)])])

    def trainer(**kw):
        return PPOTrainer(Simulator(bank, 64, SimConfig(max_agents=4, max_roads=8)),
                          DenseRouteReward(), PPOConfig(num_envs=64, seed=1, **kw),
                          TeacherConfig(width=16, heads=2))
    assert (trainer().sim.state.start == 0).all()
    late = trainer(random_start_s=20.0).sim.state      # capped by the 3 s of log kept
    spread = trainer(random_start_s=2.0).sim.state
    last = bank.num_steps[late.scene] - 1
    assert late.start.max() <= (last - 30).max() and late.start.max() > 20
    assert spread.start.max() <= 20 and len(np.unique(spread.start)) > 10
    np.testing.assert_array_equal(spread.t, spread.start)
    # the ego is placed on its logged state there, and route completion counts from there
    sim = Simulator(bank, 64, SimConfig(max_agents=4, max_roads=8))
    np.testing.assert_allclose(spread.ego, sim.log_ego_state(spread.scene, spread.start))


def test_perturbed_starts_move_a_fraction_of_episodes_sideways_off_the_log():
    bank = pack_scenes([_accelerating_scene(), scene_with([(40.0, 0.0, 0.0, 4.0, 2.0)])])
    trainer = PPOTrainer(Simulator(bank, 256, SimConfig(max_agents=4, max_roads=8)),
                         DenseRouteReward(), PPOConfig(num_envs=256, seed=1, perturb_fraction=0.5,
                                                       perturb_lateral_m=2.0,
                                                       perturb_yaw_rad=0.2),
                         TeacherConfig(width=16, heads=2))
    st = trainer.sim.state
    log = trainer.sim.log_ego_state(st.scene, st.t)
    offset = st.ego[:, :2] - log[:, :2]
    moved = np.linalg.norm(offset, axis=1) > 1e-9
    assert 0.35 < moved.mean() < 0.65
    # sideways: perpendicular to the logged heading, within the bound; turned within its bound
    heading = np.stack([np.cos(log[:, 2]), np.sin(log[:, 2])], 1)
    np.testing.assert_allclose((offset * heading).sum(1), 0.0, atol=1e-9)
    assert np.abs(offset).max() <= 2.0 + 1e-9 and np.linalg.norm(offset, axis=1).max() > 1.5
    turn = st.ego[:, 2] - log[:, 2]
    assert np.abs(turn).max() <= 0.2 + 1e-9 and np.all(turn[~moved] == 0)
    np.testing.assert_array_equal(st.ego[~moved], log[~moved])
    # the route and goal count from the perturbed start, and episodes run from there
    np.testing.assert_array_equal(st.start, st.t)
    trainer.train_iteration()


def test_value_warmup_moves_only_the_value_head_and_fits_it():
    torch.set_num_threads(1)
    bank = pack_scenes([_accelerating_scene(), scene_with([(40.0, 0.0, 0.0, 4.0, 2.0)])])
    config = PPOConfig(num_envs=4, rollout_steps=16, minibatches=2, seed=3,
                       value_warmup_iterations=2)
    trainer = PPOTrainer(Simulator(bank, 4, SimConfig(max_agents=4, max_roads=8)),
                         DenseRouteReward(), config, TeacherConfig(width=16, heads=2))
    # (parameters: the input normalisers' running statistics update as in any iteration)
    start = {k: v.detach().clone() for k, v in trainer.model.named_parameters()}
    rollout = trainer.collect()
    _, returns = gae(rollout.rewards, rollout.values, rollout.next_values, rollout.ends,
                     config.gamma, config.gae_lambda)

    def value_error():          # on this rollout's states, against its returns
        with torch.no_grad():
            value = trainer.model({k: v.flatten(0, 1) for k, v in rollout.obs.items()}, None)[2]
        return float(((value - returns.flatten()) ** 2).mean())
    errors = [value_error()]
    for _ in range(2):                              # the two warm-up iterations
        trainer.update(rollout)
        trainer.iteration += 1
        errors.append(value_error())
    after = dict(trainer.model.named_parameters())
    moved = {k for k in start if not torch.equal(start[k], after[k])}
    assert moved and all(k.startswith('value.') for k in moved), moved
    assert errors[2] < errors[1] < errors[0], errors
    trainer.train_iteration()                       # warm-up over: the policy learns too
    assert any(not torch.equal(start[k], v) for k, v in trainer.model.named_parameters()
               if not k.startswith('value.'))
    # With fixed input statistics, nothing but the value head moves during a warm-up at all.
    frozen = PPOTrainer(Simulator(bank, 4, SimConfig(max_agents=4, max_roads=8)),
                        DenseRouteReward(), dataclasses.replace(config, update_normalisation=False),
                        TeacherConfig(width=16, heads=2))
    before = {k: v.clone() for k, v in frozen.model.state_dict().items()}
    frozen.train_iteration()
    changed = {k for k, v in frozen.model.state_dict().items() if not torch.equal(before[k], v)}
    assert changed and all(k.startswith('value.') for k in changed), changed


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


def _randomised(model, seed=1, scale=0.5):
    """Every parameter and normalisation statistic away from its initial value."""
    torch.manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.normal_(0.0, scale)
        for norm in (model.ego_norm, model.agent_norm, model.road_norm):
            norm.mean.normal_(0.0, 1.0)
            norm.var.uniform_(0.5, 2.0)
    return model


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
    model = _randomised(build_teacher(TeacherConfig(width=32, heads=4))).eval()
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
    model = _randomised(build_teacher(TeacherConfig(width=32, heads=4)))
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
    model = _randomised(build_teacher(TeacherConfig(width=16, heads=2)))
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


def test_behaviour_cloning_warm_start_fits_the_logged_actions():
    from opted_teacher.bc_init import behaviour_clone, logged_dataset
    torch.manual_seed(0)
    bank = pack_scenes([_accelerating_scene(), scene_with([])])
    sim = Simulator(bank, 2, SimConfig(max_agents=4, max_roads=8))
    obs, actions = logged_dataset(sim, stride=2)
    assert len(actions) == 2 * 45
    np.testing.assert_allclose(actions[:2, 0].numpy(), [0.5, 0.0], atol=0.05)  # 2 m/s^2 / 4
    model = build_teacher(TeacherConfig(width=16, heads=2))
    losses = behaviour_clone(model, obs, actions, epochs=40, batch=32)
    assert losses[-1] < 0.1 * losses[0]


def test_human_regularised_ppo_pulls_the_policy_to_the_logged_actions_and_resumes(tmp_path):
    torch.set_num_threads(1)
    bank = pack_scenes([_accelerating_scene(), scene_with([(40.0, 0.0, 0.0, 4.0, 2.0)])])
    obs, actions, weights = logged_demonstrations(
        Simulator(bank, 2, SimConfig(max_agents=4, max_roads=8)), min_speed=1.0)
    # the accelerating car starts from 0 m/s: its first steering (speed < 1 m/s) is not trusted
    assert weights[0].tolist() == [1.0, 0.0] and weights[:, 0].all()
    assert weights[:, 1].sum() > 0.8 * len(weights)

    def trainer(bc_coef):
        t = PPOTrainer(Simulator(bank, 4, SimConfig(max_agents=4, max_roads=8)),
                       DenseRouteReward(), PPOConfig(num_envs=4, rollout_steps=16, minibatches=2,
                                                     epochs=2, seed=3, lr=3e-3, bc_coef=bc_coef,
                                                     bc_batch=64),
                       TeacherConfig(width=16, heads=2))
        if bc_coef:
            t.set_demonstrations(obs, actions, weights)
        return t

    def imitation_error(t):
        with torch.no_grad():
            return float(((t.model(obs, t.model.initial_state(len(actions)))[0] - actions) ** 2
                          ).mean())
    plain, regularised = trainer(0.0), trainer(10.0)
    start = imitation_error(plain)
    assert start == pytest.approx(imitation_error(regularised))     # same seed, same network
    for _ in range(6):
        plain.train_iteration()
        stats = regularised.train_iteration()
    assert stats['bc_loss'] > 0
    assert imitation_error(regularised) < 0.5 * start
    assert imitation_error(regularised) < 0.5 * imitation_error(plain)
    # the demonstrations' minibatches come from the run's rng: a resumed run is the same run
    straight = trainer(10.0)          # (the two above drew interleaved from torch's global rng)
    for _ in range(6):
        straight.train_iteration()
    interrupted = trainer(10.0)
    for _ in range(4):
        interrupted.train_iteration()
    interrupted.save(tmp_path / 'ckpt.pt')
    resumed = trainer(10.0)
    resumed.restore(tmp_path / 'ckpt.pt')
    for _ in range(2):
        resumed.train_iteration()
    for a, b in zip(straight.model.state_dict().values(), resumed.model.state_dict().values()):
        torch.testing.assert_close(a, b)
    with pytest.raises(ValueError, match='set_demonstrations'):
        _without_demonstrations(bank)


def _without_demonstrations(bank):
    t = PPOTrainer(Simulator(bank, 4, SimConfig(max_agents=4, max_roads=8)), DenseRouteReward(),
                   PPOConfig(num_envs=4, rollout_steps=16, bc_coef=1.0),
                   TeacherConfig(width=16, heads=2))
    t.train_iteration()


def test_plan_following_teacher_tracks_the_log_through_the_mpc():
    from opted_sim.closed_loop import drive, evaluate
    from opted_teacher.plan_following import PlanFollowingTeacher
    bank = pack_scenes([scene_with([]), _accelerating_scene()])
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


def test_a_resumed_run_drops_the_log_rows_after_its_checkpoint(tmp_path):
    from opted_common.logs import truncate_log, write_log_row
    log = tmp_path / 'log.csv'
    for i in range(1, 6):       # a run killed after logging iteration 5, checkpointed at 3
        write_log_row(log, {'approx_kl': 0.01 * i, 'iteration': i, 'env_steps': 100 * i})
    assert truncate_log(log, 3) == 2
    text = log.read_text().splitlines()
    assert text[0] == 'approx_kl,iteration,env_steps'
    assert [line.split(',')[1] for line in text[1:]] == ['1', '2', '3']
    write_log_row(log, {'approx_kl': 0.04, 'iteration': 4, 'env_steps': 400})   # resumed
    assert [line.split(',')[1] for line in log.read_text().splitlines()[1:]] == ['1', '2', '3', '4']
    assert truncate_log(log, 10) == 0 and truncate_log(tmp_path / 'none.csv', 1) == 0


def test_a_teacher_trained_with_its_goal_past_the_log_end_labels_with_it(tmp_path):
    """train-teacher --goal-beyond-end-m, --goal-observation and --view-fov-deg are recorded in
    the checkpoint; Lambda and evaluate drive the teacher with them, and an explicit goal distance
    overrides."""
    from opted_sim.bank import pack_scenes
    from opted_sim.scenes.sources import load_scene_set
    from opted_teacher import train
    from opted_teacher.lambda_labeller import lambda_from_checkpoint, teacher_sim_config
    from opted_teacher.policy import load_teacher
    run = tmp_path / 'run'
    assert train.main(['--run-dir', str(run), '--scenes', 'gen:target:2', '--iterations', '1',
                       '--num-envs', '4', '--rollout-steps', '4', '--threads', '1',
                       '--goal-beyond-end-m', '25', '--goal-observation', 'command',
                       '--view-fov-deg', '90']) == 0
    _, payload = load_teacher(run / 'teacher.pt')
    assert teacher_sim_config(payload).goal_beyond_end_m == 25.0
    assert teacher_sim_config(payload).goal_observation == 'command'
    assert teacher_sim_config(payload).view_fov_deg == 90.0
    assert teacher_sim_config({}).goal_observation == 'goal'         # checkpoints from before
    assert teacher_sim_config({}).view_fov_deg == 360.0
    bank = pack_scenes(load_scene_set('gen:target:2'))
    config = lambda_from_checkpoint(run / 'teacher.pt', bank).base.config
    assert config.goal_beyond_end_m == 25.0 and config.goal_observation == 'command'
    assert config.view_fov_deg == 90.0
    assert lambda_from_checkpoint(run / 'teacher.pt', bank, goal_beyond_end_m=0.0
                                  ).base.config.goal_beyond_end_m == 0.0
    # a resumed run with another goal is refused (the setting is pinned)
    assert train.main(['--run-dir', str(run), '--scenes', 'gen:target:2', '--iterations', '2',
                       '--num-envs', '4', '--rollout-steps', '4', '--threads', '1']) == 2


def test_reward_weights_from_the_command_line_train_and_are_recorded(tmp_path, capsys):
    """train-teacher --reward-w-collision sets DenseRouteReward's weight (the flag generated from
    the dataclass), records the reward in the checkpoint, pins it in the run folder, and refuses
    a weight the chosen reward does not have."""
    from opted_sim.rewards import DenseRouteReward
    from opted_teacher import train
    from opted_teacher.policy import load_teacher
    base = ['--scenes', 'gen:target:2', '--iterations', '1', '--num-envs', '4',
            '--rollout-steps', '4', '--threads', '1']
    run = tmp_path / 'run'
    assert train.main(['--run-dir', str(run), *base, '--reward-w-collision', '2.0',
                       '--no-reward-penalize-rear']) == 0
    recorded = load_teacher(run / 'teacher.pt')[1]['reward_config']
    assert recorded == {**dataclasses.asdict(DenseRouteReward()), 'w_collision': 2.0}
    default = tmp_path / 'default'
    assert train.main(['--run-dir', str(default), *base]) == 0
    assert load_teacher(default / 'teacher.pt')[1]['reward_config'] == dataclasses.asdict(
        DenseRouteReward())
    # resuming with another weight is refused: the weights are pinned
    capsys.readouterr()
    assert train.main(['--run-dir', str(run), *base, '--iterations', '2']) == 2
    assert 'was started with reward_overrides=' in capsys.readouterr().err
    assert train.main(['--run-dir', str(tmp_path / 'lane'), *base, '--reward', 'sparse',
                       '--reward-lane-distance-m', '1.0']) == 2
    assert 'SparseGoalReward (--reward sparse) has no such weight' in capsys.readouterr().err


def test_bench_label_prints_its_rate_as_the_last_json_line(capsys):
    import json
    from opted_teacher.bench import label
    threads = torch.get_num_threads()
    try:
        assert label(['--scenes', 'gen:target:4', '--batch', '8', '--rounds', '1',
                      '--workers', '1', '--threads', '1']) == 0
    finally:
        torch.set_num_threads(threads)
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out['labels_per_s_k40'] > 0 and out['workers'] == 1 and out['batch'] == 8
    assert (out['max_agents'], out['max_roads']) == (32, 64)        # the shipped teacher's


def test_a_teacher_trained_with_resampled_goals_labels_with_them(tmp_path):
    """train-teacher --long-scene-s 0: every scene's route goal is the log position 4 s ahead
    (the paper's camera-domain teacher). The checkpoint records it, so Lambda places the goal of
    a state at log step 10 at step 50, where a teacher trained with the default (one goal at the
    end of a 9.1 s log) gets the log's last step; a resumed run may not change it."""
    from opted_sim.bank import pack_scenes
    from opted_sim.scenes.sources import load_scene_set
    from opted_teacher import train
    from opted_teacher.lambda_labeller import lambda_from_checkpoint
    bank = pack_scenes(load_scene_set('gen:target:2'))
    goals = {}
    for name, extra in (('resampled', ['--long-scene-s', '0']), ('default', [])):
        run = tmp_path / name
        assert train.main(['--run-dir', str(run), '--scenes', 'gen:target:2', '--iterations', '1',
                           '--num-envs', '4', '--rollout-steps', '4', '--threads', '1',
                           *extra]) == 0
        sim = lambda_from_checkpoint(run / 'teacher.pt', bank).base
        scenes, steps = np.array([0]), np.array([10])
        sim.set_ego_state(np.array([0]), scenes, steps, sim.log_ego_state(scenes, steps))
        goals[name] = int(sim.state.goal_step[0])
    assert bank.num_steps[0] == 91
    assert goals == {'resampled': 50, 'default': 90}
    assert train.main(['--run-dir', str(tmp_path / 'resampled'), '--scenes', 'gen:target:2',
                       '--iterations', '2', '--num-envs', '4', '--rollout-steps', '4',
                       '--threads', '1']) == 2


def test_an_ensemble_teacher_acts_as_its_members_average_and_labels_through_lambda(tmp_path):
    from opted_teacher.ensemble import main as ensemble_main
    from opted_teacher.lambda_labeller import recorded_sim_config
    from opted_teacher.policy import TeacherEnsemble, save_teacher
    scenes = load_womd_file(DATA / 'tfrecord-00004-of-01000_157.json.gz')
    bank = pack_scenes(scenes)
    config = SimConfig(max_agents=8, max_roads=16)
    members = [_randomised(build_teacher(TeacherConfig(width=16, heads=2)), seed, 0.3).eval()
               for seed in (1, 2, 3)]
    paths = []
    for k, model in enumerate(members):
        paths.append(tmp_path / f'm{k}.pt')
        save_teacher(paths[-1], model, {'sim_config': recorded_sim_config(config)})
    out = tmp_path / 'ensemble.pt'
    assert ensemble_main(['--members', ','.join(map(str, paths)), '--out', str(out)]) == 0
    ensemble, payload = load_teacher(out)            # (weights_only, as every teacher.pt)
    assert type(ensemble) is TeacherEnsemble and ensemble.config.members == 3
    assert payload['sim_config'] == recorded_sim_config(config)

    sim = Simulator(bank, bank.num_scenes, config)
    sim.reset(np.arange(bank.num_scenes))
    obs = obs_to_torch(sim.obs)
    with torch.no_grad():
        outs = [[x.detach() for x in m(obs, None, 'reference')[:3]] for m in members]
        mean, log_std, value, state = ensemble(obs, None, 'reference')
    np.testing.assert_allclose(mean, sum(o[0] for o in outs) / 3, atol=1e-6)
    np.testing.assert_allclose(log_std, sum(o[1] for o in outs) / 3, atol=1e-6)
    np.testing.assert_allclose(value, sum(o[2] for o in outs) / 3, atol=1e-6)
    assert state is None and np.ptp(mean.numpy(), 0).min() > 1e-3     # the states differ
    # Lambda's fast path (one AttentionInference per member) acts as the module does.
    actor = TorchTeacher(ensemble)
    assert actor.concurrent
    actor.reset(sim.num_envs)
    fast_mean, fast_std = actor.act(sim)
    np.testing.assert_allclose(fast_mean, (mean * torch.tensor(ACTION_SCALE)).numpy(), atol=1e-5)
    labels = Lambda(Simulator(bank, 1, config), actor, 20).label(
        np.arange(bank.num_scenes), np.zeros(bank.num_scenes, np.int64),
        sim.log_ego_state(np.arange(bank.num_scenes), np.zeros(bank.num_scenes, np.int64)),
        [0.5, 1.0, 2.0])
    np.testing.assert_allclose(labels.action_mean, fast_mean, atol=1e-6)

    # Members trained in other simulator settings, or not attention teachers, are refused.
    other = tmp_path / 'other.pt'
    save_teacher(other, members[0], {'sim_config': recorded_sim_config(
        dataclasses.replace(config, max_roads=32))})
    assert ensemble_main(['--members', f'{paths[0]},{other}', '--out',
                          str(tmp_path / 'x.pt')]) == 2
    puffer = tmp_path / 'puffer.pt'
    save_teacher(puffer, build_teacher(TeacherConfig(kind='puffer', width=16, hidden=16)))
    assert ensemble_main(['--members', f'{paths[0]},{puffer}', '--out',
                          str(tmp_path / 'y.pt')]) == 2
    assert not (tmp_path / 'x.pt').exists() and not (tmp_path / 'y.pt').exists()
    with pytest.raises(ValueError, match='PPO trains one teacher'):
        PPOTrainer(sim, DenseRouteReward(), PPOConfig(num_envs=bank.num_scenes),
                   dataclasses.replace(ensemble.config))


def test_a_teacher_saved_before_route_tokens_loads_blind_to_them_and_records_the_setting(tmp_path):
    """A checkpoint whose road encoder knows 8 road-token types (before the route token) loads
    with a zero input column for the route type: on observations without route tokens it is the
    function it was. A run's `sim_config` records route_tokens and route_spacing_m, and
    `teacher_sim_config` gives them back, so Lambda and evaluate observe what it trained on."""
    from opted_teacher.lambda_labeller import recorded_sim_config, teacher_sim_config
    from opted_teacher.policy import save_teacher
    model = _randomised(build_teacher(TeacherConfig(width=16, heads=2)), 4, 0.3).eval()
    old = {k: (v[:, :-1] if k == 'road_enc.0.weight' else v) for k, v in model.state_dict().items()}
    with torch.no_grad():
        model.road_enc[0].weight[:, -1] = 0.0
    config = SimConfig(max_agents=8, max_roads=16, route_tokens=6, route_spacing_m=5.0)
    path = tmp_path / 'old.pt'
    save_teacher(path, model, {'sim_config': recorded_sim_config(config)})
    payload = torch.load(path, weights_only=True)
    payload['state_dict'] = old
    torch.save(payload, path)
    loaded, payload = load_teacher(path)
    assert loaded.road_enc[0].weight.shape[1] == model.road_enc[0].weight.shape[1]
    assert torch.all(loaded.road_enc[0].weight[:, -1] == 0)
    got = teacher_sim_config(payload)
    assert (got.route_tokens, got.route_spacing_m) == (6, 5.0)

    bank = pack_scenes(load_womd_file(DATA / 'tfrecord-00004-of-01000_157.json.gz'))
    plain = Simulator(bank, bank.num_scenes, SimConfig(max_agents=8, max_roads=16))
    plain.reset(np.arange(bank.num_scenes))
    with torch.no_grad():
        want = model(obs_to_torch(plain.obs), None, 'reference')[0]
        np.testing.assert_allclose(loaded(obs_to_torch(plain.obs), None, 'reference')[0], want,
                                   atol=1e-6)
        routed = Simulator(bank, bank.num_scenes, got)
        routed.reset(np.arange(bank.num_scenes))
        # The route tokens are real road tokens to it (type 8): a trained teacher can read them.
        assert routed.obs.road_mask[:, 16:].any()


def test_teacher_curves_draws_several_runs_and_names_a_folder_without_a_log(tmp_path, capsys):
    from opted_teacher.train import curves_main
    header = 'iteration,env_steps,episode_return,mean_reward,approx_kl\n'
    for name, slope in (('a', 1.0), ('b', 2.0)):
        (tmp_path / name).mkdir()
        (tmp_path / name / 'log.csv').write_text(header + ''.join(
            f'{i},{i * 100},{slope * i},{0.01 * i},0.001\n' for i in range(1, 31)))
    out = tmp_path / 'curves.png'
    assert curves_main([f'first={tmp_path / "a"}', str(tmp_path / 'b'), '--out', str(out)]) == 0
    assert out.stat().st_size > 1000 and out.read_bytes()[:4] == b'\x89PNG'
    with pytest.raises(SystemExit):
        curves_main([str(tmp_path / 'missing'), '--out', str(out)])
    assert 'missing: no log.csv' in capsys.readouterr().err


def test_networks_and_ppo_runs_saved_before_route_tokens_load_and_resume(tmp_path):
    """The zero column for the route type is given where every network loads, not in one loader:
    the vectorized waypoint student's attention encoder loads a state saved with 8 road types,
    and a PPO run folder saved then resumes (its optimiser moments get the same column) and
    trains on."""
    from opted_student.vector_waypoint import VectorWaypointConfig, VectorWaypointStudent
    key = 'road_enc.0.weight'
    student = VectorWaypointStudent(VectorWaypointConfig(width=16, heads=2))
    old = {k: (v[:, :-1] if k == 'encoder.' + key else v) for k, v in student.state_dict().items()}
    fresh = VectorWaypointStudent(VectorWaypointConfig(width=16, heads=2))
    fresh.load_state_dict(old)
    torch.testing.assert_close(fresh.encoder.road_enc[0].weight[:, :-1], old['encoder.' + key])
    assert torch.all(fresh.encoder.road_enc[0].weight[:, -1] == 0)

    torch.set_num_threads(1)
    bank = pack_scenes([scene_with([])])

    def trainer():
        return PPOTrainer(Simulator(bank, 4, SimConfig(max_agents=4, max_roads=8)),
                          DenseRouteReward(), PPOConfig(num_envs=4, rollout_steps=4, seed=0),
                          TeacherConfig(width=16, heads=2))
    first = trainer()
    first.train_iteration()
    path = tmp_path / 'checkpoint.pt'
    first.save(path)
    payload = torch.load(path, weights_only=True)
    index = [name for name, _ in first.model.named_parameters()].index(key)
    payload['state_dict'][key] = payload['state_dict'][key][:, :-1]
    moments = payload['optimiser']['state'][index]
    for name in ('exp_avg', 'exp_avg_sq'):
        moments[name] = moments[name][:, :-1]
    torch.save(payload, path)
    resumed = trainer()
    resumed.restore(path)
    assert resumed.iteration == 1
    assert torch.all(resumed.model.road_enc[0].weight[:, -1] == 0)
    state = resumed.optimiser.state[resumed.model.road_enc[0].weight]
    assert state['exp_avg'].shape == resumed.model.road_enc[0].weight.shape
    assert torch.all(state['exp_avg'][:, -1] == 0)
    assert resumed.train_iteration()['iteration'] == 2
