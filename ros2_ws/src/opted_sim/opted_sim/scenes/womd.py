"""Loader for real WOMD scenes in the JSON layouts of GPUDrive and Nocturne (gzipped or not).

Every layout of data/womd and data/womd-extra (see their READMEs) loads:
- GPUDrive old / intermediate / new, Nocturne, converted ScenarioNet: objects hold lists of
  {x, y[, z]} points; Nocturne columnar: `position` / `velocity` as {"x": [...], "y": [...]}.
- Heading units differ by layout (unwrapped degrees, radians, unwrapped radians) and no field
  says which: they are inferred per file from the logged velocities (whichever reading points
  the moving agents' boxes along their velocity; `_heading_in_degrees`), said at debug level.
- Invalid steps hold -10000; coordinates carry a large offset (shifted to a per-file origin).
- No SDC index in the older files: every vehicle valid over the whole log that moves at least
  `min_ego_travel_m` becomes its own ego-episode (said at debug level).
- Objects whose box is recorded as 0 x 0 m (Nocturne files, where the first state was invalid)
  get their type's typical box (`WomdConfig.default_box_m`), said at debug level.
- No lane connectivity: inferred from geometry (`lane_graph.py`).
"""
from __future__ import annotations

import gzip
import json
import logging
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from opted_sim.scenes.lane_graph import LaneGraphConfig, infer_lane_graph
from opted_sim.scenes.model import (
    AgentLogs, AgentType, LightState, LineColour, LineStyle, NoEgoError, RoadGraph, RoadType,
    Scene, SceneFormatError, TrafficLights,
)

FILL = -10000.0
LOG = logging.getLogger('opted.scenes')
_ROAD_TYPES = {'lane': RoadType.LANE, 'road_edge': RoadType.ROAD_EDGE,
               'road_line': RoadType.ROAD_LINE, 'crosswalk': RoadType.CROSSWALK,
               'speed_bump': RoadType.SPEED_BUMP, 'stop_sign': RoadType.STOP_SIGN,
               'driveway': RoadType.DRIVEWAY}
# GPUDrive's `map_element_id` of road lines is WOMD's RoadLine type + 5 (newer files only).
_LINE_KINDS = {6: (LineStyle.BROKEN, LineColour.WHITE), 7: (LineStyle.SOLID, LineColour.WHITE),
               8: (LineStyle.DOUBLE_SOLID, LineColour.WHITE),
               9: (LineStyle.BROKEN, LineColour.YELLOW), 10: (LineStyle.BROKEN, LineColour.YELLOW),
               11: (LineStyle.SOLID, LineColour.YELLOW),
               12: (LineStyle.DOUBLE_SOLID, LineColour.YELLOW),
               13: (LineStyle.SOLID, LineColour.YELLOW)}    # passing double yellow
_AGENT_TYPES = {'vehicle': AgentType.VEHICLE, 'pedestrian': AgentType.PEDESTRIAN,
                'cyclist': AgentType.CYCLIST}


@dataclass(frozen=True)
class WomdConfig:
    min_ego_travel_m: float = field(default=5.0, metadata={
        'doc': 'm, an ego candidate (files without SDC) must move at least this far'})
    default_box_m: tuple = field(default=((4.5, 2.0), (0.8, 0.8), (1.8, 0.8)), metadata={
        'doc': 'm, (length, width) of a vehicle, pedestrian and cyclist whose file records a '
               '0 x 0 box'})
    lane_graph: LaneGraphConfig = LaneGraphConfig()


def _light_state(name: str) -> LightState:
    if name.endswith('stop'):
        return LightState.STOP
    if name.endswith('caution'):
        return LightState.CAUTION
    if name.endswith('go'):
        return LightState.GO
    return LightState.UNKNOWN


