"""Loader for real WOMD `waymo.open_dataset.Scenario` records (TFRecord files) into the scene model.

This reads the "scenario" format of the Waymo Open Motion Dataset (e.g.
`uncompressed/scenario/training/training.tfrecord-00000-of-01000`) without TensorFlow or the
waymo-open-dataset package: the framing by `tfrecord.iter_records`, the protobuf by message classes
built at runtime (`scenario_classes`) from the public field numbers of waymo-open-dataset's
`src/waymo_open_dataset/protos/scenario.proto` and `map.proto`. Fields the scene model does not use
(lidar, camera tokens, z, lane boundaries, ...) are either declared but ignored or left out of the
schema, where protobuf skips them as unknown fields. Enum fields are declared as int32 (the same
wire encoding), so a value newer than this schema arrives as its number instead of being dropped.

Conventions are those of the GPUDrive JSON loader (`womd.py`): origin = np.round(mean of the valid
agent positions), everything shifted by it and stored float32, yaw wrapped to [-pi, pi), invalid
steps zeroed, errors `SceneFormatError(f'{path}: {where}: {message}')` naming the file, the record
and the element and field. Unlike the JSON, a Scenario carries its lane graph (`exit_lanes`,
`left_neighbors`, `right_neighbors`), so nothing is inferred from geometry here.
"""
from __future__ import annotations

import functools
import os
from operator import attrgetter
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from opted_sim.scenes.model import (
    AgentLogs, AgentType, LightState, NoEgoError, RoadGraph, RoadType, Scene, SceneFormatError,
    TrafficLights,
)
from opted_sim.scenes.tfrecord import iter_records
from opted_sim.scenes.womd import _LINE_KINDS, LOG, WomdConfig, _ego_candidates

# Schema: message -> fields (name, number, type). Type: a scalar name or a message of this file;
# a leading '*' marks repeated, a trailing '!' packed (as declared in the public proto), a
# '|' suffix membership of the message's oneof. Enums are int32 (see the module docstring).
_WAYMO = {
    'MapPoint': [('x', 1, 'double'), ('y', 2, 'double'), ('z', 3, 'double')],
    'BoundarySegment': [('lane_start_index', 1, 'int32'), ('lane_end_index', 2, 'int32'),
                        ('boundary_feature_id', 3, 'int64'), ('boundary_type', 4, 'int32')],
    'LaneNeighbor': [('feature_id', 1, 'int64'), ('self_start_index', 2, 'int32'),
                     ('self_end_index', 3, 'int32'), ('neighbor_start_index', 4, 'int32'),
                     ('neighbor_end_index', 5, 'int32'), ('boundaries', 6, '*BoundarySegment')],
    'LaneCenter': [('speed_limit_mph', 1, 'double'), ('type', 2, 'int32'),
                   ('interpolating', 3, 'bool'), ('polyline', 8, '*MapPoint'),
                   ('entry_lanes', 9, '*int64!'), ('exit_lanes', 10, '*int64!'),
                   ('left_neighbors', 11, '*LaneNeighbor'),
                   ('right_neighbors', 12, '*LaneNeighbor'),
                   ('left_boundaries', 13, '*BoundarySegment'),
                   ('right_boundaries', 14, '*BoundarySegment')],
    'RoadEdge': [('type', 1, 'int32'), ('polyline', 2, '*MapPoint')],
    'RoadLine': [('type', 1, 'int32'), ('polyline', 2, '*MapPoint')],
    'StopSign': [('lane', 1, '*int64'), ('position', 2, 'MapPoint')],
    'Crosswalk': [('polygon', 1, '*MapPoint')],
    'SpeedBump': [('polygon', 1, '*MapPoint')],
    'Driveway': [('polygon', 1, '*MapPoint')],
    'MapFeature': [('id', 1, 'int64'), ('lane', 3, 'LaneCenter|'), ('road_line', 4, 'RoadLine|'),
                   ('road_edge', 5, 'RoadEdge|'), ('stop_sign', 7, 'StopSign|'),
                   ('crosswalk', 8, 'Crosswalk|'), ('speed_bump', 9, 'SpeedBump|'),
                   ('driveway', 10, 'Driveway|')],
    'TrafficSignalLaneState': [('lane', 1, 'int64'), ('state', 2, 'int32'),
                               ('stop_point', 3, 'MapPoint')],
    'ObjectState': [('center_x', 2, 'double'), ('center_y', 3, 'double'),
                    ('center_z', 4, 'double'), ('length', 5, 'float'), ('width', 6, 'float'),
                    ('height', 7, 'float'), ('heading', 8, 'float'), ('velocity_x', 9, 'float'),
                    ('velocity_y', 10, 'float'), ('valid', 11, 'bool')],
    'Track': [('id', 1, 'int32'), ('object_type', 2, 'int32'), ('states', 3, '*ObjectState')],
    'DynamicMapState': [('lane_states', 1, '*TrafficSignalLaneState')],
    'RequiredPrediction': [('track_index', 1, 'int32'), ('difficulty', 2, 'int32')],
    'Scenario': [('timestamps_seconds', 1, '*double'), ('tracks', 2, '*Track'),
                 ('objects_of_interest', 4, '*int32'), ('scenario_id', 5, 'string'),
                 ('sdc_track_index', 6, 'int32'), ('dynamic_map_states', 7, '*DynamicMapState'),
                 ('map_features', 8, '*MapFeature'), ('current_time_index', 10, 'int32'),
                 ('tracks_to_predict', 11, '*RequiredPrediction')],
}
# Just enough of TensorFlow's example.proto / feature.proto to recognise a tf.train.Example:
# `map<string, Feature> feature = 1` is on the wire a repeated entry {key = 1; value = 2}.
_TENSORFLOW = {
    'FeatureEntry': [('key', 1, 'bytes'), ('value', 2, 'bytes')],
    'Features': [('feature', 1, '*FeatureEntry')],
    'Example': [('features', 1, 'Features')],
}
_ONEOF = 'feature_data'

