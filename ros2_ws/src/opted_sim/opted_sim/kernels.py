"""Per-environment numba kernels of the render-free simulator: measurements and observations.

Every function works on one environment i of a batch and reads the packed SceneBank arrays
(bank.py); simulator.py loops over the batch inside one compiled call, so there is no Python in
the per-step path.
"""
from __future__ import annotations

import numba
import numpy as np

from opted_sim.geometry import (
    box_corners_cs, boxes_overlap, point_segment_distance, segment_touches_box,
)
from opted_sim.metrics import CollisionKind
from opted_sim.scenes.model import LightState, RoadType

NONE, FRONT, REAR, LATERAL = (int(k) for k in CollisionKind)
LANE, ROAD_EDGE = int(RoadType.LANE), int(RoadType.ROAD_EDGE)
LIGHT_STOP, LIGHT_CAUTION = int(LightState.STOP), int(LightState.CAUTION)

# Columns of bank.agent_frame (T, A_tot, 8) and bank.seg_feat (G, 8), both float32.
F_X, F_Y, F_COS, F_SIN, F_SPEED, F_LENGTH, F_WIDTH, F_VALID = range(8)
G_MID_X, G_MID_Y, G_DIR_X, G_DIR_Y, G_HALF, G_TYPE, G_LIGHT = range(7)

EGO_FEATURES = 9
AGENT_FEATURES = 7
ROAD_FEATURES = 7
# The road-token type of a route token (SimConfig.route_tokens): the logged route ahead, written
# after the map's segments in the road slots. Not a map feature: RoadType's values are 1..7.
ROUTE_TOKEN_TYPE = 8

# Observation normalisation (positions, speeds, sizes): values of order one for typical scenes.
POS_SCALE = 50.0
SPEED_SCALE = 30.0
LENGTH_SCALE = 10.0
WIDTH_SCALE = 5.0


@numba.njit(cache=True)
def cell_list(bank_grid_origin, bank_grid_shape, bank_grid_map_offset, bank_grid_map, cell_m,
              scene, x, y):
    """Row of cell_segments for position (x, y) of a scene, -1 outside the precomputed region."""
    gx = int(np.floor((x - bank_grid_origin[scene, 0]) / cell_m))
    gy = int(np.floor((y - bank_grid_origin[scene, 1]) / cell_m))
    nx, ny = bank_grid_shape[scene, 0], bank_grid_shape[scene, 1]
    if gx < 0 or gy < 0 or gx >= nx or gy >= ny:
        return -1
    return bank_grid_map[bank_grid_map_offset[scene] + gx * ny + gy]


@numba.njit(cache=True)
def nearest_segments(seg_offset, seg_a, seg_b, cell_segments, cell_distance, row, scene, x, y,
                     out, out_dist):
    """Fill out (K,) with the scene's segments nearest to (x, y) and out_dist with their distance
    from the reference point: the cell's precomputed list (distances from the cell centre), or an
    exact search where (x, y) lies outside the precomputed region. Returns the count; callers
    add the cell's half-diagonal to distance bounds when row >= 0."""
    k = out.shape[0]
    if row >= 0:
        n = 0
        for j in range(k):
            s = cell_segments[row, j]
            out[j] = s
            out_dist[j] = cell_distance[row, j]
            if s >= 0:
                n += 1
        return n
    lo, hi = seg_offset[scene], seg_offset[scene + 1]
    d = np.empty(hi - lo)
    for s in range(lo, hi):
        d[s - lo] = point_segment_distance(x, y, seg_a[s, 0], seg_a[s, 1], seg_b[s, 0],
                                           seg_b[s, 1])[0]
    n = min(k, hi - lo)
    if n == 0:
        out[:] = -1
        out_dist[:] = np.inf
        return 0
    # Linear-time selection of the k nearest, then a sort of those k only.
    kth = np.partition(d, n - 1)[n - 1]
    chosen = np.empty(n, np.int64)
    m = 0
    for s in range(hi - lo):
        if d[s] <= kth and m < n:
            chosen[m] = s
            m += 1
    order = np.argsort(d[chosen])
    for j in range(k):
        out[j] = lo + chosen[order[j]] if j < n else -1
        out_dist[j] = d[chosen[order[j]]] if j < n else np.inf
    return n


