"""The other agents as a perception stack reports them, for Lambda to label with instead of the log.

A real stack knows the objects it tracks now, not their future. `PerceivedAgents` holds the objects
of one observation time, checked on construction (each error names the field, the object and the
value); `constant_velocity_tracks` turns a batch of them into the agents' tracks over Lambda's K
steps: each box keeps its heading and moves at its velocity. Class, class probability, height and
the covariances are checked and carried, but the teacher's simulator sees boxes, headings and
speeds only, and Lambda extrapolates the means.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from opted_sim.bank import AgentTracks
from opted_sim.scenes.model import AgentType
from opted_teacher.labeller import LabelRequestError

MAX_PERCEIVED_AGENTS = 256   # objects per state: the simulator checks every one at every step
MAX_DIMENSION_M = 50.0       # longest plausible box side (an articulated truck is about 25 m)


class PerceptionError(LabelRequestError):
    """Perceived objects that break the contract. `field` names the PerceivedAgents field,
    `index` the object (None where the whole field is wrong)."""

    def __init__(self, field: str, index: int | None, reason: str):
        self.field, self.index, self.reason = field, index, reason
        where = field if index is None else f'{field}[{index}]'
        super().__init__(f'{where}: {reason}')


@dataclass(frozen=True, eq=False)
class PerceivedAgents:
    """N objects perceived at one time, in the scene frame `map` (the frame of the student state).

    ids: (N,) int64, track ids, unique.  types: (N,) int64, AgentType.
    probability: (N,) float64 in [0, 1], of the class.
    xy: (N, 2) float64 m, box centre.  yaw: (N,) float64 rad, box heading.
    velocity: (N, 2) float64 m/s, of the box centre, in `map`.
    length, width: (N,) float64 m, in (0, MAX_DIMENSION_M].
    height: (N,) float64 m, >= 0 (0: unknown).
    pose_covariance: (N, 3, 3) over (x, y, yaw); velocity_covariance: (N, 2, 2) over the velocity
    in `map`; both symmetric with a non-negative diagonal.
    """

    ids: np.ndarray
    types: np.ndarray
    probability: np.ndarray
    xy: np.ndarray
    yaw: np.ndarray
    velocity: np.ndarray
    length: np.ndarray
    width: np.ndarray
    height: np.ndarray
    pose_covariance: np.ndarray
    velocity_covariance: np.ndarray

    def __post_init__(self):
        count = len(np.atleast_1d(self.ids))
        if count > MAX_PERCEIVED_AGENTS:
            raise PerceptionError('ids', None, f'{count} objects exceed the cap of '
                                  f'{MAX_PERCEIVED_AGENTS}')
        for f in dataclasses.fields(self):
            dtype, tail = _LAYOUT[f.name]
            value = np.asarray(getattr(self, f.name))
            if value.shape != (count,) + tail:
                raise PerceptionError(f.name, None, f'expected shape {(count,) + tail}, '
                                      f'got {value.shape}')
            if dtype == np.float64:
                _require(f.name, value, np.isfinite(value), 'not finite')
            object.__setattr__(self, f.name, value.astype(dtype))
        _require('ids', self.ids, _first_occurrence(self.ids), 'duplicate track id')
        _require('types', self.types, np.isin(self.types, [int(t) for t in AgentType]),
                 f'not an AgentType {[int(t) for t in AgentType]}')
        _require('probability', self.probability,
                 (self.probability >= 0.0) & (self.probability <= 1.0), 'outside [0, 1]')
        for name in ('length', 'width'):
            value = getattr(self, name)
            _require(name, value, (value > 0.0) & (value <= MAX_DIMENSION_M),
                     f'outside (0, {MAX_DIMENSION_M}] m')
        _require('height', self.height, self.height >= 0.0, 'negative')
        for name in ('pose_covariance', 'velocity_covariance'):
            cov = getattr(self, name)
            _require(name, cov, np.isclose(cov, cov.transpose(0, 2, 1), atol=1e-9),
                     'not symmetric')
            _require(name, cov, np.diagonal(cov, axis1=1, axis2=2) >= 0.0,
                     'negative variance')

    def __len__(self) -> int:
        return len(self.ids)

    @staticmethod
    def empty() -> 'PerceivedAgents':
        return PerceivedAgents(**{name: np.zeros((0,) + tail, dtype)
                                  for name, (dtype, tail) in _LAYOUT.items()})

    def propagated(self, seconds: float) -> 'PerceivedAgents':
        """The same objects `seconds` later at constant velocity (covariances carried unchanged),
        e.g. from the stamp they were observed at to the stamp of the state being labelled."""
        return dataclasses.replace(self, xy=self.xy + seconds * self.velocity)


_LAYOUT = {
    'ids': (np.int64, ()), 'types': (np.int64, ()), 'probability': (np.float64, ()),
    'xy': (np.float64, (2,)), 'yaw': (np.float64, ()), 'velocity': (np.float64, (2,)),
    'length': (np.float64, ()), 'width': (np.float64, ()), 'height': (np.float64, ()),
    'pose_covariance': (np.float64, (3, 3)), 'velocity_covariance': (np.float64, (2, 2)),
}


def _require(field: str, values: np.ndarray, ok: np.ndarray, reason: str) -> None:
    """Raise for the first object whose entries are not all ok."""
    ok = np.asarray(ok)
    bad = np.flatnonzero(~ok.reshape(len(ok), int(np.prod(ok.shape[1:]))).all(axis=1))
    if bad.size:
        i = int(bad[0])
        raise PerceptionError(field, i, f'{reason} ({values[i].tolist()})')


def _first_occurrence(ids: np.ndarray) -> np.ndarray:
    first = np.zeros(len(ids), bool)
    first[np.unique(ids, return_index=True)[1]] = True
    return first


def constant_velocity_tracks(agents: Sequence[PerceivedAgents], steps: np.ndarray,
                             horizon_steps: int, dt: float, num_log_steps: int) -> AgentTracks:
    """Tracks of each state's perceived agents on a log time axis of `num_log_steps`: at log step
    steps[b] + k, k = 0..horizon_steps, object n of agents[b] is at xy + k dt velocity with its
    heading, speed and box unchanged; it is invalid at every other step. steps: (B,) int."""
    steps = np.asarray(steps, np.int64)
    batch, slots = len(agents), max((len(a) for a in agents), default=0)
    present = np.zeros((batch, slots), bool)
    xy0, vel = np.zeros((batch, slots, 2)), np.zeros((batch, slots, 2))
    yaw, size = np.zeros((batch, slots)), np.zeros((batch, slots, 2))
    types = np.zeros((batch, slots), np.int8)
    for b, a in enumerate(agents):
        n = len(a)
        present[b, :n], xy0[b, :n], vel[b, :n], yaw[b, :n] = True, a.xy, a.velocity, a.yaw
        size[b, :n, 0], size[b, :n, 1], types[b, :n] = a.length, a.width, a.types
    k = np.arange(num_log_steps)[None, :] - steps[:, None]                 # (B, T)
    valid = present[:, :, None] & ((k >= 0) & (k <= horizon_steps))[:, None, :]
    seconds = (k * dt)[:, None, :, None]
    xy = np.where(valid[..., None], xy0[:, :, None, :] + seconds * vel[:, :, None, :], 0.0)
    return AgentTracks(
        xy=xy.astype(np.float32),
        yaw=np.where(valid, yaw[:, :, None], 0.0).astype(np.float32),
        velocity=np.where(valid[..., None], vel[:, :, None, :], 0.0).astype(np.float32),
        valid=valid, size=size.astype(np.float32), types=types)
