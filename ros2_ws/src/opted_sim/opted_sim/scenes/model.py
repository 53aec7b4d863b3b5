"""The scene model shared by every scene source, the simulator, the renderer and the metrics.

Coordinates are metres in the scene frame `map` (REP-103: x east, y north, yaw counter-clockwise
from +x), shifted by `Scene.origin` so float32 arithmetic stays exact to millimetres. Time runs at
`Scene.dt` (0.1 s) per log step. All arrays are numpy; shapes are documented per field with
R road polylines, P polyline points, A agents, T log steps, S signalised lanes.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from enum import IntEnum

import numpy as np


class SceneFormatError(ValueError):
    """A scene file or array that violates the model; the message names file, element and field."""


class NoEgoError(SceneFormatError):
    """A well-formed scene file in which no agent qualifies as the controlled ego."""


class RoadType(IntEnum):
    LANE = 1          # lane centreline, in driving direction
    ROAD_EDGE = 2     # kerb / boundary of the drivable surface
    ROAD_LINE = 3     # painted line between lanes
    CROSSWALK = 4     # polygon
    SPEED_BUMP = 5    # polygon
    STOP_SIGN = 6     # point
    DRIVEWAY = 7      # polygon


class LineStyle(IntEnum):
    UNKNOWN = 0
    BROKEN = 1
    SOLID = 2
    DOUBLE_SOLID = 3


class LineColour(IntEnum):
    UNKNOWN = 0
    WHITE = 1
    YELLOW = 2


class AgentType(IntEnum):
    """Same numbering as opted_interfaces/msg/AgentState TYPE_*."""

    UNKNOWN = 0
    VEHICLE = 1
    PEDESTRIAN = 2
    CYCLIST = 3


class LightState(IntEnum):
    UNKNOWN = 0
    STOP = 1
    CAUTION = 2
    GO = 3


@dataclass(frozen=True, eq=False)
class RoadGraph:
    """Road polylines with types and the lane graph inferred from (or generated with) them.

    points: (P, 2) float32, every polyline's vertices, concatenated.
    offsets: (R + 1,) int64, polyline r is points[offsets[r]:offsets[r + 1]] (>= 1 point).
    types: (R,) int8, RoadType.
    line_style: (R,) int8, LineStyle (road lines; UNKNOWN elsewhere or where the source lacks it).
    line_colour: (R,) int8, LineColour.
    source_ids: (R,) int64, the element id in the source (-1 where none).
    successor_offsets: (R + 1,) int64 and successors: (E,) int64, CSR lists of the lanes that
        continue lane r (empty for non-lanes).
    left_neighbour, right_neighbour: (R,) int64, the adjacent parallel lane in the same direction
        on each side, -1 where none (and for non-lanes).
    """

    points: np.ndarray
    offsets: np.ndarray
    types: np.ndarray
    line_style: np.ndarray
    line_colour: np.ndarray
    source_ids: np.ndarray
    successor_offsets: np.ndarray
    successors: np.ndarray
    left_neighbour: np.ndarray
    right_neighbour: np.ndarray

    @property
    def num_polylines(self) -> int:
        return len(self.types)

    def polyline(self, r: int) -> np.ndarray:
        return self.points[self.offsets[r]:self.offsets[r + 1]]

    def successors_of(self, r: int) -> np.ndarray:
        return self.successors[self.successor_offsets[r]:self.successor_offsets[r + 1]]

    @staticmethod
    def from_polylines(polylines: list[np.ndarray], types, line_style=None, line_colour=None,
                       source_ids=None, successors: list[list[int]] | None = None,
                       left_neighbour=None, right_neighbour=None) -> 'RoadGraph':
        """Pack a list of (n_r, 2) polylines; missing attributes default to unknown/none."""
        count = len(polylines)
        lengths = np.array([len(p) for p in polylines], dtype=np.int64)
        offsets = np.zeros(count + 1, dtype=np.int64)
        np.cumsum(lengths, out=offsets[1:])
        points = (np.concatenate(polylines).astype(np.float32) if count
                  else np.zeros((0, 2), np.float32))
        successors = successors if successors is not None else [[] for _ in range(count)]
        succ_offsets = np.zeros(count + 1, dtype=np.int64)
        np.cumsum([len(s) for s in successors], out=succ_offsets[1:])
        flat = np.array([i for s in successors for i in s], dtype=np.int64)

        def column(values, fill, dtype):
            return (np.full(count, fill, dtype) if values is None
                    else np.asarray(values, dtype=dtype).reshape(count))

        return RoadGraph(
            points=points, offsets=offsets, types=column(types, 0, np.int8),
            line_style=column(line_style, LineStyle.UNKNOWN, np.int8),
            line_colour=column(line_colour, LineColour.UNKNOWN, np.int8),
            source_ids=column(source_ids, -1, np.int64),
            successor_offsets=succ_offsets, successors=flat,
            left_neighbour=column(left_neighbour, -1, np.int64),
            right_neighbour=column(right_neighbour, -1, np.int64))


@dataclass(frozen=True, eq=False)
class AgentLogs:
    """Logged trajectories of every agent (ego included) at 10 Hz.

    xy: (A, T, 2) float32, box-centre position; yaw: (A, T) float32, rad, box heading;
    velocity: (A, T, 2) float32, m/s in the scene frame; valid: (A, T) bool (False: the agent is
    absent at that step and its other values are meaningless, zeroed).
    length, width, height: (A,) float32, m (height 0 where unknown).
    types: (A,) int8, AgentType.  ids: (A,) int64, track id in the source.
    """

    xy: np.ndarray
    yaw: np.ndarray
    velocity: np.ndarray
    valid: np.ndarray
    length: np.ndarray
    width: np.ndarray
    height: np.ndarray
    types: np.ndarray
    ids: np.ndarray

    @property
    def num_agents(self) -> int:
        return self.xy.shape[0]

    @property
    def num_steps(self) -> int:
        return self.xy.shape[1]


@dataclass(frozen=True, eq=False)
class TrafficLights:
    """Signal state per controlled lane and step, where the source knows it.

    lanes: (S,) int64, index into RoadGraph of the lane the signal controls.
    states: (S, T) int8, LightState.
    stop_points: (S, 2) float32, the stop line where traffic controlled by the signal waits.
    """

    lanes: np.ndarray
    states: np.ndarray
    stop_points: np.ndarray

    @staticmethod
    def none(num_steps: int) -> 'TrafficLights':
        return TrafficLights(np.zeros(0, np.int64), np.zeros((0, num_steps), np.int8),
                             np.zeros((0, 2), np.float32))


@dataclass(frozen=True, eq=False)
class Scene:
    """One ego-episode: a road graph, every agent's log and the index of the controlled ego.

    The ego's logged trajectory is its route. A multi-ego source gives one Scene per eligible
    ego, sharing arrays (`with_ego`).
    scene_id: unique, "<source name>#<ego track id>".
    origin: (2,) float64, the source coordinates of this frame's (0, 0).
    tracks_to_predict: (M,) int64, agent indices the source marks for prediction (WOMD's
        `tracks_to_predict`; empty where the source has none).
    """

    scene_id: str
    source: str
    origin: np.ndarray
    roads: RoadGraph
    agents: AgentLogs
    lights: TrafficLights
    ego_index: int
    dt: float = 0.1
    tracks_to_predict: np.ndarray = dataclasses.field(
        default_factory=lambda: np.zeros(0, np.int64))

    @property
    def num_steps(self) -> int:
        return self.agents.num_steps

    @property
    def ego_route(self) -> np.ndarray:
        """(T_valid, 2) float32, the ego's logged box-centre positions at its valid steps."""
        return self.agents.xy[self.ego_index][self.agents.valid[self.ego_index]]

    def with_ego(self, ego_index: int, scene_id: str) -> 'Scene':
        return dataclasses.replace(self, ego_index=int(ego_index), scene_id=scene_id)

    def validate(self, name: str = '') -> 'Scene':
        """Check shapes and finiteness; raise SceneFormatError naming the offending field."""
        where = name or self.scene_id
        a, r = self.agents, self.roads
        steps = a.num_steps
        for field, shape in (('xy', (a.num_agents, steps, 2)), ('yaw', (a.num_agents, steps)),
                             ('velocity', (a.num_agents, steps, 2)),
                             ('valid', (a.num_agents, steps))):
            if getattr(a, field).shape != shape:
                raise SceneFormatError(
                    f'{where}: agents.{field} has shape {getattr(a, field).shape}, expected {shape}')
        for field in ('length', 'width', 'height', 'types', 'ids'):
            if getattr(a, field).shape != (a.num_agents,):
                raise SceneFormatError(f'{where}: agents.{field} must have shape ({a.num_agents},)')
        if not (0 <= self.ego_index < a.num_agents):
            raise SceneFormatError(f'{where}: ego_index {self.ego_index} out of range')
        for field in ('xy', 'yaw', 'velocity'):
            values = getattr(a, field)[a.valid]
            if not np.all(np.isfinite(values)):
                agent = int(np.nonzero(~np.isfinite(getattr(a, field)).reshape(a.num_agents, -1)
                                       .any(1) & a.valid.any(1))[0][0])
                raise SceneFormatError(f'{where}: object {agent}: field {field} is not finite')
        if r.offsets[-1] != len(r.points) or np.any(np.diff(r.offsets) < 1):
            raise SceneFormatError(f'{where}: roads.offsets inconsistent with roads.points')
        if not np.all(np.isfinite(r.points)):
            road = int(np.searchsorted(r.offsets, np.nonzero(~np.isfinite(r.points).all(1))[0][0],
                                       side='right') - 1)
            raise SceneFormatError(f'{where}: road {road}: field geometry is not finite')
        predict = np.asarray(self.tracks_to_predict)
        if predict.ndim != 1 or np.any((predict < 0) | (predict >= a.num_agents)):
            raise SceneFormatError(f'{where}: tracks_to_predict must be agent indices in '
                                   f'0..{a.num_agents - 1}')
        if self.lights.states.shape != (len(self.lights.lanes), steps):
            raise SceneFormatError(f'{where}: lights.states must have shape (S, {steps})')
        return self
