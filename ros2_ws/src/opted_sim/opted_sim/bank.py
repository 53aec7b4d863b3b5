"""SceneBank: a batch of scenes packed into flat arrays for the numba kernels.

Scenes are stored once and referenced by index, so many environments (and every Lambda fork)
share one copy. Per scene it precomputes what the hot path must not: simplified road segments,
and a grid over the region around the ego's route whose cells list the nearest road segments to
the cell centre, sorted by distance (observations and off-road/lane queries read one cell).

Shapes: S scenes, A_tot agents over all scenes, T = the longest log, G segments over all
scenes, K segments per grid cell, C grid cells over all scenes.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numba
import numpy as np
from scipy.spatial import cKDTree

from opted_sim.scenes.model import Scene


@dataclass(frozen=True)
class BankConfig:
    cell_m: float = field(default=5.0, metadata={'doc': 'm, grid cell size'})
    cell_segments: int = field(default=200, metadata={'doc': 'nearest segments kept per cell'})
    route_margin_m: float = field(default=40.0, metadata={
        'doc': 'm, cells are precomputed within this distance of the logged route'})
    simplify_tolerance_m: float = field(default=0.1, metadata={
        'doc': 'm, max deviation when merging polyline vertices into segments'})
    max_segment_m: float = field(default=10.0, metadata={'doc': 'm, longest road segment'})


@numba.njit(cache=True)
def _simplify_keep(points, tolerance, max_len):
    """Mask of the vertices to keep so the polyline stays within `tolerance`, segments <= max_len."""
    n = points.shape[0]
    keep = np.zeros(n, np.bool_)
    keep[0] = True
    keep[n - 1] = True
    anchor = 0
    for i in range(2, n):
        ax, ay = points[anchor, 0], points[anchor, 1]
        abx, aby = points[i, 0] - ax, points[i, 1] - ay
        length = np.hypot(abx, aby)
        worst = 0.0
        for j in range(anchor + 1, i):
            if length > 1e-9:
                dev = abs(abx * (points[j, 1] - ay) - aby * (points[j, 0] - ax)) / length
            else:
                dev = np.hypot(points[j, 0] - ax, points[j, 1] - ay)
            worst = max(worst, dev)
        if length > max_len or worst > tolerance:
            anchor = i - 1
            keep[anchor] = True
    return keep


def _road_segments(roads, config: BankConfig):
    """(a, b, type, polyline) arrays of the simplified segments of a RoadGraph."""
    a, b, types, owner = [], [], [], []
    for r in range(roads.num_polylines):
        pts = roads.polyline(r).astype(np.float64)
        if len(pts) > 2:
            pts = pts[_simplify_keep(pts, config.simplify_tolerance_m, config.max_segment_m)]
        if len(pts) == 1:
            pts = np.repeat(pts, 2, axis=0)   # points (stop signs) become zero-length segments
        a.append(pts[:-1])
        b.append(pts[1:])
        types.append(np.full(len(pts) - 1, roads.types[r], np.int8))
        owner.append(np.full(len(pts) - 1, r, np.int64))
    if not a:
        return np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0, np.int8), np.zeros(0, np.int64)
    return np.concatenate(a), np.concatenate(b), np.concatenate(types), np.concatenate(owner)


@dataclass(frozen=True, eq=False)
class SceneBank:
    scene_ids: tuple[str, ...]
    num_steps: np.ndarray          # (S,) int64
    # agents, CSR by scene; the ego is one of them
    agent_offset: np.ndarray       # (S + 1,) int64
    agent_xy: np.ndarray           # (A_tot, T, 2) float32 box centre
    agent_yaw: np.ndarray          # (A_tot, T) float32
    agent_vel: np.ndarray          # (A_tot, T, 2) float32
    agent_valid: np.ndarray        # (A_tot, T) bool
    agent_size: np.ndarray         # (A_tot, 2) float32 length, width
    agent_type: np.ndarray         # (A_tot,) int8
    ego_agent: np.ndarray          # (S,) int64, global agent index of each scene's ego
    # route = ego log (box centre) at its valid steps, with cumulative arc length
    route_xy: np.ndarray           # (S, T, 2) float64, padded by repeating the last point
    route_s: np.ndarray            # (S, T) float64, m
    route_len: np.ndarray          # (S,) int64 number of route points
    # road segments, CSR by scene
    seg_offset: np.ndarray         # (S + 1,) int64
    seg_a: np.ndarray              # (G, 2) float32 start
    seg_b: np.ndarray              # (G, 2) float32 end
    seg_type: np.ndarray           # (G,) int8 RoadType
    seg_light: np.ndarray          # (G,) int64 row of light_states, -1 where unsignalised
    light_states: np.ndarray       # (L, T) int8 LightState
    # grid of nearest-segment lists
    grid_origin: np.ndarray        # (S, 2) float64
    grid_shape: np.ndarray         # (S, 2) int64 cells in x, y
    grid_map_offset: np.ndarray    # (S + 1,) int64 into grid_map
    grid_map: np.ndarray           # (sum nx*ny,) int64 row of cell_segments or -1
    cell_segments: np.ndarray      # (C, K) int32 global segment index sorted by distance, -1 pad
    cell_distance: np.ndarray      # (C, K) float32 m, segment distance from the cell centre
    cell_m: float
    # The hot path's gathers, packed one cache line per item (columns: kernels.F_* / G_*):
    seg_dir: np.ndarray            # (G, 2) float32 unit direction (0, 0 for points)
    seg_feat: np.ndarray           # (G, 8) float32 midpoint, direction, half-length, type, light
    agent_frame: np.ndarray        # (T, A_tot, 8) float32 x, y, cos, sin, speed, length, width,
                                   # valid: a time step's agents of a scene are contiguous

    @property
    def num_scenes(self) -> int:
        return len(self.scene_ids)


def pack_scenes(scenes: list[Scene], config: BankConfig = BankConfig()) -> SceneBank:
    if not scenes:
        raise ValueError('pack_scenes: no scenes given')
    t_max = max(s.num_steps for s in scenes)
    num = len(scenes)

    def padded(arr, steps):
        """Pad the time axis (axis 1) to t_max by repeating nothing: zeros, invalid."""
        out = np.zeros((arr.shape[0], t_max) + arr.shape[2:], arr.dtype)
        out[:, :steps] = arr
        return out

    agent_offset = np.zeros(num + 1, np.int64)
    xy, yaw, vel, valid, size, types, ego = [], [], [], [], [], [], []
    route_xy = np.zeros((num, t_max, 2))
    route_s = np.zeros((num, t_max))
    route_len = np.zeros(num, np.int64)
    seg_offset = np.zeros(num + 1, np.int64)
    seg_a, seg_b, seg_type, seg_light, light_rows = [], [], [], [], []
    grid_origin = np.zeros((num, 2))
    grid_shape = np.zeros((num, 2), np.int64)
    grid_map_offset = np.zeros(num + 1, np.int64)
    grid_maps, cells, cell_dists = [], [], []
    light_count = 0
    road_cache = {}
    cell_count = 0
    for i, scene in enumerate(scenes):
        a = scene.agents
        steps = scene.num_steps
        agent_offset[i + 1] = agent_offset[i] + a.num_agents
        ego.append(agent_offset[i] + scene.ego_index)
        xy.append(padded(a.xy, steps))
        yaw.append(padded(a.yaw, steps))
        vel.append(padded(a.velocity, steps))
        valid.append(padded(a.valid, steps))
        size.append(np.stack([a.length, a.width], 1))
        types.append(a.types)

        route = scene.ego_route.astype(np.float64)
        if len(route) == 0:
            raise ValueError(f'{scene.scene_id}: the ego has no valid step')
        n = len(route)
        route_len[i] = n
        route_xy[i, :n], route_xy[i, n:] = route, route[-1]
        arc = np.r_[0.0, np.cumsum(np.hypot(*np.diff(route, axis=0).T))]
        route_s[i, :n], route_s[i, n:] = arc, arc[-1]

        # Road segments from simplified polylines; signalised lanes carry their light row.
        for k in range(len(scene.lights.lanes)):
            row = np.zeros(t_max, np.int8)
            row[:steps] = scene.lights.states[k]
            light_rows.append(row)
        # Ego-episodes of one source share their RoadGraph object: simplify its roads once.
        if id(scene.roads) not in road_cache:
            road_cache[id(scene.roads)] = (scene.roads, _road_segments(scene.roads, config))
        scene_a, scene_b, types_r, owner = road_cache[id(scene.roads)][1]
        seg_a.append(scene_a)
        seg_b.append(scene_b)
        seg_type.append(types_r)
        light_of_road = np.full(scene.roads.num_polylines + 1, -1, np.int64)
        light_of_road[scene.lights.lanes] = light_count + np.arange(len(scene.lights.lanes))
        seg_light.append(light_of_road[owner])
        light_count += len(scene.lights.lanes)
        seg_offset[i + 1] = seg_offset[i] + len(scene_a)

        # Grid: cells whose centre lies within route_margin of the route get a sorted list.
        lo = route.min(0) - config.route_margin_m
        hi = route.max(0) + config.route_margin_m
        shape = np.maximum(np.ceil((hi - lo) / config.cell_m).astype(np.int64), 1)
        grid_origin[i], grid_shape[i] = lo, shape
        gx, gy = np.meshgrid(np.arange(shape[0]), np.arange(shape[1]), indexing='ij')
        centres = lo + (np.stack([gx.ravel(), gy.ravel()], 1) + 0.5) * config.cell_m
        near_route = cKDTree(route).query(centres, distance_upper_bound=config.route_margin_m)[0]
        wanted = np.isfinite(near_route)
        grid_map = np.full(len(centres), -1, np.int64)
        if len(scene_a) and wanted.any():
            k = min(config.cell_segments, len(scene_a))
            lists, dists = _nearest_segments(centres[wanted], scene_a, scene_b, k)
            block = np.full((len(lists), config.cell_segments), -1, np.int32)
            block[:, :k] = lists + seg_offset[i]
            dist_block = np.full((len(lists), config.cell_segments), np.inf, np.float32)
            dist_block[:, :k] = dists
            cell_dists.append(dist_block)
            grid_map[wanted] = cell_count + np.arange(len(lists))
            cell_count += len(lists)
            cells.append(block)
        grid_maps.append(grid_map)
        grid_map_offset[i + 1] = grid_map_offset[i] + len(grid_map)

    def cat(parts, shape, dtype):
        return np.concatenate(parts).astype(dtype) if parts else np.zeros(shape, dtype)

    all_a, all_b = cat(seg_a, (0, 2), np.float32), cat(seg_b, (0, 2), np.float32)
    delta = (all_b - all_a).astype(np.float64)
    length = np.linalg.norm(delta, axis=1)
    unit = np.where(length[:, None] > 0, delta / np.maximum(length, 1e-12)[:, None], 0.0)
    all_yaw = cat(yaw, (0, t_max), np.float32)
    all_xy, all_vel = cat(xy, (0, t_max, 2), np.float32), cat(vel, (0, t_max, 2), np.float32)
    all_size, all_valid = cat(size, (0, 2), np.float32), cat(valid, (0, t_max), np.bool_)
    all_light = cat(seg_light, (0,), np.int64)
    seg_feat = np.zeros((len(all_a), 8), np.float32)
    seg_feat[:, 0:2] = 0.5 * (all_a + all_b)
    seg_feat[:, 2:4] = unit
    seg_feat[:, 4] = 0.5 * length
    seg_feat[:, 5] = cat(seg_type, (0,), np.int8)
    seg_feat[:, 6] = all_light

    return SceneBank(
        scene_ids=tuple(s.scene_id for s in scenes),
        num_steps=np.array([s.num_steps for s in scenes], np.int64),
        agent_offset=agent_offset, agent_xy=all_xy, agent_yaw=all_yaw, agent_vel=all_vel,
        agent_valid=all_valid, agent_size=all_size,
        agent_type=cat(types, (0,), np.int8), ego_agent=np.array(ego, np.int64),
        route_xy=route_xy, route_s=route_s, route_len=route_len,
        seg_offset=seg_offset, seg_a=all_a, seg_b=all_b, seg_type=cat(seg_type, (0,), np.int8),
        seg_light=all_light,
        light_states=(np.stack(light_rows) if light_rows else np.zeros((0, t_max), np.int8)),
        grid_origin=grid_origin, grid_shape=grid_shape, grid_map_offset=grid_map_offset,
        grid_map=cat(grid_maps, (0,), np.int64),
        cell_segments=cat(cells, (0, config.cell_segments), np.int32),
        cell_distance=cat(cell_dists, (0, config.cell_segments), np.float32), cell_m=config.cell_m,
        seg_dir=unit.astype(np.float32), seg_feat=seg_feat,
        agent_frame=_agent_frame(all_xy, all_yaw, all_vel, all_size, all_valid))


@dataclass(frozen=True, eq=False)
class AgentTracks:
    """The other agents of B scenes, N slots each, on a bank's time axis T (a slot is invalid at
    the steps where it has no track).

    xy: (B, N, T, 2) float32 m, box centre.  yaw: (B, N, T) float32 rad.  velocity: (B, N, T, 2)
    float32 m/s.  valid: (B, N, T) bool.  size: (B, N, 2) float32 m, length and width.
    types: (B, N) int8 AgentType.
    """

    xy: np.ndarray
    yaw: np.ndarray
    velocity: np.ndarray
    valid: np.ndarray
    size: np.ndarray
    types: np.ndarray


def with_agents(bank: SceneBank, scenes: np.ndarray, tracks: AgentTracks) -> SceneBank:
    """A bank of B scenes: row b is bank scene `scenes[b]` (roads, lights, route and ego log) with
    row b of `tracks` instead of its logged other agents. Rows may repeat a scene; each row gets
    its own copy of the road arrays, so the kernels need no change."""
    scenes = np.asarray(scenes, np.int64)
    batch, slots, steps = tracks.valid.shape
    if len(scenes) != batch or steps != bank.agent_xy.shape[1]:
        raise ValueError(f'with_agents: tracks of shape {tracks.valid.shape} do not fit '
                         f'{len(scenes)} scenes of {bank.agent_xy.shape[1]} steps')
    seg, seg_offset = _take_ranges(bank.seg_offset, scenes)
    seg_shift = seg_offset[:-1] - bank.seg_offset[scenes]
    # Each grid entry >= 0 owns one row of cell_segments, in scene order: that is the cells' CSR.
    owned = np.r_[0, np.cumsum(bank.grid_map >= 0)]
    cell_offset = owned[bank.grid_map_offset]
    cells, new_cell_offset = _take_ranges(cell_offset, scenes)
    cell_rows = np.diff(new_cell_offset)
    cell_segments = bank.cell_segments[cells]
    cell_segments = np.where(cell_segments >= 0,
                             cell_segments + np.repeat(seg_shift, cell_rows)[:, None], -1)
    grid, grid_map_offset = _take_ranges(bank.grid_map_offset, scenes)
    grid_map = bank.grid_map[grid]
    grid_shift = np.repeat(new_cell_offset[:-1] - cell_offset[scenes], np.diff(grid_map_offset))
    grid_map = np.where(grid_map >= 0, grid_map + grid_shift, -1)

    ego = bank.ego_agent[scenes]

    def agents(logged, tracked):
        """Per scene the ego's logged row, then the tracked slots: (B * (1 + N), ...)."""
        rows = np.concatenate([logged[ego][:, None], tracked.astype(logged.dtype)], axis=1)
        return rows.reshape((batch * (1 + slots),) + rows.shape[2:])

    xy, yaw = agents(bank.agent_xy, tracks.xy), agents(bank.agent_yaw, tracks.yaw)
    vel, valid = agents(bank.agent_vel, tracks.velocity), agents(bank.agent_valid, tracks.valid)
    size = agents(bank.agent_size, tracks.size)
    return SceneBank(
        scene_ids=tuple(bank.scene_ids[s] for s in scenes), num_steps=bank.num_steps[scenes],
        agent_offset=np.arange(batch + 1, dtype=np.int64) * (1 + slots), agent_xy=xy,
        agent_yaw=yaw, agent_vel=vel, agent_valid=valid, agent_size=size,
        agent_type=agents(bank.agent_type, tracks.types),
        ego_agent=np.arange(batch, dtype=np.int64) * (1 + slots),
        route_xy=bank.route_xy[scenes], route_s=bank.route_s[scenes],
        route_len=bank.route_len[scenes], seg_offset=seg_offset, seg_a=bank.seg_a[seg],
        seg_b=bank.seg_b[seg], seg_type=bank.seg_type[seg], seg_light=bank.seg_light[seg],
        light_states=bank.light_states, grid_origin=bank.grid_origin[scenes],
        grid_shape=bank.grid_shape[scenes], grid_map_offset=grid_map_offset, grid_map=grid_map,
        cell_segments=cell_segments.astype(np.int32), cell_distance=bank.cell_distance[cells],
        cell_m=bank.cell_m, seg_dir=bank.seg_dir[seg], seg_feat=bank.seg_feat[seg],
        agent_frame=_agent_frame(xy, yaw, vel, size, valid))


