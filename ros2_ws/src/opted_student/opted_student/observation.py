"""What a camera student sees: camera frames, the navigation command and what the real car measures.

No privileged input exists in this type: no map, no other agents, no route geometry. The
navigation command is what a route planner gives a real car (turn left / go straight / turn
right), derived here from the logged trajectory 40 m ahead, as LTF's command is from the route.

`StudentObserver` builds these from a simulator's state with any `Renderer` (opted_sim.render);
`FrameHistory` keeps the short frame history the video student needs (the student node feeds it
camera frames from topics instead).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import IntEnum
from typing import Sequence

import numpy as np

from opted_sim.bank import SceneBank
from opted_sim.render.camera import CameraSpec
from opted_sim.render.interface import Renderer


class Command(IntEnum):
    LEFT = 0
    STRAIGHT = 1
    RIGHT = 2


@dataclass(frozen=True)
class CommandConfig:
    ahead_m: float = field(default=40.0, metadata={
        'doc': 'm, the command looks at the logged trajectory this far ahead along it'})
    turn_rad: float = field(default=0.3, metadata={
        'doc': 'rad, bearing of the look-ahead point beyond which the command is a turn '
               '(0.3 rad at 40 m is 12 m sideways: turns, not lane changes)'})


@dataclass(eq=False)
class CameraObservation:
    """B student inputs. frames: (B, F, C, H, W, 3) uint8, F frames oldest first (F = 1 for a
    single-frame student), C cameras; speed (B,) m/s and accel (B,) m/s^2 from odometry/IMU;
    command (B,) int64 Command."""

    frames: np.ndarray
    speed: np.ndarray
    accel: np.ndarray
    command: np.ndarray

    def __post_init__(self):
        if self.frames.ndim != 6 or self.frames.dtype != np.uint8 or self.frames.shape[-1] != 3:
            raise ValueError(f'CameraObservation.frames: expected (B, F, C, H, W, 3) uint8, got '
                             f'{self.frames.shape} {self.frames.dtype}')
        b = self.frames.shape[0]
        for name in ('speed', 'accel', 'command'):
            if np.shape(getattr(self, name)) != (b,):
                raise ValueError(f'CameraObservation.{name}: expected shape ({b},), got '
                                 f'{np.shape(getattr(self, name))}')

    @property
    def batch(self) -> int:
        return self.frames.shape[0]


def route_arclength_at(bank: SceneBank, scenes: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """(B,) m, arc length of the logged route point nearest each position."""
    out = np.zeros(len(scenes))
    for i, (s, p) in enumerate(zip(scenes, xy)):
        n = int(bank.route_len[s])
        d = np.sum((bank.route_xy[s, :n] - p) ** 2, axis=1)
        out[i] = bank.route_s[s, int(np.argmin(d))]
    return out


def navigation_command(bank: SceneBank, scenes: np.ndarray, pose: np.ndarray,
                       config: CommandConfig = CommandConfig()) -> np.ndarray:
    """(B,) Command: bearing, in the ego frame, of the logged route point `ahead_m` beyond the
    route point nearest the ego (the route's end where it is shorter)."""
    scenes = np.asarray(scenes, np.int64)
    pose = np.asarray(pose, np.float64)
    s_now = route_arclength_at(bank, scenes, pose[:, :2])
    out = np.full(len(scenes), int(Command.STRAIGHT), np.int64)
    for i, s in enumerate(scenes):
        n = int(bank.route_len[s])
        k = min(int(np.searchsorted(bank.route_s[s, :n], s_now[i] + config.ahead_m)), n - 1)
        dx, dy = bank.route_xy[s, k] - pose[i, :2]
        if math.hypot(dx, dy) < 2.0:
            continue
        c, si = math.cos(pose[i, 2]), math.sin(pose[i, 2])
        bearing = math.atan2(-si * dx + c * dy, c * dx + si * dy)
        if bearing > config.turn_rad:
            out[i] = Command.LEFT
        elif bearing < -config.turn_rad:
            out[i] = Command.RIGHT
    return out


class FrameHistory:
    """Per-row ring of the last camera frames: push one (B, C, H, W, 3) image per control step,
    get the (B, F, C, H, W, 3) frames a sample holds, oldest first.

    frames: how many frames a sample holds (1, or the video student's context); frame_stride:
    control steps between them. Before enough history exists the oldest frame repeats; a batch of
    another size starts a new history.
    """

    def __init__(self, frames: int = 1, frame_stride: int = 1):
        self.frames, self.frame_stride = int(frames), int(frame_stride)
        self.span = (self.frames - 1) * self.frame_stride + 1
        self._ring: np.ndarray | None = None      # (B, span, C, H, W, 3), newest last

    def reset(self):
        self._ring = None

    def push(self, image: np.ndarray) -> np.ndarray:
        if self._ring is None or self._ring.shape[0] != image.shape[0] or \
                self._ring.shape[2:] != image.shape[1:]:
            self._ring = np.repeat(image[:, None], self.span, axis=1)
        else:
            self._ring = np.concatenate([self._ring[:, 1:], image[:, None]], axis=1)
        return np.ascontiguousarray(self._ring[:, ::self.frame_stride][:, -self.frames:])


class StudentObserver:
    """Camera observations of a batch of simulator states, with a per-row frame history
    (`FrameHistory`: frames per sample, simulator steps between them)."""

    def __init__(self, renderer: Renderer, cameras: Sequence[CameraSpec], frames: int = 1,
                 frame_stride: int = 1, command: CommandConfig = CommandConfig()):
        self.renderer, self.cameras = renderer, list(cameras)
        self.history, self.command = FrameHistory(frames, frame_stride), command

    @property
    def frames(self) -> int:
        return self.history.frames

    @property
    def frame_stride(self) -> int:
        return self.history.frame_stride

    def reset(self):
        self.history.reset()

    def observe(self, bank: SceneBank, scenes: np.ndarray, steps: np.ndarray, ego: np.ndarray,
                rng: np.random.Generator | None = None) -> CameraObservation:
        """One control step of B rows (call once per simulator step, in order)."""
        image = self.renderer.render(bank, scenes, steps, ego, self.cameras, rng)
        return CameraObservation(self.history.push(image), ego[:, 3].copy(), ego[:, 4].copy(),
                                 navigation_command(bank, scenes, ego, self.command))
