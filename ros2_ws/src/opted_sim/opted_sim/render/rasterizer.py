"""The camera rasterizer: scene state + camera rig -> RGB frames, in one compiled call per batch.

Per frame and camera the kernel
1. paints sky and off-road ground per image row (with a flat road and no roll, a row's ground
   depth is one number, so fog costs nothing per pixel);
2. paints the scene's ground triangles in drawing order (primitives.py): chunks culled against
   the view with one circle test, triangles transformed to the optical frame, clipped against the
   near plane (so nothing behind the camera wraps around), projected and scan-converted;
3. draws 3-D boxes (vehicles as under-body, painted body, tail lights and glass cabin;
   pedestrians, cyclists, sign posts, signal heads in their current state) face by face with a
   1/z buffer: back faces are skipped, faces are shaded by the sun, fogged by depth, clipped and
   scan-converted; 1/z is affine in the pixel coordinates on a plane, so the depth test costs
   one add per pixel. Ground never occludes a box (the camera is above the road), so the ground
   needs no depth; before the boxes, a camera with `ground_texture` > 0 modulates every ground
   pixel by a map-fixed, mip-mapped texture (_texture_ground);
4. optionally adds sensor noise sampled from a fixed texture at a random offset.

Pixels are sampled at their centres (integer coordinates, camera.py), one sample per pixel.
"""
from __future__ import annotations

import math
import weakref
from typing import Iterable, Sequence

import numba
import numpy as np

from opted_sim.bank import SceneBank
from opted_sim.render.appearance import (
    NOISE_MARGIN, Appearance, canonical_appearance, ground_texture, noise_texture,
    random_appearance,
)
from opted_sim.render.camera import CameraSpec, check_rig
from opted_sim.render.config import RasterConfig
from opted_sim.render.primitives import Body, Ground, ScenePrimitives, build_primitives
from opted_sim.scenes.model import AgentType, Scene

_MAX_POLY = 8   # vertices of a clipped face (a quad gains at most one per clipping plane)
_VEHICLE = int(AgentType.VEHICLE)
_OFFROAD, _NUM_GROUND = int(Ground.OFFROAD), len(Ground)
_GLASS, _LIGHT, _VEHICLE_BODY = int(Body.GLASS), int(Body.LIGHT), int(Body.VEHICLE)
_UNDERBODY, _TAIL_LIGHT = int(Body.UNDERBODY), int(Body.TAIL_LIGHT)
_NO_TEXTURE = np.zeros((2, 4, 4), np.float32)   # what the kernel gets when no camera textures
_BODY_FOR_TYPE = np.array([Body.UNKNOWN_AGENT, -1, Body.PEDESTRIAN, Body.CYCLIST], np.int64)


# ================================================================================ kernels
@numba.njit(cache=True, inline='always')
def _clip_near(px, py, pz, n, near, ox, oy, oz):
    """Sutherland-Hodgman against z >= near: (px, py, pz)[:n] -> (ox, oy, oz), returns count."""
    m = 0
    for k in range(n):
        j = (k + 1) % n
        ak, aj = pz[k] >= near, pz[j] >= near
        if ak:
            ox[m], oy[m], oz[m] = px[k], py[k], pz[k]
            m += 1
        if ak != aj:
            t = (near - pz[k]) / (pz[j] - pz[k])
            ox[m] = px[k] + t * (px[j] - px[k])
            oy[m] = py[k] + t * (py[j] - py[k])
            oz[m] = near
            m += 1
    return m


@numba.njit(cache=True, inline='always')
def _row_span(pu, pv, n, v):
    """Left and right x where image row v crosses the convex polygon (left > right: misses).
    Each edge is evaluated from its upper end, so two polygons sharing an edge agree exactly."""
    xl, xr = np.inf, -np.inf
    for k in range(n):
        a, b = k, (k + 1) % n
        if pv[a] == pv[b]:
            continue
        if pv[a] > pv[b]:
            a, b = b, a
        if v < pv[a] or v > pv[b]:
            continue
        x = pu[a] + (v - pv[a]) * (pu[b] - pu[a]) / (pv[b] - pv[a])
        xl = min(xl, x)
        xr = max(xr, x)
    return xl, xr


