"""Closed-loop driving metrics: the AlpaSim scene score and km per infraction (paper Eq. 3), their
sub-metrics, open-loop ADE, jerk Wasserstein distances to human driving, latency summaries, and
the reports every evaluation writes (aggregate dict, mean ± std over seeds, Markdown, JSON).

Conventions follow `opted_sim.scenes.model`: metres in the scene frame `map`, 10 Hz (dt = 0.1 s).
N episodes, T recorded steps per episode, T_log logged steps of the ego's human trajectory (the
route). Everything is batched over N with numpy; nothing here touches ROS.

How a scene is scored (AlpaSim's evaluator, NVlabs/alpasim src/eval, which Eq. 3 follows):
1. Steps before `warmup_steps` are ignored: the ego followed the log then.
2. The evaluation window is cut after the first step with any collision (rear included) or
   off-road, and at the first step whose distance to the logged path reaches `corridor_m`; the
   cut step itself is kept.
3. A scene fails on an at-fault (front or lateral) collision, an off-road step or a lateral
   corridor exit inside the window. Its progress is the projection of the ego centroid onto the
   whole logged polyline at the last kept step; its score is 0 if it failed, else
   min(progress / progress_saturation, 1), and 1 for a logged path shorter than
   `min_path_length_m` unless it failed.
4. km per infraction = distance driven inside the windows / number of at-fault collision or
   off-road events (at most one per scene, since the window ends at the first) / 1000.
Two deliberate differences from AlpaSim's code, where the paper's definition is the plainer one:
progress is not rescaled to the part of the log reachable within the simulated time (AlpaSim's
`progress_rel_to_total`), and the distance driven starts at the warm-up, whereas AlpaSim's
`dist_traveled_m` is measured along the ego's whole trajectory, warm-up included.
"""
from __future__ import annotations

import csv
import io
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np
from scipy.stats import wasserstein_distance

from opted_common.atomic import write_text_atomic  # noqa: F401  (re-exported for reports)

# Keeps each (episodes x steps x segments) block of the route projection to a few tens of MB.
_PROJECTION_BLOCK_ELEMENTS = 1 << 21
# Arc lengths within this of the route's end count as "past the end" (float round-off margin).
_END_TOLERANCE_M = 1e-6


class CollisionKind(IntEnum):
    """What the ego touched at a step, classified as AlpaSim does.

    An actor touching the ego's front bumper (front edge of the ego box) is FRONT, else one
    touching its rear bumper is REAR, else LATERAL. When several actors touch the ego in one
    step the simulator reports an at-fault kind (FRONT, then LATERAL) before REAR, because
    AlpaSim flags the step at fault if any actor's contact is.
    """

    NONE = 0
    FRONT = 1
    REAR = 2
    LATERAL = 3


AT_FAULT_COLLISIONS = (CollisionKind.FRONT, CollisionKind.LATERAL)


@dataclass(frozen=True)
class MetricsConfig:
    """Thresholds of the AlpaSim metrics (defaults: AlpaSim's base config and the paper).

    corridor_m = math.inf drops the corridor condition, as the paper's WOMD evaluation does.
    """

    corridor_m: float = field(default=4.0, metadata={
        'doc': 'm, distance to the logged path that cuts the evaluation (a lateral exit fails)'})
    progress_saturation: float = field(default=0.8, metadata={
        'doc': 'fraction of route progress that earns the full scene score'})
    min_path_length_m: float = field(default=5.0, metadata={
        'doc': 'm, logged paths shorter than this give full progress score'})
    ade_horizon_s: float = field(default=3.0, metadata={
        'doc': 's, waypoints up to this time after the plan enter the ADE'})
    dt_s: float = field(default=0.1, metadata={
        'doc': 's, recording period of trajectories and logs (10 Hz)'})
    jerk_smoothing_steps: int = field(default=11, metadata={
        'doc': 'odd Savitzky-Golay window (steps, cubic) applied to positions before the jerk is '
               'differenced, identically for policy and human; 1 disables. Logged positions '
               'carry cm-level noise that a third difference at 10 Hz multiplies by 1000'})

    def __post_init__(self):
        for name in ('corridor_m', 'progress_saturation', 'ade_horizon_s', 'dt_s'):
            value = getattr(self, name)
            if not value > 0.0:
                raise ValueError(f'MetricsConfig.{name} must be positive, got {value}')
        if self.min_path_length_m < 0.0:
            raise ValueError('MetricsConfig.min_path_length_m must be >= 0')
        if self.jerk_smoothing_steps < 1 or self.jerk_smoothing_steps % 2 == 0 or \
                self.jerk_smoothing_steps == 3:
            raise ValueError('MetricsConfig.jerk_smoothing_steps must be 1 or an odd number >= 5')


