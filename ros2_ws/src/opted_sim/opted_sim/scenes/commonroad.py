"""Loader for CommonRoad XML scenarios (recorded traffic such as NGSIM) into the scene model.

Read through commonroad-io's XML reader (`XMLFileReader`, which reads 2018b and 2020a); plain or
gzipped files. Before the reader sees the document it is checked here, so that a malformed file
is refused naming the file, the element and the field (the reader itself fails with bare
exceptions or fills missing fields silently), and adapted:
- 2017a / 2018a: no `initialState` (the first trajectory state is the initial one) and
  `time/exact` in seconds: converted in memory to the 2018b layout;
- a lanelet whose bounds have different point counts: both bounds are resampled at the union of
  their normalised arc lengths (the polygon is unchanged), so the centre line is their mean;
- planning problems are removed: their ego has no trajectory and is not one of the obstacles.

Mapping:
- drivable lanelets (not sidewalk, crosswalk, bicycle lane, border or restricted area, and open to
  vehicles) -> RoadType.LANE centre lines (mean of the bounds), successors from `successor`,
  left / right neighbours from the same-direction `adjacentLeft` / `adjacentRight`; crosswalk
  lanelets -> CROSSWALK polygons;
- a bound between two adjacent drivable lanelets -> one ROAD_LINE (dashed -> BROKEN, solid ->
  SOLID, solid_solid -> DOUBLE_SOLID, else UNKNOWN);
- road edges (kerbs): the boundary of the union of the drivable lanelets' polygons (gaps
  narrower than 2 x `edge_close_m` closed; exterior and interior rings, holes smaller than
  `min_hole_area_m2` dropped as slivers), grown by `kerb_offset_m` (lanelet bounds are lane
  markings; the gutter or shoulder beyond the outermost one is not mapped), without the stretches
  across the start of lanelets that have no predecessor and the end of those that have no
  successor: there the map stops, the road does not (recorded vehicles drive on past it);
- stop signs (the STOP / STOP_4_WAY sign of any country) -> STOP_SIGN points;
- traffic lights -> TrafficLights rows of the lanelets that reference them, waiting at the
  lanelet's stop line (its end where none); a lanelet referencing several directional lights
  (left arrow, straight-right, ...) takes the light of the direction of its successor
  (`_lanelet_direction`), the most specific light that is not inactive at each step;
- dynamic obstacles -> agents (car, truck, bus, motorcycle, taxi, priorityVehicle, parkedVehicle
  -> VEHICLE, bicycle -> CYCLIST, pedestrian -> PEDESTRIAN, else UNKNOWN), box centre from the
  state position (minus the shape's originXShift along the heading), velocity = scalar speed
  along the heading (or (vx, vy) where a state records velocityY); static obstacles -> agents
  valid at every step with zero velocity.

Lane width: the scene model has none, and the simulator's 'lanes' off-road rule takes one half
width for every lane (`SimConfig.lane_half_width_m`, 1.75 m); NGSIM's lanelets are 3.2-3.9 m wide
on US-101, 2.9-5.4 m at Lankershim and 2.5-4.3 m at Peachtree (5th-95th percentiles; medians 3.5,
3.2, 3.0 m). Under that rule every lane counts as 3.5 m wide; wherever it does not contain the
ego, off-road is decided by the road edges, which follow the lanelets' own outline (plus
`kerb_offset_m`), so no lanelet width is lost.

Trajectories are loaded as recorded (`smooth_window_steps` 0). NGSIM's tracks are noisy: the
acceleration their positions imply exceeds 4 m/s^2 on 8 % (US-101, Lankershim) to 19 %
(Peachtree) of the steps, and some steps jump sideways by 5-20 cm against the recorded heading.
Replaying the recorded poses is unaffected, but the inverse-dynamics log policy
(`dynamics.inverse_actions`) answers with saturated accelerations and steering swings: where it
fails and the log replay does not, its box is mostly 10-40 degrees off the logged heading, into
neighbours and over kerbs. A Savitzky-Golay window (`smooth_window_steps`, e.g. 9) removes part
of that, at the price of positions no longer equal to the file's.

One Scene per ego-episode: every vehicle whose longest contiguous run of states spans at least
`min_ego_duration_s` and whose box centre ends at least `min_ego_travel_m` from where it started;
the episode is cropped in time to that run (its first step is the ego's first state); every
obstacle of the file is an agent of every episode, valid where it has a state in the window.

The document checks and conversion are in commonroad_document.py, the roads and traffic lights
in commonroad_roads.py; this module holds the settings, the agents and the loader.
"""
from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from opted_sim.scenes.commonroad_document import SIM_DT, _checked_document, _open
from opted_sim.scenes.commonroad_roads import _light_rows, _roads, _value
from opted_sim.scenes.model import (
    AgentLogs, AgentType, NoEgoError, Scene, SceneFormatError, TrafficLights,
)