@numba.njit(cache=True, inline='always')
def _row_range(pv, n, height):
    lo, hi = pv[0], pv[0]
    for k in range(1, n):
        lo = min(lo, pv[k])
        hi = max(hi, pv[k])
    return max(0, int(math.ceil(lo))), min(height - 1, int(math.floor(hi)))


@numba.njit(cache=True)
def _fill_ground(img, row_rgb, material, pu, pv, n):
    height, width = img.shape[0], img.shape[1]
    r0, r1 = _row_range(pv, n, height)
    for v in range(r0, r1 + 1):
        xl, xr = _row_span(pu, pv, n, v)
        if xl > xr:
            continue
        c0, c1 = max(0, int(math.ceil(xl))), min(width - 1, int(math.floor(xr)))
        r, g, b = row_rgb[v, material, 0], row_rgb[v, material, 1], row_rgb[v, material, 2]
        for u in range(c0, c1 + 1):
            img[v, u, 0] = r
            img[v, u, 1] = g
            img[v, u, 2] = b


@numba.njit(cache=True)
def _fill_depth(img, zbuf, pu, pv, n, r, g, b, iz_u, iz_v, iz_0):
    """Scan-convert with the 1/z test: 1/z = iz_0 + iz_u u + iz_v v on the face's plane."""
    height, width = img.shape[0], img.shape[1]
    r0, r1 = _row_range(pv, n, height)
    for v in range(r0, r1 + 1):
        xl, xr = _row_span(pu, pv, n, v)
        if xl > xr:
            continue
        c0, c1 = max(0, int(math.ceil(xl))), min(width - 1, int(math.floor(xr)))
        iz = iz_0 + iz_v * v + iz_u * c0
        for u in range(c0, c1 + 1):
            if iz > zbuf[v, u]:
                zbuf[v, u] = iz
                img[v, u, 0] = r
                img[v, u, 1] = g
                img[v, u, 2] = b
            iz += iz_u


@numba.njit(cache=True, inline='always')
def _visible(dx, dy, radius, z0, z1, cam, pitch_c, pitch_s, tan_h, max_distance):
    """Conservative test of a vertical cylinder (centre offset dx, dy from the camera, radius,
    height z0..z1) against the view: distance, behind the near plane, outside the side planes."""
    if dx * dx + dy * dy > (max_distance + radius) ** 2:
        return False
    fwd = dx * cam[0] + dy * cam[1]
    lat = -dx * cam[1] + dy * cam[0]
    # Optical depth is fwd cos(pitch) - (z - camera z) sin(pitch), largest at one end of z0..z1.
    rise = max(-(z0 - cam[4]) * pitch_s, -(z1 - cam[4]) * pitch_s)
    depth = (fwd + radius) * pitch_c + rise
    if depth <= 0.0:
        return False
    return abs(lat) - radius <= tan_h * depth


@numba.njit(cache=True, inline='always')
def _to_optical(rot, cam, x, y, z):
    rx, ry, rz = x - cam[2], y - cam[3], z - cam[4]
    return (rot[0, 0] * rx + rot[0, 1] * ry + rot[0, 2] * rz,
            rot[1, 0] * rx + rot[1, 1] * ry + rot[1, 2] * rz,
            rot[2, 0] * rx + rot[2, 1] * ry + rot[2, 2] * rz)


