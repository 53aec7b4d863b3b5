"""Procedural scene generator: road layouts, named scene distributions (domains), corpora.

A scene is drawn in five steps, every random draw from one numpy Generator seeded by
(seed, index, attempt): a layout builds the road graph and the lane network (multi-lane straight
and curved two-way roads, lane drops, on-ramps, signalised or all-way-stop four-way and T
intersections with turn lanes); a signal plan cycles the lights (protected phases, then an
all-red pedestrian phase); pedestrians walk the sidewalks and cross during the pedestrian phase;
parked cars fill parking strips at the kerb; vehicles are spawned on the lanes and driven by the
driver model (driver_model.py), which writes their logs. One vehicle that stays on the map, moves
and has traffic around it becomes the ego; a scene whose logs overlap (never seen, but checked)
or that has no such vehicle is redrawn with the next attempt.

Conventions: metres in the scene frame (origin 0), right-hand traffic, lanes 3.5 m apart, road
edges (kerbs) traced with the drivable surface on their left. Ending lanes (lane drops, on-ramp
acceleration lanes) are the rightmost and merge left.

The parts live in sibling modules: generator_config.py (Layout, GeneratorConfig, the named
DOMAINS), generator_map.py (geometry and the map a layout writes), generator_layouts.py (roads
and intersections), generator_agents.py (signal plans, pedestrians, parked cars, the vehicle
spawn); this module draws and checks whole scenes, builds corpora and holds the command line.
"""
from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numba
import numpy as np

from opted_sim.geometry import box_corners, boxes_overlap
from opted_sim.scenes import store
from opted_sim.scenes.driver_model import Drivers, simulate
from opted_sim.scenes.driver_routes import Routes, compile_routes
from opted_sim.scenes.generator_agents import _parked_cars, _pedestrians, _signal_plan, _spawn
from opted_sim.scenes.generator_config import (
    DOMAINS, GeneratorConfig, Layout, _Class, _INTERSECTIONS,
)
from opted_sim.scenes.generator_layouts import _build_intersection, _build_road
from opted_sim.scenes.generator_map import _Map
from opted_sim.scenes.model import AgentLogs, AgentType, Scene, TrafficLights

__all__ = [
    'DOMAINS', 'GENERATOR_VERSION', 'GeneratorConfig', 'Layout', 'SceneGenerationError',
    'add_arguments', 'corpus_key', 'generate_corpus', 'generate_scene', 'iter_corpus', 'main',
    'overlapping_boxes', 'run',
]


# Part of every corpus cache key: bump it whenever the same config and seed would give other scenes.
GENERATOR_VERSION = 2


class SceneGenerationError(RuntimeError):
    """No valid scene within max_attempts draws (names the config and seed)."""


@numba.njit(cache=True)
def _overlaps(xy, yaw, valid, length, width, checked, out):
    radius = 0.5 * np.sqrt(length * length + width * width)
    box_i = np.empty((4, 2))
    box_j = np.empty((4, 2))
    found = 0
    for i in range(xy.shape[0]):
        for j in range(i + 1, xy.shape[0]):
            if not checked[i, j]:
                continue
            reach = (radius[i] + radius[j]) ** 2
            for t in range(xy.shape[1]):
                if not (valid[i, t] and valid[j, t]):
                    continue
                dx, dy = xy[i, t, 0] - xy[j, t, 0], xy[i, t, 1] - xy[j, t, 1]
                if dx * dx + dy * dy >= reach:
                    continue
                box_corners(xy[i, t, 0], xy[i, t, 1], yaw[i, t], length[i], width[i], box_i)
                box_corners(xy[j, t, 0], xy[j, t, 1], yaw[j, t], length[j], width[j], box_j)
                if boxes_overlap(box_i, box_j):
                    if found < out.shape[0]:
                        out[found, 0], out[found, 1], out[found, 2] = i, j, t
                    found += 1
                    break
    return found


def overlapping_boxes(xy: np.ndarray, yaw: np.ndarray, valid: np.ndarray, length: np.ndarray,
                      width: np.ndarray, checked: np.ndarray) -> np.ndarray:
    """Pairs of agents whose oriented boxes overlap (touching counts) at some step.

    xy (A, T, 2), yaw (A, T), valid (A, T), length/width (A,); checked (A, A) bool: the pairs to
    test. Returns (P, 3) int64 rows (agent i, agent j, first step), i < j.
    """
    args = (np.ascontiguousarray(xy, np.float64), np.ascontiguousarray(yaw, np.float64),
            np.ascontiguousarray(valid, np.bool_), np.asarray(length, np.float64),
            np.asarray(width, np.float64), np.ascontiguousarray(checked, np.bool_))
    out = np.zeros((16, 3), np.int64)
    found = _overlaps(*args, out)
    if found > len(out):
        out = np.zeros((found, 3), np.int64)
        _overlaps(*args, out)
    return out[:found]


