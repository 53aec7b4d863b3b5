"""Rewards as pure functions of the simulator's Measurements (batched over N envs).

- `DenseRouteReward`: the paper's Eq. (1): lane-gated route-completion increment, a small recurring
  bonus for reaching the route goal, per-step collision and off-road penalties (non-terminating).
- `SparseGoalReward`: PufferDrive's reward: goal bonus paid once per goal (the first step at it),
  per-step collision and off-road penalties.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from opted_sim.kernels import FRONT, LATERAL, NONE


def _collided(collision: np.ndarray, penalize_rear: bool) -> np.ndarray:
    if penalize_rear:
        return collision != NONE
    return (collision == FRONT) | (collision == LATERAL)


@dataclass(frozen=True)
class DenseRouteReward:
    """r_t = I_lane dRC_t + w_goal I_goal - w_collision I_coll - w_offroad I_off (Eq. 1)."""

    lane_distance_m: float = field(default=1.75, metadata={
        'doc': 'm, lane gate: ego centre within this distance of a lane centreline'})
    lane_angle_rad: float = field(default=0.5236, metadata={
        'doc': 'rad, lane gate: heading within this angle of the lane tangent (30 deg)'})
    w_goal: float = field(default=0.01, metadata={'doc': 'per step with the route goal reached'})
    w_collision: float = field(default=0.5, metadata={'doc': 'per step in collision'})
    w_offroad: float = field(default=0.2, metadata={'doc': 'per step off-road'})
    penalize_rear: bool = field(default=False, metadata={
        'doc': 'also penalise rear collisions (log-replayed traffic cannot yield to the ego)'})

    def __call__(self, m) -> np.ndarray:
        in_lane = (m.lane_distance <= self.lane_distance_m) & \
            (m.lane_heading_error <= self.lane_angle_rad)
        return (in_lane * m.rc_delta + self.w_goal * m.goal_reached
                - self.w_collision * _collided(m.collision, self.penalize_rear)
                - self.w_offroad * m.offroad).astype(np.float32)


@dataclass(frozen=True)
class SparseGoalReward:
    """PufferDrive: +w_goal once when a goal is reached (Measurements.goal_first; waiting at the
    goal earns nothing more), per-step collision/off-road penalties."""

    w_goal: float = field(default=1.0, metadata={'doc': 'once, on first reaching each goal'})
    w_collision: float = field(default=0.5, metadata={'doc': 'per step in collision'})
    w_offroad: float = field(default=0.2, metadata={'doc': 'per step off-road'})
    penalize_rear: bool = field(default=True, metadata={'doc': 'PufferDrive penalises every collision'})

    def __call__(self, m) -> np.ndarray:
        return (self.w_goal * m.goal_first
                - self.w_collision * _collided(m.collision, self.penalize_rear)
                - self.w_offroad * m.offroad).astype(np.float32)