@dataclass(frozen=True, eq=False)
class EpisodeBatch:
    """What the simulator records for N closed-loop episodes; the input of `evaluate_scenes`.

    ego_xy: (N, T, 2) float64, ego box-centre (centroid) position per step, scene frame, m.
    ego_yaw: (N, T) float64, ego heading, rad.
    alive: (N, T) bool, the step was simulated; a prefix mask (episodes may differ in length)
        that covers at least step `warmup_steps`.
    collision: (N, T) int8, CollisionKind per step.
    offroad: (N, T) bool, the ego was off-road at that step.
    log_xy: (N, T_log, 2) float64, the ego's logged (human) box-centre positions: the route.
    log_valid: (N, T_log) bool, at least one valid step per episode; invalid steps are skipped.
    warmup_steps: steps before this index are excluded (the ego followed the log then).
    Arrays are converted to these dtypes on construction.
    """

    ego_xy: np.ndarray
    ego_yaw: np.ndarray
    alive: np.ndarray
    collision: np.ndarray
    offroad: np.ndarray
    log_xy: np.ndarray
    log_valid: np.ndarray
    warmup_steps: int

    def __post_init__(self):
        dtypes = {'ego_xy': np.float64, 'ego_yaw': np.float64, 'alive': np.bool_,
                  'collision': np.int8, 'offroad': np.bool_, 'log_xy': np.float64,
                  'log_valid': np.bool_}
        for name, dtype in dtypes.items():
            object.__setattr__(self, name, np.asarray(getattr(self, name), dtype=dtype))
        object.__setattr__(self, 'warmup_steps', int(self.warmup_steps))
        if self.ego_xy.ndim != 3 or self.ego_xy.shape[2] != 2 or self.ego_xy.shape[0] < 1:
            raise ValueError(f'ego_xy must have shape (N >= 1, T, 2), got {self.ego_xy.shape}')
        n, t = self.ego_xy.shape[:2]
        for name in ('ego_yaw', 'alive', 'collision', 'offroad'):
            if getattr(self, name).shape != (n, t):
                raise ValueError(f'{name} has shape {getattr(self, name).shape}, expected {(n, t)}')
        if self.log_xy.ndim != 3 or self.log_xy.shape[0] != n or self.log_xy.shape[2] != 2:
            raise ValueError(f'log_xy must have shape ({n}, T_log, 2), got {self.log_xy.shape}')
        if self.log_valid.shape != self.log_xy.shape[:2]:
            raise ValueError(f'log_valid has shape {self.log_valid.shape}, '
                             f'expected {self.log_xy.shape[:2]}')
        if not 0 <= self.warmup_steps < t:
            raise ValueError(f'warmup_steps {self.warmup_steps} outside [0, {t})')
        if np.any(self.alive[:, 1:] & ~self.alive[:, :-1]):
            raise ValueError('alive must be a prefix mask (no step alive after a dead one)')
        short = np.nonzero(~self.alive[:, self.warmup_steps])[0]
        if len(short):
            raise ValueError(f'episodes {short.tolist()} end before warm-up step '
                             f'{self.warmup_steps}: nothing to evaluate')
        if np.any(~self.log_valid.any(axis=1)):
            raise ValueError(f'episodes {np.nonzero(~self.log_valid.any(axis=1))[0].tolist()} '
                             'have no valid logged step')
        kinds = np.isin(self.collision, [int(k) for k in CollisionKind])
        if not kinds.all():
            raise ValueError(f'collision holds values outside CollisionKind: '
                             f'{np.unique(self.collision[~kinds]).tolist()}')

    @property
    def num_episodes(self) -> int:
        return self.ego_xy.shape[0]

    @property
    def num_steps(self) -> int:
        return self.ego_xy.shape[1]