__all__ = ['LOG', 'SIM_DT', 'CommonRoadConfig', 'load_commonroad_file', 'scene_name']

LOG = logging.getLogger('opted.scenes')
_VEHICLES = {'car', 'truck', 'bus', 'motorcycle', 'priorityVehicle', 'taxi', 'parkedVehicle'}
_AGENT_TYPES = {'bicycle': AgentType.CYCLIST, 'pedestrian': AgentType.PEDESTRIAN,
                **{name: AgentType.VEHICLE for name in _VEHICLES}}


@dataclass(frozen=True)
class CommonRoadConfig:
    min_ego_duration_s: float = field(default=3.0, metadata={
        'doc': 's, an ego candidate must have contiguous states spanning at least this long'})
    min_ego_travel_m: float = field(default=5.0, metadata={
        'doc': 'm, an ego candidate must end at least this far (straight line) from its start'})
    edge_close_m: float = field(default=0.25, metadata={
        'doc': 'm, gaps narrower than twice this between drivable lanelets are closed before the '
               'road edge is traced (bounds of neighbouring lanelets rarely meet exactly)'})
    kerb_offset_m: float = field(default=0.5, metadata={
        'doc': 'm, the road edge (kerb) is traced this far outside the drivable lanelets: '
               'lanelet bounds are lane markings, and the gutter or shoulder beyond the outer '
               'marking is not mapped'})
    open_end_tolerance_m: float = field(default=0.15, metadata={
        'doc': 'm, a stretch of the drivable surface boundary this close to the start (end) of '
               'a lanelet without predecessor (successor) is where the map stops, not a kerb: '
               'no road edge there'})
    min_hole_area_m2: float = field(default=2.0, metadata={
        'doc': 'm^2, holes in the drivable surface smaller than this are slivers between '
               'lanelets, not islands: no road edge'})
    smooth_window_steps: int = field(default=0, metadata={
        'doc': 'steps; 0: every obstacle state as recorded. An odd window >= 5: a quadratic '
               'Savitzky-Golay filter over each obstacle track (box centre, unwrapped heading, '
               'velocity) before the episodes are cut, against the tracking noise of NGSIM '
               '(see the module doc)'})
    turn_angle_rad: float = field(default=0.5, metadata={
        'doc': 'rad, heading change over a successor lanelet that makes it a left / right turn '
               '(for lights that control one direction; where the intersection does not say)'})

    def __post_init__(self):
        w = self.smooth_window_steps
        if w != 0 and (int(w) != w or w < 5 or w % 2 == 0):
            raise ValueError(f'CommonRoadConfig.smooth_window_steps must be 0 or an odd number '
                             f'>= 5, got {w}')
        for name in ('min_ego_duration_s', 'min_ego_travel_m', 'edge_close_m', 'kerb_offset_m',
                     'open_end_tolerance_m', 'min_hole_area_m2'):
            if not getattr(self, name) >= 0.0:
                raise ValueError(f'CommonRoadConfig.{name} must be >= 0, got '
                                 f'{getattr(self, name)}')


# --------------------------------------------------------------------------------------------
# Agents


def _shape_box(path: str, where: str, shape) -> tuple[float, float, float, float]:
    """(length, width, x offset of the box centre from the reference point, 0) of a shape."""
    name = type(shape).__name__
    if hasattr(shape, 'length') and hasattr(shape, 'width'):
        return (float(shape.length), float(shape.width),
                -float(getattr(shape, 'origin_x_shift', 0.0) or 0.0), 0.0)
    if hasattr(shape, 'radius'):
        return 2.0 * float(shape.radius), 2.0 * float(shape.radius), 0.0, 0.0
    vertices = getattr(shape, 'vertices', None)
    if vertices is not None:
        v = np.asarray(vertices, np.float64)
        lo, hi = v.min(0), v.max(0)
        return (float(hi[0] - lo[0]), float(hi[1] - lo[1]), float(0.5 * (lo[0] + hi[0])),
                float(0.5 * (lo[1] + hi[1])))
    raise SceneFormatError(f'{path}: {where}: shape {name} is not supported')