@numba.njit(cache=True)
def project_on_route(route_xy, route_s, route_len, scene, x, y, hint, window):
    """Nearest point of the scene's route polyline to (x, y), searching segments around `hint`
    (all segments when window < 0). Returns (distance, arc length, segment index)."""
    n = route_len[scene]
    if n == 1:
        dx, dy = x - route_xy[scene, 0, 0], y - route_xy[scene, 0, 1]
        return np.sqrt(dx * dx + dy * dy), 0.0, 0
    lo, hi = 0, n - 1
    if window >= 0:
        lo = max(0, hint - window)
        hi = min(n - 1, hint + 3 * window)
    best_d, best_s, best_k = np.inf, 0.0, lo
    for k in range(lo, hi):
        ax, ay = route_xy[scene, k, 0], route_xy[scene, k, 1]
        bx, by = route_xy[scene, k + 1, 0], route_xy[scene, k + 1, 1]
        d, u = point_segment_distance(x, y, ax, ay, bx, by)
        if d < best_d:
            best_d = d
            best_s = route_s[scene, k] + u * (route_s[scene, k + 1] - route_s[scene, k])
            best_k = k
    return best_d, best_s, best_k


@numba.njit(cache=True)
def navigation_turn(route_xy, route_s, route_len, scene, x, y, yaw, ahead, turn):
    """The navigation command (`opted_sim.navigation`) at one pose (rear axle x, y, yaw) as a
    turn: +1 left, 0 straight, -1 right. The bearing, in the ego frame, of the route point
    `ahead` m beyond the route point nearest the pose (the route's end where it is shorter) is a
    turn beyond +-`turn` rad; straight within 2 m of that point."""
    n = route_len[scene]
    best, s_now = np.inf, 0.0
    for k in range(n):
        dx, dy = route_xy[scene, k, 0] - x, route_xy[scene, k, 1] - y
        d = dx * dx + dy * dy
        if d < best:
            best, s_now = d, route_s[scene, k]
    k = min(np.searchsorted(route_s[scene, :n], s_now + ahead), n - 1)
    dx, dy = route_xy[scene, k, 0] - x, route_xy[scene, k, 1] - y
    if np.sqrt(dx * dx + dy * dy) < 2.0:
        return 0
    c, s = np.cos(yaw), np.sin(yaw)
    bearing = np.arctan2(-s * dx + c * dy, c * dx + s * dy)
    if bearing > turn:
        return 1
    if bearing < -turn:
        return -1
    return 0


@numba.njit(cache=True)
def navigation_turns(route_xy, route_s, route_len, scenes, pose, ahead, turn, out):
    """`navigation_turn` of each row (scenes (B,), pose (B, >=3)) into out (B,)."""
    for i in range(len(scenes)):
        out[i] = navigation_turn(route_xy, route_s, route_len, scenes[i], pose[i, 0], pose[i, 1],
                                 pose[i, 2], ahead, turn)


