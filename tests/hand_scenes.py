"""Small hand-built scenes whose measurements can be computed by hand."""
import numpy as np

from opted_sim.scenes.model import AgentLogs, AgentType, RoadGraph, RoadType, Scene, TrafficLights

STEPS = 91
EGO_LENGTH, EGO_WIDTH = 4.8, 2.0


def straight_road(lanes_y=(0.0,), edges_y=(-3.0, 3.0), length=200.0):
    polylines, types = [], []
    for y in lanes_y:
        polylines.append(np.array([[-50.0, y], [length, y]]))
        types.append(RoadType.LANE)
    for y in edges_y:
        polylines.append(np.array([[-50.0, y], [length, y]]))
        types.append(RoadType.ROAD_EDGE)
    return RoadGraph.from_polylines(polylines, types)


def scene_with(agents, ego_speed=10.0, roads=None, steps=STEPS):
    """Ego (agent 0) logged along y = 0 from x = 0 at ego_speed; `agents` is a list of
    (x, y, yaw, length, width) stationary boxes valid throughout."""
    count = 1 + len(agents)
    xy = np.zeros((count, steps, 2), np.float32)
    yaw = np.zeros((count, steps), np.float32)
    vel = np.zeros((count, steps, 2), np.float32)
    xy[0, :, 0] = ego_speed * 0.1 * np.arange(steps)
    vel[0, :, 0] = ego_speed
    length = np.array([EGO_LENGTH] + [a[3] for a in agents], np.float32)
    width = np.array([EGO_WIDTH] + [a[4] for a in agents], np.float32)
    for k, (x, y, h, _, _) in enumerate(agents, start=1):
        xy[k, :] = (x, y)
        yaw[k, :] = h
    logs = AgentLogs(xy=xy, yaw=yaw, velocity=vel, valid=np.ones((count, steps), bool),
                     length=length, width=width, height=np.zeros(count, np.float32),
                     types=np.full(count, AgentType.VEHICLE, np.int8),
                     ids=np.arange(count, dtype=np.int64))
    return Scene(scene_id='hand#0', source='test', origin=np.zeros(2),
                 roads=roads if roads is not None else straight_road(), agents=logs,
                 lights=TrafficLights.none(steps), ego_index=0).validate()