@numba.njit(cache=True)
def _draw_box(img, zbuf, rot, cam, intr, near, geom, rgb, emissive, sun, ambient, diffuse,
              haze, fog_m, scratch):
    """One box geom = (x, y, cos, sin, half length, half width, z0, z1) with base colour rgb."""
    x, y, c, s, hl, hw, z0, z1 = geom[0], geom[1], geom[2], geom[3], geom[4], geom[5], geom[6], \
        geom[7]
    fx, fy, cx, cy = intr[0], intr[1], intr[2], intr[3]
    px, py, pz = scratch[0], scratch[1], scratch[2]
    qx, qy, qz = scratch[3], scratch[4], scratch[5]
    pu, pv = scratch[6], scratch[7]
    # Faces: 4 sides (outward normal along +-length, +-width) and the top. The bottom rests on
    # the road and is never seen from above it.
    for face in range(5):
        if face < 4:
            sign = 1.0 if face % 2 == 0 else -1.0
            if face < 2:
                nx, ny, ex, ey = c * sign, s * sign, -s * hw, c * hw
                fcx, fcy = x + nx * hl, y + ny * hl
            else:
                nx, ny, ex, ey = -s * sign, c * sign, c * hl, s * hl
                fcx, fcy = x + nx * hw, y + ny * hw
            nz = 0.0
            if nx * (cam[2] - fcx) + ny * (cam[3] - fcy) <= 0.0:
                continue
            px[0], py[0], pz[0] = fcx - ex, fcy - ey, z0
            px[1], py[1], pz[1] = fcx + ex, fcy + ey, z0
            px[2], py[2], pz[2] = fcx + ex, fcy + ey, z1
            px[3], py[3], pz[3] = fcx - ex, fcy - ey, z1
            fcz = 0.5 * (z0 + z1)
        else:
            if cam[4] <= z1:
                continue
            nx, ny, nz = 0.0, 0.0, 1.0
            ax, ay, bx, by = c * hl, s * hl, -s * hw, c * hw
            px[0], py[0] = x - ax - bx, y - ay - by
            px[1], py[1] = x + ax - bx, y + ay - by
            px[2], py[2] = x + ax + bx, y + ay + by
            px[3], py[3] = x - ax + bx, y - ay + by
            pz[0] = pz[1] = pz[2] = pz[3] = z1
            fcx, fcy, fcz = x, y, z1
        for k in range(4):
            px[k], py[k], pz[k] = _to_optical(rot, cam, px[k], py[k], pz[k])
        m = _clip_near(px, py, pz, 4, near, qx, qy, qz)
        if m < 3:
            continue
        for k in range(m):
            pu[k] = fx * qx[k] / qz[k] + cx
            pv[k] = fy * qy[k] / qz[k] + cy
        # Plane n . X = d in the optical frame gives 1/z = (n_x x' + n_y y' + n_z) / d, with
        # x' = (u - cx) / fx, y' = (v - cy) / fy.
        onx = rot[0, 0] * nx + rot[0, 1] * ny + rot[0, 2] * nz
        ony = rot[1, 0] * nx + rot[1, 1] * ny + rot[1, 2] * nz
        onz = rot[2, 0] * nx + rot[2, 1] * ny + rot[2, 2] * nz
        d = onx * qx[0] + ony * qy[0] + onz * qz[0]
        if d == 0.0:
            continue
        iz_u, iz_v = onx / (fx * d), ony / (fy * d)
        iz_0 = (onz - onx * cx / fx - ony * cy / fy) / d
        shade = 1.0 if emissive else ambient + diffuse * max(
            0.0, nx * sun[0] + ny * sun[1] + nz * sun[2])
        _, _, depth = _to_optical(rot, cam, fcx, fcy, fcz)
        fog = 1.0 - math.exp(-max(depth, 0.0) / fog_m)
        r = min(255.0, rgb[0] * shade) * (1.0 - fog) + haze[0] * fog
        g = min(255.0, rgb[1] * shade) * (1.0 - fog) + haze[1] * fog
        b = min(255.0, rgb[2] * shade) * (1.0 - fog) + haze[2] * fog
        _fill_depth(img, zbuf, pu, pv, m, np.uint8(r + 0.5), np.uint8(g + 0.5),
                    np.uint8(b + 0.5), iz_u, iz_v, iz_0)


