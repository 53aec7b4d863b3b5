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
"""
from __future__ import annotations

import gzip
import logging
import math
import os
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from xml.etree import ElementTree

import numpy as np

from opted_sim.scenes.model import (
    AgentLogs, AgentType, LightState, LineStyle, NoEgoError, RoadGraph, RoadType, Scene,
    SceneFormatError, TrafficLights,
)

LOG = logging.getLogger('opted.scenes')
SIM_DT = 0.1
_READER_VERSIONS = ('2018b', '2020a')
_CONVERTED_VERSIONS = ('2017a', '2018a')     # time in seconds, no initialState
_VEHICLES = {'car', 'truck', 'bus', 'motorcycle', 'priorityVehicle', 'taxi', 'parkedVehicle'}
_AGENT_TYPES = {'bicycle': AgentType.CYCLIST, 'pedestrian': AgentType.PEDESTRIAN,
                **{name: AgentType.VEHICLE for name in _VEHICLES}}
_LINE_STYLES = {'dashed': LineStyle.BROKEN, 'broad_dashed': LineStyle.BROKEN,
                'dashed_dashed': LineStyle.BROKEN, 'solid': LineStyle.SOLID,
                'broad_solid': LineStyle.SOLID, 'solid_solid': LineStyle.DOUBLE_SOLID}
# Lanelet types no vehicle drives on (their polygons stay out of the drivable surface).
_NOT_DRIVABLE = {'sidewalk', 'crosswalk', 'bicycleLane', 'border', 'restricted_area'}
_VEHICLE_USERS = {'vehicle', 'car', 'truck', 'bus', 'priorityVehicle', 'motorcycle', 'taxi'}
_LIGHT_STATES = {'red': LightState.STOP, 'redYellow': LightState.STOP,
                 'yellow': LightState.CAUTION, 'green': LightState.GO,
                 'inactive': LightState.UNKNOWN}
# Turn directions each light direction covers.
_LIGHT_COVERS = {'right': {'right'}, 'straight': {'straight'}, 'left': {'left'},
                 'leftStraight': {'left', 'straight'}, 'straightRight': {'straight', 'right'},
                 'leftRight': {'left', 'right'}, 'all': {'left', 'straight', 'right'}}
_STOP_SIGNS = {'STOP', 'STOP_4_WAY'}       # member names in every country's sign-ID enum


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
# Document checks and conversion (before commonroad-io)


class _Check:
    """Field access on the XML tree that names the file, the element and the field on failure."""

    def __init__(self, path: str):
        self.path = path

    def fail(self, where: str, message: str):
        raise SceneFormatError(f'{self.path}: {where}: {message}')

    def child(self, node, tag: str, where: str):
        found = node.find(tag)
        if found is None:
            self.fail(where, f"missing field '{tag}'")
        return found

    def number(self, node, tag: str, where: str) -> float:
        """The float of `<tag>` (or of `<tag><exact>`); intervals are refused."""
        found = self.child(node, tag, where)
        if len(found):
            exact = found.find('exact')
            if exact is None:
                self.fail(where, f"field '{tag}' must hold an exact value (got "
                                 f"{', '.join(c.tag for c in found)})")
            found = exact
        return self.parse(found.text, tag, where)

    def parse(self, text, tag: str, where: str) -> float:
        try:
            value = float(text)
        except (TypeError, ValueError):
            self.fail(where, f"field '{tag}' is not a number: {text!r}")
        if not math.isfinite(value):
            self.fail(where, f"field '{tag}' is not finite: {text!r}")
        return value

    def point(self, node, where: str) -> tuple[float, float]:
        return self.number(node, 'x', where), self.number(node, 'y', where)

    def attribute(self, node, name: str, where: str) -> str:
        value = node.get(name)
        if value is None:
            self.fail(where, f"missing attribute '{name}'")
        return value

    def integer_id(self, node, where: str) -> int:
        text = self.attribute(node, 'id', where)
        try:
            return int(text)
        except ValueError:
            self.fail(where, f"attribute 'id' is not an integer: {text!r}")


def _read_document(path: str) -> ElementTree.Element:
    try:
        with open(path, 'rb') as f:
            data = f.read()
        if data[:2] == b'\x1f\x8b':
            data = gzip.decompress(data)
    except (OSError, EOFError, zlib.error) as exc:
        raise SceneFormatError(f'{path}: not a readable (gzipped) CommonRoad XML file: {exc}'
                               ) from exc
    try:
        root = ElementTree.fromstring(data)
    except ElementTree.ParseError as exc:
        raise SceneFormatError(f'{path}: not well-formed XML: {exc}') from exc
    if root.tag != 'commonRoad':
        raise SceneFormatError(f"{path}: root element is <{root.tag}>, expected <commonRoad>")
    return root


def _arc_parameter(points: np.ndarray) -> np.ndarray:
    arc = np.r_[0.0, np.cumsum(np.hypot(*np.diff(points, axis=0).T))]
    return arc / arc[-1] if arc[-1] > 0 else np.linspace(0.0, 1.0, len(points))


def _resample(points: np.ndarray, at: np.ndarray) -> np.ndarray:
    u = _arc_parameter(points)
    return np.stack([np.interp(at, u, points[:, 0]), np.interp(at, u, points[:, 1])], 1)


def _set_bound_points(bound, points: np.ndarray):
    others = [c for c in bound if c.tag != 'point']
    for c in list(bound):
        bound.remove(c)
    for x, y in points:
        p = ElementTree.SubElement(bound, 'point')
        ElementTree.SubElement(p, 'x').text = repr(float(x))
        ElementTree.SubElement(p, 'y').text = repr(float(y))
    bound.extend(others)


def _check_lanelets(check: _Check, root) -> None:
    """Every lanelet has an id and two bounds of >= 2 points; unequal point counts resampled."""
    seen = set()
    for node in root.findall('lanelet'):
        lid = check.integer_id(node, 'lanelet')
        where = f'lanelet {lid}'
        if lid in seen:
            check.fail(where, "attribute 'id' is not unique")
        seen.add(lid)
        bounds = []
        for side in ('leftBound', 'rightBound'):
            bound = check.child(node, side, where)
            points = bound.findall('point')
            if len(points) < 2:
                check.fail(f'{where}: {side}', f"field 'point' has {len(points)} entries, "
                                               'expected at least 2')
            bounds.append(np.array([check.point(p, f'{where}: {side}: point {k}')
                                    for k, p in enumerate(points)], np.float64))
        left, right = bounds
        if len(left) != len(right):
            at = np.unique(np.r_[_arc_parameter(left), _arc_parameter(right)])
            at = at[np.r_[True, np.diff(at) > 1e-9]]
            _set_bound_points(node.find('leftBound'), _resample(left, at))
            _set_bound_points(node.find('rightBound'), _resample(right, at))
        for ref_tag in ('predecessor', 'successor'):
            for ref in node.findall(ref_tag):
                check.attribute(ref, 'ref', f'{where}: {ref_tag}')
        for ref_tag in ('adjacentLeft', 'adjacentRight'):
            ref = node.find(ref_tag)
            if ref is not None:
                check.attribute(ref, 'ref', f'{where}: {ref_tag}')
                check.attribute(ref, 'drivingDir', f'{where}: {ref_tag}')


def _obstacle_nodes(root, version: str) -> list[tuple[str, object, bool]]:
    """(element name, node, dynamic) of every obstacle the reader will read."""
    if version == '2020a':
        return ([('staticObstacle', o, False) for o in root.findall('staticObstacle')]
                + [('dynamicObstacle', o, True) for o in root.findall('dynamicObstacle')])
    out = []
    for o in root.findall('obstacle'):
        role = o.find('role')
        out.append(('obstacle', o, role is not None and role.text == 'dynamic'))
    return out


def _check_state(check: _Check, state, where: str, seconds: bool, dt: float) -> int:
    position = check.child(state, 'position', where)
    if position.find('point') is None:
        check.fail(where, "field 'position' must hold a point (shapes and lanelet references "
                          'are not a recorded trajectory)')
    check.point(position.find('point'), f'{where}: position')
    check.number(state, 'orientation', where)
    if state.find('velocity') is not None:
        check.number(state, 'velocity', where)
    time = check.number(state, 'time', where)
    if seconds:
        step = round(time / dt)
        if abs(step * dt - time) > 1e-3 * dt:
            check.fail(where, f"field 'time' ({time} s) is not on the {dt} s grid")
        state.find('time').find('exact').text = str(step)
        return step
    if time != int(time):
        check.fail(where, f"field 'time' must be an integer time step, got {time}")
    return int(time)


def _check_obstacles(check: _Check, root, version: str, dt: float) -> None:
    seconds = version in _CONVERTED_VERSIONS
    seen = set()
    for tag, node, dynamic in _obstacle_nodes(root, version):
        oid = check.integer_id(node, tag)
        where = f'{tag} {oid}'
        if oid in seen:
            check.fail(where, "attribute 'id' is not unique")
        seen.add(oid)
        if tag == 'obstacle' and node.find('role') is None:
            check.fail(where, "missing field 'role'")
        check.child(node, 'type', where)
        shape = check.child(node, 'shape', where)
        kinds = [c for c in shape]
        if len(kinds) != 1:
            check.fail(f'{where}: shape', f'expected one shape, got {len(kinds)}')
        kind = kinds[0]
        if kind.tag == 'rectangle':
            for key in ('length', 'width'):
                if check.number(kind, key, f'{where}: shape: rectangle') <= 0:
                    check.fail(f'{where}: shape: rectangle', f"field '{key}' must be positive")
        elif kind.tag == 'circle':
            if check.number(kind, 'radius', f'{where}: shape: circle') <= 0:
                check.fail(f'{where}: shape: circle', "field 'radius' must be positive")
        elif kind.tag == 'polygon':
            if len(kind.findall('point')) < 3:
                check.fail(f'{where}: shape: polygon', "field 'point' needs at least 3 entries")
        else:
            check.fail(f'{where}: shape', f"unsupported shape '{kind.tag}' (rectangle, circle "
                                          'or polygon)')
        trajectory = node.find('trajectory')
        states = trajectory.findall('state') if trajectory is not None else []
        initial = node.find('initialState')
        if seconds and initial is None:
            # 2017a / 2018a: the first trajectory state is the initial one.
            if not states:
                check.fail(where, "missing field 'trajectory' (or 'initialState')")
            initial = states.pop(0)
            trajectory.remove(initial)
            initial.tag = 'initialState'
            node.insert(list(node).index(trajectory), initial)
            if not states:
                node.remove(trajectory)
        if initial is None:
            check.fail(where, "missing field 'initialState'")
        if not dynamic:
            check.point(check.child(check.child(initial, 'position', f'{where}: initialState'),
                                    'point', f'{where}: initialState: position'),
                        f'{where}: initialState: position')
            check.number(initial, 'orientation', f'{where}: initialState')
            if initial.find('time') is not None:
                _check_state(check, initial, f'{where}: initialState', seconds, dt)
            continue
        previous = _check_state(check, initial, f'{where}: initialState', seconds, dt)
        for k, state in enumerate(states):
            step = _check_state(check, state, f'{where}: trajectory: state {k}', seconds, dt)
            if step != previous + 1:
                check.fail(f'{where}: trajectory: state {k}',
                           f"field 'time' is step {step}, expected {previous + 1} (states must "
                           'follow each other step by step)')
            previous = step
        if trajectory is not None and not states:
            node.remove(trajectory)


def _checked_document(path: str):
    """The parsed, checked and (for 2017a / 2018a) converted document, its version and dt."""
    check = _Check(path)
    root = _read_document(path)
    version = check.attribute(root, 'commonRoadVersion', 'commonRoad')
    if version not in _READER_VERSIONS + _CONVERTED_VERSIONS:
        check.fail('commonRoad', f"attribute 'commonRoadVersion' is '{version}', expected one "
                                 f"of {', '.join(_CONVERTED_VERSIONS + _READER_VERSIONS)}")
    dt = check.parse(check.attribute(root, 'timeStepSize', 'commonRoad'), 'timeStepSize',
                     'commonRoad')
    if abs(dt - SIM_DT) > 1e-9:
        check.fail('commonRoad', f"attribute 'timeStepSize' is {dt} s, expected {SIM_DT} s "
                                 '(the simulator steps and replays logs at 10 Hz)')
    check.attribute(root, 'benchmarkID', 'commonRoad')
    _check_lanelets(check, root)
    _check_obstacles(check, root, version, dt)
    # Unused here, and where malformed they would stop the reader: planning problems (their ego
    # has no trajectory) and the location (GPS, weather).
    for node in root.findall('planningProblem') + root.findall('location'):
        root.remove(node)
    if version == '2020a' and root.find('scenarioTags') is None:
        ElementTree.SubElement(root, 'scenarioTags')       # the 2020a reader expects one
    if version in _CONVERTED_VERSIONS:
        root.set('commonRoadVersion', '2018b')
    if root.get('commonRoadVersion') == '2018b' and root.get('tags') is None:
        root.set('tags', '')          # the reader splits it unconditionally
    return root, version, dt


def _open(path: str, root):
    """commonroad-io's Scenario of a checked document."""
    from commonroad.common.reader.file_reader_xml import XMLFileReader

    class _TreeReader(XMLFileReader):
        """XMLFileReader on an already parsed (and checked) tree."""

        def _parse_file(self):
            self._tree = ElementTree.ElementTree(root)

    reader_log = logging.getLogger('commonroad')
    level = reader_log.level
    reader_log.setLevel(logging.ERROR)   # 2020a intersections: one deprecation line per turn
    try:
        scenario, _ = _TreeReader(path).open()
    except SceneFormatError:
        raise
    except Exception as exc:       # noqa: BLE001 - the reader raises bare exceptions
        raise SceneFormatError(f'{path}: commonroad-io cannot read it: '
                               f'{type(exc).__name__}: {exc}') from exc
    finally:
        reader_log.setLevel(level)
    return scenario


