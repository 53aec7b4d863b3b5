"""The vectorized study's shared pieces (Table III, sample efficiency): its teachers and students,
scoring a vectorized policy, the OPTED and RLFT schedules of its action student."""
from __future__ import annotations

from opted_sim import metrics
from opted_trainer.experiments.common import REPO, SHIPPED_TEACHER


def vector_study_teacher(path) -> str | None:
    """Why the teacher at `path` cannot label the vectorized study's action students (Table
    III, sample efficiency), or None when it can: they read the teacher's own observation, so
    it must hold no route tokens (SimConfig.route_tokens)."""
    from opted_teacher.lambda_labeller import teacher_sim_config
    from opted_teacher.policy import load_teacher
    tokens = teacher_sim_config(load_teacher(path)[1]).route_tokens
    if tokens:
        return (f'{path}: observes {tokens} route tokens (sim_config.route_tokens), which the '
                'action students of the vectorized study do not read; give a teacher trained '
                f'without them (the default, {SHIPPED_TEACHER}, has none)')
    return None


TEACHERS = {'attention + dense (ours)': SHIPPED_TEACHER,
            'LSTM + sparse': REPO / 'checkpoints' / 'teacher-lstm-sparse' / 'teacher.pt',
            'LSTM + dense': REPO / 'checkpoints' / 'teacher-lstm-dense' / 'teacher.pt'}
WAYPOINT_STUDENT = REPO / 'checkpoints' / 'student-vector-waypoint' / 'student.pt'
TABLE3_COLUMNS = tuple(c for c in metrics.TABLE_COLUMNS if c.key in (
    'scene_score', 'km_per_infraction', 'collision_at_fault_rate', 'offroad_rate', 'progress',
    'jerk_w1_lon_mps3', 'jerk_w1_lat_mps3'))


def vector_metrics(model, bank, sim_config, metrics_config) -> dict:
    """Closed-loop metrics of a vectorized policy on its mean actions (recurrent ones carry their
    state through the episode, as they were trained)."""
    from opted_sim.closed_loop import drive, evaluate
    from opted_teacher.lambda_labeller import TorchTeacher
    out = evaluate(drive(bank, TorchTeacher(model.eval()), sim_config), metrics_config)
    return {k: float(v) for k, v in out.items() if isinstance(v, (int, float))}


def score_action_policy(model, bank, sim_config) -> float:
    return vector_metrics(model, bank, sim_config, metrics.MetricsConfig())['scene_score']


def vector_opted_config(seed: int, updates: int = 40):
    """The vectorized students' OPTED schedule: 32 episodes and `updates` steps of 256 states
    per iteration (40 unless told), AdamW 3e-4 over all parameters, one pass over the scenes."""
    from opted_trainer.opted import OptedConfig
    return OptedConfig(scenes_per_iteration=32, updates_per_iteration=updates, batch=256,
                       lr=3e-4, epochs=1, seed=seed)


def action_opted(student, teacher, bank, sim_config, seed: int, updates: int = 40):
    """OPTED for the vectorized action student: the teacher labels the student's own states; all
    parameters updated with the forward KL (the schedule of experiment sample-efficiency)."""
    from opted_trainer.opted_action import ActionOptedTrainer
    return ActionOptedTrainer(student, teacher, bank, vector_opted_config(seed, updates),
                              sim_config)


def rlft_trainer(student, bank, sim_config, value_warmup: int, update_normalisation: bool,
                 seed: int):
    """RLFT: PPO continued from the BC action student with the teacher's configuration."""
    from opted_sim.rewards import DenseRouteReward
    from opted_sim.simulator import Simulator
    from opted_teacher.ppo import PPOConfig, PPOTrainer
    config = PPOConfig(num_envs=256, rollout_steps=32, lr=3e-4, epochs=1, minibatches=4,
                       value_warmup_iterations=value_warmup,
                       update_normalisation=update_normalisation, seed=seed)
    ppo = PPOTrainer(Simulator(bank, 256, sim_config), DenseRouteReward(), config, student.config)
    ppo.model.load_state_dict(student.state_dict())
    return ppo
