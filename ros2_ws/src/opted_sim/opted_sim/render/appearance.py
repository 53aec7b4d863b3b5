"""The look of each rendered frame: colours, sun, fog and sensor noise, canonical or randomised.

Randomisation draws everything from the caller's numpy Generator, so a seed reproduces a batch
of looks exactly; without a generator every frame has the canonical look of the config.
Colours are sRGB 0..255 floats; shapes have a leading axis of B frames.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from opted_sim.render.config import RasterConfig
from opted_sim.render.primitives import Body, Ground

NOISE_MARGIN = 64   # px, the noise texture exceeds the image by this much; offsets lie within it


@dataclass(frozen=True, eq=False)
class Appearance:
    """ground: (B, len(Ground), 3) float32, lit ground colours (flat ground faces the sky).
    sky: (B, 2, 3) float32, horizon (also the fog haze) and zenith.
    body: (B, Body.VEHICLE + V, 3) float32, box colours before face shading (V paint colours).
    sun: (B, 3) float64 unit vector towards the sun in map; ambient, diffuse: (B,) float64.
    fog_m: (B,) float64 m.  noise_std: (B,) float64 sRGB levels (0: no noise).
    noise_offset: (B, 2) int64 row and column where each frame samples the noise texture.
    """

    ground: np.ndarray
    sky: np.ndarray
    body: np.ndarray
    sun: np.ndarray
    ambient: np.ndarray
    diffuse: np.ndarray
    fog_m: np.ndarray
    noise_std: np.ndarray
    noise_offset: np.ndarray


def _base_colours(config: RasterConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    ground = np.zeros((len(Ground), 3))
    for g, name in ((Ground.DRIVEWAY, 'driveway'), (Ground.ROAD, 'road'), (Ground.KERB, 'kerb'),
                    (Ground.SPEED_BUMP, 'speed_bump'), (Ground.CROSSWALK, 'crosswalk'),
                    (Ground.LINE_WHITE, 'line_white'), (Ground.LINE_YELLOW, 'line_yellow'),
                    (Ground.OFFROAD, 'offroad')):
        ground[g] = getattr(config, f'{name}_rgb')
    paint = np.asarray(config.vehicle_rgb, np.float64).reshape(-1, 3)
    body = np.zeros((Body.VEHICLE + len(paint), 3))
    for b, name in ((Body.GLASS, 'glass'), (Body.PEDESTRIAN, 'pedestrian'),
                    (Body.CYCLIST, 'cyclist'), (Body.UNKNOWN_AGENT, 'unknown_agent'),
                    (Body.POLE, 'pole'), (Body.STOP_SIGN, 'stop_sign'),
                    (Body.UNDERBODY, 'underbody'), (Body.TAIL_LIGHT, 'tail_light'),
                    (Body.LIGHT + 0, 'light_unknown'), (Body.LIGHT + 1, 'light_stop'),
                    (Body.LIGHT + 2, 'light_caution'), (Body.LIGHT + 3, 'light_go')):
        body[b] = getattr(config, f'{name}_rgb')
    body[Body.VEHICLE:] = paint
    sky = np.array([config.sky_horizon_rgb, config.sky_zenith_rgb], np.float64)
    return ground, sky, body


def _sun(azimuth: np.ndarray, elevation: np.ndarray) -> np.ndarray:
    return np.stack([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth),
                     np.sin(elevation)], -1)


def _lit_ground(ground: np.ndarray, sun: np.ndarray, ambient, diffuse) -> np.ndarray:
    shade = ambient + diffuse * np.maximum(sun[:, 2], 0.0)
    return np.clip(ground * shade[:, None, None], 0.0, 255.0).astype(np.float32)


def canonical_appearance(config: RasterConfig, batch: int) -> Appearance:
    ground, sky, body = _base_colours(config)
    sun = np.repeat(_sun(np.array([config.sun_azimuth_rad]),
                         np.array([config.sun_elevation_rad])), batch, 0)
    ambient, diffuse = np.full(batch, config.ambient), np.full(batch, config.diffuse)
    return Appearance(
        ground=_lit_ground(np.broadcast_to(ground, (batch,) + ground.shape), sun, ambient, diffuse),
        sky=np.broadcast_to(sky, (batch,) + sky.shape).astype(np.float32),
        body=np.broadcast_to(body, (batch,) + body.shape).astype(np.float32),
        sun=sun, ambient=ambient, diffuse=diffuse, fog_m=np.full(batch, config.fog_distance_m),
        noise_std=np.zeros(batch), noise_offset=np.zeros((batch, 2), np.int64))


def random_appearance(config: RasterConfig, batch: int, rng: np.random.Generator) -> Appearance:
    """Per frame: every material colour jittered, the paint palette rotated (agents change
    colour), a global brightness and white balance, a random sun and sun strength, fog distance
    and noise level."""
    ground, sky, base_body = _base_colours(config)
    j, b, w = config.random_colour_jitter, config.random_brightness, config.random_white_balance
    gain = (rng.uniform(1 - b, 1 + b, (batch, 1, 1))
            * rng.uniform(1 - w, 1 + w, (batch, 1, 3)))
    ground = ground * rng.uniform(1 - j, 1 + j, (batch,) + ground.shape) * gain
    sky = sky * rng.uniform(1 - j, 1 + j, (batch,) + sky.shape) * gain
    paint_count = len(base_body) - Body.VEHICLE
    shift = rng.integers(0, paint_count, batch)
    rotated = (np.arange(paint_count)[None] + shift[:, None]) % paint_count
    body = np.broadcast_to(base_body, (batch,) + base_body.shape).copy()
    body[:, Body.VEHICLE:] = base_body[Body.VEHICLE:][rotated]
    body = body * rng.uniform(1 - j, 1 + j, body.shape) * gain
    # Signal heads are emitters: their hue is the information, only brightness varies.
    lights = slice(Body.LIGHT, Body.LIGHT + 4)
    body[:, lights] = base_body[lights] * gain[:, :, :1]
    sun = _sun(rng.uniform(0.0, 2 * np.pi, batch), rng.uniform(*config.random_sun_elevation_rad,
                                                               batch))
    ambient = np.full(batch, config.ambient)
    c = config.random_sun_strength
    diffuse = config.diffuse * rng.uniform(1 - c, 1 + c, batch)
    lo, hi = np.log(config.random_fog_distance_m)
    return Appearance(
        ground=_lit_ground(ground, sun, ambient, diffuse),
        sky=np.clip(sky, 0.0, 255.0).astype(np.float32),
        body=np.clip(body, 0.0, 255.0).astype(np.float32), sun=sun, ambient=ambient,
        diffuse=diffuse,
        fog_m=np.exp(rng.uniform(lo, hi, batch)),
        noise_std=rng.uniform(0.0, config.random_noise_std, batch),
        noise_offset=rng.integers(0, NOISE_MARGIN, (batch, 2)))


def noise_texture(config: RasterConfig, height: int, width: int) -> np.ndarray:
    """(height + NOISE_MARGIN, 3 (width + NOISE_MARGIN)) float32 unit Gaussian noise per pixel
    channel, fixed by config.noise_seed: frames sample it at random offsets instead of drawing
    fresh noise."""
    rng = np.random.default_rng(config.noise_seed)
    return rng.standard_normal((height + NOISE_MARGIN, 3 * (width + NOISE_MARGIN)), np.float32)


def ground_texture(config: RasterConfig) -> np.ndarray:
    """(levels, N, N) float32 mip pyramid of the world-anchored ground texture, N =
    config.texture_tile_cells; level k holds (N >> k) cells of texture_cell_m 2^k in its top-left
    corner, each the mean of four level-(k - 1) cells. Level 0 sums texture_octaves octaves of
    periodic, bilinearly interpolated value noise of equal amplitude (cells 1, 2, 4, ... level-0
    cells wide), normalised to zero mean and unit std; it tiles the map without seams."""
    n = config.texture_tile_cells
    rng = np.random.default_rng(config.texture_seed)
    base = np.zeros((n, n))
    for octave in range(config.texture_octaves):
        cells = n >> octave
        lattice = rng.standard_normal((cells, cells))
        x = (np.arange(n) + 0.5) / (1 << octave) - 0.5
        i0 = np.floor(x).astype(np.int64)
        frac = x - i0
        i0, i1 = i0 % cells, (i0 + 1) % cells
        rows = lattice[i0] * (1 - frac)[:, None] + lattice[i1] * frac[:, None]
        base += rows[:, i0] * (1 - frac)[None, :] + rows[:, i1] * frac[None, :]
    base = (base - base.mean()) / base.std()
    levels = n.bit_length() - 2          # down to 4 x 4 cells
    pyramid = np.zeros((levels, n, n), np.float32)
    pyramid[0] = base
    for k in range(1, levels):
        m = n >> k
        prev = pyramid[k - 1, :2 * m, :2 * m]
        pyramid[k, :m, :m] = 0.25 * (prev[0::2, 0::2] + prev[1::2, 0::2] + prev[0::2, 1::2]
                                     + prev[1::2, 1::2])
    return pyramid
