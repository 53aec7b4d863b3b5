"""`scripts/opted bench render`: camera frames per second on one core, real WOMD scenes.

Renders batches of logged ego states (random scenes and steps of every shipped WOMD file) with
the front camera at 256x128 and at AlpaSim's 512x320, in the canonical look and randomised.
Prints readable lines, then one JSON object as the last line (keys fps_256x128, fps_512x320,
fps_256x128_randomised, fps_512x320_randomised, fps_256x128_textured, fps_512x320_textured
(canonical look with CameraSpec.ground_texture = 0.15, as in results/vavam-ground-texture),
scenes, batch).
"""
from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np

from opted_sim.bank import pack_scenes
from opted_sim.dynamics import VehicleParams, centre_to_rear_axle
from opted_sim.render.camera import CameraSpec
from opted_sim.render.rasterizer import Rasterizer
from opted_sim.scenes.sources import WOMD_DIR
from opted_sim.scenes.womd import load_womd_dir

RESOLUTIONS = ((256, 128), (512, 320))
TEXTURE = 0.15


def _frames_per_second(renderer, bank, scenes, steps, ego, camera, seconds, rng) -> float:
    out = np.empty((len(scenes), 1, camera.height_px, camera.width_px, 3), np.uint8)
    renderer.render(bank, scenes, steps, ego, [camera], rng=rng, out=out)   # compile, caches
    frames, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        renderer.render(bank, scenes, steps, ego, [camera], rng=rng, out=out)
        frames += len(scenes)
    return frames / (time.perf_counter() - start)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog='opted bench render', description=__doc__.splitlines()[0])
    parser.add_argument('--seconds', type=float, default=3.0, help='timing window per setting')
    parser.add_argument('--batch', type=int, default=64, help='frames per render call')
    parser.add_argument('--data', default=str(WOMD_DIR), help='WOMD scene folder')
    parser.add_argument('--core', type=int, default=None,
                        help='CPU core to pin to (default: the lowest allowed)')
    args = parser.parse_args(argv)
    try:
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0)) if args.core is None
                                 else args.core})
    except (AttributeError, OSError):
        pass
    scenes = load_womd_dir(args.data)
    bank = pack_scenes(scenes)
    start = time.perf_counter()
    renderer = Rasterizer(scenes)
    build_s = time.perf_counter() - start
    triangles = [len(renderer.primitives(s.scene_id).triangles) for s in scenes]
    print(f'{bank.num_scenes} real WOMD ego-episodes, {np.mean(triangles):,.0f} ground triangles '
          f'per scene (primitives built in {build_s:.1f} s), one core, batch {args.batch}')

    rng = np.random.default_rng(0)
    index = rng.integers(0, bank.num_scenes, args.batch)
    steps = rng.integers(0, bank.num_steps[index])
    j = bank.ego_agent[index]
    yaw = bank.agent_yaw[j, steps].astype(np.float64)
    rear = centre_to_rear_axle(bank.agent_xy[j, steps].astype(np.float64), yaw, VehicleParams())
    ego = np.column_stack([rear, yaw])

    result = {}
    for width, height in RESOLUTIONS:
        camera = CameraSpec(width_px=width, height_px=height)
        textured = CameraSpec(width_px=width, height_px=height, ground_texture=TEXTURE)
        for look, look_rng, cam in (('', None, camera),
                                    ('_randomised', np.random.default_rng(1), camera),
                                    ('_textured', None, textured)):
            fps = _frames_per_second(renderer, bank, index, steps, ego, cam, args.seconds,
                                     look_rng)
            result[f'fps_{width}x{height}{look}'] = round(fps, 1)
            print(f'{width}x{height} {look[1:] or "canonical":>10}: {fps:10,.0f} frames/s')
    result.update(scenes=bank.num_scenes, batch=args.batch)
    print(json.dumps(result))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
