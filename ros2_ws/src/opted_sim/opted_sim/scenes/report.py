"""`scripts/opted scenes SPEC`: what a scene set holds, so a user checks their data before training.

Per source (the Scene.source of each episode: womd, ngsim, commonroad, gen-...): files (scenes
before ego selection), ego-episodes, episode duration, agents per episode, road polylines, how
many episodes have signals, and the ego's logged route length. `--png` draws a bird's-eye sheet
of a few episodes at their first step (evenly spaced over the set), the ego's logged route in red.
`--json` prints the figures as one JSON object as well.
"""
from __future__ import annotations

import argparse
import json
import math
from collections import defaultdict
from pathlib import Path

import numpy as np

from opted_sim.scenes.model import Scene
from opted_sim.scenes.sources import load_scene_set


def summarise(scenes: list[Scene]) -> dict:
    """Figures per source and over all: {source: {files, episodes, duration_s, ...}}."""
    groups: dict[str, list[Scene]] = defaultdict(list)
    for scene in scenes:
        groups[scene.source].append(scene)
    groups['all'] = list(scenes)

    def spread(values) -> dict:
        values = np.asarray(values, np.float64)
        return {'min': float(values.min()), 'median': float(np.median(values)),
                'max': float(values.max())}

    out = {}
    for source, members in groups.items():
        route = [float(np.linalg.norm(np.diff(s.ego_route, axis=0), axis=1).sum())
                 for s in members]
        out[source] = {
            'files': len({s.scene_id.split('#')[0] for s in members}),
            'episodes': len(members),
            'duration_s': spread([(s.num_steps - 1) * s.dt for s in members]),
            'agents': spread([s.agents.num_agents for s in members]),
            'roads': spread([s.roads.num_polylines for s in members]),
            'ego_route_m': spread(route),
            'with_signals': sum(len(s.lights.lanes) > 0 for s in members),
        }
    return out


def format_summary(summary: dict) -> str:
    header = (f"{'source':12s} {'files':>6s} {'episodes':>8s} {'duration s':>17s} "
              f"{'agents':>13s} {'roads':>13s} {'route m':>17s} {'signals':>7s}")
    lines = [header, '-' * len(header)]

    def rng(d, digits=0):
        return f"{d['min']:.{digits}f}/{d['median']:.{digits}f}/{d['max']:.{digits}f}"

    for source, s in summary.items():
        lines.append(f"{source:12s} {s['files']:6d} {s['episodes']:8d} "
                     f"{rng(s['duration_s'], 1):>17s} {rng(s['agents']):>13s} "
                     f"{rng(s['roads']):>13s} {rng(s['ego_route_m'], 0):>17s} "
                     f"{s['with_signals']:7d}")
    lines.append('(min/median/max per ego-episode)')
    return '\n'.join(lines)


def sheet(scenes: list[Scene], count: int, path: Path, size_px: int = 320) -> list[str]:
    """Write a PNG of `count` evenly spaced episodes; returns their scene ids."""
    import cv2
    from opted_common.atomic import write_atomic
    from opted_sim.dynamics import VehicleParams, centre_to_rear_axle
    from opted_sim.render.camera import CameraSpec
    from opted_sim.render.contact_sheet import bird_eye_view
    count = max(1, min(count, len(scenes)))
    picks = sorted({round(i * (len(scenes) - 1) / max(count - 1, 1)) for i in range(count)})
    columns = min(4, len(picks))
    rows = math.ceil(len(picks) / columns)
    canvas = np.full((rows * (size_px + 22), columns * size_px, 3), 255, np.uint8)
    params = VehicleParams()
    ids = []
    for k, i in enumerate(picks):
        scene = scenes[i]
        a, e = scene.agents, scene.ego_index
        step = int(np.argmax(a.valid[e]))
        yaw = float(a.yaw[e, step])
        axle = centre_to_rear_axle(a.xy[e, step].astype(np.float64), np.float64(yaw), params)
        ego = np.array([axle[0], axle[1], yaw])
        view = bird_eye_view(scene, step, ego, CameraSpec(), size_px=size_px, metres=120.0)
        # the ego's logged route, drawn in the view's frame (heading up, ego 70 % down)
        c, s = math.cos(ego[2]), math.sin(ego[2])
        rel = scene.ego_route.astype(np.float64) - ego[:2]
        scale = size_px / 120.0
        pts = np.stack([size_px / 2 - (rel @ (-s, c)) * scale,
                        0.7 * size_px - (rel @ (c, s)) * scale], 1)
        view = np.ascontiguousarray(view)
        cv2.polylines(view, [np.round(pts).astype(np.int32)], False, (230, 40, 40), 1,
                      cv2.LINE_AA)
        r, col = divmod(k, columns)
        y0, x0 = r * (size_px + 22), col * size_px
        canvas[y0 + 22:y0 + 22 + size_px, x0:x0 + size_px] = view
        name = scene.scene_id if len(scene.scene_id) <= 44 else \
            f'{scene.scene_id[:20]}..{scene.scene_id[-22:]}'
        cv2.putText(canvas, name, (x0 + 4, y0 + 15), cv2.FONT_HERSHEY_SIMPLEX,
                    0.38, (0, 0, 0), 1, cv2.LINE_AA)
        ids.append(scene.scene_id)
    ok, png = cv2.imencode('.png', canvas[:, :, ::-1])
    if not ok:
        raise ValueError(f'{path}: PNG encoding failed')
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, lambda stream: stream.write(png.tobytes()))
    return ids


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog='opted scenes', description=__doc__.splitlines()[0])
    parser.add_argument('spec', help='scene set: a named set, a file, folder or glob, joined '
                                     "with '+' (docs/scenes.md)")
    parser.add_argument('--png', type=Path, default=None, help="write a bird's-eye sheet here")
    parser.add_argument('--count', type=int, default=8, help='episodes on the sheet')
    parser.add_argument('--json', action='store_true', help='also print the figures as JSON')
    args = parser.parse_args(argv)
    if args.count < 1:
        parser.error(f'--count must be at least 1, got {args.count}')
    scenes = load_scene_set(args.spec)
    summary = summarise(scenes)
    print(f'{args.spec}: {len(scenes)} ego-episodes')
    print(format_summary(summary))
    if args.png:
        ids = sheet(scenes, args.count, args.png)
        print(f'wrote {args.png} ({len(ids)} episodes: {", ".join(ids)})')
    if args.json:
        print(json.dumps(summary))
    return 0