@numba.njit(cache=True)
def _draw_vehicle(img, zbuf, rot, cam, intr, near, geom, body_rgb, paint, profile, sun, ambient,
                  diffuse, haze, fog_m, scratch, part):
    """A vehicle box geom as four boxes: dark under-body (wheels), painted body, tail-light bar
    on the rear (so the heading reads from behind), glass cabin a little behind the middle.
    profile: under-body top, cabin bottom, cabin length, cabin width, as fractions of the box;
    part: (8,) scratch for the boxes."""
    x, y, c, s, hl, hw, h = geom[0], geom[1], geom[2], geom[3], geom[4], geom[5], geom[7]
    part[:] = geom
    part[4], part[5], part[7] = 0.92 * hl, 0.96 * hw, profile[0] * h
    _draw_box(img, zbuf, rot, cam, intr, near, part, body_rgb[_UNDERBODY], False, sun, ambient,
              diffuse, haze, fog_m, scratch)
    part[4], part[5], part[6], part[7] = hl, hw, profile[0] * h, profile[1] * h
    _draw_box(img, zbuf, rot, cam, intr, near, part, body_rgb[paint], False, sun, ambient,
              diffuse, haze, fog_m, scratch)
    # The bar stands 3 cm proud of the rear face, so the depth test never has to split a tie.
    part[0], part[1] = x - (hl + 0.01) * c, y - (hl + 0.01) * s
    part[4], part[5] = 0.02, 0.85 * hw
    part[6], part[7] = (0.55 * profile[0] + 0.45 * profile[1]) * h, \
        (0.25 * profile[0] + 0.75 * profile[1]) * h
    _draw_box(img, zbuf, rot, cam, intr, near, part, body_rgb[_TAIL_LIGHT], False, sun, ambient,
              diffuse, haze, fog_m, scratch)
    part[0], part[1] = x - 0.1 * hl * c, y - 0.1 * hl * s
    part[4], part[5] = profile[2] * hl, profile[3] * hw
    part[6], part[7] = profile[1] * h, h
    _draw_box(img, zbuf, rot, cam, intr, near, part, body_rgb[_GLASS], False, sun, ambient,
              diffuse, haze, fog_m, scratch)


@numba.njit(cache=True, fastmath=True)
def _add_noise(img, noise, row, column, std):
    """img (H, W, 3) += std * noise (rows, 3 * columns) from (row, column) on: flat contiguous
    rows in float32, so the loop vectorises."""
    flat = 3 * img.shape[1]
    gain = np.float32(std)
    for v in range(img.shape[0]):
        pixels = img[v].reshape(flat)
        grain = noise[row + v, 3 * column:3 * column + flat]
        for i in range(flat):
            value = np.float32(pixels[i]) + gain * grain[i] + np.float32(0.5)
            pixels[i] = np.uint8(min(np.float32(255.0), max(np.float32(0.0), value)))


@numba.njit(cache=True, inline='always')
def _texel(texture, level, x, y):
    """Bilinear sample of pyramid level `level` at (x, y) in its cells (centres at + 0.5),
    wrapping around the tile."""
    mask = (texture.shape[1] >> level) - 1
    fx, fy = math.floor(x - 0.5), math.floor(y - 0.5)
    ax, ay = x - 0.5 - fx, y - 0.5 - fy
    i0, j0 = int(fx) & mask, int(fy) & mask
    i1, j1 = (i0 + 1) & mask, (j0 + 1) & mask
    lev = texture[level]
    return ((lev[j0, i0] * (1.0 - ax) + lev[j0, i1] * ax) * (1.0 - ay)
            + (lev[j1, i0] * (1.0 - ax) + lev[j1, i1] * ax) * ay)


@numba.njit(cache=True)
def _texture_ground(img, texture, cell_m, contrast, rot, cam, fx, fy, cx, cy, cp, sp, fog_m):
    """Modulate every ground pixel's brightness by the map-fixed texture where its ray meets the
    road plane, before any box is drawn (so every pixel below the horizon is ground). Flat road,
    no roll: a row's ray parameter t is one number and the ground point is affine in the column.
    The mip level follows the pixel's ground footprint (the larger of its across- and along-row
    extents), trilinearly, so distant ground does not shimmer; contrast fades with the fog."""
    height, width = img.shape[0], img.shape[1]
    levels = texture.shape[0]
    for v in range(height):
        yn = (v - cy) / fy
        up = -yn * cp - sp
        if up >= -1e-9:
            continue
        t = cam[4] / -up
        gain = contrast * math.exp(-t / fog_m)
        if gain * 4.0 < 0.5 / 255.0:    # the texture's +-4 std change no level here
            continue
        footprint = max(t / fx, t * t * cp / (cam[4] * fy))
        lod = min(max(math.log2(max(footprint / cell_m, 1e-9)), 0.0), levels - 1.0)
        k0 = min(int(lod), levels - 2)
        blend = lod - k0
        # ground point of column u: (x0 + du_x u, y0 + du_y u) in level-0 cells
        scale = t / cell_m
        x0 = (cam[2] + t * (rot[1, 0] * yn + rot[2, 0] - rot[0, 0] * cx / fx)) / cell_m
        y0 = (cam[3] + t * (rot[1, 1] * yn + rot[2, 1] - rot[0, 1] * cx / fx)) / cell_m
        du_x, du_y = scale * rot[0, 0] / fx, scale * rot[0, 1] / fx
        s0, s1 = 1.0 / (1 << k0), 1.0 / (2 << k0)
        for u in range(width):
            x, y = x0 + du_x * u, y0 + du_y * u
            value = _texel(texture, k0, x * s0, y * s0)
            if blend > 0.0:
                value += (_texel(texture, k0 + 1, x * s1, y * s1) - value) * blend
            g = 1.0 + gain * value
            for ch in range(3):
                img[v, u, ch] = np.uint8(min(255.0, max(0.0, img[v, u, ch] * g + 0.5)))


