"""Pinhole camera specs: intrinsics from image size and horizontal field of view, extrinsics
`base_link` -> camera, and the numbers of a `sensor_msgs/CameraInfo` (no ROS import here).

Frames (REP-103/105):
- `base_link`: the ego's rear axle on the ground (z = 0 is the road), x forward, y left, z up.
- camera body frame `<name>`: at (x_m, y_m, z_m) in `base_link`, rotated by yaw about z, then by
  pitch about the new y; x along the optical axis, y left, z up. A positive pitch turns the optical
  axis down (right-hand rotation about +y).
- camera optical frame `<name>_optical` (the ROS/OpenCV image convention): z along the optical axis,
  x right in the image, y down in the image. Pixel (column u, row v) has its centre at integer
  coordinates, so an image W pixels wide spans u in [-0.5, W - 0.5] and a centred principal point
  is (W - 1) / 2. A point (X, Y, Z) in the optical frame projects to u = fx X / Z + cx,
  v = fy Y / Z + cy.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

# Optical axes expressed in the body frame: optical x = -body y, optical y = -body z,
# optical z = body x. Rows map body coordinates to optical coordinates.
OPTICAL_FROM_BODY = np.array([[0.0, -1.0, 0.0],
                              [0.0, 0.0, -1.0],
                              [1.0, 0.0, 0.0]])


@dataclass(frozen=True)
class CameraSpec:
    """One pinhole camera on the ego, without distortion; square pixels."""

    name: str = field(default='front', metadata={
        'doc': 'camera name; frames are <name> (body) and <name>_optical'})
    width_px: int = field(default=256, metadata={'doc': 'px, image width'})
    height_px: int = field(default=128, metadata={'doc': 'px, image height'})
    hfov_deg: float = field(default=90.0, metadata={'doc': 'deg, horizontal field of view'})
    x_m: float = field(default=1.9, metadata={
        'doc': 'm, camera position ahead of the rear axle (base_link x)'})
    y_m: float = field(default=0.0, metadata={'doc': 'm, camera position left of base_link'})
    z_m: float = field(default=1.5, metadata={'doc': 'm, camera height above the ground'})
    yaw_rad: float = field(default=0.0, metadata={
        'doc': 'rad, optical axis heading in base_link, counter-clockwise from x'})
    pitch_rad: float = field(default=0.087, metadata={
        'doc': 'rad, optical axis tilt, positive looks down (about 5 degrees)'})
    near_m: float = field(default=0.1, metadata={
        'doc': 'm, near clipping plane: geometry closer along the optical axis is cut away'})
    ground_texture: float = field(default=0.0, metadata={
        'doc': 'contrast of the world-anchored ground texture this camera resolves (asphalt '
               'grain and patches, grass), relative brightness per unit of texture std; 0 draws '
               'the ground flat-shaded. The texture is fixed in the map, so the ground shows the '
               "ego's motion as optical flow, as real asphalt does (RasterConfig.texture_*)"})

    def __post_init__(self):
        if self.width_px < 1 or self.height_px < 1:
            raise ValueError(f'CameraSpec {self.name}: image size must be positive')
        if not 0.0 < self.hfov_deg < 170.0:
            raise ValueError(f'CameraSpec {self.name}: hfov_deg must lie in (0, 170)')
        if self.near_m <= 0.0:
            raise ValueError(f'CameraSpec {self.name}: near_m must be positive')
        if not 0.0 <= self.ground_texture <= 1.0:
            raise ValueError(f'CameraSpec {self.name}: ground_texture must lie in [0, 1], got '
                             f'{self.ground_texture}')

    @property
    def focal_px(self) -> float:
        """px, fx = fy = W / (2 tan(hfov / 2)): the image edges lie at +-hfov / 2."""
        return self.width_px / (2.0 * math.tan(math.radians(self.hfov_deg) / 2.0))

    @property
    def vfov_deg(self) -> float:
        return math.degrees(2.0 * math.atan(self.height_px / (2.0 * self.focal_px)))

    def intrinsics(self) -> np.ndarray:
        """(3, 3) K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] with a centred principal point."""
        f = self.focal_px
        return np.array([[f, 0.0, (self.width_px - 1) / 2.0],
                         [0.0, f, (self.height_px - 1) / 2.0],
                         [0.0, 0.0, 1.0]])

    def body_rotation(self) -> np.ndarray:
        """(3, 3) rotation of the camera body frame in base_link: Rz(yaw) @ Ry(pitch)."""
        cy, sy = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        cp, sp = math.cos(self.pitch_rad), math.sin(self.pitch_rad)
        rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
        ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
        return rz @ ry

    def base_link_to_camera(self) -> np.ndarray:
        """(4, 4) pose of the camera body frame in base_link (what a static TF publishes)."""
        pose = np.eye(4)
        pose[:3, :3] = self.body_rotation()
        pose[:3, 3] = (self.x_m, self.y_m, self.z_m)
        return pose

    def base_link_to_optical(self) -> np.ndarray:
        """(4, 4) pose of the optical frame in base_link."""
        pose = self.base_link_to_camera()
        pose[:3, :3] = pose[:3, :3] @ OPTICAL_FROM_BODY.T
        return pose

    def project(self, points_base_link: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 3) points in base_link -> (N, 2) pixel (u, v) and (N,) depth along the optical
        axis (m; points with depth <= 0 are behind the camera and their pixels meaningless)."""
        pose = self.base_link_to_optical()
        optical = (np.asarray(points_base_link, np.float64) - pose[:3, 3]) @ pose[:3, :3]
        depth = optical[:, 2]
        with np.errstate(divide='ignore', invalid='ignore'):
            uv = (optical[:, :2] / depth[:, None]) * self.focal_px
        uv += ((self.width_px - 1) / 2.0, (self.height_px - 1) / 2.0)
        return uv, depth


@dataclass(frozen=True)
class CameraInfo:
    """The numbers of a sensor_msgs/CameraInfo for an undistorted pinhole camera.

    d: (5,) plumb_bob coefficients (all zero); k: (9,) row-major K; r: (9,) identity (monocular);
    p: (12,) row-major [K | 0] projection.
    """

    frame_id: str
    width: int
    height: int
    distortion_model: str
    d: np.ndarray
    k: np.ndarray
    r: np.ndarray
    p: np.ndarray


def camera_info(spec: CameraSpec) -> CameraInfo:
    k = spec.intrinsics()
    return CameraInfo(frame_id=f'{spec.name}_optical', width=spec.width_px,
                      height=spec.height_px, distortion_model='plumb_bob', d=np.zeros(5),
                      k=k.ravel(), r=np.eye(3).ravel(), p=np.hstack([k, np.zeros((3, 1))]).ravel())


def check_rig(cameras: tuple[CameraSpec, ...] | list[CameraSpec]) -> tuple[int, int]:
    """(height, width) shared by every camera of a rig; renders stack the cameras on one axis."""
    if not cameras:
        raise ValueError('camera rig is empty')
    sizes = {(c.height_px, c.width_px) for c in cameras}
    if len(sizes) != 1:
        raise ValueError(f'cameras of one render call must share the image size, got '
                         f'{sorted(sizes)}')
    names = [c.name for c in cameras]
    if len(set(names)) != len(names):
        raise ValueError(f'camera names must be unique, got {names}')
    return sizes.pop()