@numba.njit(cache=True)
def classify_collision(ego_poly, agent_frame, agent_lo, agent_hi, ego_agent, t, ex, ey, radius,
                       agent_scale, poly):
    """Worst collision of the ego box this step: FRONT/LATERAL (at fault) over REAR over NONE.

    An actor touching the ego's front bumper (edge 0) is a front collision, else touching the
    rear bumper (edge 2) a rear one, else lateral (AlpaSim's rule)."""
    worst = NONE
    frame = agent_frame[t]
    for j in range(agent_lo, agent_hi):
        if j == ego_agent or frame[j, F_VALID] == 0.0:
            continue
        dx, dy = frame[j, F_X] - ex, frame[j, F_Y] - ey
        if dx * dx + dy * dy > radius * radius:
            continue
        box_corners_cs(frame[j, F_X], frame[j, F_Y], frame[j, F_COS], frame[j, F_SIN],
                       agent_scale * frame[j, F_LENGTH], agent_scale * frame[j, F_WIDTH], poly)
        if not boxes_overlap(ego_poly, poly):
            continue
        if _edge_touches(poly, ego_poly, 0):
            return FRONT
        if _edge_touches(poly, ego_poly, 2):
            kind = REAR
        else:
            kind = LATERAL
        if kind == LATERAL:
            worst = LATERAL
        elif worst == NONE:
            worst = REAR
    return worst


@numba.njit(cache=True, inline='always')
def _edge_touches(poly, ego_poly, edge):
    a, b = edge, (edge + 1) % 4
    return segment_touches_box(poly, ego_poly[a, 0], ego_poly[a, 1], ego_poly[b, 0], ego_poly[b, 1])


@numba.njit(cache=True)
def is_offroad(ego_poly, segs, segd, count, slack, seg_a, seg_b, seg_type, lane_half_width,
               ego_radius, lanes_contain=True):
    """AlpaSim's rule (lanes_contain): not off-road while the lanes contain the ego polygon (every
    corner within lane_half_width of a lane centreline); otherwise off-road iff the polygon
    touches a road edge. PufferDrive's (not lanes_contain): off-road iff it touches a road edge.
    segd are the list's distances from a point within `slack` of the ego centre; ego_radius bounds
    the centre-to-corner distance, so farther segments are skipped (the list is sorted)."""
    contained = lanes_contain
    reach = ego_radius + lane_half_width + slack
    for c in range(4 if lanes_contain else 0):
        px, py = ego_poly[c, 0], ego_poly[c, 1]
        inside = False
        for j in range(count):
            if segd[j] > reach:
                break
            s = segs[j]
            if seg_type[s] != LANE:
                continue
            d = point_segment_distance(px, py, seg_a[s, 0], seg_a[s, 1], seg_b[s, 0], seg_b[s, 1])[0]
            if d <= lane_half_width:
                inside = True
                break
        if not inside:
            contained = False
            break
    if contained:
        return False
    reach = ego_radius + slack
    for j in range(count):
        if segd[j] > reach:
            break
        s = segs[j]
        if seg_type[s] != ROAD_EDGE:
            continue
        if segment_touches_box(ego_poly, seg_a[s, 0], seg_a[s, 1], seg_b[s, 0], seg_b[s, 1]):
            return True
    return False


@numba.njit(cache=True)
def lane_alignment(segs, segd, count, slack, seg_a, seg_b, seg_dir, seg_type, x, y, yaw):
    """Distance to, and absolute heading error from, the nearest lane centreline segment that runs
    within 90 degrees of the ego heading (the nearest lane of any direction if none does)."""
    c, s_ = np.cos(yaw), np.sin(yaw)
    best_d, best_cos = np.inf, -1.0
    any_d, any_cos = np.inf, -1.0
    for j in range(count):
        if segd[j] - slack > best_d:
            break       # sorted: no later segment can be nearer
        s = segs[j]
        if seg_type[s] != LANE or (seg_dir[s, 0] == 0.0 and seg_dir[s, 1] == 0.0):
            continue
        d = point_segment_distance(x, y, seg_a[s, 0], seg_a[s, 1], seg_b[s, 0], seg_b[s, 1])[0]
        cos_e = seg_dir[s, 0] * c + seg_dir[s, 1] * s_
        if d < any_d:
            any_d, any_cos = d, cos_e
        if cos_e > 0.0 and d < best_d:
            best_d, best_cos = d, cos_e
    if best_d == np.inf:
        best_d, best_cos = any_d, any_cos
    return best_d, np.arccos(min(1.0, max(-1.0, best_cos)))


