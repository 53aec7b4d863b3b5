"""Scenes: one model for every source (real WOMD logs, procedurally generated corpora)."""
from opted_sim.scenes.model import (  # noqa: F401
    AgentLogs, AgentType, LightState, LineColour, LineStyle, RoadGraph, RoadType, Scene,
    SceneFormatError, TrafficLights,
)
