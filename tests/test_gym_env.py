import numpy as np
from hand_scenes import EGO_LENGTH, scene_with

from opted_sim.bank import pack_scenes
from opted_sim.gym_env import DrivingVectorEnv
from opted_sim.rewards import DenseRouteReward, SparseGoalReward
from opted_sim.simulator import Simulator


def test_vector_env_spaces_autoreset_and_rewards():
    bank = pack_scenes([scene_with([]), scene_with([(EGO_LENGTH / 2 + 30.0, 0.0, 0.0, 4.0, 2.0)])])
    env = DrivingVectorEnv(bank, 4, seed=0)
    obs, info = env.reset(options={'scenes': [0, 0, 1, 1]})
    assert env.observation_space.contains(obs)
    total = np.zeros(4)
    goal_steps = np.zeros(4)
    at_fault_steps = np.zeros(4)
    finals = 0
    for step in range(95):
        action = np.tile([0.0, 0.0], (4, 1)).astype(np.float32)
        obs, reward, terminated, truncated, info = env.step(action)
        assert env.observation_space.contains(obs) and reward.shape == (4,)
        assert not terminated.any()
        total += reward
        goal_steps += info['goal_reached']
        at_fault_steps += np.isin(info['collision'], (1, 3))
        if truncated.any():
            finals += 1
            assert info['_final_obs'].tolist() == truncated.tolist()
            break
    # Holding the logged 10 m/s speed follows the log: the free road earns its whole route
    # (route completion 0 -> 1) plus 0.01 per step within 2 m of the final goal, no penalties;
    # the parked car 30 m ahead is hit and penalised every step from then on.
    assert finals == 1 and step == 89
    assert 1 <= goal_steps[0] <= 3
    np.testing.assert_allclose(total[0], 1.0 + 0.01 * goal_steps[0], atol=1e-4)
    assert total[0] == total[1] and at_fault_steps[:2].sum() == 0
    # Passing through the (non-reactive) parked car: 4 m of contact at the front bumper at 1 m per
    # step, each step -0.5; rear contact afterwards is not penalised.
    assert at_fault_steps[2] == 4
    np.testing.assert_allclose(total[0] - total[2], 0.5 * at_fault_steps[2], atol=1e-4)


def test_dense_and_sparse_rewards_on_hand_cases():
    sim = Simulator(pack_scenes([scene_with([(EGO_LENGTH / 2 + 1.5, 0.0, 0.0, 4.0, 2.0)])]), 1)
    sim.reset(np.array([0]))
    m = sim.measurements
    assert m.collision[0] == 1
    dense, sparse = DenseRouteReward(), SparseGoalReward()
    assert dense(m)[0] == np.float32(-0.5) and sparse(m)[0] == np.float32(-0.5)
    m.collision[0], m.rc_delta[0], m.goal_reached[0] = 2, 0.1, True   # rear collision, progress
    m.goal_first[0] = True
    assert dense(m)[0] == np.float32(0.1 + 0.01)                      # rear not penalised
    assert sparse(m)[0] == np.float32(1.0 - 0.5)
    m.goal_first[0] = False                   # still at the goal a step later: sparse pays no more
    assert dense(m)[0] == np.float32(0.1 + 0.01) and sparse(m)[0] == np.float32(-0.5)
    m.lane_heading_error[0] = 1.0                                     # outside the lane gate
    assert dense(m)[0] == np.float32(0.01)


def test_sparse_reward_pays_the_goal_once_per_episode():
    # The free road, driven at the logged pace, sits within the goal radius for a few steps at the
    # end of its 9 s log: the dense reward pays 0.01 on each, the sparse one pays 1.0 exactly once.
    env = DrivingVectorEnv(pack_scenes([scene_with([])]), 2, reward_fn=SparseGoalReward(), seed=0)
    env.reset(options={'scenes': [0, 0]})
    total, at_goal, first = np.zeros(2), np.zeros(2), np.zeros(2)
    for _ in range(90):
        _, reward, _, truncated, info = env.step(np.zeros((2, 2), np.float32))
        total += reward
        at_goal += info['goal_reached']
        first += info['goal_first']
        if truncated.any():
            break
    assert truncated.all() and at_goal[0] >= 2
    assert first.tolist() == [1, 1]
    np.testing.assert_allclose(total, [1.0, 1.0], atol=1e-6)
