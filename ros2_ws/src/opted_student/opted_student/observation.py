"""What a camera student sees: camera frames, the navigation command and what the real car measures.

No privileged input exists in this type: no map, no other agents, no route geometry. The
navigation command is what a route planner gives a real car (turn left / go straight / turn
right), derived here from the logged trajectory 40 m ahead, as LTF's command is from the route.

`StudentObserver` builds these from a simulator's state with any `Renderer` (opted_sim.render);
`FrameHistory` keeps the short frame history the video student needs (the student node feeds it
camera frames from topics instead).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from opted_sim.bank import SceneBank
from opted_sim.navigation import (  # noqa: F401  (re-exported: part of the student's contract)
    Command, CommandConfig, navigation_command, route_arclength_at,
)
from opted_sim.render.camera import CameraSpec
from opted_sim.render.interface import Renderer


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

    def take(self, rows) -> 'CameraObservation':
        """The observations of some rows (a slice or an index array)."""
        return CameraObservation(self.frames[rows], self.speed[rows], self.accel[rows],
                                 self.command[rows])


class FrameHistory:
    """Per-row ring of the last camera frames: push one (B, C, H, W, 3) image per control step,
    get the (B, F, C, H, W, 3) frames a sample holds, oldest first.

    frames: how many frames a sample holds (1, or the video student's context); frame_stride:
    control steps between them. A new history takes the images before it when given (`push`),
    else its first image repeats; a batch of another size starts a new history.
    """

    def __init__(self, frames: int = 1, frame_stride: int = 1):
        self.frames, self.frame_stride = int(frames), int(frame_stride)
        self.span = (self.frames - 1) * self.frame_stride + 1
        self._ring: np.ndarray | None = None      # (B, span, C, H, W, 3), newest last

    def reset(self):
        self._ring = None

    @property
    def past_offsets(self) -> np.ndarray:
        """Steps before the newest image of every older image the history keeps (oldest first):
        what a new history's `past` holds."""
        return np.arange(self.span - 1, 0, -1)

    def fresh(self, image: np.ndarray) -> bool:
        """Whether pushing `image` starts a new history (none yet, or another batch or size)."""
        return self._ring is None or self._ring.shape[0] != image.shape[0] or \
            self._ring.shape[2:] != image.shape[1:]

    def push(self, image: np.ndarray, past: np.ndarray | None = None) -> np.ndarray:
        """Add the newest (B, C, H, W, 3) image. A new history takes `past` (B, span - 1, C, H, W,
        3), the images `past_offsets` steps before it, as its older images; without it the
        newest image repeats."""
        if self.fresh(image):
            self._ring = np.repeat(image[:, None], self.span, axis=1)
            if past is not None and self.span > 1:
                self._ring[:, :-1] = past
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
        """One control step of B rows (call once per simulator step, in order). The first step of
        a video student's history also renders what the camera saw before it (`past_frames`): a
        car that starts an episode in motion has been filming, and a still video would tell an
        ego-motion student that it stands."""
        before = None if rng is None else rng.bit_generator.state
        image = self.renderer.render(bank, scenes, steps, ego, self.cameras, rng)
        past = None
        if self.history.frames > 1 and self.history.fresh(image):
            after = None if rng is None else rng.bit_generator.state
            past = self.past_frames(bank, scenes, steps, ego, rng, before)
            if rng is not None:
                rng.bit_generator.state = after
        return CameraObservation(self.history.push(image, past), ego[:, 3].copy(),
                                 ego[:, 4].copy(), navigation_command(bank, scenes, ego,
                                                                      self.command))

    def past_frames(self, bank: SceneBank, scenes: np.ndarray, steps: np.ndarray,
                    ego: np.ndarray, rng: np.random.Generator | None = None,
                    look: dict | None = None, dt: float = 0.1) -> np.ndarray:
        """(B, span - 1, C, H, W, 3): the camera `past_offsets` steps of dt ago, the ego put back
        along its heading at its current speed (its pose before the episode is not simulated) and
        the other agents as logged then (at the first log step before the log begins). rng
        None draws the canonical look; else each frame's look is drawn from rng set to `look`
        (the state the newest frame's was drawn from), so a sample's frames share one look; rng
        is left where the last draw put it."""
        out = []
        for k in self.history.past_offsets:
            back = ego.copy()
            back[:, 0] -= ego[:, 3] * k * dt * np.cos(ego[:, 2])
            back[:, 1] -= ego[:, 3] * k * dt * np.sin(ego[:, 2])
            if rng is not None:
                rng.bit_generator.state = look
            out.append(self.renderer.render(bank, scenes, np.maximum(steps - k, 0), back,
                                            self.cameras, rng))
        return np.stack(out, axis=1)
