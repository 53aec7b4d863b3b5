"""Teacher run folders and commands: train-teacher settings recorded and pinned, resumed logs, benches, ensembles, checkpoints from before a change, learning curves."""
import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch
from hand_scenes import scene_with

from opted_sim.bank import pack_scenes
from opted_sim.rewards import DenseRouteReward
from opted_sim.scenes.womd import load_womd_file
from opted_sim.simulator import SimConfig, Simulator
from opted_teacher.lambda_labeller import Lambda, TorchTeacher
from opted_teacher.policy import ACTION_SCALE, TeacherConfig, build_teacher, load_teacher
from opted_teacher.ppo import PPOConfig, PPOTrainer, obs_to_torch

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / 'data' / 'womd'
SHIPPED_TEACHER = ROOT / 'checkpoints' / 'teacher-attention' / 'teacher.pt'

from teacher_helpers import randomised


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
    # the rate is of what was timed: 8 labels of 8 waypoints from a 40-step (4 s) rollout each,
    # most of them valid (steps < 50 of 91-step logs: the 4 s fit before the log's end)
    assert out['horizon_steps'] == 40 and out['labels'] == 8 and out['waypoints'] == 8
    assert out['valid_fraction'] > 0.5 and out['labels_per_s_k40'] > 0
    assert out['workers'] == 1 and out['batch'] == 8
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
    members = [randomised(build_teacher(TeacherConfig(width=16, heads=2)), seed, 0.3).eval()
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
    model = randomised(build_teacher(TeacherConfig(width=16, heads=2)), 4, 0.3).eval()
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