# --------------------------------------------------------------------------------------------
# Roads


def _value(enum_or_none) -> str:
    return getattr(enum_or_none, 'value', None) or ''


def _drivable(lanelet) -> bool:
    types = {_value(t) for t in (lanelet.lanelet_type or ())}
    if types & _NOT_DRIVABLE:
        return False
    users = {_value(u) for u in (lanelet.user_one_way or ())} | \
        {_value(u) for u in (lanelet.user_bidirectional or ())}
    return not users or bool(users & _VEHICLE_USERS)


def _line_style(marking) -> LineStyle:
    return _LINE_STYLES.get(_value(marking), LineStyle.UNKNOWN)


def _lanelet_polygon(lanelet):
    import shapely
    ring = np.concatenate([lanelet.right_vertices, lanelet.left_vertices[::-1]])
    polygon = shapely.Polygon(ring)
    if not polygon.is_valid:
        polygon = shapely.make_valid(polygon)
    return polygon


def _open_ends(lanelets):
    """Shapely lines across the start of every lanelet without a predecessor and the end of
    every lanelet without a successor (among `lanelets`): where the map stops, not a kerb."""
    import shapely
    ids = {la.lanelet_id for la in lanelets}
    caps = []
    for la in lanelets:
        if not any(p in ids for p in la.predecessor):
            caps.append(shapely.LineString([la.right_vertices[0], la.left_vertices[0]]))
        if not any(s in ids for s in la.successor):
            caps.append(shapely.LineString([la.left_vertices[-1], la.right_vertices[-1]]))
    return caps