# ---------------------------------------------------------------------------------------------
# Scenes
def _draw_class(rng, config: GeneratorConfig) -> tuple[_Class, Layout]:
    highway = rng.random() < config.highway_fraction
    weights = np.asarray(config.highway_layout_weights if highway
                         else config.urban_layout_weights, np.float64)
    layout = Layout(int(rng.choice(len(Layout), p=weights / weights.sum())))
    limit = config.highway_speed_limit if highway else config.urban_speed_limit
    return _Class(
        highway=highway, speed_limit=rng.uniform(*limit),
        speed_range=config.highway_speed_range if highway else config.urban_speed_range,
        density=(config.highway_density if highway else config.urban_density) * rng.uniform(0.6,
                                                                                             1.4),
        truck_fraction=config.truck_fraction if highway else 0.0,
    ), layout


_EGO_MAP_BEHIND = 20.0   # m of route the ego has behind it at the first step
_TRAFFIC_RADIUS = 40.0   # m, other vehicles this close at the first step count as traffic around


@dataclass(frozen=True, eq=False)
class _VehicleLogs:
    """The recorded window of the V vehicles still on the map in it: kept (V,) kernel indices;
    centre (V, T, 2) box centres; yaw (V, T); velocity (V, T, 2) of the box centre; valid (V, T)."""

    kept: np.ndarray
    centre: np.ndarray
    yaw: np.ndarray
    velocity: np.ndarray
    valid: np.ndarray


def _vehicle_logs(log, drivers: Drivers, config: GeneratorConfig) -> _VehicleLogs:
    rec = slice(config.warmup_steps, config.warmup_steps + config.num_steps)
    kept = np.nonzero(log.valid[:, rec].any(1))[0]
    valid = log.valid[kept, rec]
    yaw = log.yaw[kept, rec]
    axle = drivers.axle[kept]
    heading = np.stack([np.cos(yaw), np.sin(yaw)], -1)
    centre = log.rear_xy[kept, rec] + axle[:, None, None] * heading
    # box-centre velocity: rear-axle speed along the heading plus the turn of the axle lever
    unwrapped = np.unwrap(yaw, axis=1)      # a vehicle's invalid steps all follow its valid ones
    last = np.maximum(valid.sum(1) - 1, 0)[:, None]
    yaw_rate = np.gradient(np.where(valid, unwrapped, np.take_along_axis(unwrapped, last, 1)),
                           config.dt, axis=1)
    lever = np.stack([-np.sin(yaw), np.cos(yaw)], -1)
    velocity = (log.speed[kept, rec][..., None] * heading
                + (yaw_rate * axle[:, None])[..., None] * lever)
    return _VehicleLogs(kept, centre, yaw, velocity, valid)


def _choose_ego(rng, config: GeneratorConfig, log, routes: Routes, vehicles: _VehicleLogs,
                is_truck: np.ndarray) -> int | None:
    """Index (into the kept vehicles) of a car valid throughout that moves, has map ahead and
    behind and traffic around, drawn with weight 1 + its neighbour count; None if there is none."""
    first, last = config.warmup_steps, config.warmup_steps + config.num_steps - 1
    kept = vehicles.kept
    start = vehicles.centre[:, 0]
    travel = np.hypot(*(vehicles.centre[:, -1] - start).T)
    behind = routes.length[log.route[kept, first]] - log.remaining[kept, first]
    neighbours = (np.hypot(*(start[:, None] - start[None]).transpose(2, 0, 1))
                  < _TRAFFIC_RADIUS).sum(1) - 1
    eligible = (vehicles.valid.all(1) & ~is_truck[kept] & (travel >= config.min_ego_travel)
                & (log.remaining[kept, last] >= config.ego_map_margin)
                & (behind >= _EGO_MAP_BEHIND) & (neighbours >= 1))
    if not eligible.any():
        return None
    weights = np.where(eligible, 1.0 + neighbours, 0.0)
    return int(rng.choice(len(kept), p=weights / weights.sum()))