class _Reader:
    """Field access that names the file, the element and the field on every failure."""

    def __init__(self, path: str):
        self.path = path

    def fail(self, where: str, message: str):
        raise SceneFormatError(f'{self.path}: {where}: {message}')

    def get(self, obj, key: str, where: str, kind=None):
        if not isinstance(obj, dict) or key not in obj:
            self.fail(where, f"missing field '{key}'")
        value = obj[key]
        if kind is not None and not isinstance(value, kind):
            self.fail(where, f"field '{key}' has type {type(value).__name__}, expected "
                             f"{getattr(kind, '__name__', kind)}")
        return value

    def points(self, seq, where: str, key: str, steps: int | None = None) -> np.ndarray:
        if isinstance(seq, dict) and steps is not None:     # Nocturne's columnar layout
            columns = [self.numbers(seq.get(axis), where, f'{key}.{axis}', steps)
                       for axis in ('x', 'y')]
            return np.stack(columns, axis=1)
        if not isinstance(seq, list) or (steps is not None and len(seq) != steps):
            got = len(seq) if isinstance(seq, list) else type(seq).__name__
            self.fail(where, f"field '{key}' has {got} entries, expected {steps}")
        try:
            return np.array([[p['x'], p['y']] for p in seq], np.float64).reshape(-1, 2)
        except (TypeError, KeyError, ValueError):
            self.fail(where, f"field '{key}' must be a list of {{x, y}} points")

    def numbers(self, seq, where: str, key: str, steps: int) -> np.ndarray:
        if not isinstance(seq, list) or len(seq) != steps:
            got = len(seq) if isinstance(seq, list) else type(seq).__name__
            self.fail(where, f"field '{key}' has {got} entries, expected {steps}")
        try:
            return np.array(seq, np.float64)
        except (TypeError, ValueError):
            self.fail(where, f"field '{key}' must be a list of numbers")