def _road_edges(lanelets, config: CommonRoadConfig) -> list[np.ndarray]:
    """The kerbs of the drivable surface: the boundary (exterior and interior rings) of the union
    of the lanelets' polygons, closed over gaps narrower than 2 x edge_close_m and grown by
    kerb_offset_m, less its stretches across the open ends of the road network (the map's
    extent, not a kerb), as polylines."""
    import shapely
    from shapely.ops import linemerge, unary_union
    if not lanelets:
        return []
    eps, grow = config.edge_close_m, config.kerb_offset_m
    polygons = [_lanelet_polygon(la) for la in lanelets]
    surface = unary_union([p.buffer(eps, join_style='mitre') if eps > 0 else p
                           for p in polygons])
    if eps - grow != 0:
        surface = surface.buffer(grow - eps, join_style='mitre')
    surface = surface.simplify(0.01)
    rings = []
    for part in getattr(surface, 'geoms', [surface]):
        if not isinstance(part, shapely.Polygon) or part.is_empty:
            continue
        rings.append(part.exterior)
        rings += [hole for hole in part.interiors
                  if shapely.Polygon(hole).area >= config.min_hole_area_m2]
    caps = _open_ends(lanelets)
    zone = (unary_union(caps).buffer(config.open_end_tolerance_m + eps + grow) if caps
            else None)
    edges = []
    for ring in rings:
        line = shapely.LineString(ring.coords)
        if zone is not None:
            line = line.difference(zone)
            if line.is_empty:
                continue
            if isinstance(line, shapely.MultiLineString):
                line = linemerge(line)
        for piece in getattr(line, 'geoms', [line]):
            if isinstance(piece, shapely.LineString) and len(piece.coords) >= 2:
                edges.append(np.asarray(piece.coords, np.float64))
    return edges


