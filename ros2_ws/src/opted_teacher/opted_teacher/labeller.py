"""The labelling contract of Lambda and the simplest labeller that honours it.

A labeller maps a batch of student states to target plans: for each state, the positions the
labelling policy drives through at the student's waypoint times, in the student's `base_link`
frame at that state. The privileged teacher's Lambda implements the same contract; the
constant-acceleration labeller below needs no scene knowledge and serves as the reference
baseline (and as the labeller of the smoke graph).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np


class LabelRequestError(ValueError):
    """A labelling request that cannot be answered (names the offending field)."""


@dataclass(frozen=True)
class LabelBatch:
    """Target plans for a batch of B states with H waypoints each.

    waypoints: (B, H, 2) float64, metres, (x forward, y left) in base_link at each state.
    action_mean: (B, 2) float64, (acceleration m/s^2, steering rad) the labeller would apply now.
    action_std: (B, 2) float64, standard deviation of that action (> 0).
    """

    waypoints: np.ndarray
    action_mean: np.ndarray
    action_std: np.ndarray


class Labeller(Protocol):
    max_horizon_s: float

    def label(self, speed: np.ndarray, acceleration: np.ndarray, times: np.ndarray) -> LabelBatch:
        ...


def validate_times(times: np.ndarray, max_horizon_s: float) -> np.ndarray:
    """Check waypoint times of shape (B, H): finite, strictly increasing, in (0, max_horizon_s]."""
    times = np.asarray(times, dtype=np.float64)
    if times.ndim != 2 or times.shape[1] == 0:
        raise LabelRequestError(f'waypoint_times: expected shape (B, H>0), got {times.shape}')
    if not np.all(np.isfinite(times)):
        raise LabelRequestError('waypoint_times: contains a non-finite value')
    if np.any(np.diff(times, axis=1) <= 0.0):
        raise LabelRequestError('waypoint_times: times must strictly increase')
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

    def label(self, speed: np.ndarray, acceleration: np.ndarray, times: np.ndarray) -> LabelBatch:
        times = validate_times(times, self.max_horizon_s)
        speed = np.asarray(speed, dtype=np.float64)[:, None]
        accel = np.asarray(acceleration, dtype=np.float64)[:, None]
        if speed.shape[0] != times.shape[0] or accel.shape[0] != times.shape[0]:
            raise LabelRequestError('speed/acceleration: batch size differs from waypoint_times')
        # Decelerating vehicles stop rather than reverse.
        braking = (accel < 0.0) & (speed > 0.0)
        t_stop = np.where(braking, -speed / np.where(braking, accel, -1.0), np.inf)
        t = np.minimum(times, t_stop)
        x = speed * t + 0.5 * accel * t * t
        waypoints = np.stack([x, np.zeros_like(x)], axis=-1)
        batch = speed.shape[0]
        mean = np.concatenate([accel, np.zeros((batch, 1))], axis=1)
        std = np.broadcast_to(np.asarray(self.action_std, dtype=np.float64), (batch, 2)).copy()
        return LabelBatch(waypoints=waypoints, action_mean=mean, action_std=std)