@numba.njit(cache=True)
def _render_kernel(tri, tri_material, chunk_offsets, chunk_centre, chunk_radius, world_chunks,
                   boxes, box_body, box_light, world_boxes, agent_height, world_agents,
                   agent_frame, agent_type, agent_offset, ego_agent, light_states,
                   frame_world, frame_scene, frame_light, steps, ego, cams, body_for_type,
                   ground_rgb, sky_rgb, body_rgb, sun, ambient, diffuse, fog_m, noise_std,
                   noise_offset, noise, texture, params, out):
    num_frames, num_cams, height, width = out.shape[0], out.shape[1], out.shape[2], out.shape[3]
    max_distance, profile = params[0], params[1:5]
    num_paint = body_rgb.shape[1] - _VEHICLE_BODY
    zbuf = np.zeros((height, width), np.float32)
    row_rgb = np.zeros((height, _NUM_GROUND, 3), np.uint8)
    rot = np.zeros((3, 3))
    cam = np.zeros(5)       # camera heading cos, sin; position x, y, z in map
    intr = np.zeros(4)
    scratch = np.zeros((8, _MAX_POLY))
    geom, part = np.zeros(8), np.zeros(8)
    for f in range(num_frames):
        w, s, t = frame_world[f], frame_scene[f], steps[f]
        haze = sky_rgb[f, 0]
        ce, se = math.cos(ego[f, 2]), math.sin(ego[f, 2])
        for k in range(num_cams):
            img = out[f, k]
            # ---------------------------------------------------------------- camera pose
            psi, pitch = ego[f, 2] + cams[k, 3], cams[k, 4]
            cp, sp, cpsi, spsi = math.cos(pitch), math.sin(pitch), math.cos(psi), math.sin(psi)
            cam[0], cam[1] = cpsi, spsi
            cam[2] = ego[f, 0] + ce * cams[k, 0] - se * cams[k, 1]
            cam[3] = ego[f, 1] + se * cams[k, 0] + ce * cams[k, 1]
            cam[4] = cams[k, 2]
            # Rows: optical x = -left, y = -up, z = forward of the camera body in map.
            rot[0, 0], rot[0, 1], rot[0, 2] = spsi, -cpsi, 0.0
            rot[1, 0], rot[1, 1], rot[1, 2] = -sp * cpsi, -sp * spsi, -cp
            rot[2, 0], rot[2, 1], rot[2, 2] = cp * cpsi, cp * spsi, -sp
            fx, fy, cx, cy, near = cams[k, 5], cams[k, 6], cams[k, 7], cams[k, 8], cams[k, 9]
            intr[0], intr[1], intr[2], intr[3] = fx, fy, cx, cy
            tan_h = (cx + 1.0) / fx
            # ---------------------------------------------------------------- sky and ground rows
            for v in range(height):
                yn = (v - cy) / fy
                up = -yn * cp - sp          # map z of the ray (optical z = 1) through row v
                if up < -1e-9:
                    fog = 1.0 - math.exp(-(cam[4] / -up) / fog_m[f])
                    for m in range(_NUM_GROUND):
                        for ch in range(3):
                            row_rgb[v, m, ch] = np.uint8(
                                ground_rgb[f, m, ch] * (1.0 - fog) + haze[ch] * fog + 0.5)
                    r, g, b = row_rgb[v, _OFFROAD, 0], row_rgb[v, _OFFROAD, 1], \
                        row_rgb[v, _OFFROAD, 2]
                else:
                    e = min(1.0, up / math.sqrt(1.0 + yn * yn) / 0.5) ** 0.7
                    r = np.uint8(haze[0] * (1.0 - e) + sky_rgb[f, 1, 0] * e + 0.5)
                    g = np.uint8(haze[1] * (1.0 - e) + sky_rgb[f, 1, 1] * e + 0.5)
                    b = np.uint8(haze[2] * (1.0 - e) + sky_rgb[f, 1, 2] * e + 0.5)
                for u in range(width):
                    img[v, u, 0] = r
                    img[v, u, 1] = g
                    img[v, u, 2] = b
            # ---------------------------------------------------------------- ground triangles
            px, py, pz = scratch[0], scratch[1], scratch[2]
            qx, qy, qz = scratch[3], scratch[4], scratch[5]
            pu, pv = scratch[6], scratch[7]
            for ch_i in range(world_chunks[w], world_chunks[w + 1]):
                if not _visible(chunk_centre[ch_i, 0] - cam[2], chunk_centre[ch_i, 1] - cam[3],
                                chunk_radius[ch_i], 0.0, 0.0, cam, cp, sp, tan_h, max_distance):
                    continue
                for i in range(chunk_offsets[ch_i], chunk_offsets[ch_i + 1]):
                    ahead, left, right = 0, 0, 0
                    for j in range(3):
                        px[j], py[j], pz[j] = _to_optical(rot, cam, tri[i, j, 0], tri[i, j, 1],
                                                          0.0)
                        ahead += pz[j] >= near
                        left += px[j] < -tan_h * pz[j]
                        right += px[j] > tan_h * pz[j]
                    if ahead == 0 or left == 3 or right == 3:
                        continue
                    m = _clip_near(px, py, pz, 3, near, qx, qy, qz)
                    if m < 3:
                        continue
                    for j in range(m):
                        pu[j] = fx * qx[j] / qz[j] + cx
                        pv[j] = fy * qy[j] / qz[j] + cy
                    _fill_ground(img, row_rgb, tri_material[i], pu, pv, m)
            if cams[k, 10] > 0.0:
                _texture_ground(img, texture, params[5], cams[k, 10], rot, cam, fx, fy, cx, cy,
                                cp, sp, fog_m[f])
            # ---------------------------------------------------------------- boxes
            zbuf[:, :] = 0.0
            for i in range(world_boxes[w], world_boxes[w + 1]):
                radius = math.hypot(boxes[i, 4], boxes[i, 5])
                if not _visible(boxes[i, 0] - cam[2], boxes[i, 1] - cam[3], radius, boxes[i, 6],
                                boxes[i, 7], cam, cp, sp, tan_h, max_distance):
                    continue
                colour = box_body[i]
                if box_light[i] >= 0:
                    colour = _LIGHT + light_states[frame_light[f] + box_light[i], t]
                _draw_box(img, zbuf, rot, cam, intr, near, boxes[i], body_rgb[f, colour],
                          box_light[i] >= 0, sun[f], ambient[f], diffuse[f], haze, fog_m[f],
                          scratch)
            a0 = agent_offset[s]
            for a in range(a0, agent_offset[s + 1]):
                if a == ego_agent[s] or agent_frame[t, a, 7] < 0.5:
                    continue
                x, y, c, sn = agent_frame[t, a, 0], agent_frame[t, a, 1], agent_frame[t, a, 2], \
                    agent_frame[t, a, 3]
                hl, hw = 0.5 * agent_frame[t, a, 5], 0.5 * agent_frame[t, a, 6]
                h = agent_height[world_agents[w] + a - a0]
                if not _visible(x - cam[2], y - cam[3], math.hypot(hl, hw), 0.0, h, cam, cp, sp,
                                tan_h, max_distance):
                    continue
                geom[0], geom[1], geom[2], geom[3], geom[4], geom[5] = x, y, c, sn, hl, hw
                geom[6], geom[7] = 0.0, h
                if agent_type[a] == _VEHICLE:
                    # Paint by the agent's index in its scene: stable across banks and steps.
                    paint = _VEHICLE_BODY + ((a - a0) * 7 + 3) % num_paint
                    _draw_vehicle(img, zbuf, rot, cam, intr, near, geom, body_rgb[f],
                                  paint, profile, sun[f], ambient[f], diffuse[f], haze,
                                  fog_m[f], scratch, part)
                else:
                    kind = agent_type[a] if 0 <= agent_type[a] < body_for_type.shape[0] else 0
                    _draw_box(img, zbuf, rot, cam, intr, near, geom,
                              body_rgb[f, body_for_type[kind]], False, sun[f], ambient[f],
                              diffuse[f], haze, fog_m[f], scratch)
            # ---------------------------------------------------------------- sensor noise
            if noise_std[f] > 0.0:
                _add_noise(img, noise, noise_offset[f, 0], noise_offset[f, 1], noise_std[f])


