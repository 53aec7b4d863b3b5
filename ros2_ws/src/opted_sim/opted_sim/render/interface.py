"""The plug-in contract of camera rendering: anything that turns scene states and a camera rig
into images can stand in for the rasterizer (a neural renderer, a recorded camera stream)."""
from __future__ import annotations

from typing import Protocol, Sequence, runtime_checkable

import numpy as np

from opted_sim.bank import SceneBank
from opted_sim.render.camera import CameraSpec


@runtime_checkable
class Renderer(Protocol):
    def render(self, bank: SceneBank, scenes: np.ndarray, steps: np.ndarray, ego: np.ndarray,
               cameras: Sequence[CameraSpec],
               rng: np.random.Generator | None = None) -> np.ndarray:
        """Camera frames of B scene states.

        bank: the scenes, with every agent's log and the traffic-light states.
        scenes: (B,) int, bank scene indices.  steps: (B,) int, log steps: the other agents and
        the lights are shown as logged at that step (the ego itself is not drawn).
        ego: (B, >= 3) float, the ego's base_link (rear axle) x, y in m and yaw in rad in the
        scene frame; further columns (a SimState.ego row: speed, accel, steer) are ignored.
        cameras: the rig; every camera has the same image size H x W (camera.check_rig).
        rng: None for the deterministic canonical look, else a Generator that draws the
        appearance of each frame (so a seed reproduces a batch exactly).
        Returns (B, len(cameras), H, W, 3) uint8 RGB; images follow the optical-frame convention
        of camera.py (row 0 at the top, column 0 on the left).
        """
        ...
