"""Teacher training core: GAE, policies, PPO learning, resuming, devices, starts, human regularisation."""
import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch
from hand_scenes import scene_with

from opted_common.runtime import resolve_device
from opted_sim.bank import pack_scenes
from opted_sim.rewards import DenseRouteReward
from opted_sim.simulator import SimConfig, Simulator
from opted_teacher.bc_init import logged_demonstrations
from opted_teacher.policy import TeacherConfig, build_teacher, load_teacher
from opted_teacher.ppo import PPOConfig, PPOTrainer, gae, obs_to_torch

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / 'data' / 'womd'
SHIPPED_TEACHER = ROOT / 'checkpoints' / 'teacher-attention' / 'teacher.pt'

from teacher_helpers import accelerating_scene, randomised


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


def test_ppo_learns_to_drive_along_the_route():
    torch.set_num_threads(1)
    bank = pack_scenes([accelerating_scene()])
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
    bank = pack_scenes([accelerating_scene(), scene_with([(40.0, 0.0, 0.0, 4.0, 2.0)])])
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
    bank = pack_scenes([accelerating_scene(), scene_with([(40.0, 0.0, 0.0, 4.0, 2.0)])])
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
    bank = pack_scenes([accelerating_scene()])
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
    bank = pack_scenes([accelerating_scene(), scene_with([(40.0, 0.0, 0.0, 4.0, 2.0)])])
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
    bank = pack_scenes([accelerating_scene(), scene_with([(40.0, 0.0, 0.0, 4.0, 2.0)])])
    rollouts = []
    for fast, threads in ((False, 1), (True, 2), (False, 2)):
        torch.set_num_threads(threads)
        trainer = PPOTrainer(Simulator(bank, 8, SimConfig(max_agents=4, max_roads=8)),
                             DenseRouteReward(), PPOConfig(num_envs=8, rollout_steps=96, seed=5),
                             TeacherConfig(width=16, heads=2))
        randomised(trainer.model, seed, scale=0.25)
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
    bank = pack_scenes([accelerating_scene(), scene_with([(40.0, 0.0, 0.0, 4.0, 2.0)])])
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
    bank = pack_scenes([accelerating_scene(), scene_with([(40.0, 0.0, 0.0, 4.0, 2.0)])])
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
    bank = pack_scenes([accelerating_scene(), scene_with([(40.0, 0.0, 0.0, 4.0, 2.0)])])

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
    bank = pack_scenes([accelerating_scene(), scene_with([(40.0, 0.0, 0.0, 4.0, 2.0)])])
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
    bank = pack_scenes([accelerating_scene(), scene_with([(40.0, 0.0, 0.0, 4.0, 2.0)])])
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


def test_behaviour_cloning_warm_start_fits_the_logged_actions():
    from opted_teacher.bc_init import behaviour_clone, logged_dataset
    torch.manual_seed(0)
    bank = pack_scenes([accelerating_scene(), scene_with([])])
    sim = Simulator(bank, 2, SimConfig(max_agents=4, max_roads=8))
    obs, actions = logged_dataset(sim, stride=2)
    assert len(actions) == 2 * 45
    np.testing.assert_allclose(actions[:2, 0].numpy(), [0.5, 0.0], atol=0.05)  # 2 m/s^2 / 4
    model = build_teacher(TeacherConfig(width=16, heads=2))
    losses = behaviour_clone(model, obs, actions, epochs=40, batch=32)
    assert losses[-1] < 0.1 * losses[0]


def test_human_regularised_ppo_pulls_the_policy_to_the_logged_actions_and_resumes(tmp_path):
    torch.set_num_threads(1)
    bank = pack_scenes([accelerating_scene(), scene_with([(40.0, 0.0, 0.0, 4.0, 2.0)])])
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