_AGENT_TYPES = {1: AgentType.VEHICLE, 2: AgentType.PEDESTRIAN, 3: AgentType.CYCLIST}
# TrafficSignalLaneState.State: 1 ARROW_STOP 2 ARROW_CAUTION 3 ARROW_GO 4 STOP 5 CAUTION 6 GO
# 7 FLASHING_STOP 8 FLASHING_CAUTION (0 UNKNOWN).
_LIGHT_STATES = np.array([LightState.UNKNOWN, LightState.STOP, LightState.CAUTION, LightState.GO,
                          LightState.STOP, LightState.CAUTION, LightState.GO, LightState.STOP,
                          LightState.CAUTION], np.int8)
_POLYGONS = {'crosswalk': RoadType.CROSSWALK, 'speed_bump': RoadType.SPEED_BUMP,
             'driveway': RoadType.DRIVEWAY}
_STATE = attrgetter('center_x', 'center_y', 'heading', 'velocity_x', 'velocity_y', 'length',
                    'width', 'height', 'valid')
_XY = attrgetter('x', 'y')
_PAIR = np.dtype([('x', np.float64), ('y', np.float64)])


def _file_proto(name: str, package: str, messages: dict):
    from google.protobuf import descriptor_pb2
    F = descriptor_pb2.FieldDescriptorProto
    scalars = {'double': F.TYPE_DOUBLE, 'float': F.TYPE_FLOAT, 'int64': F.TYPE_INT64,
               'int32': F.TYPE_INT32, 'bool': F.TYPE_BOOL, 'string': F.TYPE_STRING,
               'bytes': F.TYPE_BYTES}
    proto = descriptor_pb2.FileDescriptorProto(name=name, package=package, syntax='proto2')
    for message, fields in messages.items():
        m = proto.message_type.add(name=message)
        for field, number, kind in fields:
            repeated, packed, oneof = kind.startswith('*'), kind.endswith('!'), kind.endswith('|')
            kind = kind.strip('*!|')
            f = m.field.add(name=field, number=number,
                            label=F.LABEL_REPEATED if repeated else F.LABEL_OPTIONAL)
            if kind in scalars:
                f.type = scalars[kind]
            else:
                f.type, f.type_name = F.TYPE_MESSAGE, f'.{package}.{kind}'
            if packed:
                f.options.packed = True
            if oneof:
                if not m.oneof_decl:
                    m.oneof_decl.add(name=_ONEOF)
                f.oneof_index = 0
    return proto


@functools.cache
def scenario_classes() -> SimpleNamespace:
    """The message classes (`.Scenario`, `.Track`, `.MapFeature`, ..., and `.Example`), built once
    in a private descriptor pool (no clash with an installed waymo-open-dataset)."""
    from google.protobuf import descriptor_pool, message_factory
    pool = descriptor_pool.DescriptorPool()
    pool.Add(_file_proto('opted_sim/womd_scenario.proto', 'waymo.open_dataset', _WAYMO))
    pool.Add(_file_proto('opted_sim/tf_example.proto', 'tensorflow', _TENSORFLOW))
    classes = {name: message_factory.GetMessageClass(
        pool.FindMessageTypeByName(f'waymo.open_dataset.{name}')) for name in _WAYMO}
    classes['Example'] = message_factory.GetMessageClass(
        pool.FindMessageTypeByName('tensorflow.Example'))
    return SimpleNamespace(**classes)


