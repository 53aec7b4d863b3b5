"""The scene distributions of the procedural generator (generator.py): the road layouts a scene
can have (`Layout`), every setting of one distribution with its checks and cache digest
(`GeneratorConfig`), the two named domains the experiments use (`DOMAINS`: nuPlan-like
pre-training and the NuRec-like target), and what the speed class (highway or urban) drawn for a
scene fixes (`_Class`).
"""
from __future__ import annotations

import dataclasses
import hashlib
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np

from opted_sim.scenes.driver_model import DriverModelConfig


class Layout(IntEnum):
    STRAIGHT = 0
    CURVED = 1
    FOUR_WAY = 2
    T_JUNCTION = 3
    LANE_DROP = 4
    ON_RAMP = 5


_INTERSECTIONS = (Layout.FOUR_WAY, Layout.T_JUNCTION)


@dataclass(frozen=True)
class GeneratorConfig:
    """One scene distribution (a domain). Distances m, speeds m/s, times s, curvature 1/m.

    A scene is a highway scene with probability `highway_fraction`, else urban. Its layout is
    drawn from the weights of its class, given in Layout order (straight, curved, four-way,
    T junction, lane drop, on-ramp); intersections are urban only.
    """

    name: str = field(default='custom', metadata={'doc': 'domain name, part of every scene id'})
    num_steps: int = field(default=91, metadata={'doc': 'log steps per scene (WOMD: 91 = 9.1 s)'})
    dt: float = field(default=0.1, metadata={'doc': 's, log step'})
    warmup_steps: int = field(default=20, metadata={
        'doc': 'steps driven before the log starts, so gaps and queues settle'})
    highway_fraction: float = field(default=0.2, metadata={
        'doc': 'probability that a scene is a highway scene'})
    highway_layout_weights: tuple[float, ...] = field(default=(0.3, 0.35, 0.0, 0.0, 0.15, 0.2),
                                                      metadata={'doc': 'layout weights, highway'})
    urban_layout_weights: tuple[float, ...] = field(default=(0.25, 0.2, 0.25, 0.2, 0.1, 0.0),
                                                    metadata={'doc': 'layout weights, urban'})
    highway_speed_limit: tuple[float, float] = field(default=(22.0, 32.0), metadata={
        'doc': 'm/s, range of a highway scene speed limit'})
    urban_speed_limit: tuple[float, float] = field(default=(7.0, 14.0), metadata={
        'doc': 'm/s, range of an urban scene speed limit'})
    highway_speed_range: tuple[float, float] = field(default=(20.0, 35.0), metadata={
        'doc': 'm/s, desired speeds of highway drivers stay in this range'})
    urban_speed_range: tuple[float, float] = field(default=(5.0, 15.0), metadata={
        'doc': 'm/s, desired speeds of urban drivers stay in this range'})
    highway_lanes: tuple[int, int] = field(default=(1, 4), metadata={
        'doc': 'lanes per direction on highways (a one-lane highway is an undivided rural road)'})
    urban_lanes: tuple[int, int] = field(default=(1, 3), metadata={
        'doc': 'lanes per direction on urban roads (intersection legs: at most 2 through lanes)'})
    highway_curvature: tuple[float, float] = field(default=(0.0015, 0.004), metadata={
        'doc': '1/m, |curvature| of the bends of curved highways'})
    urban_curvature: tuple[float, float] = field(default=(0.006, 0.025), metadata={
        'doc': '1/m, |curvature| of the bends of curved urban roads'})
    highway_density: float = field(default=18.0, metadata={
        'doc': 'vehicles per km and lane at the start, highways'})
    urban_density: float = field(default=35.0, metadata={
        'doc': 'vehicles per km and lane at the start, urban'})
    truck_fraction: float = field(default=0.08, metadata={
        'doc': 'fraction of highway vehicles that are trucks (8-12 m); urban scenes have none, '
               'as their tight turns would need the off-tracking of long vehicles'})
    parking_probability: float = field(default=0.6, metadata={
        'doc': 'probability that an urban kerb has a 2.4 m parking strip'})
    parked_per_100m: float = field(default=8.0, metadata={
        'doc': 'parked cars per 100 m of parking strip (at most about 15)'})
    pedestrians_per_100m: float = field(default=3.0, metadata={
        'doc': 'pedestrians per 100 m of urban sidewalk'})
    crossing_pedestrians: float = field(default=2.0, metadata={
        'doc': 'mean pedestrians per crosswalk waiting to cross at a signalised intersection'})
    left_turn_lane_probability: float = field(default=0.5, metadata={
        'doc': 'probability that an intersection approach has a dedicated left-turn lane'})
    stop_sign_fraction: float = field(default=0.25, metadata={
        'doc': 'fraction of intersections that are all-way stops instead of signalised'})
    lane_width: float = field(default=3.5, metadata={'doc': 'm, lane width'})
    min_ego_travel: float = field(default=5.0, metadata={'doc': 'm, the ego moves at least this'})
    ego_map_margin: float = field(default=40.0, metadata={
        'doc': 'm of mapped route the ego still has ahead at the end of the log'})
    max_agents: int = field(default=128, metadata={
        'doc': 'agents kept per scene (the nearest to the ego at the first step)'})
    map_spacing: float = field(default=1.0, metadata={'doc': 'm, road polyline point spacing'})
    max_attempts: int = field(default=20, metadata={
        'doc': 'redraws before giving up on a (seed, index)'})
    drivers: DriverModelConfig = field(default=DriverModelConfig(), metadata={
        'doc': 'driver style ranges and limits of the driver model'})

    def __post_init__(self):
        for name in ('highway_layout_weights', 'urban_layout_weights'):
            weights = np.asarray(getattr(self, name), np.float64)
            if weights.shape != (len(Layout),) or np.any(weights < 0):
                raise ValueError(f'GeneratorConfig.{name}: expected {len(Layout)} non-negative '
                                 f'weights in Layout order, got {getattr(self, name)}')
        if any(self.highway_layout_weights[k] for k in _INTERSECTIONS):
            raise ValueError('GeneratorConfig.highway_layout_weights: intersections are urban only')
        if self.highway_fraction > 0 and sum(self.highway_layout_weights) <= 0:
            raise ValueError('GeneratorConfig.highway_layout_weights: all zero')
        if self.highway_fraction < 1 and sum(self.urban_layout_weights) <= 0:
            raise ValueError('GeneratorConfig.urban_layout_weights: all zero')
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.name.endswith(('_limit', '_range', '_lanes', '_curvature')) and not (
                    len(value) == 2 and 0 <= value[0] <= value[1]):
                raise ValueError(f'GeneratorConfig.{f.name}: expected (low, high), got {value}')
        if self.urban_lanes[0] < 1 or self.highway_lanes[0] < 1:
            raise ValueError('GeneratorConfig: at least one lane per direction')
        for name in ('highway_fraction', 'parking_probability', 'left_turn_lane_probability',
                     'stop_sign_fraction', 'truck_fraction'):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f'GeneratorConfig.{name}: must lie in [0, 1]')
        if self.num_steps < 2 or self.warmup_steps < 0 or self.dt <= 0:
            raise ValueError('GeneratorConfig: num_steps >= 2, warmup_steps >= 0, dt > 0')

    def digest(self) -> str:
        """Short hash of every value, so a cache never serves scenes of an edited config."""
        return hashlib.sha256(repr(self).encode()).hexdigest()[:12]