def _lanelet_direction(lanelet, network, incoming_turns: dict[int, str],
                       config: CommonRoadConfig) -> set[str]:
    """Turn directions ('left', 'straight', 'right') a lanelet's successors take: the
    intersection's outgoing groups where it lists them, else the heading change over each
    successor; 'straight' where there is no successor."""
    directions = set()
    for succ in lanelet.successor:
        if succ in incoming_turns:
            directions.add(incoming_turns[succ])
            continue
        other = network.find_lanelet_by_id(succ)
        if other is None:
            continue
        c = other.center_vertices
        if len(c) < 2:
            directions.add('straight')
            continue
        a, b = c[1] - c[0], c[-1] - c[-2]
        turn = math.atan2(a[0] * b[1] - a[1] * b[0], a @ b)
        directions.add('left' if turn > config.turn_angle_rad
                       else 'right' if turn < -config.turn_angle_rad else 'straight')
    return directions or {'straight'}


def _incoming_turns(network) -> dict[int, str]:
    turns = {}
    for intersection in network.intersections:
        for incoming in intersection.incomings:
            for ids, name in ((incoming.outgoing_left, 'left'),
                              (incoming.outgoing_straight, 'straight'),
                              (incoming.outgoing_right, 'right')):
                for lid in ids or ():
                    turns.setdefault(int(lid), name)
    return turns