@dataclass(frozen=True, eq=False)
class RouteProjection:
    """Points projected onto each episode's logged polyline.

    arc_m: (N, T) arc length of the nearest polyline point from the route's start, m.
    distance_m: (N, T) distance to that nearest point, m (it cuts the evaluation window).
    lateral_m: (N, T) like distance_m, except past the route's end, where only the offset
        perpendicular to the final heading counts, so that driving on beyond the end of the
        recording is not a lateral corridor exit (AlpaSim's `left_corridor_laterally`).
    length_m: (N,) total length of the logged polyline, m.
    """

    arc_m: np.ndarray
    distance_m: np.ndarray
    lateral_m: np.ndarray
    length_m: np.ndarray

    @property
    def progress(self) -> np.ndarray:
        """(N, T) arc / length in [0, 1]; 1 on a zero-length route (nothing left to cover)."""
        length = self.length_m[:, None]
        return np.where(length > 0.0, self.arc_m / np.where(length > 0.0, length, 1.0), 1.0)


@dataclass(frozen=True, eq=False)
class SceneResults:
    """Per-scene outcome of `evaluate_scenes`; every field has shape (N,).

    progress: float64, route progress at the last kept step, [0, 1].
    score: float64, scene score, [0, 1].
    failed: bool, at-fault collision, off-road or lateral corridor exit in the window.
    collision_at_fault, collision_rear, offroad, corridor_exit: bool, the event in the window.
    infraction: bool, at-fault collision or off-road (what km per infraction counts).
    distance_m: float64, path length driven by the ego centroid over the window, m.
    log_length_m: float64, length of the logged path, m.
    cut_step: int64, index of the last kept step (the window is [warmup_steps, cut_step]).
    """

    progress: np.ndarray
    score: np.ndarray
    failed: np.ndarray
    collision_at_fault: np.ndarray
    collision_rear: np.ndarray
    offroad: np.ndarray
    corridor_exit: np.ndarray
    infraction: np.ndarray
    distance_m: np.ndarray
    log_length_m: np.ndarray
    cut_step: np.ndarray


def _route_vertices(log_xy: np.ndarray, log_valid: np.ndarray) -> np.ndarray:
    """(N, V, 2) valid logged points moved to the front in time order, V = max(T_log, 2).

    The tail is padded with each episode's last valid point; the zero-length segments this
    creates change neither nearest points nor arc lengths, and they keep the batch rectangular.
    """
    count = log_valid.sum(axis=1)
    order = np.argsort(~log_valid, axis=1, kind='stable')
    slots = np.minimum(np.arange(max(log_xy.shape[1], 2))[None, :], count[:, None] - 1)
    source = np.take_along_axis(order, slots, axis=1)
    return np.take_along_axis(log_xy, source[..., None], axis=1)


