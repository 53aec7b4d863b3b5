"""The labelling contract of Lambda and the simplest labeller that honours it.

A labeller maps a batch of student states to target plans: for each state, the positions the
labelling policy drives through at the student's waypoint times, in the student's `base_link`
frame at that state. `TeacherLabeller` (lambda_labeller.py) answers with the privileged teacher;
the constant-acceleration labeller below needs no scene knowledge and serves as the reference
baseline.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol

import numpy as np

if TYPE_CHECKING:
    from opted_teacher.perception import PerceivedAgents


class LabelRequestError(ValueError):
    """A labelling request that cannot be answered (names the offending field)."""


class UnknownSceneError(LabelRequestError):
    """The request names a scene the labeller has not loaded."""


@dataclass(frozen=True)
class StudentStates:
    """B student states: scene_ids (B,) str, steps (B,) int log step, ego (B, 6) dynamics state
    (rear-axle x, y, yaw in the scene frame `map`, speed, acceleration, steering); agents: the
    other agents as perceived at each state, for labellers that drive among traffic (None: the
    scene's log, which the labeller knows)."""

    scene_ids: tuple[str, ...]
    steps: np.ndarray
    ego: np.ndarray
    agents: tuple[PerceivedAgents, ...] | None = None


@dataclass(frozen=True)
class LabelBatch:
    """Target plans for a batch of B states with H waypoints each.

    waypoints: (B, H, 2) float64, metres, (x forward, y left) in base_link at each state.
    valid: (B, H) bool, False where the labeller could not drive that far (end of the log).
    action_mean: (B, 2) float64, (acceleration m/s^2, steering rad) the labeller would apply now.
    action_std: (B, 2) float64, standard deviation of that action (> 0).
    """

    waypoints: np.ndarray
    valid: np.ndarray
    action_mean: np.ndarray
    action_std: np.ndarray


class Labeller(Protocol):
    max_horizon_s: float

    def label(self, states: StudentStates, times: np.ndarray) -> LabelBatch:
        ...


def validate_times(times: np.ndarray, max_horizon_s: float) -> np.ndarray:
    """Check waypoint times of shape (B, H): finite, strictly increasing, in (0, max_horizon_s]."""
    times = np.asarray(times, dtype=np.float64)
    if times.ndim != 2 or times.shape[1] == 0:
        raise LabelRequestError(f'waypoint_times: expected shape (B, H>0), got {times.shape}')
    if not np.all(np.isfinite(times)):
        b, h = np.argwhere(~np.isfinite(times))[0]
        raise LabelRequestError(f'waypoint_times: non-finite value {times[b, h]} at index {h}')
    if np.any(np.diff(times, axis=1) <= 0.0):
        b, h = np.argwhere(np.diff(times, axis=1) <= 0.0)[0]
        raise LabelRequestError(f'waypoint_times: times must strictly increase, got '
                                f'{times[b, h]} then {times[b, h + 1]} at index {h + 1}')
    if np.any(times[:, 0] <= 0.0) or np.any(times[:, -1] > max_horizon_s):
        raise LabelRequestError(
            f'waypoint_times: times must lie in (0, {max_horizon_s}] s, '
            f'got [{times.min():.3f}, {times.max():.3f}]')
    return times


@dataclass(frozen=True)
class ConstantAccelerationLabeller:
    """Extrapolates the current speed and acceleration along the current heading until standstill.

    max_horizon_s: s, the longest waypoint time this labeller answers.
    action_std: (m/s^2, rad) spread reported with its (deterministic) action.
    """

    max_horizon_s: float = field(
        default=8.0, metadata={'doc': 's, the longest waypoint time answered'})
    action_std: tuple[float, float] = field(
        default=(0.1, 0.01), metadata={'doc': '(m/s^2, rad) spread reported with the action'})

    def label(self, states: StudentStates, times: np.ndarray) -> LabelBatch:
        times = validate_times(times, self.max_horizon_s)
        ego = np.asarray(states.ego, dtype=np.float64).reshape(-1, 6)
        if ego.shape[0] != times.shape[0]:
            raise LabelRequestError('ego: batch size differs from waypoint_times')
        speed, accel = ego[:, 3:4], ego[:, 4:5]
        # Decelerating vehicles stop rather than reverse.
        braking = (accel < 0.0) & (speed > 0.0)
        t_stop = np.where(braking, -speed / np.where(braking, accel, -1.0), np.inf)
        t = np.minimum(times, t_stop)
        x = speed * t + 0.5 * accel * t * t
        waypoints = np.stack([x, np.zeros_like(x)], axis=-1)
        batch = speed.shape[0]
        mean = np.concatenate([accel, np.zeros((batch, 1))], axis=1)
        std = np.broadcast_to(np.asarray(self.action_std, dtype=np.float64), (batch, 2)).copy()
        return LabelBatch(waypoints=waypoints, valid=np.ones(times.shape, bool), action_mean=mean,
                          action_std=std)