# ================================================================================ the renderer
class _World:
    """Every added scene's primitives concatenated, with CSR offsets per world scene."""

    def __init__(self, primitives: list[ScenePrimitives]):
        def offsets(counts):
            out = np.zeros(len(counts) + 1, np.int64)
            np.cumsum(counts, out=out[1:])
            return out

        def cat(arrays, shape, dtype):
            return (np.ascontiguousarray(np.concatenate(arrays), dtype) if arrays
                    else np.zeros(shape, dtype))

        tri_base = offsets([len(p.triangles) for p in primitives])
        self.tri = cat([p.triangles for p in primitives], (0, 3, 2), np.float32)
        self.tri_material = cat([p.material for p in primitives], (0,), np.int8)
        self.chunk_offsets = np.r_[0, np.concatenate(
            [p.chunk_offsets[1:] + base for p, base in zip(primitives, tri_base)])
            if primitives else np.zeros(0, np.int64)].astype(np.int64)
        self.chunk_centre = cat([p.chunk_centre for p in primitives], (0, 2), np.float32)
        self.chunk_radius = cat([p.chunk_radius for p in primitives], (0,), np.float32)
        self.world_chunks = offsets([len(p.chunk_radius) for p in primitives])
        self.boxes = cat([p.boxes for p in primitives], (0, 8), np.float32)
        self.box_body = cat([p.box_body for p in primitives], (0,), np.int8)
        self.box_light = cat([p.box_light for p in primitives], (0,), np.int64)
        self.world_boxes = offsets([len(p.boxes) for p in primitives])
        self.agent_height = cat([p.agent_height for p in primitives], (0,), np.float32)
        self.world_agents = offsets([len(p.agent_height) for p in primitives])