# The students are pre-trained on nuPlan-like driving (urban, slow, dense: < 1 % of the scenes
# faster than 50 km/h) and fine-tuned on a NuRec-like target (22 % above 50 km/h, highways, fewer
# intersections, sparser traffic); the paper's domain gap is this difference.
DOMAINS: dict[str, GeneratorConfig] = {
    'pretrain': GeneratorConfig(
        name='pretrain', highway_fraction=0.005,
        urban_layout_weights=(0.2, 0.1, 0.35, 0.25, 0.1, 0.0),
        urban_speed_limit=(6.0, 12.0), urban_density=45.0, highway_density=26.0,
        parked_per_100m=10.0, pedestrians_per_100m=3.0, crossing_pedestrians=3.0,
        left_turn_lane_probability=0.6, stop_sign_fraction=0.3),
    'target': GeneratorConfig(
        name='target', highway_fraction=0.22,
        highway_layout_weights=(0.3, 0.35, 0.0, 0.0, 0.15, 0.2),
        urban_layout_weights=(0.3, 0.3, 0.2, 0.15, 0.05, 0.0),
        urban_speed_limit=(8.0, 14.0), urban_density=28.0, highway_density=16.0,
        parked_per_100m=5.0, pedestrians_per_100m=2.0, crossing_pedestrians=1.5,
        left_turn_lane_probability=0.4, stop_sign_fraction=0.2),
}


# ---------------------------------------------------------------------------------------------
# The speed class of one scene (drawn in generator.py, read by the layouts and the spawn)
@dataclass(frozen=True)
class _Class:
    """What the speed class (highway or urban) of a scene fixes."""

    highway: bool
    speed_limit: float
    speed_range: tuple[float, float]
    density: float
    truck_fraction: float