def load_tfrecord_file(path: str | os.PathLike, config: WomdConfig = WomdConfig()) -> list[Scene]:
    """Parse every Scenario record of a (plain or gzip) TFRecord file into its ego-episodes.

    The ego is the SDC (`sdc_track_index`) when it is set, in range and valid at every step;
    otherwise every vehicle valid over the whole log that moves at least
    `config.min_ego_travel_m` (womd.py's rule for files without SDC), one Scene each. A record
    with neither adds no episode (said at debug level); NoEgoError only when no record of the
    file has an ego, so one such scenario does not cost the rest of a shard.
    Agent sizes (length, width, height) are the median over the track's valid steps (tracks with
    no valid step get 0). Scene ids are '<scenario_id>#<ego track id>'; source 'womd'.
    """
    path = str(path)
    classes = scenario_classes()
    scenes: list[Scene] = []
    no_ego: list[NoEgoError] = []
    for index, data in iter_records(path):
        try:
            scenes += _record_scenes(path, index, data, config, classes)
        except NoEgoError as error:
            no_ego.append(error)
            LOG.debug('%s', error)
    if not scenes:
        if no_ego:
            raise no_ego[0] if len(no_ego) == 1 else NoEgoError(
                f'{path}: none of its {len(no_ego)} records has a usable ego ({no_ego[0]})')
        raise SceneFormatError(f'{path}: file holds no records')
    return scenes


class _Record:
    """Failure messages naming the file, the record and the element and field."""

    def __init__(self, path: str, index: int):
        self.path, self.index = path, index

    def fail(self, where: str, message: str, error=SceneFormatError):
        where = f'record {self.index}' + (f', {where}' if where else '')
        raise error(f'{self.path}: {where}: {message}')


def _not_a_scenario(rec: _Record, data: bytes, classes, reason: str):
    example = classes.Example()
    try:
        example.ParseFromString(data)
        keys = [entry.key.decode('utf-8', 'replace') for entry in example.features.feature]
    except Exception:                      # noqa: BLE001 - any failure: not an Example either
        keys = []
    if keys and all(k.isprintable() for k in keys):
        groups = {}                 # one key per prefix: 'roadgraph_samples/...', 'state/...'
        for k in sorted(keys):
            groups.setdefault(k.split('/')[0], k)
        sample = ', '.join(repr(k) for k in list(groups.values())[:4])
        rec.fail('', f'this is a tf.train.Example (the WOMD "tf.Example" format; {len(keys)} '
                     f'features such as {sample}), not a waymo.open_dataset.Scenario. This loader '
                     f'reads Scenario records, the "scenario" format of WOMD (e.g. '
                     f'uncompressed/scenario/training/training.tfrecord-*)')
    rec.fail('', f'not a waymo.open_dataset.Scenario record ({reason})')


def _record_scenes(path: str, index: int, data: bytes, config: WomdConfig, classes) -> list[Scene]:
    from google.protobuf.message import DecodeError
    rec = _Record(path, index)
    scenario = classes.Scenario()
    try:
        scenario.ParseFromString(data)
    except DecodeError as exc:
        _not_a_scenario(rec, data, classes, f'protobuf parse failed: {exc}')
    tracks, features = scenario.tracks, scenario.map_features
    if not tracks and not features:
        _not_a_scenario(rec, data, classes, 'it has no tracks and no map features')
    steps = len(scenario.timestamps_seconds)
    if steps == 0:
        rec.fail('', "field 'timestamps_seconds' is empty")
    if not tracks:
        rec.fail('', "field 'tracks' is empty")

    agents, origin = _agents(rec, tracks, steps)
    roads, lane_of_id = _roads(rec, features, origin)
    lights = _lights(rec, scenario.dynamic_map_states, lane_of_id, roads, steps, origin)
    count = agents.num_agents
    predict = np.array([p.track_index for p in scenario.tracks_to_predict], np.int64)
    bad = np.nonzero((predict < 0) | (predict >= count))[0]
    if len(bad):
        rec.fail(f'tracks_to_predict[{bad[0]}]',
                 f"field 'track_index' is {predict[bad[0]]}, outside 0..{count - 1}")

    egos, why = [], 'unset'
    if scenario.HasField('sdc_track_index'):
        sdc = scenario.sdc_track_index
        if not 0 <= sdc < count:
            why = f'{sdc}, outside 0..{count - 1}'
        elif not agents.valid[sdc].all():
            why = f'{sdc}, a track not valid at every step'
        else:
            egos = [sdc]
    if not egos:
        egos = _ego_candidates(None, agents, config, f'{path}: record {index}')
    if not egos:
        rec.fail('', f"no usable ego: field 'sdc_track_index' is {why}, and no vehicle is valid at "
                     f"every step and moves at least {config.min_ego_travel_m} m", NoEgoError)

    name = scenario.scenario_id or f'{Path(path).name}:{index}'
    base = Scene(scene_id=name, source='womd', origin=origin, roads=roads, agents=agents,
                 lights=lights, ego_index=0, tracks_to_predict=predict)
    scenes = [base.with_ego(e, f'{name}#{agents.ids[e]}') for e in egos]
    for scene in scenes:
        scene.validate(f'{path}: record {index}')
    return scenes