class Rasterizer:
    """The reference Renderer (interface.py): a numba rasterizer over per-scene primitives.

    Built from the Scenes it may be asked to render (their road geometry, line styles, agent
    heights and signal stop points are not in a SceneBank); the frames' dynamic state (agents
    at the step, light states) comes from the bank. Ego-episodes of one source share primitives.
    """

    def __init__(self, scenes: Iterable[Scene] = (), config: RasterConfig = RasterConfig()):
        self.config = config
        self._primitives: list[ScenePrimitives] = []
        self._index: dict[str, int] = {}
        self._world: _World | None = None
        self._banks: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
        self._noise = np.zeros((0, 0), np.float32)
        self._texture: np.ndarray | None = None
        self.add_scenes(scenes)

    def add_scenes(self, scenes: Iterable[Scene]) -> None:
        """Build the primitives of scenes not seen before (once per shared road graph)."""
        shared: dict[tuple[int, int, int], tuple[Scene, int]] = {}
        for scene in scenes:
            if scene.scene_id in self._index:
                continue
            key = (id(scene.roads), id(scene.agents), id(scene.lights))
            if key not in shared:   # the Scene is kept in `shared`, so its ids stay unique
                shared[key] = (scene, len(self._primitives))
                self._primitives.append(build_primitives(scene, self.config))
                self._world = None
            self._index[scene.scene_id] = shared[key][1]

    def primitives(self, scene_id: str) -> ScenePrimitives:
        return self._primitives[self._index[scene_id]]

    def _bank_view(self, bank: SceneBank) -> tuple[np.ndarray, np.ndarray]:
        """(S,) world index and (S,) first light_states row of each bank scene, checked once."""
        view = self._banks.get(bank)
        if view is not None:
            return view
        missing = [sid for sid in bank.scene_ids if sid not in self._index]
        if missing:
            raise KeyError(f'Rasterizer has no primitives for {len(missing)} bank scene(s), e.g. '
                           f'{missing[0]!r}: pass their Scenes to add_scenes first')
        world = np.array([self._index[sid] for sid in bank.scene_ids], np.int64)
        agents = np.diff(bank.agent_offset)
        for s, w in enumerate(world):
            if len(self._primitives[w].agent_height) != agents[s]:
                raise ValueError(f'bank scene {bank.scene_ids[s]!r} has {agents[s]} agents, its '
                                 f'Scene {len(self._primitives[w].agent_height)}')
        # pack_scenes appends each scene's light rows in scene order.
        lights = np.array([self._primitives[w].num_lights for w in world], np.int64)
        first = np.r_[0, np.cumsum(lights)[:-1]].astype(np.int64)
        if lights.sum() != bank.light_states.shape[0]:
            raise ValueError(f'bank holds {bank.light_states.shape[0]} light rows, its scenes '
                             f'{lights.sum()}')
        view = (world, first)
        self._banks[bank] = view
        return view

    def render(self, bank: SceneBank, scenes: np.ndarray, steps: np.ndarray, ego: np.ndarray,
               cameras: Sequence[CameraSpec], rng: np.random.Generator | None = None,
               out: np.ndarray | None = None) -> np.ndarray:
        """Renderer.render (shapes and meaning there); `out`, when given, is the preallocated
        (B, len(cameras), H, W, 3) uint8 array the frames are written into."""
        cameras = tuple(cameras)
        height, width = check_rig(cameras)
        scenes = np.ascontiguousarray(scenes, np.int64).reshape(-1)
        count = len(scenes)
        steps = np.ascontiguousarray(np.broadcast_to(steps, (count,)), np.int64)
        ego = np.ascontiguousarray(ego, np.float64).reshape(count, -1)
        if ego.shape[1] < 3 or not np.isfinite(ego[:, :3]).all():
            raise ValueError('render: ego must be (B, >= 3) finite rear-axle x, y, yaw')
        if np.any((scenes < 0) | (scenes >= bank.num_scenes)):
            raise ValueError(f'render: scene index outside 0..{bank.num_scenes - 1}')
        if np.any((steps < 0) | (steps >= bank.num_steps[scenes])):
            raise ValueError('render: log step outside the scene')
        world_of, first_light = self._bank_view(bank)
        if self._world is None:
            self._world = _World(self._primitives)
        shape = (count, len(cameras), height, width, 3)
        if out is None:
            out = np.empty(shape, np.uint8)
        elif out.shape != shape or out.dtype != np.uint8 or not out.flags.c_contiguous:
            raise ValueError(f'render: out must be a C-contiguous uint8 array of shape {shape}')
        look = (canonical_appearance(self.config, count) if rng is None
                else random_appearance(self.config, count, rng))
        self._kernel(bank, world_of[scenes], scenes, first_light[scenes], steps, ego, cameras,
                     look, out)
        return out

    def _kernel(self, bank, frame_world, scenes, frame_light, steps, ego, cameras, look: Appearance,
                out):
        height, width = out.shape[2], out.shape[3]
        if self._noise.shape[0] < height + NOISE_MARGIN or \
                self._noise.shape[1] < 3 * (width + NOISE_MARGIN):
            self._noise = noise_texture(self.config, height, width)
        cams = np.array([(c.x_m, c.y_m, c.z_m, c.yaw_rad, c.pitch_rad, c.focal_px, c.focal_px,
                          (c.width_px - 1) / 2.0, (c.height_px - 1) / 2.0, c.near_m,
                          c.ground_texture) for c in cameras])
        cfg, wd = self.config, self._world
        params = np.array([cfg.max_distance_m, *cfg.vehicle_profile, cfg.texture_cell_m])
        textured = any(c.ground_texture > 0 for c in cameras)
        if textured and self._texture is None:
            self._texture = ground_texture(cfg)
        _render_kernel(wd.tri, wd.tri_material, wd.chunk_offsets, wd.chunk_centre,
                       wd.chunk_radius, wd.world_chunks, wd.boxes, wd.box_body, wd.box_light,
                       wd.world_boxes, wd.agent_height, wd.world_agents, bank.agent_frame,
                       bank.agent_type, bank.agent_offset, bank.ego_agent, bank.light_states,
                       frame_world, scenes, frame_light, steps, ego, cams, _BODY_FOR_TYPE,
                       np.ascontiguousarray(look.ground), np.ascontiguousarray(look.sky),
                       np.ascontiguousarray(look.body), look.sun, look.ambient, look.diffuse,
                       look.fog_m, look.noise_std, look.noise_offset, self._noise,
                       self._texture if textured else _NO_TEXTURE, params, out)