def _light_rows(network, lane_index: dict[int, int], lane_polylines, steps_abs: np.ndarray,
                origin: np.ndarray, config: CommonRoadConfig):
    """(lanes, states (S, T) int8, stop points) of the lanelets that reference lights."""
    lights = {tl.traffic_light_id: tl for tl in network.traffic_lights}
    if not lights:
        return [], [], []
    turns = _incoming_turns(network)
    cache: dict[int, np.ndarray] = {}

    def states_of(tl) -> np.ndarray:
        if tl.traffic_light_id not in cache:
            row = np.zeros(len(steps_abs), np.int8)
            cycle = tl.traffic_light_cycle
            if tl.active is not False and (cycle is not None and cycle.cycle_elements):
                for k, t in enumerate(steps_abs):
                    row[k] = _LIGHT_STATES.get(_value(tl.get_state_at_time_step(int(t))),
                                               LightState.UNKNOWN)
            cache[tl.traffic_light_id] = row
        return cache[tl.traffic_light_id]

    lanes, rows, stops = [], [], []
    for lanelet in network.lanelets:
        refs = set(lanelet.traffic_lights or ())
        if lanelet.stop_line is not None:
            refs |= set(lanelet.stop_line.traffic_light_ref or ())
        refs = [lights[r] for r in sorted(refs) if r in lights]
        if not refs or lanelet.lanelet_id not in lane_index:
            continue
        wanted = _lanelet_direction(lanelet, network, turns, config)
        main = 'straight' if 'straight' in wanted else sorted(wanted)[0]
        covering = [tl for tl in refs if main in _LIGHT_COVERS.get(_value(tl.direction),
                                                                     _LIGHT_COVERS['all'])]
        covering = covering or refs
        # Most specific first: a turn arrow that is dark hands over to the general light.
        covering.sort(key=lambda tl: len(_LIGHT_COVERS.get(_value(tl.direction), ())) or 3)
        row = np.zeros(len(steps_abs), np.int8)
        for tl in covering:
            s = states_of(tl)
            row = np.where(row == LightState.UNKNOWN, s, row)
        lane = lane_index[lanelet.lanelet_id]
        stop = lanelet.stop_line
        if stop is not None and stop.start is not None and stop.end is not None:
            point = 0.5 * (np.asarray(stop.start, np.float64) + np.asarray(stop.end, np.float64))
            point = point - origin
        else:
            point = lane_polylines[lane][-1]
        lanes.append(lane)
        rows.append(row)
        stops.append(point)
    return lanes, rows, stops