def _attempt(config: GeneratorConfig, rng) -> tuple | None:
    """One draw of a scene: (roads, agents, lights, ego id), or None when it has no eligible ego
    or its logs overlap."""
    cls, layout = _draw_class(rng, config)
    m = _Map()
    if layout in _INTERSECTIONS:
        _build_intersection(m, rng, config, layout)
    else:
        _build_road(m, rng, config, cls, layout)
    network = m.network()
    routes = compile_routes(network, config.drivers)
    total = config.warmup_steps + config.num_steps
    times = np.arange(total) * config.dt
    plan = (_signal_plan(rng, m.phases, len(m.signal_lanes), total, config.dt,
                         max([c.road_hi for c in m.crossings], default=0.0))
            if m.signal_lanes else None)
    peds = _pedestrians(m, rng, config, plan, times)
    spawned = _spawn(network, routes, rng, config, cls,
                     plan.states[:, 0] if plan else np.zeros(0, np.int8))
    if spawned is None:
        return None
    spawn, drivers = spawned
    log = simulate(routes, drivers, spawn.route, spawn.arc, spawn.speed,
                   plan.states if plan else np.zeros((0, total), np.int8),
                   plan.time_to_stop if plan else np.zeros((0, total)), peds.busy, config.dt,
                   total, config.drivers)
    vehicles = _vehicle_logs(log, drivers, config)
    ego = _choose_ego(rng, config, log, routes, vehicles, spawn.is_truck)
    if ego is None:
        return None

    # all agents: vehicles, parked cars, pedestrians
    parked_pose, parked_size = _parked_cars(m, rng, config)
    steps, rec = config.num_steps, slice(config.warmup_steps, total)
    n_v, n_p, n_w = len(vehicles.kept), len(parked_pose), len(peds.xy)
    kept = vehicles.kept
    xy = np.concatenate([vehicles.centre, np.repeat(parked_pose[:, None, :2], steps, 1),
                         peds.xy[:, rec]])
    yaw = np.concatenate([vehicles.yaw, np.repeat(parked_pose[:, None, 2], steps, 1),
                          peds.yaw[:, rec]])
    velocity = np.concatenate([vehicles.velocity, np.zeros((n_p, steps, 2)),
                               peds.velocity[:, rec]])
    valid = np.concatenate([vehicles.valid, np.ones((n_p + n_w, steps), bool)])
    length = np.concatenate([drivers.length[kept], parked_size[:, 0], peds.size[:, 0]])
    width = np.concatenate([drivers.width[kept], parked_size[:, 1], peds.size[:, 1]])
    height = np.concatenate([spawn.height[kept], parked_size[:, 2], peds.size[:, 2]])
    types = np.concatenate([np.full(n_v + n_p, AgentType.VEHICLE),
                            np.full(n_w, AgentType.PEDESTRIAN)]).astype(np.int8)

    # a pedestrian may pass another pedestrian; every other pair must stay apart
    is_vehicle = types == AgentType.VEHICLE
    checked = is_vehicle[:, None] | is_vehicle[None]
    checked[n_v:n_v + n_p, n_v:n_v + n_p] = False     # parked cars were placed apart
    if len(overlapping_boxes(xy, yaw, valid, length, width, checked)):
        return None

    # ego first, the rest by distance to the ego at the first step, cut at max_agents
    distance = np.hypot(*(xy[:, 0] - xy[ego, 0]).T)
    distance[ego] = -1.0
    order = np.argsort(distance, kind='stable')[:config.max_agents]
    shown = valid[order]
    agents = AgentLogs(
        xy=np.where(shown[..., None], xy[order], 0.0).astype(np.float32),
        yaw=np.where(shown, np.pi - np.mod(np.pi - yaw[order], 2 * np.pi), 0.0).astype(np.float32),
        velocity=np.where(shown[..., None], velocity[order], 0.0).astype(np.float32),
        valid=shown, length=length[order].astype(np.float32),
        width=width[order].astype(np.float32), height=height[order].astype(np.float32),
        types=types[order], ids=order.astype(np.int64))
    roads = m.road_graph(config.map_spacing)
    if plan is not None:
        lanes = np.array([m.lane_polyline[k] for k in m.signal_lanes], np.int64)
        stops = np.array([m.centrelines[k][-1] for k in m.signal_lanes], np.float32)
        lights = TrafficLights(lanes, plan.states[:, rec].copy(), stops)
    else:
        lights = TrafficLights.none(steps)
    return roads, agents, lights, int(order[0])


