"""The road side of the CommonRoad loader (commonroad.py): from a commonroad-io lanelet network
to the scene's RoadGraph (`_roads`: lane centre lines with their successors and neighbours,
road lines, crosswalks, stop signs, and the road edges traced around the union of the drivable
lanelets' polygons) and to the rows of its TrafficLights (`_light_rows`: a lanelet that
references lights takes the light of the direction its successors turn). The mapping is
described in commonroad.py's docstring.
"""
from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from opted_sim.scenes.model import LightState, LineStyle, RoadGraph, RoadType

if TYPE_CHECKING:
    from opted_sim.scenes.commonroad import CommonRoadConfig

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