def _agents(rec: _Record, tracks, steps: int) -> tuple[AgentLogs, np.ndarray]:
    rows = []
    for i, track in enumerate(tracks):
        states = track.states
        if len(states) != steps:
            rec.fail(f'tracks[{i}] (id {track.id})', f"field 'states' has {len(states)} entries, "
                                                     f"expected {steps} (one per timestamp)")
        rows.extend(map(_STATE, states))
    count = len(tracks)
    arr = np.array(rows, np.float64).reshape(count, steps, 9)
    valid = arr[..., 8] != 0
    motion = arr[..., :5]
    bad = valid & ~np.isfinite(motion).all(-1)
    if bad.any():
        i, t = np.argwhere(bad)[0]
        rec.fail(f'tracks[{i}] (id {tracks[int(i)].id})',
                 f"field 'states' holds a non-finite position, heading or velocity at step {t}")
    if not valid.any():
        rec.fail('tracks', 'no track has a valid step')
    origin = np.round(arr[..., :2][valid].mean(axis=0))

    # Median over the valid steps: NaN at the invalid ones sorts last, so the middle of the
    # first n = valid-count entries is the median (np.nanmedian is slower for small rows).
    n = valid.sum(1)
    ordered = np.sort(np.where(valid[..., None], arr[..., 5:8], np.nan), axis=1)
    rows_i = np.arange(count)[:, None]
    lo, hi = np.maximum(n - 1, 0) // 2, n // 2
    size = np.where((n > 0)[:, None],
                    0.5 * (ordered[rows_i, lo[:, None], np.arange(3)]
                           + ordered[rows_i, np.minimum(hi, steps - 1)[:, None], np.arange(3)]),
                    0.0)
    seen = n > 0
    bad = seen & ~((np.isfinite(size[:, :2]) & (size[:, :2] > 0)).all(1))
    if bad.any():
        i = int(np.argmax(bad))
        rec.fail(f'tracks[{i}] (id {tracks[i].id})',
                 f"fields 'length' and 'width' must be positive at the valid steps, median "
                 f"{size[i, 0]:g} x {size[i, 1]:g}")
    size[:, 2] = np.where(np.isfinite(size[:, 2]), size[:, 2], 0.0)

    live = valid[..., None]
    xy = np.where(live, arr[..., :2] - origin, 0.0)
    yaw = np.where(valid, np.mod(arr[..., 2] + np.pi, 2.0 * np.pi) - np.pi, 0.0)
    vel = np.where(live, arr[..., 3:5], 0.0)
    types = np.array([_AGENT_TYPES.get(t.object_type, AgentType.UNKNOWN) for t in tracks], np.int8)
    ids = np.array([t.id for t in tracks], np.int64)
    yaw = yaw.astype(np.float32)
    yaw[yaw >= np.float32(np.pi)] = -np.float32(np.pi)     # float32 rounding up to +pi
    agents = AgentLogs(xy=xy.astype(np.float32), yaw=yaw,
                       velocity=vel.astype(np.float32), valid=valid,
                       length=size[:, 0].astype(np.float32), width=size[:, 1].astype(np.float32),
                       height=size[:, 2].astype(np.float32), types=types, ids=ids)
    return agents, origin


