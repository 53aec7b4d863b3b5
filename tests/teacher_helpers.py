"""Helpers of the teacher's tests: a hand-made scene and a network moved off its initial values."""
import numpy as np
import torch
from hand_scenes import scene_with

from opted_sim.scenes.model import AgentLogs


def accelerating_scene():
    """The log starts at rest and accelerates at 2 m/s^2 along a straight road."""
    scene = scene_with([], ego_speed=0.0)
    t = np.arange(scene.num_steps) * 0.1
    a = scene.agents
    xy = a.xy.copy()
    vel = a.velocity.copy()
    xy[0, :, 0] = t ** 2
    vel[0, :, 0] = 2.0 * t
    agents = AgentLogs(xy=xy, yaw=a.yaw, velocity=vel, valid=a.valid, length=a.length,
                       width=a.width, height=a.height, types=a.types, ids=a.ids)
    return type(scene)(scene_id='accelerate#0', source='test', origin=scene.origin,
                       roads=scene.roads, agents=agents, lights=scene.lights, ego_index=0)


def randomised(model, seed=1, scale=0.5):
    """Every parameter and normalisation statistic away from its initial value."""
    torch.manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.normal_(0.0, scale)
        for norm in (model.ego_norm, model.agent_norm, model.road_norm):
            norm.mean.normal_(0.0, 1.0)
            norm.var.uniform_(0.5, 2.0)
    return model
