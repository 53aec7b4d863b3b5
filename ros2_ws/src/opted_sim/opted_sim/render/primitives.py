"""Static render primitives of a scene, built once per scene and reused for every frame.

The ground (z = 0) becomes triangles in drawing order: driveways, road surface (a strip around
each lane centreline, widened to a nearby road edge), kerbs, speed bumps, crosswalk stripes,
painted lines and stop lines. Later layers paint over earlier ones, so the ground needs no depth
test. Triangles are grouped into small spatially coherent chunks with bounding circles, so a frame
culls a chunk with one test. Stop signs and signal heads become static boxes; agents are boxes
built per frame from the bank.

Shapes: NT triangles, NC chunks, NB static boxes, A agents of the scene.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum

import cv2
import numpy as np
from scipy.spatial import cKDTree

from opted_sim.render.config import RasterConfig
from opted_sim.scenes.model import AgentType, LineColour, LineStyle, RoadType, Scene


class Ground(IntEnum):
    """Ground materials, in drawing order; OFFROAD is the background, never a triangle."""

    DRIVEWAY = 0
    ROAD = 1
    KERB = 2
    SPEED_BUMP = 3
    CROSSWALK = 4
    LINE_WHITE = 5
    LINE_YELLOW = 6
    OFFROAD = 7


class Body(IntEnum):
    """Colours of 3-D boxes: LIGHT + LightState for signal heads, VEHICLE + palette index."""

    GLASS = 0
    PEDESTRIAN = 1
    CYCLIST = 2
    UNKNOWN_AGENT = 3
    POLE = 4
    STOP_SIGN = 5
    UNDERBODY = 6
    TAIL_LIGHT = 7
    LIGHT = 8
    VEHICLE = 12


CHUNK_TRIANGLES = 16    # triangles per culling chunk: small enough to cull tightly
EDGE_SAMPLE_M = 0.5     # m, road-edge and lane sampling for the road-surface fill
_FILL_NEIGHBOURS = 48   # nearest samples examined per lane vertex


@dataclass(frozen=True, eq=False)
class ScenePrimitives:
    """triangles: (NT, 3, 2) float32 map xy, ordered by `material`: (NT,) int8 Ground.
    chunk_offsets: (NC + 1,) int64, chunk c is triangles[chunk_offsets[c]:chunk_offsets[c + 1]],
    one material per chunk; chunk_centre: (NC, 2) float32, chunk_radius: (NC,) float32 m.
    boxes: (NB, 8) float32 static boxes: centre x, y, cos and sin of yaw, half length, half
    width, bottom z, top z (m); box_body: (NB,) int8 Body; box_light: (NB,) int64 index into
    scene.lights of a signal head (its colour is Body.LIGHT + state), -1 for other boxes.
    agent_height: (A,) float32 m, the source's height or the type default.
    num_lights: signalised lanes of the scene (rows it adds to a SceneBank's light_states).
    """

    triangles: np.ndarray
    material: np.ndarray
    chunk_offsets: np.ndarray
    chunk_centre: np.ndarray
    chunk_radius: np.ndarray
    boxes: np.ndarray
    box_body: np.ndarray
    box_light: np.ndarray
    agent_height: np.ndarray
    num_lights: int


# ------------------------------------------------------------------------------- polylines
def _clean(points: np.ndarray) -> np.ndarray:
    """Drop consecutive duplicate vertices (they have no direction)."""
    points = np.asarray(points, np.float64)
    if len(points) < 2:
        return points
    keep = np.r_[True, np.hypot(*np.diff(points, axis=0).T) > 1e-3]
    return points[keep]


def _simplify(points: np.ndarray, tolerance: float) -> np.ndarray:
    if len(points) < 3:
        return points
    return cv2.approxPolyDP(points.astype(np.float32).reshape(-1, 1, 2), tolerance,
                            False).reshape(-1, 2).astype(np.float64)


def _subdivide(points: np.ndarray, max_len: float) -> np.ndarray:
    """Insert vertices so that no segment is longer than max_len."""
    if len(points) < 2:
        return points
    seg = np.diff(points, axis=0)
    pieces = np.maximum(np.ceil(np.hypot(*seg.T) / max_len).astype(np.int64), 1)
    start = np.repeat(np.arange(len(seg)), pieces)
    first = np.repeat(np.cumsum(pieces) - pieces, pieces)
    t = (np.arange(len(start)) - first) / pieces[start]
    return np.vstack([points[start] + t[:, None] * seg[start], points[-1:]])


def _vertex_normals(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(n, 2) unit left normals at the vertices and (n,) mitre scales, so that offsetting by
    normal * scale * d keeps both adjacent segments at distance d (scale capped at 2)."""
    seg = np.diff(points, axis=0)
    seg /= np.hypot(*seg.T)[:, None]
    seg_normal = np.stack([-seg[:, 1], seg[:, 0]], 1)
    normal = np.vstack([seg_normal[:1], seg_normal[:-1] + seg_normal[1:], seg_normal[-1:]])
    length = np.hypot(*normal.T)
    # A hairpin cancels the two normals: keep the incoming segment's.
    flat = length < 1e-6
    normal[flat] = np.vstack([seg_normal[:1], seg_normal])[flat]
    normal /= np.hypot(*normal.T)[:, None]
    cos_half = np.minimum(np.einsum('ij,ij->i', normal, np.vstack([seg_normal, seg_normal[-1:]])),
                          np.einsum('ij,ij->i', normal, np.vstack([seg_normal[:1], seg_normal])))
    return normal, 1.0 / np.maximum(cos_half, 0.5)


def _strip(points: np.ndarray, right, left) -> np.ndarray:
    """Triangles (2 (n - 1), 3, 2) of the band between signed lateral offsets right < left
    (m, positive to the left of the direction of travel; scalars or (n,) per vertex)."""
    if len(points) < 2:
        return np.zeros((0, 3, 2))
    normal, scale = _vertex_normals(points)
    offset = normal * scale[:, None]
    lo = points + offset * np.broadcast_to(right, len(points))[:, None]
    hi = points + offset * np.broadcast_to(left, len(points))[:, None]
    first = np.stack([hi[:-1], lo[:-1], lo[1:]], 1)
    second = np.stack([hi[:-1], lo[1:], hi[1:]], 1)
    return np.stack([first, second], 1).reshape(-1, 3, 2)


def _dashed_strip(points: np.ndarray, dash: float, gap: float, right: float,
                  left: float) -> np.ndarray:
    """The triangles of _strip(points, right, left) under a dash pattern that starts with a dash
    at the first vertex: the dash ends become vertices, then only segments inside dashes stay."""
    arc = np.r_[0.0, np.cumsum(np.hypot(*np.diff(points, axis=0).T))]
    period = dash + gap
    starts = np.arange(0.0, arc[-1], period)
    cuts = np.concatenate([starts, starts + dash])
    at = np.unique(np.concatenate([arc, cuts[(cuts > 0) & (cuts < arc[-1])]]))
    dense = np.stack([np.interp(at, arc, points[:, 0]), np.interp(at, arc, points[:, 1])], 1)
    keep = np.fmod(0.5 * (at[:-1] + at[1:]), period) < dash
    keep &= np.diff(at) > 1e-6
    return _strip(dense, right, left).reshape(-1, 2, 3, 2)[keep].reshape(-1, 3, 2)


# ------------------------------------------------------------------------------- polygons
def _triangulate(polygon: np.ndarray) -> np.ndarray:
    """Ear clipping of a simple polygon (n, 2) -> (n - 2, 3, 2) triangles (small polygons)."""
    pts = _clean(polygon)
    if len(pts) > 3 and np.allclose(pts[0], pts[-1]):
        pts = pts[:-1]
    if len(pts) < 3:
        return np.zeros((0, 3, 2))
    x, y = pts[:, 0], pts[:, 1]
    if np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y) < 0:
        pts = pts[::-1]

    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    idx = list(range(len(pts)))
    triangles = []
    while len(idx) > 3:
        for k in range(len(idx)):
            i, j, l = idx[k - 1], idx[k], idx[(k + 1) % len(idx)]
            a, b, c = pts[i], pts[j], pts[l]
            if cross(a, b, c) <= 1e-12:
                continue
            if any(cross(a, b, pts[m]) >= 0 and cross(b, c, pts[m]) >= 0
                   and cross(c, a, pts[m]) >= 0 for m in idx if m not in (i, j, l)):
                continue
            triangles.append((a, b, c))
            del idx[k]
            break
        else:
            break    # degenerate (self-touching) remainder: fan it
    triangles += [(pts[idx[0]], pts[idx[k]], pts[idx[k + 1]]) for k in range(1, len(idx) - 1)]
    return np.array(triangles, np.float64).reshape(-1, 3, 2)