def _roads(rec: _Record, features, origin: np.ndarray) -> tuple[RoadGraph, dict[int, int]]:
    points, lengths, types, ids, styles, colours, lanes = [], [], [], [], [], [], []
    for k, feature in enumerate(features):
        kind = feature.WhichOneof(_ONEOF)
        if kind is None:
            continue            # an empty feature, or a kind newer than this schema
        where = f'map_features[{k}] (id {feature.id})'
        style = colour = 0
        start = len(points)
        if kind == 'stop_sign':
            if not feature.stop_sign.HasField('position'):
                rec.fail(where, "field 'stop_sign.position' is missing")
            points.append(_XY(feature.stop_sign.position))
            road_type = RoadType.STOP_SIGN
        elif kind in _POLYGONS:
            points.extend(map(_XY, getattr(feature, kind).polygon))
            if len(points) - start > 1 and points[-1] != points[start]:
                points.append(points[start])        # close the polygon
            road_type = _POLYGONS[kind]
        else:
            element = getattr(feature, kind)
            points.extend(map(_XY, element.polyline))
            if kind == 'lane':
                road_type = RoadType.LANE
                lanes.append((len(types), element))
            elif kind == 'road_edge':
                road_type = RoadType.ROAD_EDGE
            else:
                road_type = RoadType.ROAD_LINE
                style, colour = _LINE_KINDS.get(element.type + 5, (0, 0))
        if len(points) == start:
            rec.fail(where, f"field '{kind}.{'polygon' if kind in _POLYGONS else 'polyline'}' "
                            f"is empty")
        lengths.append(len(points) - start)
        types.append(road_type)
        ids.append(feature.id)
        styles.append(style)
        colours.append(colour)
    # A structured array converts a list of float pairs faster than a (P, 2) float array does.
    flat = np.array(points, _PAIR).view(np.float64).reshape(-1, 2)
    if not np.isfinite(flat).all():
        road = int(np.searchsorted(np.cumsum(lengths), np.nonzero(~np.isfinite(flat).all(1))[0][0],
                                   side='right'))
        rec.fail(f'map_features (road {road}, id {ids[road]})', 'geometry is not finite')
    polylines = np.split(flat - origin, np.cumsum(lengths)[:-1]) if lengths else []

    count = len(types)
    lane_of_id = {ids[r]: r for r, _ in lanes}
    successors = [[] for _ in range(count)]
    left = np.full(count, -1, np.int64)
    right = np.full(count, -1, np.int64)

    def first_lane(neighbours) -> int:
        for n in neighbours:
            r = lane_of_id.get(n.feature_id)
            if r is not None:
                return r
        return -1

    for r, lane in lanes:
        successors[r] = list(dict.fromkeys(lane_of_id[i] for i in lane.exit_lanes
                                           if i in lane_of_id))
        left[r] = first_lane(lane.left_neighbors)
        right[r] = first_lane(lane.right_neighbors)
    graph = RoadGraph.from_polylines(polylines, types, line_style=styles, line_colour=colours,
                                     source_ids=ids, successors=successors, left_neighbour=left,
                                     right_neighbour=right)
    return graph, lane_of_id


def _lights(rec: _Record, dynamic, lane_of_id: dict[int, int], roads: RoadGraph, steps: int,
            origin: np.ndarray) -> TrafficLights:
    """Signal states per controlled lane (rows in order of first appearance). A signal on a lane
    the map lacks is skipped; steps with no entry for a lane, and dynamic states beyond the last
    timestamp, are UNKNOWN / ignored. The stop point is the first one given, else the lane's
    start."""
    row_of: dict[int, int] = {}
    lanes, stops, cells = [], [], []
    for t, frame in enumerate(dynamic):
        if t >= steps:
            break
        for s in frame.lane_states:
            road = lane_of_id.get(s.lane)
            if road is None:
                continue
            row = row_of.get(road)
            if row is None:
                row = row_of[road] = len(lanes)
                lanes.append(road)
                if s.HasField('stop_point'):
                    stops.append(np.array(_XY(s.stop_point), np.float64) - origin)
                else:
                    stops.append(roads.polyline(road)[0].astype(np.float64))
            state = s.state
            cells.append((row, t, _LIGHT_STATES[state] if 0 <= state < len(_LIGHT_STATES) else 0))
    if not lanes:
        return TrafficLights.none(steps)
    states = np.zeros((len(lanes), steps), np.int8)
    cell = np.array(cells, np.int64)
    states[cell[:, 0], cell[:, 1]] = cell[:, 2]
    if not np.isfinite(np.array(stops)).all():
        rec.fail('dynamic_map_states', "field 'stop_point' is not finite")
    return TrafficLights(np.array(lanes, np.int64), states, np.array(stops, np.float32))