def _nearest_on_segments(points, starts, segments, squared_lengths, arc_at_start):
    """Nearest point on the polyline for a block of episodes: (arc (n, T), distance (n, T))."""
    # x and y kept apart: two (n, T, S) planes are much faster than einsum over a trailing 2.
    rel_x = points[:, :, None, 0] - starts[:, None, :, 0]
    rel_y = points[:, :, None, 1] - starts[:, None, :, 1]
    seg_x, seg_y = segments[:, None, :, 0], segments[:, None, :, 1]
    inverse = 1.0 / np.where(squared_lengths > 0.0, squared_lengths, 1.0)[:, None, :]
    fraction = np.clip((rel_x * seg_x + rel_y * seg_y) * inverse, 0.0, 1.0)
    rel_x -= fraction * seg_x
    rel_y -= fraction * seg_y
    squared = rel_x * rel_x + rel_y * rel_y
    best = squared.argmin(axis=2)
    pick = best[..., None]
    fraction = np.take_along_axis(fraction, pick, axis=2)[..., 0]
    arc = (np.take_along_axis(arc_at_start, best, axis=1)
           + fraction * np.take_along_axis(np.sqrt(squared_lengths), best, axis=1))
    return arc, np.sqrt(np.take_along_axis(squared, pick, axis=2)[..., 0])


