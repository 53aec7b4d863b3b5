"""Helpers of the camera students' tests: small students on small images, random observations."""
import numpy as np

from opted_sim.render.camera import CameraSpec
from opted_student.observation import CameraObservation, Command

# Small students on small images keep every test fast. The backbone's GroupNorm(8) needs every
# conv width (w, 1.5 w, 2 w, 3 w, 4 w) divisible by 8, so the smallest width is 16.
CAMERA = CameraSpec(width_px=64, height_px=32)
SMALL = dict(width=16, latent=32, hidden=64, camera=CAMERA)


def observation(batch, frames, camera=CAMERA, seed=0, speed=None):
    rng = np.random.default_rng(seed)
    pixels = rng.integers(0, 256, (batch, frames, 1, camera.height_px, camera.width_px, 3),
                          dtype=np.uint8)
    return CameraObservation(pixels, np.full(batch, 8.0) if speed is None else speed,
                             np.zeros(batch), np.full(batch, int(Command.STRAIGHT)))