@numba.njit(cache=True)
def in_view(lx, ly, view_cos, view_x):
    """Whether a point (lx, ly) of the ego frame (rear axle) lies within the view: its bearing
    from the view's origin (view_x m ahead) at most acos(view_cos) off the heading."""
    if view_cos <= -1.0:
        return True
    ax = lx - view_x
    return ax >= view_cos * np.sqrt(ax * ax + ly * ly)


@numba.njit(cache=True)
def write_observation(ego_obs, agent_obs, agent_mask, road_obs, road_type, road_mask,
                      segs, count, seg_feat, light_states, agent_frame, agent_lo, agent_hi,
                      ego_agent, t, rx, ry, yaw, speed, accel, steer, length, width, goal_x, goal_y,
                      collided, offroad, max_steer, agent_radius, scratch_d, scratch_j,
                      view_cos=-1.0, view_x=0.0):
    """Egocentric, normalised observation at the rear axle (rx, ry, yaw), written in place.
    Partners and road-segment midpoints outside the view are left out (`in_view`: view_cos the
    cosine of half its angle, view_x its origin ahead of the rear axle; -1 sees all round)."""
    c, s = np.cos(yaw), np.sin(yaw)
    gx, gy = goal_x - rx, goal_y - ry
    ego_obs[0] = (c * gx + s * gy) / POS_SCALE
    ego_obs[1] = (-s * gx + c * gy) / POS_SCALE
    ego_obs[2] = speed / SPEED_SCALE
    ego_obs[3] = width / WIDTH_SCALE
    ego_obs[4] = length / LENGTH_SCALE
    ego_obs[5] = 1.0 if collided else 0.0
    ego_obs[6] = 1.0 if offroad else 0.0
    ego_obs[7] = accel / 8.0
    ego_obs[8] = steer / max_steer

    # Partners: every valid agent within agent_radius, the nearest ones if there are too many.
    # agent_frame[t] holds the scene's agents contiguously (one cache line each).
    frame = agent_frame[t]
    n = 0
    r2 = agent_radius * agent_radius
    for j in range(agent_lo, agent_hi):
        if j == ego_agent or frame[j, F_VALID] == 0.0:
            continue
        dx, dy = frame[j, F_X] - rx, frame[j, F_Y] - ry
        d2 = dx * dx + dy * dy
        if d2 <= r2 and in_view(c * dx + s * dy, -s * dx + c * dy, view_cos, view_x):
            scratch_d[n] = d2
            scratch_j[n] = j
            n += 1
    slots = agent_obs.shape[0]
    if n > slots:
        # Keep the `slots` nearest (linear-time selection; slot order carries no meaning). The
        # compaction reads index k before writing index m <= k, so it can work in place.
        kth = np.partition(scratch_d[:n], slots - 1)[slots - 1]
        ties = slots
        for k in range(n):
            if scratch_d[k] < kth:
                ties -= 1
        m = 0
        for k in range(n):
            d2 = scratch_d[k]
            if d2 < kth or (d2 == kth and ties > 0):
                if d2 == kth:
                    ties -= 1
                scratch_j[m] = scratch_j[k]
                m += 1
        n = slots
    for k in range(slots):
        if k >= n:
            agent_mask[k] = False
            agent_obs[k, :] = 0.0
            continue
        j = scratch_j[k]
        dx, dy = frame[j, F_X] - rx, frame[j, F_Y] - ry
        ac, as_ = frame[j, F_COS], frame[j, F_SIN]
        agent_obs[k, 0] = (c * dx + s * dy) / POS_SCALE
        agent_obs[k, 1] = (-s * dx + c * dy) / POS_SCALE
        agent_obs[k, 2] = frame[j, F_WIDTH] / WIDTH_SCALE
        agent_obs[k, 3] = frame[j, F_LENGTH] / LENGTH_SCALE
        agent_obs[k, 4] = ac * c + as_ * s       # cos(agent yaw - ego yaw)
        agent_obs[k, 5] = as_ * c - ac * s       # sin(agent yaw - ego yaw)
        agent_obs[k, 6] = frame[j, F_SPEED] / SPEED_SCALE
        agent_mask[k] = True

    # Road segments: midpoint, half-length, direction, traffic-light state, type. The slots take
    # the nearest segments of the cell list (sorted by distance), those in view where it is limited.
    slots, k = road_obs.shape[0], 0
    for j in range(count):
        if k >= slots:
            break
        g = segs[j]
        if g < 0:
            continue
        feat = seg_feat[g]
        mx, my = feat[G_MID_X] - rx, feat[G_MID_Y] - ry
        lx, ly = c * mx + s * my, -s * mx + c * my
        if not in_view(lx, ly, view_cos, view_x):
            continue
        ux, uy = feat[G_DIR_X], feat[G_DIR_Y]
        road_obs[k, 0] = lx / POS_SCALE
        road_obs[k, 1] = ly / POS_SCALE
        road_obs[k, 2] = feat[G_HALF] / LENGTH_SCALE
        road_obs[k, 3] = c * ux + s * uy
        road_obs[k, 4] = -s * ux + c * uy
        light = int(feat[G_LIGHT])
        state = light_states[light, t] if light >= 0 else 0
        road_obs[k, 5] = 1.0 if state == LIGHT_STOP else 0.0
        road_obs[k, 6] = 1.0 if state == LIGHT_CAUTION else 0.0
        road_type[k] = int(feat[G_TYPE])
        road_mask[k] = True
        k += 1
    for m in range(k, slots):
        road_mask[m] = False
        road_type[m] = 0
        road_obs[m, :] = 0.0


