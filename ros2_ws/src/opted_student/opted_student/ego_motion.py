"""Ground-plane visual odometry: the ego's motion between two video frames, read off the road.

A camera-only student (VaVAM-like) is not told its speed, yet its plan is mostly "drive on at the
current speed". The car knows its camera's calibration, and the road near the car is a plane: two
frames see the same patch of road from two poses. For every candidate motion of the rear axle
between the frames, an arc of length s with heading change psi, `GroundOdometry` maps a fixed grid
of ground points seen in the newer frame into the older one, samples both images there and scores
the disagreement (a robust L1 photometric cost: direct visual odometry on the ground plane). The
cost volume is fixed geometry without parameters; its curves over s and over psi, and their soft
arg-minima, are the features a small learned head (`OdometrySpeedHead`) turns into the speed at
the newest frame.

This needs a road surface with texture (`CameraSpec.ground_texture` > 0, as real asphalt has):
on flat-shaded ground only lane dashes, crosswalks, stop lines and objects move in the image.

The module is torch; it reads frames as `frames_to_tensor` lays them out (oldest first, 3
channels per frame, values in [-1, 1]) and uses the first camera's channels only.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from opted_sim.render.camera import CameraSpec


@dataclass(frozen=True)
class OdometryGrid:
    """The search: candidate arc lengths and heading changes between two frames, and the ground
    points (in the newer frame's base_link) whose images are compared. Defaults cover 0-30 m/s and
    +-0.6 rad/s at 0.2 s between frames."""

    max_speed_mps: float = 30.0
    speed_bins: int = 49
    max_yaw_rate: float = 0.6
    yaw_bins: int = 7
    ahead_m: tuple[float, float] = (3.0, 9.0)   # ground points this far ahead of the camera
    half_width_m: float = 2.4
    spacing_m: float = 0.4
    cost_cap: float = 0.3                        # per-point L1 cap (images in [-1, 1])
    temperature: float = 0.25                    # soft arg-min over the standardised curve


def arc_pose(s: np.ndarray, psi: np.ndarray) -> np.ndarray:
    """(..., 3) pose (x, y, yaw) of the newer base_link in the older one after driving an arc of
    length s (m) that turns the heading by psi (rad); a straight line where psi is 0."""
    s, psi = np.broadcast_arrays(np.asarray(s, np.float64), np.asarray(psi, np.float64))
    small = np.abs(psi) < 1e-6
    safe = np.where(small, 1.0, psi)
    x = np.where(small, s, s / safe * np.sin(psi))
    y = np.where(small, s * psi / 2.0, s / safe * (1.0 - np.cos(psi)))
    return np.stack([x, y, psi], axis=-1)


def _normalised(uv: np.ndarray, depth: np.ndarray, camera: CameraSpec):
    """Pixel coordinates -> grid_sample's [-1, 1] (align_corners=False), and whether each lies
    in the image in front of the camera."""
    w, h = camera.width_px, camera.height_px
    inside = (depth > camera.near_m) & (uv[:, 0] >= 0) & (uv[:, 0] <= w - 1) & \
        (uv[:, 1] >= 0) & (uv[:, 1] <= h - 1)
    grid = np.stack([(uv[:, 0] + 0.5) / w * 2 - 1, (uv[:, 1] + 0.5) / h * 2 - 1], axis=-1)
    return np.where(inside[:, None], grid, -4.0), inside


class GroundOdometry(nn.Module):
    """Frames (B, F * 3 [* cameras], H, W) -> features (B, (F - 1) * (speed_bins + yaw_bins + 2)),
    one block per pair of successive frames (oldest pair first): the standardised cost curve
    over s (minimum over psi), the one over psi (minimum over s), and the soft arg-minima s_hat
    (m) / s_max and psi_hat / psi_max. `displacement(features)` reads s_hat back per pair."""

    def __init__(self, camera: CameraSpec, frames: int, frame_interval_s: float,
                 grid: OdometryGrid = OdometryGrid()):
        super().__init__()
        if frames < 2:
            raise ValueError(f'GroundOdometry needs at least 2 frames, got {frames}')
        self.frames, self.grid_spec, self.interval_s = frames, grid, frame_interval_s
        self.s_max = grid.max_speed_mps * frame_interval_s
        self.psi_max = grid.max_yaw_rate * frame_interval_s
        s = np.linspace(0.0, self.s_max, grid.speed_bins)
        psi = np.linspace(-self.psi_max, self.psi_max, grid.yaw_bins)
        xs = camera.x_m + np.arange(grid.ahead_m[0], grid.ahead_m[1] + 1e-9, grid.spacing_m)
        ys = np.arange(-grid.half_width_m, grid.half_width_m + 1e-9, grid.spacing_m)
        gx, gy = np.meshgrid(xs, ys, indexing='ij')
        points = np.column_stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)])
        ref, seen = _normalised(*camera.project(points), camera)
        points, ref = points[seen], ref[seen]
        if len(points) < 16:
            raise ValueError(f'GroundOdometry: camera {camera.name} sees only {len(points)} of the '
                             f'ground points {grid.ahead_m} m ahead; it must look at the road')
        pose = arc_pose(s[:, None], psi[None, :]).reshape(-1, 3)           # (K, 3)
        c, sn = np.cos(pose[:, 2]), np.sin(pose[:, 2])
        # the newer frame's ground points in the older base_link: p_old = R(psi) p_new + t
        old = np.stack([c[:, None] * points[None, :, 0] - sn[:, None] * points[None, :, 1]
                        + pose[:, None, 0],
                        sn[:, None] * points[None, :, 0] + c[:, None] * points[None, :, 1]
                        + pose[:, None, 1], np.zeros((len(pose), len(points)))], axis=-1)
        cand, valid = _normalised(*camera.project(old.reshape(-1, 3)), camera)
        k, p = len(pose), len(points)
        self.register_buffer('s_bins', torch.tensor(s, dtype=torch.float32), persistent=False)
        self.register_buffer('psi_bins', torch.tensor(psi, dtype=torch.float32), persistent=False)
        self.register_buffer('ref_grid', torch.tensor(ref, dtype=torch.float32).view(1, 1, p, 2),
                             persistent=False)
        self.register_buffer('cand_grid', torch.tensor(cand, dtype=torch.float32).view(1, k, p, 2),
                             persistent=False)
        self.register_buffer('cand_valid', torch.tensor(valid.reshape(k, p), dtype=torch.float32),
                             persistent=False)
        self.register_buffer('valid_count', self.cand_valid.sum(-1).clamp_min(1.0),
                             persistent=False)

    @property
    def features(self) -> int:
        g = self.grid_spec
        return (self.frames - 1) * (g.speed_bins + g.yaw_bins + 2)

    def cost_volume(self, x: torch.Tensor) -> torch.Tensor:
        """(B, F - 1, speed_bins, yaw_bins) mean capped L1 between each newer frame's ground points
        and their images in the older frame under each candidate motion."""
        b, f = x.shape[0], self.frames
        gray = x.view(b, f, x.shape[1] // f, *x.shape[2:])[:, :, :3].mean(2)   # first camera
        older = gray[:, :-1].reshape(b * (f - 1), 1, *gray.shape[2:])
        newer = gray[:, 1:].reshape(b * (f - 1), 1, *gray.shape[2:])
        n, (_, k, p, _) = older.shape[0], self.cand_grid.shape
        sample = dict(mode='bilinear', padding_mode='zeros', align_corners=False)
        ref = nn.functional.grid_sample(newer, self.ref_grid.expand(n, -1, -1, -1), **sample)
        cand = nn.functional.grid_sample(older, self.cand_grid.expand(n, -1, -1, -1), **sample)
        diff = (cand[:, 0] - ref[:, 0]).abs().clamp_max_(self.grid_spec.cost_cap)   # (n, K, P)
        cost = diff.mul_(self.cand_valid).sum(-1).div_(self.valid_count)
        g = self.grid_spec
        return cost.view(b, f - 1, g.speed_bins, g.yaw_bins)

    def _soft(self, curve: torch.Tensor, bins: torch.Tensor):
        z = (curve - curve.mean(-1, keepdim=True)) / (curve.std(-1, keepdim=True) + 1e-4)
        w = torch.softmax(-z / self.grid_spec.temperature, dim=-1)
        return z, (w * bins).sum(-1)

    @torch.no_grad()
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        cost = self.cost_volume(x)
        z_s, s_hat = self._soft(cost.amin(-1), self.s_bins)
        z_psi, psi_hat = self._soft(cost.amin(-2), self.psi_bins)
        return torch.cat([z_s, z_psi, (s_hat / self.s_max)[..., None],
                          (psi_hat / self.psi_max)[..., None]], dim=-1).flatten(1)

    def displacement(self, features: torch.Tensor) -> torch.Tensor:
        """(B, F - 1) s_hat (m) per frame pair, read back from `forward`'s features."""
        g = self.grid_spec
        return pair_displacement(features, self.frames - 1, g.speed_bins + g.yaw_bins, self.s_max)


def pair_displacement(features: torch.Tensor, pairs: int, s_index: int, s_max: float):
    """(B, pairs) s_hat (m) per frame pair of `GroundOdometry` features: entry s_index of each
    pair's block, in units of s_max."""
    return features.view(features.shape[0], pairs, -1)[..., s_index] * s_max


class OdometrySpeedHead(nn.Module):
    """Odometry features -> the speed at the newest frame (m/s, >= 0): the newest pair's
    displacement over the frame interval plus a learned correction from all the cost curves
    (which can tell a clear minimum from a flat one, and extrapolate the pairs' trend). Starts
    as the plain geometric estimate (the correction's last layer is zero)."""

    def __init__(self, odometry: GroundOdometry, hidden: int = 64):
        super().__init__()
        g = odometry.grid_spec
        self.pairs, self.s_index = odometry.frames - 1, g.speed_bins + g.yaw_bins
        self.s_max, self.interval_s = odometry.s_max, odometry.interval_s
        self.net = nn.Sequential(nn.Linear(odometry.features, hidden), nn.GELU(),
                                 nn.Linear(hidden, 1))
        nn.init.zeros_(self.net[-1].weight)
        nn.init.zeros_(self.net[-1].bias)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        newest = pair_displacement(features, self.pairs, self.s_index, self.s_max)[:, -1]
        base = newest / self.interval_s
        return (base + 10.0 * self.net(features)[:, 0]).clamp_min(0.0)
