"""Planar geometry kernels (numba) for the simulator's per-step measurements.

Boxes are (centre x, centre y, yaw, length, width); corners are ordered front-left, front-right,
rear-right, rear-left, so edge 0 (corners 0-1) is the front bumper and edge 2 (corners 2-3) the
rear bumper.
"""
from __future__ import annotations

import numba
import numpy as np

NJIT = dict(cache=True, fastmath=False, inline='always')


@numba.njit(**NJIT)
def box_corners(cx, cy, yaw, length, width, out):
    """Write the (4, 2) corners of a box into out."""
    box_corners_cs(cx, cy, np.cos(yaw), np.sin(yaw), length, width, out)


@numba.njit(**NJIT)
def box_corners_cs(cx, cy, c, s, length, width, out):
    """box_corners with the heading given as its cosine and sine."""
    hl, hw = 0.5 * length, 0.5 * width
    for k, (lx, ly) in enumerate(((hl, hw), (hl, -hw), (-hl, -hw), (-hl, hw))):
        out[k, 0] = cx + c * lx - s * ly
        out[k, 1] = cy + s * lx + c * ly


@numba.njit(**NJIT)
def _project(poly, ax, ay):
    lo = np.inf
    hi = -np.inf
    for k in range(4):
        p = poly[k, 0] * ax + poly[k, 1] * ay
        lo = min(lo, p)
        hi = max(hi, p)
    return lo, hi


@numba.njit(**NJIT)
def boxes_overlap(p, q):
    """Separating-axis test of two convex quadrilaterals (4, 2); touching counts as overlap."""
    for poly in (p, q):
        for k in range(2):
            ex = poly[k + 1, 0] - poly[k, 0]
            ey = poly[k + 1, 1] - poly[k, 1]
            ax, ay = -ey, ex
            p_lo, p_hi = _project(p, ax, ay)
            q_lo, q_hi = _project(q, ax, ay)
            if p_hi < q_lo or q_hi < p_lo:
                return False
    return True


@numba.njit(**NJIT)
def _cross(ox, oy, ax, ay, bx, by):
    return (ax - ox) * (by - oy) - (ay - oy) * (bx - ox)


@numba.njit(**NJIT)
def _within(px, py, qx, qy, rx, ry):
    """r (collinear with pq) lies within the bounding box of pq."""
    eps = 1e-12
    return (min(px, qx) - eps <= rx <= max(px, qx) + eps
            and min(py, qy) - eps <= ry <= max(py, qy) + eps)


@numba.njit(**NJIT)
def segments_intersect(ax, ay, bx, by, cx, cy, dx, dy):
    """Closed segments ab and cd share at least one point."""
    d1 = _cross(cx, cy, dx, dy, ax, ay)
    d2 = _cross(cx, cy, dx, dy, bx, by)
    d3 = _cross(ax, ay, bx, by, cx, cy)
    d4 = _cross(ax, ay, bx, by, dx, dy)
    if ((d1 > 0 and d2 < 0) or (d1 < 0 and d2 > 0)) and ((d3 > 0 and d4 < 0) or (d3 < 0 and d4 > 0)):
        return True
    eps = 1e-12
    if abs(d1) <= eps and _within(cx, cy, dx, dy, ax, ay):
        return True
    if abs(d2) <= eps and _within(cx, cy, dx, dy, bx, by):
        return True
    if abs(d3) <= eps and _within(ax, ay, bx, by, cx, cy):
        return True
    if abs(d4) <= eps and _within(ax, ay, bx, by, dx, dy):
        return True
    return False


@numba.njit(**NJIT)
def point_in_box(poly, px, py):
    """Point inside or on a convex quadrilateral with corners in either winding."""
    sign = 0.0
    for k in range(4):
        j = (k + 1) % 4
        c = _cross(poly[k, 0], poly[k, 1], poly[j, 0], poly[j, 1], px, py)
        if c != 0.0:
            if sign == 0.0:
                sign = c
            elif (c > 0) != (sign > 0):
                return False
    return True


@numba.njit(**NJIT)
def segment_touches_box(poly, ax, ay, bx, by):
    if point_in_box(poly, ax, ay) or point_in_box(poly, bx, by):
        return True
    for k in range(4):
        j = (k + 1) % 4
        if segments_intersect(ax, ay, bx, by, poly[k, 0], poly[k, 1], poly[j, 0], poly[j, 1]):
            return True
    return False


@numba.njit(**NJIT)
def point_segment_distance(px, py, ax, ay, bx, by):
    """Distance from p to segment ab and the segment parameter u in [0, 1] of the closest point."""
    abx, aby = bx - ax, by - ay
    denom = abx * abx + aby * aby
    u = 0.0
    if denom > 1e-12:
        u = min(max(((px - ax) * abx + (py - ay) * aby) / denom, 0.0), 1.0)
    qx, qy = ax + u * abx - px, ay + u * aby - py
    return np.sqrt(qx * qx + qy * qy), u