def load_womd_file(path: str | os.PathLike, config: WomdConfig = WomdConfig()) -> list[Scene]:
    """Parse one GPUDrive JSON(.gz) file into its ego-episodes (one Scene per eligible ego)."""
    path = str(path)
    reader = _Reader(path)
    try:
        opener = gzip.open if path.endswith('.gz') else open
        with opener(path, 'rt') as f:
            raw = json.load(f)
    except (OSError, EOFError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise SceneFormatError(f'{path}: not a readable (gzipped) JSON scene: {exc}') from exc
    objects = reader.get(raw, 'objects', 'top level', list)
    roads = reader.get(raw, 'roads', 'top level', list)
    if not objects:
        reader.fail('top level', "field 'objects' is empty")
    metadata = raw.get('metadata')
    steps = len(reader.get(objects[0], 'valid', 'objects[0]', list))
    name = Path(path).name.split('.json')[0]

    count = len(objects)
    xy = np.zeros((count, steps, 2))
    yaw = np.zeros((count, steps))
    vel = np.zeros((count, steps, 2))
    valid = np.zeros((count, steps), bool)
    size = np.zeros((count, 3))
    types = np.zeros(count, np.int8)
    ids = np.arange(count, dtype=np.int64)
    boxed: list[int] = []
    for i, obj in enumerate(objects):
        where = f'objects[{i}]'
        v = reader.get(obj, 'valid', where, list)
        if len(v) != steps:
            reader.fail(where, f"field 'valid' has {len(v)} entries, expected {steps}")
        valid[i] = np.array(v, bool)
        xy[i] = reader.points(reader.get(obj, 'position', where), where, 'position', steps)
        vel[i] = reader.points(reader.get(obj, 'velocity', where), where, 'velocity', steps)
        yaw[i] = reader.numbers(reader.get(obj, 'heading', where), where, 'heading', steps)
        types[i] = _AGENT_TYPES.get(reader.get(obj, 'type', where, str), AgentType.UNKNOWN)
        for k, key in enumerate(('length', 'width')):
            value = reader.get(obj, key, where, (int, float))
            if not np.isfinite(value) or value < 0:
                reader.fail(where, f"field '{key}' must be positive, got {value}")
            size[i, k] = value
        if size[i, 0] == 0 and size[i, 1] == 0:
            boxed.append(i)
            size[i, :2] = config.default_box_m[max(int(types[i]), 1) - 1]
        elif size[i, 0] <= 0 or size[i, 1] <= 0:
            reader.fail(where, f"fields 'length', 'width' must be positive, got "
                               f"{size[i, 0]} x {size[i, 1]}")
        size[i, 2] = float(obj.get('height', 0.0) or 0.0)
        if 'id' in obj:
            ids[i] = int(obj['id'])
        # The exact -10000 fill marks invalid steps even where `valid` claims otherwise (real
        # coordinates can lie below -10000, so only equality identifies the fill).
        filled = np.any(xy[i] == FILL, axis=1)
        valid[i] &= ~filled
        bad = valid[i] & ~(np.isfinite(xy[i]).all(1) & np.isfinite(yaw[i]))
        if bad.any():
            reader.fail(where, f"field 'position' or 'heading' is not finite at step "
                               f"{int(np.argmax(bad))}")
    in_degrees, why = _heading_in_degrees(yaw, vel, valid, isinstance(metadata, dict))
    LOG.debug('%s: heading in %s (inferred: %s)', path, 'degrees' if in_degrees else 'radians',
              why)
    if boxed:
        LOG.debug('%s: %d objects record a 0 x 0 box (objects %s); given their type\'s typical '
                  'box', path, len(boxed), ', '.join(map(str, boxed[:8])) +
                  (', ...' if len(boxed) > 8 else ''))
    if in_degrees:
        yaw = np.deg2rad(yaw)
    yaw = np.pi - np.mod(np.pi - yaw, 2.0 * np.pi)
    if not valid.any():
        reader.fail('objects', 'no object has a valid step')
    origin = np.round(xy[valid].mean(axis=0))
    xy = np.where(valid[..., None], xy - origin, 0.0)
    vel = np.where(valid[..., None], vel, 0.0)
    yaw = np.where(valid, yaw, 0.0)

    polylines, road_types, road_ids, styles, colours = [], [], [], [], []
    for r, road in enumerate(roads):
        where = f'roads[{r}]'
        kind = reader.get(road, 'type', where, str)
        if kind not in _ROAD_TYPES:
            reader.fail(where, f"field 'type' has unknown value '{kind}'")
        pts = reader.points(reader.get(road, 'geometry', where), where, 'geometry')
        if len(pts) == 0:
            reader.fail(where, "field 'geometry' is empty")
        if not np.isfinite(pts).all() or (pts == FILL).any():
            reader.fail(where, "field 'geometry' holds a non-finite or fill value")
        polylines.append(pts - origin)
        road_types.append(_ROAD_TYPES[kind])
        road_ids.append(int(road.get('id', r)))
        style, colour = (_LINE_KINDS.get(road.get('map_element_id'), (0, 0))
                         if kind == 'road_line' else (0, 0))
        styles.append(style)
        colours.append(colour)
    lane_idx = [r for r, t in enumerate(road_types) if t == RoadType.LANE]
    succ_l, left_l, right_l = infer_lane_graph([polylines[r] for r in lane_idx], config.lane_graph)
    successors = [[] for _ in polylines]
    left = np.full(len(polylines), -1, np.int64)
    right = np.full(len(polylines), -1, np.int64)
    for k, r in enumerate(lane_idx):
        successors[r] = [lane_idx[j] for j in succ_l[k]]
        left[r] = lane_idx[left_l[k]] if left_l[k] >= 0 else -1
        right[r] = lane_idx[right_l[k]] if right_l[k] >= 0 else -1
    graph = RoadGraph.from_polylines(polylines, road_types, line_style=styles,
                                     line_colour=colours, source_ids=road_ids,
                                     successors=successors, left_neighbour=left,
                                     right_neighbour=right)
    lights = _traffic_lights(reader, raw.get('tl_states') or {}, road_ids, road_types, polylines,
                             steps, origin)
    agents = AgentLogs(xy=xy.astype(np.float32), yaw=yaw.astype(np.float32),
                       velocity=vel.astype(np.float32), valid=valid,
                       length=size[:, 0].astype(np.float32), width=size[:, 1].astype(np.float32),
                       height=size[:, 2].astype(np.float32), types=types, ids=ids)
    base = Scene(scene_id=name, source='womd', origin=origin, roads=graph, agents=agents,
                 lights=lights, ego_index=0)
    egos = _ego_candidates(metadata, agents, config, path)
    if not egos:
        raise NoEgoError(f'{path}: objects: no usable ego: no SDC index and no vehicle valid at '
                         f'every step that moves at least {config.min_ego_travel_m} m')
    scenes = [base.with_ego(e, f'{name}#{ids[e]}') for e in egos]
    for scene in scenes:
        scene.validate(path)
    return scenes


def _heading_in_degrees(heading: np.ndarray, velocity: np.ndarray, valid: np.ndarray,
                        has_metadata: bool) -> tuple[bool, str]:
    """Whether a file's headings are degrees, and why: the reading under which the boxes of agents
    moving faster than 2 m/s point along their velocity (median angular error) wins. A file with
    no such agent falls back on its layout (GPUDrive's newer files, with `metadata`, are radians;
    the older ones degrees) unless a value beyond 2 pi proves degrees."""
    speed = np.linalg.norm(velocity, axis=-1)
    moving = valid & (speed > 2.0)
    if moving.sum() >= 5:
        course = np.arctan2(velocity[..., 1], velocity[..., 0])[moving]
        raw = heading[moving]
        errors = {}
        for degrees, value in ((False, raw), (True, np.deg2rad(raw))):
            errors[degrees] = float(np.median(np.abs(np.angle(np.exp(1j * (value - course))))))
        degrees = errors[True] < errors[False]
        return degrees, (f'median heading-to-velocity error {errors[degrees]:.3f} rad, '
                         f'{errors[not degrees]:.3f} rad read as '
                         f"{'radians' if degrees else 'degrees'}")
    if np.abs(heading[valid]).max(initial=0.0) > 2 * np.pi + 0.1:
        return True, 'values beyond 2 pi'
    return not has_metadata, 'too few moving agents; by layout (metadata: radians)'


def _ego_candidates(metadata, agents: AgentLogs, config: WomdConfig, path: str = ''
                    ) -> list[int]:
    if isinstance(metadata, dict) and isinstance(metadata.get('sdc_track_index'), int):
        sdc = metadata['sdc_track_index']
        if 0 <= sdc < agents.num_agents:
            return [sdc]
    full = agents.valid.all(axis=1) & (agents.types == AgentType.VEHICLE)
    travel = np.linalg.norm(agents.xy[:, -1] - agents.xy[:, 0], axis=1)
    egos = [int(i) for i in np.nonzero(full & (travel >= config.min_ego_travel_m))[0]]
    LOG.debug('%s: no SDC index: %d ego-episodes, the vehicles valid at every step that move '
              'at least %.1f m', path, len(egos), config.min_ego_travel_m)
    return egos


def _traffic_lights(reader: _Reader, tl_states: dict, road_ids, road_types, polylines,
                    steps: int, origin: np.ndarray) -> TrafficLights:
    """WOMD signals control the lane that starts at their stop line (the signal's x, y is that
    lane's first point), so that is the stop point."""
    by_id = {rid: r for r, (rid, t) in enumerate(zip(road_ids, road_types)) if t == RoadType.LANE}
    lanes, states, stops = [], [], []
    for key, entry in tl_states.items():
        where = f'tl_states[{key}]'
        lane = by_id.get(int(key))
        if lane is None:
            continue  # a signal on a lane the map does not contain cannot affect anyone
        names = reader.get(entry, 'state', where, list)
        times = entry.get('time_index', list(range(len(names))))
        row = np.zeros(steps, np.int8)
        for t, s in zip(times, names):
            if 0 <= int(t) < steps:
                row[int(t)] = _light_state(str(s))
        lanes.append(lane)
        states.append(row)
        xs, ys = entry.get('x'), entry.get('y')
        if isinstance(xs, list) and isinstance(ys, list) and xs and ys:
            stops.append(np.array([xs[0], ys[0]], np.float64) - origin)
        else:
            stops.append(polylines[lane][0])
    if not lanes:
        return TrafficLights.none(steps)
    return TrafficLights(np.array(lanes, np.int64), np.stack(states),
                         np.array(stops, np.float32))


def load_womd_dir(folder: str | os.PathLike, config: WomdConfig = WomdConfig(),
                  names: list[str] | None = None) -> list[Scene]:
    """Load every `*.json.gz` (or the given file names) of a folder, sorted by name; a file in
    which no agent can be the ego adds no episode (said at debug level)."""
    folder = Path(folder)
    files = sorted(folder.glob('*.json.gz')) if names is None else [folder / n for n in names]
    if not files:
        raise SceneFormatError(f'{folder}: no *.json.gz scene files')
    scenes = []
    for f in files:
        try:
            scenes += load_womd_file(f, config)
        except NoEgoError as error:
            LOG.debug('%s', error)
    return scenes