@numba.njit(cache=True)
def write_route_tokens(road_obs, road_type, road_mask, route_xy, route_s, route_len, scene,
                       s_now, rx, ry, yaw, spacing):
    """The logged route ahead as road tokens (type ROUTE_TOKEN_TYPE), written in place into the
    slots given: token k is the route point `k * spacing` m along the route beyond `s_now` (the
    arc length of the ego's projection on it), in the ego frame at the rear axle (rx, ry, yaw),
    with the route's direction there and half-length spacing / 2. Tokens past the route's end
    are masked (and zero), so a route that ends ahead shows where it ends."""
    n = route_len[scene]
    total = route_s[scene, n - 1]
    c, s = np.cos(yaw), np.sin(yaw)
    k_seg = 0
    for k in range(road_obs.shape[0]):
        at = s_now + k * spacing
        if n < 2 or at > total + 1e-9:
            road_obs[k, :] = 0.0
            road_type[k] = 0
            road_mask[k] = False
            continue
        while k_seg < n - 2 and route_s[scene, k_seg + 1] < at:
            k_seg += 1
        a0, a1 = route_s[scene, k_seg], route_s[scene, k_seg + 1]
        u = (at - a0) / (a1 - a0) if a1 - a0 > 1e-9 else 0.0
        ax, ay = route_xy[scene, k_seg, 0], route_xy[scene, k_seg, 1]
        dx, dy = route_xy[scene, k_seg + 1, 0] - ax, route_xy[scene, k_seg + 1, 1] - ay
        norm = np.sqrt(dx * dx + dy * dy)
        ux, uy = (dx / norm, dy / norm) if norm > 1e-9 else (np.cos(yaw), np.sin(yaw))
        px, py = ax + u * dx - rx, ay + u * dy - ry
        road_obs[k, 0] = (c * px + s * py) / POS_SCALE
        road_obs[k, 1] = (-s * px + c * py) / POS_SCALE
        road_obs[k, 2] = 0.5 * spacing / LENGTH_SCALE
        road_obs[k, 3] = c * ux + s * uy
        road_obs[k, 4] = -s * ux + c * uy
        road_obs[k, 5] = 0.0
        road_obs[k, 6] = 0.0
        road_type[k] = ROUTE_TOKEN_TYPE
        road_mask[k] = True