def generate_scene(config: GeneratorConfig, seed: int, index: int = 0) -> Scene:
    """Scene `index` of the corpus drawn with `seed`: the same arguments give the same arrays.

    scene_id is "gen-<config.name>-<seed>-<index>#<ego id>", source "generated:<config.name>".
    """
    for attempt in range(config.max_attempts):
        rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence([seed, index, attempt])))
        drawn = _attempt(config, rng)
        if drawn is not None:
            roads, agents, lights, ego_id = drawn
            scene = Scene(scene_id=f'gen-{config.name}-{seed}-{index}#{ego_id}',
                          source=f'generated:{config.name}', origin=np.zeros(2), roads=roads,
                          agents=agents, lights=lights, ego_index=0, dt=config.dt)
            return scene.validate()
    raise SceneGenerationError(f'{config.name}: no valid scene for seed {seed}, index {index} '
                               f'in {config.max_attempts} attempts')


def iter_corpus(config: GeneratorConfig, count: int, seed: int) -> Iterator[Scene]:
    """Scenes 0 .. count - 1 of the corpus drawn with `seed`, one at a time."""
    for index in range(count):
        yield generate_scene(config, seed, index)


def corpus_key(domain: str, count: int, seed: int) -> store.CorpusKey:
    return store.CorpusKey(domain=domain, seed=seed, count=count, version=GENERATOR_VERSION,
                           config_digest=DOMAINS[domain].digest())


def _domain(domain: str) -> GeneratorConfig:
    if domain not in DOMAINS:
        raise KeyError(f'unknown scene domain {domain!r}; known: {", ".join(sorted(DOMAINS))}')
    return DOMAINS[domain]


def generate_corpus(domain: str, count: int, seed: int, cache_dir: str | Path | None = None,
                    progress: bool = False) -> list[Scene]:
    """`count` scenes of a named domain. With cache_dir, a corpus generated before with the same
    (domain, seed, count, generator version, config) is loaded from there, else written there."""
    config = _domain(domain)
    if cache_dir is None:
        return list(_progress(iter_corpus(config, count, seed), count, progress))
    folder = store.corpus_folder(cache_dir, corpus_key(domain, count, seed))
    if not store.corpus_complete(folder):
        store.write_corpus(folder, _progress(iter_corpus(config, count, seed), count, progress),
                           corpus_key(domain, count, seed))
    return store.read_corpus(folder)


def _progress(scenes: Iterator[Scene], count: int, enabled: bool) -> Iterator[Scene]:
    if not enabled:
        return scenes
    from tqdm import tqdm
    return iter(tqdm(scenes, total=count, unit='scene', desc='generating'))


# ---------------------------------------------------------------------------------------------
# Command line (registered as `scripts/opted generate`)
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('--domain', default='target', choices=sorted(DOMAINS),
                        help='scene distribution (default: target)')
    parser.add_argument('--count', type=int, default=1000, help='scenes to generate')
    parser.add_argument('--seed', type=int, default=0, help='corpus seed (held-out split: another)')
    parser.add_argument('--out', type=Path, default=None,
                        help='scene cache folder (default: $OPTED_CACHE_DIR/scenes, else '
                             '<repo>/cache/scenes)')


def run(args: argparse.Namespace) -> int:
    if args.count < 1:
        print('generate: --count must be at least 1', file=sys.stderr)
        return 2
    cache_dir = args.out if args.out is not None else store.default_cache_dir()
    key = corpus_key(args.domain, args.count, args.seed)
    folder = store.corpus_folder(cache_dir, key)
    began = time.perf_counter()
    if store.corpus_complete(folder):
        scenes = len(store.read_corpus(folder))
        what = 'loaded from cache'
    else:
        config = _domain(args.domain)
        store.write_corpus(folder, _progress(iter_corpus(config, args.count, args.seed),
                                             args.count, True), key)
        scenes, what = args.count, 'generated'
    wall = time.perf_counter() - began
    print(f'{scenes} {args.domain} scenes (seed {args.seed}) {what} in {wall:.1f} s '
          f'({scenes / max(wall, 1e-9):.1f} scenes/s)\ncache: {folder}')
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog='opted generate', description=(
        'Generate a corpus of procedural driving scenes into the scene cache.'))
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == '__main__':
    sys.exit(main())