def project_onto_route(points: np.ndarray, log_xy: np.ndarray,
                       log_valid: np.ndarray) -> RouteProjection:
    """Project (N, T, 2) points onto the polylines through each episode's valid logged points.

    log_xy: (N, T_log, 2), log_valid: (N, T_log) bool (>= 1 valid point per episode). The
    nearest point is searched over the whole polyline (shapely's `project`/`distance`), so a
    route that passes the same place twice maps to its first pass on a tie.
    """
    points = np.asarray(points, np.float64)
    vertices = _route_vertices(np.asarray(log_xy, np.float64), np.asarray(log_valid, bool))
    segments = np.diff(vertices, axis=1)
    squared_lengths = np.einsum('nsk,nsk->ns', segments, segments)
    lengths = np.sqrt(squared_lengths)
    arc_at_vertex = np.concatenate([np.zeros((len(vertices), 1)), np.cumsum(lengths, axis=1)],
                                   axis=1)
    episodes, steps = points.shape[:2]
    arc = np.empty((episodes, steps))
    distance = np.empty((episodes, steps))
    block = max(1, _PROJECTION_BLOCK_ELEMENTS // max(1, steps * segments.shape[1]))
    for start in range(0, episodes, block):
        rows = slice(start, start + block)
        arc[rows], distance[rows] = _nearest_on_segments(
            points[rows], vertices[rows, :-1], segments[rows], squared_lengths[rows],
            arc_at_vertex[rows, :-1])

    # Past the end, AlpaSim measures the offset perpendicular to the final heading; the final
    # heading is the last segment of positive length, since a logged ego that ends standing
    # still repeats its last position.
    length = arc_at_vertex[:, -1]
    last_moving = np.where(lengths > 0.0, np.arange(lengths.shape[1]), -1).max(axis=1)
    index = np.maximum(last_moving, 0)[:, None]
    heading = (np.take_along_axis(segments, index[..., None], axis=1)[:, 0]
               / np.maximum(np.take_along_axis(lengths, index, axis=1), 1e-12))
    from_end = points - vertices[:, -1:, :]
    perpendicular = np.abs(from_end[..., 0] * heading[:, None, 1]
                           - from_end[..., 1] * heading[:, None, 0])
    beyond_end = (last_moving[:, None] >= 0) & (arc >= length[:, None] - _END_TOLERANCE_M)
    lateral = np.where(beyond_end, perpendicular, distance)
    return RouteProjection(arc_m=arc, distance_m=distance, lateral_m=lateral, length_m=length)


def evaluate_scenes(batch: EpisodeBatch, config: MetricsConfig = MetricsConfig()) -> SceneResults:
    """Apply the warm-up, the cut and the failure rules to every episode (see module doc)."""
    route = project_onto_route(batch.ego_xy, batch.log_xy, batch.log_valid)
    step = np.arange(batch.num_steps)[None, :]
    in_window = batch.alive & (step >= batch.warmup_steps)
    ends_window = in_window & ((batch.collision != CollisionKind.NONE) | batch.offroad
                               | (route.distance_m >= config.corridor_m))
    last_alive = batch.alive.sum(axis=1) - 1
    cut_step = np.where(ends_window.any(axis=1), ends_window.argmax(axis=1), last_alive)
    kept = in_window & (step <= cut_step[:, None])

    collision_at_fault = (kept & np.isin(batch.collision, AT_FAULT_COLLISIONS)).any(axis=1)
    collision_rear = (kept & (batch.collision == CollisionKind.REAR)).any(axis=1)
    offroad = (kept & batch.offroad).any(axis=1)
    corridor_exit = (kept & (route.lateral_m >= config.corridor_m)).any(axis=1)
    failed = collision_at_fault | offroad | corridor_exit

    progress = np.take_along_axis(route.progress, cut_step[:, None], axis=1)[:, 0]
    progress_score = np.where(route.length_m < config.min_path_length_m, 1.0,
                              np.minimum(progress / config.progress_saturation, 1.0))
    step_length = np.linalg.norm(np.diff(batch.ego_xy, axis=1), axis=2)
    distance = (step_length * (kept[:, 1:] & kept[:, :-1])).sum(axis=1)
    return SceneResults(
        progress=progress, score=np.where(failed, 0.0, progress_score), failed=failed,
        collision_at_fault=collision_at_fault, collision_rear=collision_rear, offroad=offroad,
        corridor_exit=corridor_exit, infraction=collision_at_fault | offroad,
        distance_m=distance, log_length_m=route.length_m, cut_step=cut_step.astype(np.int64))


SCENE_COLUMNS = ('scene', 'score', 'outcome', 'cut_step', 'progress', 'distance_m',
                 'log_length_m', 'mean_speed_mps', 'log_mean_speed_mps')


def scene_rows(batch: EpisodeBatch, results: SceneResults, scene_ids: Sequence[str],
               dt: float = 0.1) -> list[dict]:
    """One row per episode (SCENE_COLUMNS), to find what fails where: the outcome is the event
    that failed the scene (at-fault collision, then off-road, then corridor exit; the window ends
    at the first) or 'slow' (no failure, progress short of the saturation) or 'ok'; the two mean
    speeds are the policy's and the log's over the same window [warmup_steps, cut_step], m/s."""
    if len(scene_ids) != batch.num_episodes:
        raise ValueError(f'scene_rows: {len(scene_ids)} scene ids for {batch.num_episodes} '
                         'episodes')
    rows = []
    for i, name in enumerate(scene_ids):
        lo, hi = batch.warmup_steps, int(results.cut_step[i])
        steps = max(hi - lo, 1) * dt
        log = batch.log_xy[i, lo:hi + 1][batch.log_valid[i, lo:hi + 1]]
        log_m = float(np.linalg.norm(np.diff(log, axis=0), axis=1).sum()) if len(log) > 1 else 0.0
        outcome = ('collision' if results.collision_at_fault[i] else
                   'off-road' if results.offroad[i] else
                   'corridor' if results.corridor_exit[i] else
                   'slow' if results.score[i] < 1.0 else 'ok')
        rows.append({'scene': name, 'score': float(results.score[i]), 'outcome': outcome,
                     'cut_step': hi, 'progress': float(results.progress[i]),
                     'distance_m': float(results.distance_m[i]),
                     'log_length_m': float(results.log_length_m[i]),
                     'mean_speed_mps': float(results.distance_m[i]) / steps,
                     'log_mean_speed_mps': log_m / steps})
    return rows


def write_scene_csv(path: str | os.PathLike, rows: Sequence[Mapping]) -> None:
    """The rows of `scene_rows` as CSV (atomic write; floats to 4 decimals)."""
    out = io.StringIO()
    writer = csv.DictWriter(out, SCENE_COLUMNS, lineterminator='\n')
    writer.writeheader()
    for row in rows:
        writer.writerow({k: f'{v:.4f}' if isinstance(v, float) else v for k, v in row.items()})
    write_text_atomic(path, out.getvalue())


def km_per_infraction(distance_m: np.ndarray, infraction: np.ndarray) -> float:
    """Total distance (km) per infraction event; inf with no events (the AlpaSim convention)."""
    events = int(np.count_nonzero(infraction))
    total_km = float(np.sum(distance_m)) / 1000.0
    return total_km / events if events else math.inf


def aggregate(results: SceneResults) -> dict[str, float]:
    """One seed's report over its N scenes. Rates and progress are fractions in [0, 1]."""
    return {
        'scene_score': float(results.score.mean()),
        'km_per_infraction': km_per_infraction(results.distance_m, results.infraction),
        'collision_at_fault_rate': float(results.collision_at_fault.mean()),
        'collision_rear_rate': float(results.collision_rear.mean()),
        'offroad_rate': float(results.offroad.mean()),
        'corridor_exit_rate': float(results.corridor_exit.mean()),
        'progress': float(results.progress.mean()),
        'distance_km': float(results.distance_m.sum()) / 1000.0,
        'infractions': int(np.count_nonzero(results.infraction)),
        'scenes': int(len(results.score)),
    }


def ade(pred_xy: np.ndarray, pred_times: np.ndarray, log_future_xy: np.ndarray,
        log_future_valid: np.ndarray, config: MetricsConfig = MetricsConfig()) -> np.ndarray:
    """Average displacement between each plan and the log over the first `ade_horizon_s`.

    pred_xy: (N, H, 2) planned waypoints; pred_times: (H,) their times after the plan's stamp, s.
    log_future_xy: (N, F, 2) the logged trajectory from the plan's stamp on: entry k is the log at
        k * dt_s after the stamp (k = 0 is the logged pose at planning time).
    log_future_valid: (N, F) bool.
    Frame: both in one frame and for one vehicle reference point. The students' plans are
    rear-axle waypoints in `base_link` at the plan's stamp (x forward, y left, WaypointPlan), so
    pass the logged rear-axle positions (`dynamics.centre_to_rear_axle`) expressed in that frame;
    any rigid transform applied to both gives the same value.
    The log is interpolated linearly at each waypoint time with t <= ade_horizon_s; waypoints
    whose two bracketing log samples are not both valid are left out.
    Returns (N,) float64, m; NaN for a plan with no comparable waypoint (average with nanmean).
    """
    pred_xy = np.asarray(pred_xy, np.float64)
    times = np.asarray(pred_times, np.float64)
    log_future_xy = np.asarray(log_future_xy, np.float64)
    log_future_valid = np.asarray(log_future_valid, bool)
    within = times <= config.ade_horizon_s + 1e-9
    times, pred_xy = times[within], pred_xy[:, within]
    position = times / config.dt_s
    # Waypoint times are multiples of dt up to round-off (3.0 / 0.1 = 29.999...96).
    nearest = np.rint(position)
    position = np.where(np.abs(position - nearest) < 1e-6, nearest, position)
    below = np.floor(position).astype(np.int64)
    weight = position - below
    above = np.where(weight > 0.0, below + 1, below)
    frames = log_future_xy.shape[1]
    inside = (below >= 0) & (above < frames)
    below_c, above_c = np.clip(below, 0, frames - 1), np.clip(above, 0, frames - 1)
    target = ((1.0 - weight)[None, :, None] * log_future_xy[:, below_c]
              + weight[None, :, None] * log_future_xy[:, above_c])
    valid = inside[None, :] & log_future_valid[:, below_c] & log_future_valid[:, above_c]
    error = np.linalg.norm(pred_xy - target, axis=2)
    count = valid.sum(axis=1)
    total = np.where(valid, error, 0.0).sum(axis=1)
    return np.where(count > 0, total / np.maximum(count, 1), np.nan)


def body_jerk(xy: np.ndarray, yaw: np.ndarray, valid: np.ndarray, dt: float,
              smoothing_steps: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Longitudinal and lateral jerk in the body frame from 10 Hz positions and headings.

    xy: (N, T, 2) m; yaw: (N, T) rad; valid: (N, T) bool. Scheme: the world-frame acceleration
    at step k is the central second difference (p[k+1] - 2 p[k] + p[k-1]) / dt^2, rotated into
    the body frame by yaw[k]; jerk at k + 1/2 is the forward difference of those body-frame
    components. Headings are only used to rotate, never differentiated, so heading noise in the
    logs (large at low speed) leaks into the result far less than a speed/yaw-rate scheme would
    let it; the body-frame derivative makes a steady turn jerk-free, as a passenger feels it.
    The scheme is exact for cubic motion (constant jerk). Samples need p[k-1..k+2] all valid.
    With smoothing_steps > 1 the positions first pass a cubic Savitzky-Golay filter of that
    window (cubics pass unchanged), and samples need their whole window valid.
    Returns lon, lat: (N, T - 3) float64, m/s^3, and their validity (N, T - 3) bool.
    """
    xy = np.asarray(xy, np.float64)
    yaw = np.asarray(yaw, np.float64)
    valid = np.asarray(valid, bool)
    if smoothing_steps > 1 and xy.shape[1] >= smoothing_steps:
        from scipy.ndimage import minimum_filter1d
        from scipy.signal import savgol_filter
        xy = savgol_filter(xy, smoothing_steps, 3, axis=1, mode='interp')
        valid = minimum_filter1d(valid.astype(np.uint8), smoothing_steps, axis=1,
                                 mode='constant', cval=1).astype(bool)
    accel = (xy[:, 2:] - 2.0 * xy[:, 1:-1] + xy[:, :-2]) / dt**2
    cos, sin = np.cos(yaw[:, 1:-1]), np.sin(yaw[:, 1:-1])
    accel_lon = cos * accel[..., 0] + sin * accel[..., 1]
    accel_lat = -sin * accel[..., 0] + cos * accel[..., 1]
    jerk_valid = valid[:, :-3] & valid[:, 1:-2] & valid[:, 2:-1] & valid[:, 3:]
    return np.diff(accel_lon, axis=1) / dt, np.diff(accel_lat, axis=1) / dt, jerk_valid


def jerk_wasserstein(policy_xy: np.ndarray, policy_yaw: np.ndarray, policy_valid: np.ndarray,
                     human_xy: np.ndarray, human_yaw: np.ndarray, human_valid: np.ndarray,
                     config: MetricsConfig = MetricsConfig()) -> dict[str, float]:
    """W1 distance (m/s^3) between the policy's and the human logs' absolute jerk distributions.

    policy_*: (N, T, 2) / (N, T) / (N, T) bool, the driven trajectories (typically alive and at
    or after the warm-up); human_*: (M, T_h, 2) / (M, T_h) / (M, T_h) bool, the logged ones.
    Jerk from `body_jerk`, pooled over all valid samples of all episodes, per axis.
    Returns {'jerk_w1_lon_mps3': ..., 'jerk_w1_lat_mps3': ...}.
    """
    policy = body_jerk(policy_xy, policy_yaw, policy_valid, config.dt_s,
                       config.jerk_smoothing_steps)
    human = body_jerk(human_xy, human_yaw, human_valid, config.dt_s, config.jerk_smoothing_steps)
    if not policy[2].any() or not human[2].any():
        raise ValueError('jerk needs four consecutive valid steps in both the policy and the '
                         'human trajectories')
    return {f'jerk_w1_{axis}_mps3': float(wasserstein_distance(
        np.abs(policy[i][policy[2]]), np.abs(human[i][human[2]])))
        for i, axis in enumerate(('lon', 'lat'))}


def latency_summary(latencies_s: Sequence[float]) -> dict[str, float]:
    """Median and 95th percentile (linear interpolation) of planning latencies given in s, as ms."""
    values = np.asarray(latencies_s, np.float64) * 1000.0
    if values.size == 0:
        raise ValueError('latency_summary needs at least one latency')
    return {'latency_median_ms': float(np.median(values)),
            'latency_p95_ms': float(np.percentile(values, 95.0))}


def aggregate_over_seeds(aggregates: Sequence[Mapping[str, float]]) -> dict[str, dict[str, float]]:
    """Mean and sample standard deviation (ddof=1, as AlpaSim's polars std) per metric.

    Every seed must report the same metrics. The std is NaN with a single seed, and for a metric
    that is infinite in some seed (km per infraction without events), whose mean is then inf.
    """
    if not aggregates:
        raise ValueError('aggregate_over_seeds needs at least one aggregate')
    keys = list(aggregates[0])
    for index, other in enumerate(aggregates[1:], start=1):
        if set(other) != set(keys):
            raise ValueError(f'seed {index} reports metrics {sorted(other)}, seed 0 {sorted(keys)}')
    summary = {}
    for key in keys:
        values = np.array([float(a[key]) for a in aggregates])
        finite = bool(np.all(np.isfinite(values)))
        summary[key] = {
            'mean': float(np.mean(values)),
            'std': float(np.std(values, ddof=1)) if finite and len(values) > 1 else math.nan}
    return summary


@dataclass(frozen=True)
class Column:
    """One column of the results table: aggregate key, header, display scale and decimals."""

    key: str
    header: str
    scale: float = 1.0
    digits: int = 2


# The paper's columns (Tables I and III) in its order and units; rates are shown in percent.
TABLE_COLUMNS = (
    Column('scene_score', 'Scene score (%) ↑', 100.0, 1),
    Column('km_per_infraction', 'km/infr. ↑', 1.0, 2),
    Column('collision_at_fault_rate', 'Coll. at-fault (%) ↓', 100.0, 1),
    Column('offroad_rate', 'Off-road (%) ↓', 100.0, 1),
    Column('corridor_exit_rate', 'Corridor (%) ↓', 100.0, 1),
    Column('progress', 'Progress (%) ↑', 100.0, 1),
    Column('ade_3s_m', 'ADE@3 s (m) ↓', 1.0, 2),
    Column('jerk_w1_lon_mps3', 'W_lon (m/s³) ↓', 1.0, 2),
    Column('jerk_w1_lat_mps3', 'W_lat (m/s³) ↓', 1.0, 2),
    Column('latency_median_ms', 'Latency (ms) ↓', 1.0, 0),
)


def _cell(stats: Mapping[str, float] | None, column: Column) -> str:
    if stats is None:
        return '–'
    mean, std = stats['mean'], stats.get('std')
    if math.isinf(mean):
        return 'inf' if mean > 0 else '-inf'
    text = f'{mean * column.scale:.{column.digits}f}'
    if std is None or not math.isfinite(std):
        return text
    return f'{text} ± {std * column.scale:.{column.digits}f}'


def markdown_table(rows: Mapping[str, Mapping[str, Mapping[str, float]]],
                   columns: Sequence[Column] | None = None, first: str = 'Method') -> str:
    """Markdown table, one row per method, cells "mean ± std" (from `aggregate_over_seeds`).

    rows: method name -> metric -> {'mean', 'std'}. columns: default the TABLE_COLUMNS that at
    least one method reports. A metric a method lacks shows as '–'; without a std (one seed)
    a cell shows the mean alone. first: the header of the row-name column.
    """
    if columns is None:
        columns = [c for c in TABLE_COLUMNS if any(c.key in metrics for metrics in rows.values())]
    lines = [f'| {first} | ' + ' | '.join(c.header for c in columns) + ' |',
             '|---|' + '---:|' * len(columns)]
    for method, metrics in rows.items():
        cells = [_cell(metrics.get(c.key), c) for c in columns]
        lines.append(f'| {method} | ' + ' | '.join(cells) + ' |')
    return '\n'.join(lines) + '\n'
