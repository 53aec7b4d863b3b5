"""Loader for real WOMD scenes in GPUDrive's JSON format (gzipped), into the scene model.

Format quirks handled (see shared/data/README.md): headings in unwrapped degrees in the older files
(those without `metadata`), radians in the newer; invalid steps filled with -10000; coordinates with
a large offset (shifted to a per-file origin); no SDC index in the older files (every vehicle valid
over the whole log that moves at least `min_ego_travel_m` becomes its own ego-episode); no lane
connectivity (inferred from geometry, `lane_graph.py`).
"""
from __future__ import annotations

import gzip
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from opted_sim.scenes.lane_graph import LaneGraphConfig, infer_lane_graph
from opted_sim.scenes.model import (
    AgentLogs, AgentType, LightState, LineColour, LineStyle, RoadGraph, RoadType, Scene,
    SceneFormatError, TrafficLights,
)

FILL = -10000.0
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
    in_degrees = not isinstance(metadata, dict)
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
    for i, obj in enumerate(objects):
        where = f'objects[{i}]'
        v = reader.get(obj, 'valid', where, list)
        if len(v) != steps:
            reader.fail(where, f"field 'valid' has {len(v)} entries, expected {steps}")
        valid[i] = np.array(v, bool)
        xy[i] = reader.points(reader.get(obj, 'position', where), where, 'position', steps)
        vel[i] = reader.points(reader.get(obj, 'velocity', where), where, 'velocity', steps)
        yaw[i] = reader.numbers(reader.get(obj, 'heading', where), where, 'heading', steps)
        for k, key in enumerate(('length', 'width')):
            value = reader.get(obj, key, where, (int, float))
            if not np.isfinite(value) or value <= 0:
                reader.fail(where, f"field '{key}' must be positive, got {value}")
            size[i, k] = value
        size[i, 2] = float(obj.get('height', 0.0) or 0.0)
        types[i] = _AGENT_TYPES.get(reader.get(obj, 'type', where, str), AgentType.UNKNOWN)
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
    scenes = [base.with_ego(e, f'{name}#{ids[e]}') for e in _ego_candidates(metadata, agents, config)]
    for scene in scenes:
        scene.validate(path)
    return scenes


def _ego_candidates(metadata, agents: AgentLogs, config: WomdConfig) -> list[int]:
    if isinstance(metadata, dict) and isinstance(metadata.get('sdc_track_index'), int):
        sdc = metadata['sdc_track_index']
        if 0 <= sdc < agents.num_agents:
            return [sdc]
    full = agents.valid.all(axis=1) & (agents.types == AgentType.VEHICLE)
    travel = np.linalg.norm(agents.xy[:, -1] - agents.xy[:, 0], axis=1)
    return [int(i) for i in np.nonzero(full & (travel >= config.min_ego_travel_m))[0]]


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
    """Load every `*.json.gz` (or the given file names) of a folder, sorted by name."""
    folder = Path(folder)
    files = sorted(folder.glob('*.json.gz')) if names is None else [folder / n for n in names]
    if not files:
        raise SceneFormatError(f'{folder}: no *.json.gz scene files')
    return [scene for f in files for scene in load_womd_file(f, config)]