def _take_ranges(offset: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The indices of CSR ranges `rows` of `offset`, concatenated, and their new offsets."""
    lengths = offset[rows + 1] - offset[rows]
    new_offset = np.r_[0, np.cumsum(lengths)].astype(np.int64)
    index = np.arange(new_offset[-1]) + np.repeat(offset[rows] - new_offset[:-1], lengths)
    return index, new_offset


def _agent_frame(xy, yaw, vel, size, valid) -> np.ndarray:
    """SceneBank.agent_frame (T, A, 8) from per-agent arrays (A, T, ...) and sizes (A, 2)."""
    frame = np.zeros((xy.shape[1], len(size), 8), np.float32)
    frame[..., 0:2] = xy.transpose(1, 0, 2)
    frame[..., 2] = np.cos(yaw).T
    frame[..., 3] = np.sin(yaw).T
    frame[..., 4] = np.linalg.norm(vel, axis=-1).T
    frame[..., 5] = size[:, 0]
    frame[..., 6] = size[:, 1]
    frame[..., 7] = valid.T
    return frame


def _point_segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(M, 2) points vs (M, J, 2) segment ends -> (M, J) distances."""
    ab = b - a
    denom = np.maximum(np.einsum('mjd,mjd->mj', ab, ab), 1e-12)
    t = np.clip(np.einsum('mjd,mjd->mj', p[:, None, :] - a, ab) / denom, 0.0, 1.0)
    closest = a + t[..., None] * ab
    return np.linalg.norm(p[:, None, :] - closest, axis=-1)


def _nearest_segments(centres: np.ndarray, a: np.ndarray, b: np.ndarray, k: int) -> np.ndarray:
    """(M, 2) cell centres -> (M, k) local segment indices sorted by exact distance, and those
    distances.

    Candidates are the segments with the nearest midpoints (segments are at most max_segment_m
    long, so a generous candidate count contains the exact nearest k).
    """
    candidates = min(len(a), 2 * k)
    _, idx = cKDTree(0.5 * (a + b)).query(centres, k=candidates)
    idx = idx.reshape(len(centres), candidates)
    d = _point_segment_distance(centres, a[idx], b[idx])
    order = np.argsort(d, axis=1, kind='stable')[:, :k]
    return np.take_along_axis(idx, order, 1), np.take_along_axis(d, order, 1)