def _crosswalk_stripes(polygon: np.ndarray, stripe: float) -> np.ndarray:
    """Zebra stripes in the polygon's minimum-area rectangle: bars across its short side, laid
    side by side along its long side (the walking direction). -> (2 n, 3, 2) triangles."""
    (cx, cy), (w, h), angle = cv2.minAreaRect(np.asarray(polygon, np.float32))
    corners = cv2.boxPoints(((cx, cy), (w, h), angle)).astype(np.float64)
    e0, e1 = corners[1] - corners[0], corners[3] - corners[0]
    along, across = (e0, e1) if np.hypot(*e0) >= np.hypot(*e1) else (e1, e0)
    length = np.hypot(*along)
    count = int((length / stripe + 1.0) // 2)
    if count < 1:
        return np.zeros((0, 3, 2))
    unit = along / length
    start = corners[0] + unit * 0.5 * (length - (2 * count - 1) * stripe)
    triangles = []
    for k in range(count):
        a = start + unit * (2 * k * stripe)
        b = a + unit * stripe
        triangles += [(a, b, b + across), (a, b + across, a + across)]
    return np.array(triangles, np.float64)


def _quad(centre: np.ndarray, direction: np.ndarray, half_len: float, half_wid: float):
    """(2, 3, 2) triangles of a rectangle centred at `centre`, long side along `direction`."""
    d = direction / np.hypot(*direction) * half_len
    n = np.array([-direction[1], direction[0]]) / np.hypot(*direction) * half_wid
    a, b, c, e = centre - d - n, centre + d - n, centre + d + n, centre - d + n
    return np.array([(a, b, c), (a, c, e)], np.float64)


# ------------------------------------------------------------------------------- the scene
@dataclass(frozen=True, eq=False)
class _Samples:
    """Dense samples of some polylines: points (M, 2), owner polyline (M,), unit direction
    (M, 2), and a KD-tree over the points (None when empty)."""

    points: np.ndarray
    owner: np.ndarray
    direction: np.ndarray
    tree: cKDTree | None

    @staticmethod
    def of(polylines: list[np.ndarray], owners: list[int]) -> '_Samples':
        pts, own, dirs = [], [], []
        for p, r in zip(polylines, owners):
            dense = _subdivide(p, EDGE_SAMPLE_M)
            seg = np.diff(dense, axis=0)
            seg /= np.hypot(*seg.T)[:, None]
            pts.append(dense)
            own.append(np.full(len(dense), r))
            dirs.append(np.vstack([seg, seg[-1:]]))
        if not pts:
            return _Samples(np.zeros((0, 2)), np.zeros(0, np.int64), np.zeros((0, 2)), None)
        points = np.vstack(pts)
        return _Samples(points, np.concatenate(own), np.vstack(dirs), cKDTree(points))


def _abeam(points: np.ndarray, normal: np.ndarray, samples: _Samples, reach: float,
           owner: int, parallel_only: bool) -> tuple[np.ndarray, np.ndarray]:
    """(n,) distances to the nearest sample straight to the right and to the left of each vertex
    (inf where none within reach), skipping the vertex's own polyline (owner) and, if
    parallel_only, samples not running parallel (lanes crossing in a junction)."""
    n = len(points)
    if samples.tree is None:
        return np.full(n, np.inf), np.full(n, np.inf)
    tangent = np.stack([normal[:, 1], -normal[:, 0]], 1)
    k = min(_FILL_NEIGHBOURS, len(samples.points))
    dist, idx = samples.tree.query(points, k=k, distance_upper_bound=reach)
    dist, idx = dist.reshape(n, k), np.minimum(idx.reshape(n, k), len(samples.points) - 1)
    rel = samples.points[idx] - points[:, None]
    lon = np.einsum('nkd,nd->nk', rel, tangent)
    lat = np.einsum('nkd,nd->nk', rel, normal)
    ok = np.isfinite(dist) & (np.abs(lon) < EDGE_SAMPLE_M * 2) & (samples.owner[idx] != owner)
    if parallel_only:
        ok &= np.abs(np.einsum('nkd,nd->nk', samples.direction[idx], tangent)) > 0.8
    return (np.where(ok & (lat < 0), -lat, np.inf).min(1),
            np.where(ok & (lat > 0), lat, np.inf).min(1))


def _lane_bounds(points: np.ndarray, lane: int, edges: _Samples, lanes: _Samples,
                 config: RasterConfig) -> tuple[np.ndarray, np.ndarray]:
    """(n,) right and left lateral bounds of a lane's road surface: half a lane each side,
    widened to the nearest road edge abeam within road_fill_max_m, or to halfway to a parallel
    lane abeam within lane_join_max_m, whichever is nearer."""
    half = config.lane_half_width_m
    normal, _ = _vertex_normals(points)
    bounds = []
    for edge, other in zip(_abeam(points, normal, edges, config.road_fill_max_m, -1, False),
                           _abeam(points, normal, lanes, config.lane_join_max_m, lane, True)):
        reach = np.minimum(edge, 0.5 * other)
        bounds.append(np.where(np.isfinite(reach), np.maximum(reach, half), half))
    return -bounds[0], bounds[1]


def _lane_end_direction(points: np.ndarray, at: np.ndarray) -> np.ndarray:
    """Unit direction of the lane segment nearest to point `at`."""
    if len(points) < 2:
        return np.array([1.0, 0.0])
    a, b = points[:-1], points[1:]
    ab = b - a
    t = np.clip(np.einsum('ij,ij->i', at - a, ab) / np.maximum(np.einsum('ij,ij->i', ab, ab),
                                                               1e-12), 0.0, 1.0)
    k = int(np.argmin(np.hypot(*(a + t[:, None] * ab - at).T)))
    return ab[k] / max(np.hypot(*ab[k]), 1e-9)


def _signal_slots(lanes: np.ndarray, stops: np.ndarray, polylines: list[np.ndarray]):
    """(light k, slot, group size) for every signal: signals whose stop points lie within 1 m
    form a group, ordered from the most left-turning lane (heading change along the lane) to
    the most right-turning."""
    def turn(points):
        if len(points) < 3:
            return 0.0
        a, b = points[1] - points[0], points[-1] - points[-2]
        return math.atan2(a[0] * b[1] - a[1] * b[0], a @ b)

    free = np.ones(len(lanes), bool)
    for k in range(len(lanes)):
        if not free[k]:
            continue
        group = np.nonzero(free & (np.hypot(*(stops - stops[k]).T) < 1.0))[0]
        free[group] = False
        ranked = sorted(group, key=lambda j: -turn(polylines[lanes[j]]))
        for slot, j in enumerate(ranked):
            yield int(j), slot, len(group)


def _line_strips(points: np.ndarray, style: LineStyle, config: RasterConfig) -> list[np.ndarray]:
    """Triangles of one painted line: solid, broken (dashes) or double solid."""
    half = 0.5 * config.line_width_m
    line = _simplify(points, config.simplify_tolerance_m)
    if style == LineStyle.BROKEN:
        return [_dashed_strip(line, config.dash_m, config.dash_gap_m, -half, half)]
    if style == LineStyle.DOUBLE_SOLID:
        inner = 0.5 * config.double_line_gap_m
        return [_strip(line, inner, inner + config.line_width_m),
                _strip(line, -inner - config.line_width_m, -inner)]
    return [_strip(line, -half, half)]


def _ground_layers(scene: Scene, polylines: list[np.ndarray], config: RasterConfig):
    """{Ground: [triangle arrays]} of the road polylines, and the lane polylines."""
    roads, kinds = scene.roads, scene.roads.types
    layers: dict[Ground, list[np.ndarray]] = {g: [] for g in Ground if g != Ground.OFFROAD}

    def samples(kind: RoadType) -> _Samples:
        rows = [r for r, t in enumerate(kinds) if t == kind and len(polylines[r]) >= 2]
        return _Samples.of([polylines[r] for r in rows], rows)

    edge_samples, lane_samples = samples(RoadType.ROAD_EDGE), samples(RoadType.LANE)
    lanes = []
    for r, (points, kind) in enumerate(zip(polylines, kinds)):
        if kind == RoadType.LANE and len(points) >= 2:
            centre = _subdivide(_simplify(points, config.simplify_tolerance_m),
                                config.ground_segment_max_m)
            layers[Ground.ROAD].append(
                _strip(centre, *_lane_bounds(centre, r, edge_samples, lane_samples, config)))
            lanes.append(points)
        elif kind == RoadType.ROAD_EDGE and len(points) >= 2:
            band = 0.5 * config.kerb_width_m
            layers[Ground.KERB].append(
                _strip(_simplify(points, config.simplify_tolerance_m), -band, band))
        elif kind == RoadType.ROAD_LINE and len(points) >= 2:
            style, colour = LineStyle(roads.line_style[r]), LineColour(roads.line_colour[r])
            if style == LineStyle.UNKNOWN:
                style = LineStyle.BROKEN if config.unknown_line_broken else LineStyle.SOLID
            if colour == LineColour.UNKNOWN:
                colour = LineColour.YELLOW if config.unknown_line_yellow else LineColour.WHITE
            layer = Ground.LINE_YELLOW if colour == LineColour.YELLOW else Ground.LINE_WHITE
            layers[layer] += _line_strips(points, style, config)
        elif kind == RoadType.CROSSWALK and len(points) >= 3:
            layers[Ground.CROSSWALK].append(_crosswalk_stripes(points, config.crosswalk_stripe_m))
        elif kind == RoadType.SPEED_BUMP and len(points) >= 3:
            layers[Ground.SPEED_BUMP].append(_triangulate(points))
        elif kind == RoadType.DRIVEWAY and len(points) >= 3:
            layers[Ground.DRIVEWAY].append(_triangulate(points))
    return layers, lanes


def _signals(scene: Scene, polylines: list[np.ndarray], config: RasterConfig, stop_lines: list,
             boxes: list) -> None:
    """A stop line at every signal's stop point and its head (box, light index) beyond it."""
    lights = scene.lights
    along, across, tall = config.light_size_m
    depth = 0.5 * config.stop_line_depth_m
    stops = lights.stop_points.astype(np.float64)
    for k, slot, count in _signal_slots(lights.lanes, stops, polylines):
        direction = _lane_end_direction(polylines[lights.lanes[k]], stops[k])
        stop_lines.append(_quad(stops[k] - direction * depth, direction, depth,
                                config.lane_half_width_m))
        # Heads of lanes sharing a stop point hang side by side, left-turn lanes leftmost.
        side = ((count - 1) / 2 - slot) * 1.5 * across
        head = (stops[k] + direction * config.light_ahead_m
                + np.array([-direction[1], direction[0]]) * side)
        boxes.append(((head[0], head[1], direction[0], direction[1], 0.5 * along, 0.5 * across,
                       config.light_bottom_m, config.light_bottom_m + tall), Body.LIGHT, k))


def _stop_signs(scene: Scene, polylines: list[np.ndarray], lanes: list[np.ndarray],
                config: RasterConfig, stop_lines: list, boxes: list) -> None:
    """Post and panel of every stop sign, and stop lines at the ends of the lanes it controls:
    those ending within stop_sign_lane_radius_m with the sign on their right."""
    depth = 0.5 * config.stop_line_depth_m
    ends = np.array([p[-1] for p in lanes]) if lanes else np.zeros((0, 2))
    dirs = np.array([_lane_end_direction(p, p[-1]) for p in lanes]) if lanes else ends
    for r in np.nonzero(scene.roads.types == RoadType.STOP_SIGN)[0]:
        sign = polylines[r][0]
        rel = sign - ends
        lon = np.einsum('ij,ij->i', rel, dirs)
        lat = dirs[:, 0] * rel[:, 1] - dirs[:, 1] * rel[:, 0]   # left positive
        controlled = np.nonzero((np.hypot(lon, lat) < config.stop_sign_lane_radius_m)
                                & (lat < 0))[0]
        for j in controlled:
            stop_lines.append(_quad(ends[j] - dirs[j] * depth, dirs[j], depth,
                                    config.lane_half_width_m))
        # The panel faces the traffic of the nearest controlled lane (else the nearest lane).
        near = controlled if len(controlled) else np.arange(len(ends))
        facing = dirs[near[np.argmin(np.hypot(*rel[near].T))]] if len(near) else (1.0, 0.0)
        boxes.append(((sign[0], sign[1], facing[0], facing[1], 0.04, 0.04, 0.0, 2.0),
                      Body.POLE, -1))
        boxes.append(((sign[0], sign[1], facing[0], facing[1], 0.03, 0.38, 1.6, 2.36),
                      Body.STOP_SIGN, -1))


def _chunks(layers: dict[Ground, list[np.ndarray]]):
    """Triangles (NT, 3, 2) and materials (NT,) in drawing order, with chunk offsets, centres
    and radii (chunks never straddle two polylines or materials)."""
    triangles, material, offsets = [], [], [0]
    for ground, parts in layers.items():
        for part in parts:
            for start in range(0, len(part), CHUNK_TRIANGLES):
                piece = part[start:start + CHUNK_TRIANGLES]
                triangles.append(piece)
                material.append(np.full(len(piece), int(ground), np.int8))
                offsets.append(offsets[-1] + len(piece))
    if not triangles:
        return (np.zeros((0, 3, 2), np.float32), np.zeros(0, np.int8), np.zeros(1, np.int64),
                np.zeros((0, 2), np.float32), np.zeros(0, np.float32))
    tri = np.concatenate(triangles).astype(np.float32)
    offsets = np.array(offsets, np.int64)
    lo = np.minimum.reduceat(tri.min(1), offsets[:-1], axis=0)
    hi = np.maximum.reduceat(tri.max(1), offsets[:-1], axis=0)
    return (tri, np.concatenate(material), offsets, (0.5 * (lo + hi)).astype(np.float32),
            (0.5 * np.hypot(*(hi - lo).T)).astype(np.float32))


def build_primitives(scene: Scene, config: RasterConfig = RasterConfig()) -> ScenePrimitives:
    """Triangulate the scene's ground and place its static boxes (once per scene)."""
    polylines = [_clean(scene.roads.polyline(r)) for r in range(scene.roads.num_polylines)]
    layers, lanes = _ground_layers(scene, polylines, config)
    boxes: list = []
    _signals(scene, polylines, config, layers[Ground.LINE_WHITE], boxes)
    _stop_signs(scene, polylines, lanes, config, layers[Ground.LINE_WHITE], boxes)
    tri, material, offsets, centre, radius = _chunks(layers)

    agents = scene.agents
    default_height = np.select(
        [agents.types == AgentType.VEHICLE, agents.types == AgentType.PEDESTRIAN,
         agents.types == AgentType.CYCLIST],
        [config.vehicle_height_m, config.pedestrian_height_m, config.cyclist_height_m],
        config.vehicle_height_m)
    height = np.where(agents.height > 0, agents.height, default_height).astype(np.float32)

    return ScenePrimitives(
        triangles=tri, material=material, chunk_offsets=offsets, chunk_centre=centre,
        chunk_radius=radius, boxes=np.array([b[0] for b in boxes], np.float32).reshape(-1, 8),
        box_body=np.array([b[1] for b in boxes], np.int8),
        box_light=np.array([b[2] for b in boxes], np.int64), agent_height=height,
        num_lights=len(scene.lights.lanes))
