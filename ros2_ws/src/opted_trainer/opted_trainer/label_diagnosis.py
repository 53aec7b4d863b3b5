"""What Lambda tells a student at the states the student visits (`scripts/opted experiment labels`).

The student drives its scenes closed loop as OPTED's collection does (render -> plan -> MPC ->
step); every visited state is labelled by Lambda, and kept with the student's speed, the
distance to the route goal at the log's end and whether it lies in the scoring window. The
table bins the labels by that distance: a teacher that parks on the goal brakes as it nears,
which a camera student cannot see coming (`results/teacher-history/README.md`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from opted_sim.bank import SceneBank
from opted_sim.metrics import MetricsConfig
from opted_sim.simulator import SimConfig, Simulator
from opted_student.data import to_local
from opted_trainer.opted import window_ends

GOAL_BINS_M = (0.0, 10.0, 20.0, 40.0, 80.0, np.inf)


@dataclass
class VisitedStates:
    """One row per visited state: speed (N,) m/s; label (N, H, 2) and label_valid (N, H) from
    Lambda at the student's waypoint times `times` (H,); goal_m (N,) m from the rear axle to the
    logged ego's last position; scored (N,) bool, inside the scoring window."""
    times: np.ndarray
    speed: np.ndarray
    label: np.ndarray
    label_valid: np.ndarray
    goal_m: np.ndarray
    scored: np.ndarray


def implied_accel(label: np.ndarray, speed: np.ndarray, times: np.ndarray) -> np.ndarray:
    """(N,) m/s^2: the constant acceleration that reaches each label's first waypoint (along x)
    from the state's speed, a = 2 (x_1 - v t_1) / t_1^2."""
    t1 = float(times[0])
    return 2.0 * (label[:, 0, 0] - speed * t1) / (t1 * t1)


def visit_and_label(driver, labeller, bank: SceneBank, rows: np.ndarray,
                    sim_config: SimConfig = SimConfig()) -> VisitedStates:
    """Drive scenes `rows` with the student (`CameraStudentDriver`) and label each state it
    visits with `labeller` (a Lambda over `bank`), in one batch when the drive ends (as
    `opted.collect` does)."""
    times = driver.times
    sim = Simulator(bank, len(rows), sim_config)
    sim.reset(rows)
    driver.reset(len(rows))
    corridor_m = MetricsConfig().corridor_m
    ended = np.zeros(len(rows), bool)     # past the window's last state
    cut = np.zeros(len(rows), bool)       # this state is the window's last (still scored)
    parts: dict[str, list] = {k: [] for k in ('scene', 'step', 'ego', 'goal_m', 'scored')}
    for _ in range(int(bank.num_steps[rows].max()) - 1):
        st = sim.state
        live = np.nonzero(st.t < bank.num_steps[st.scene] - 1)[0]
        step = driver.plan(sim)
        if len(live):
            scenes, steps, ego = st.scene[live], st.t[live], st.ego[live]
            end = sim.log_ego_state(scenes, bank.num_steps[scenes] - 1)[:, None, :2]
            parts['scene'].append(scenes)
            parts['step'].append(steps)
            parts['ego'].append(ego)
            parts['goal_m'].append(np.linalg.norm(to_local(ego, end)[:, 0], axis=-1))
            parts['scored'].append(~ended[live])
        ended |= cut
        actions, _ = driver.control(sim, step.plan)
        sim.step(actions)
        cut = window_ends(sim.measurements, corridor_m)
    visited = {k: np.concatenate(v) for k, v in parts.items()}
    labels = labeller.label(visited['scene'], visited['step'], visited['ego'], times)
    return VisitedStates(np.asarray(times), visited['ego'][:, 3], labels.waypoints, labels.valid,
                         visited['goal_m'], visited['scored'])


def label_rows(states: VisitedStates, scored_only: bool = True, min_speed: float = 3.0,
               brake_mps2: float = -2.0, bins=GOAL_BINS_M) -> dict[str, dict[str, float]]:
    """Rows 'all' and 'goal a-b m' over the states moving at `min_speed` or more (inside the
    scoring window with `scored_only`): states, median implied acceleration, the share of labels
    braking harder than `brake_mps2`, and the median of the label's x at its last waypoint over
    the constant-speed plan's (1: keeps the pace)."""
    keep = states.speed >= min_speed
    if scored_only:
        keep &= states.scored
    accel = implied_accel(states.label, states.speed, states.times)
    pace = states.label[:, -1, 0] / np.maximum(states.speed * states.times[-1], 1e-6)
    rows = {}
    masks = {'all': keep}
    for lo, hi in zip(bins[:-1], bins[1:]):
        name = f'goal {lo:g}-{hi:g} m' if np.isfinite(hi) else f'goal over {lo:g} m'
        masks[name] = keep & (states.goal_m >= lo) & (states.goal_m < hi)
    for name, m in masks.items():
        n = int(m.sum())
        rows[name] = {'states': float(n),
                      'median_accel_mps2': float(np.median(accel[m])) if n else float('nan'),
                      'brake_share': float(np.mean(accel[m] < brake_mps2)) if n else float('nan'),
                      'median_pace': float(np.median(pace[m])) if n else float('nan')}
    return rows


def labels_against_log(labeller, times: np.ndarray, alpha: np.ndarray, stride: int = 10,
                       first: int = 10) -> dict[str, float]:
    """How far Lambda's labels lie from the log's own continuation at the log's states.

    At every `stride`-th log step from `first` of each scene of the labeller's bank that leaves the
    whole horizon `times` (H,) s inside the log, the ego is put on its logged state and labelled.
    Returns: states; l1_m, the alpha-weighted (H,) L1 (|dx| + |dy|, metres) between label and log
    over the waypoints valid in both, the figure Eq. 3 trains on; dx_last_m and dy_last_m, the
    median absolute longitudinal and lateral gaps at the last waypoint; pace_last, the median of
    the label's x over the log's at the last waypoint (1: the log's pace). A student that sees
    what the log's driver saw can fit the log; how far the teacher's labels lie from it, and how
    little of that gap the decoder closes (`finetune`'s loss_last), says how much of what the
    teacher decides its input does not show."""
    from opted_student.data import logged_continuation
    bank = labeller.base.bank
    horizon = int(np.ceil(times[-1] / labeller.dt))
    rows = [(s, t) for s in range(bank.num_scenes)
            for t in range(first, int(bank.num_steps[s]) - horizon - 1, stride)]
    if not rows:
        raise ValueError(f'labels_against_log: no scene is longer than {first + horizon + 1} steps')
    scenes, steps = (np.array(c, np.int64) for c in zip(*rows))
    sim = labeller.base
    ego = sim.log_ego_state(scenes, steps)
    log, log_valid = logged_continuation(bank, sim, scenes, steps, times, ego)
    labels = labeller.label(scenes, steps, ego, times)
    weights = alpha[None] * (labels.valid & log_valid)
    gap = np.abs(labels.waypoints - log)
    return {'states': float(len(rows)),
            'l1_m': float((gap.sum(-1) * weights).sum() / weights.sum()),
            'dx_last_m': float(np.median(gap[:, -1, 0])),
            'dy_last_m': float(np.median(gap[:, -1, 1])),
            'pace_last': float(np.median(labels.waypoints[:, -1, 0]
                                         / np.maximum(log[:, -1, 0], 1.0)))}