def _stop_sign_points(network, origin: np.ndarray) -> list[np.ndarray]:
    points = []
    by_id = {la.lanelet_id: la for la in network.lanelets}
    referenced: dict[int, int] = {}
    for lanelet in network.lanelets:
        for sid in lanelet.traffic_signs or ():
            referenced.setdefault(sid, lanelet.lanelet_id)
    for sign in network.traffic_signs:
        elements = sign.traffic_sign_elements or []
        if not any(getattr(e.traffic_sign_element_id, 'name', '') in _STOP_SIGNS
                   for e in elements):
            continue
        if sign.position is not None:
            points.append(np.asarray(sign.position, np.float64)[None, :2] - origin)
        elif sign.traffic_sign_id in referenced:
            points.append(by_id[referenced[sign.traffic_sign_id]].center_vertices[-1:] - origin)
    return points


def _roads(network, origin: np.ndarray, config: CommonRoadConfig):
    """(RoadGraph, lane_index {lanelet id: polyline}, polylines) of a lanelet network."""
    lanelets = network.lanelets
    drivable = [la for la in lanelets if _drivable(la)]
    lane_index = {la.lanelet_id: k for k, la in enumerate(drivable)}
    polylines = [np.asarray(la.center_vertices, np.float64) - origin for la in drivable]
    types = [RoadType.LANE] * len(drivable)
    source_ids = [la.lanelet_id for la in drivable]
    styles = [LineStyle.UNKNOWN] * len(drivable)
    successors = [[lane_index[s] for s in la.successor if s in lane_index] for la in drivable]
    left = [lane_index[la.adj_left] if la.adj_left in lane_index and la.adj_left_same_direction
            else -1 for la in drivable]
    right = [lane_index[la.adj_right] if la.adj_right in lane_index
             and la.adj_right_same_direction else -1 for la in drivable]

    # Road lines: one per pair of adjacent drivable lanelets, on the first one's bound.
    by_id = {la.lanelet_id: la for la in drivable}
    done = set()
    for la in drivable:
        for side in ('left', 'right'):
            other_id = getattr(la, f'adj_{side}')
            if other_id not in by_id or frozenset((la.lanelet_id, other_id)) in done:
                continue
            done.add(frozenset((la.lanelet_id, other_id)))
            other = by_id[other_id]
            same = getattr(la, f'adj_{side}_same_direction')
            other_side = ('right' if side == 'left' else 'left') if same else side
            style = _line_style(getattr(la, f'line_marking_{side}_vertices'))
            if style == LineStyle.UNKNOWN:
                style = _line_style(getattr(other, f'line_marking_{other_side}_vertices'))
            polylines.append(np.asarray(getattr(la, f'{side}_vertices'), np.float64) - origin)
            types.append(RoadType.ROAD_LINE)
            source_ids.append(la.lanelet_id)
            styles.append(style)

    for la in lanelets:
        if 'crosswalk' in {_value(t) for t in (la.lanelet_type or ())}:
            ring = np.concatenate([la.right_vertices, la.left_vertices[::-1],
                                   la.right_vertices[:1]])
            polylines.append(ring - origin)
            types.append(RoadType.CROSSWALK)
            source_ids.append(la.lanelet_id)
            styles.append(LineStyle.UNKNOWN)

    for ring in _road_edges(drivable, config):
        polylines.append(ring - origin)
        types.append(RoadType.ROAD_EDGE)
        source_ids.append(-1)
        styles.append(LineStyle.UNKNOWN)

    for point in _stop_sign_points(network, origin):
        polylines.append(point)
        types.append(RoadType.STOP_SIGN)
        source_ids.append(-1)
        styles.append(LineStyle.UNKNOWN)

    count = len(polylines)
    successors += [[] for _ in range(count - len(successors))]
    left += [-1] * (count - len(left))
    right += [-1] * (count - len(right))
    graph = RoadGraph.from_polylines(polylines, types, line_style=styles, source_ids=source_ids,
                                     successors=successors, left_neighbour=left,
                                     right_neighbour=right)
    return graph, lane_index, polylines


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