def _agents(path: str, scenario):
    """Arrays of every obstacle on the scenario's time grid, in source coordinates."""
    dynamic = list(scenario.dynamic_obstacles)
    static = list(scenario.static_obstacles)
    if not dynamic:
        raise NoEgoError(f'{path}: dynamicObstacle: the scenario has no dynamic obstacle '
                         '(no recorded vehicle can be the ego)')
    tracks = []
    for ob in dynamic:
        states = [ob.initial_state]
        if ob.prediction is not None and getattr(ob.prediction, 'trajectory', None) is not None:
            states += list(ob.prediction.trajectory.state_list)
        tracks.append(states)
    t_lo = min(int(s[0].time_step) for s in tracks)
    t_hi = max(int(s[-1].time_step) for s in tracks)
    steps = t_hi - t_lo + 1
    count = len(dynamic) + len(static)
    xy = np.zeros((count, steps, 2))
    yaw = np.zeros((count, steps))
    vel = np.zeros((count, steps, 2))
    valid = np.zeros((count, steps), bool)
    size = np.zeros((count, 2))
    types = np.zeros(count, np.int8)
    ids = np.zeros(count, np.int64)
    moving = np.zeros(count, bool)
    for i, ob in enumerate(dynamic + static):
        where = f'obstacle {ob.obstacle_id}'
        ids[i] = ob.obstacle_id
        types[i] = _AGENT_TYPES.get(_value(ob.obstacle_type), AgentType.UNKNOWN)
        length, width, dx, dy = _shape_box(path, where, ob.obstacle_shape)
        size[i] = length, width
        if i >= len(dynamic):
            st = ob.initial_state
            heading = float(st.orientation)
            c, s = math.cos(heading), math.sin(heading)
            centre = np.asarray(st.position, np.float64)[:2] + [c * dx - s * dy, s * dx + c * dy]
            xy[i], yaw[i], valid[i] = centre, heading, True
            continue
        moving[i] = True
        states = tracks[i]
        k = np.array([int(st.time_step) - t_lo for st in states])
        pos = np.array([np.asarray(st.position, np.float64)[:2] for st in states])
        heading = np.array([float(st.orientation) for st in states])
        speed = np.array([np.nan if getattr(st, 'velocity', None) is None else float(st.velocity)
                          for st in states])
        lateral = np.array([float(st.velocity_y) if 'velocity_y' in st.attributes
                            and st.velocity_y is not None else np.nan for st in states])
        c, s = np.cos(heading), np.sin(heading)
        xy[i, k] = pos + np.stack([c * dx - s * dy, s * dx + c * dy], 1)
        yaw[i, k] = heading
        # CommonRoad's velocity is the speed along the heading; a point-mass state (velocityY)
        # records both components in the scenario frame.
        v = np.where(np.isnan(lateral)[:, None], np.stack([speed * c, speed * s], 1),
                     np.stack([speed, lateral], 1))
        if np.isnan(v).any():        # no velocity recorded: from the positions
            grad = (np.gradient(xy[i, k], axis=0) / SIM_DT if len(k) > 1
                    else np.zeros((1, 2)))
            v = np.where(np.isnan(v), grad, v)
        vel[i, k] = v
        valid[i, k] = True
    return xy, yaw, vel, valid, size, types, ids, moving, t_lo


def _smooth_tracks(xy, yaw, vel, valid, moving, window: int):
    """Savitzky-Golay (quadratic) filter over every contiguous run of each moving track, in
    place; runs shorter than the window stay as recorded."""
    from scipy.signal import savgol_filter
    for i in np.nonzero(moving)[0]:
        edges = np.diff(np.r_[0, valid[i].astype(np.int8), 0])
        for lo, hi in zip(np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0]):
            if hi - lo < window:
                continue
            run = slice(lo, hi)
            xy[i, run] = savgol_filter(xy[i, run], window, 2, axis=0)
            vel[i, run] = savgol_filter(vel[i, run], window, 2, axis=0)
            yaw[i, run] = savgol_filter(np.unwrap(yaw[i, run]), window, 2)


def _longest_run(valid_row: np.ndarray) -> tuple[int, int]:
    """(first, last) step of the longest run of True (first of the longest on ties)."""
    padded = np.r_[False, valid_row, False].astype(np.int8)
    edges = np.diff(padded)
    starts, ends = np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0] - 1
    k = int(np.argmax(ends - starts))
    return int(starts[k]), int(ends[k])


def _source_name(root, benchmark_id: str) -> str:
    if (benchmark_id.startswith(('USA_', 'NGSIM')) or 'NGSIM' in benchmark_id
            or 'NGSIM' in (root.get('source') or '')):
        return 'ngsim'
    return 'commonroad'


def scene_name(path: str | os.PathLike) -> str:
    """The file stem of a CommonRoad file: its name without .xml / .xml.gz."""
    name = Path(path).name
    for suffix in ('.gz', '.xml'):
        if name.lower().endswith(suffix):
            name = name[:-len(suffix)]
    return name


def load_commonroad_file(path: str | os.PathLike,
                         config: CommonRoadConfig = CommonRoadConfig()) -> list[Scene]:
    """Parse one CommonRoad XML(.gz) file into its ego-episodes (one Scene per suitable ego)."""
    path = str(path)
    root, version, dt = _checked_document(path)
    benchmark_id = root.get('benchmarkID')
    source = _source_name(root, benchmark_id)
    scenario = _open(path, root)
    xy, yaw, vel, valid, size, types, ids, moving, t_lo = _agents(path, scenario)
    if config.smooth_window_steps:
        _smooth_tracks(xy, yaw, vel, valid, moving, int(config.smooth_window_steps))
    origin = np.round(xy[valid].mean(axis=0))
    yaw = np.pi - np.mod(np.pi - yaw, 2.0 * np.pi)
    xy = np.where(valid[..., None], xy - origin, 0.0)
    vel = np.where(valid[..., None], vel, 0.0)
    yaw = np.where(valid, yaw, 0.0)
    network = scenario.lanelet_network
    graph, lane_index, polylines = _roads(network, origin, config)
    steps = xy.shape[1]
    light_lanes, light_rows, light_stops = _light_rows(
        network, lane_index, polylines, t_lo + np.arange(steps), origin, config)

    name = scene_name(path)
    scenes = []
    min_steps = config.min_ego_duration_s / dt - 1e-6
    for e in np.nonzero(moving & (types == AgentType.VEHICLE))[0]:
        first, last = _longest_run(valid[e])
        if last - first < min_steps:
            continue
        if np.linalg.norm(xy[e, last] - xy[e, first]) < config.min_ego_travel_m:
            continue
        window = slice(first, last + 1)
        agents = AgentLogs(
            xy=xy[:, window].astype(np.float32), yaw=yaw[:, window].astype(np.float32),
            velocity=vel[:, window].astype(np.float32), valid=valid[:, window].copy(),
            length=size[:, 0].astype(np.float32), width=size[:, 1].astype(np.float32),
            height=np.zeros(len(ids), np.float32), types=types.copy(), ids=ids.copy())
        if light_lanes:
            lights = TrafficLights(np.array(light_lanes, np.int64),
                                   np.stack(light_rows)[:, window].copy(),
                                   np.array(light_stops, np.float32).reshape(-1, 2))
        else:
            lights = TrafficLights.none(last + 1 - first)
        scene = Scene(scene_id=f'{name}#{ids[e]}', source=source, origin=origin.copy(),
                      roads=graph, agents=agents, lights=lights,
                      ego_index=int(e), dt=dt)
        scenes.append(scene.validate(path))
    if not scenes:
        raise NoEgoError(
            f'{path}: dynamicObstacle: no suitable ego: no vehicle has contiguous states '
            f'spanning at least {config.min_ego_duration_s} s and ends at least '
            f'{config.min_ego_travel_m} m from where it started')
    LOG.debug('%s: CommonRoad %s, %d lanelets, %d obstacles, %d ego-episodes', path, version,
              len(network.lanelets), len(ids), len(scenes))
    return scenes
