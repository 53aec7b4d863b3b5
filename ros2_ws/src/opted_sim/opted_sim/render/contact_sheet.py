"""Contact sheet: example camera frames from real WOMD scenes and generated scenes, each next to a
bird's-eye view of the same state, so a reader sees what the student sees.

Each row: the front camera in the canonical look, the same frame with randomised appearance
(sensor noise left out unless --noise: it would multiply the PNG's size), and the bird's-eye
view (drawn from the scene model, not from the renderer's primitives: ego in red, its camera's
field of view in yellow, vehicles blue, pedestrians orange, cyclists green, signal stop points
in their state's colour, stop signs as red dots).
"""
from __future__ import annotations

import argparse
import math
from pathlib import Path

import cv2
import numpy as np

from opted_sim.bank import pack_scenes
from opted_sim.dynamics import VehicleParams, centre_to_rear_axle
from opted_sim.render.camera import CameraSpec
from opted_sim.render.config import RasterConfig
from opted_sim.render.rasterizer import Rasterizer
from opted_sim.scenes.model import AgentType, LightState, LineColour, RoadType, Scene
from opted_sim.scenes.sources import REPO, WOMD_DIR
from opted_sim.scenes.womd import load_womd_file

# (file, log step): the two signalised files, dense urban scenes and a highway-like one.
WOMD_EXAMPLES = (
    ('tfrecord-00000-of-00150_2a173b334be3d32c.json.gz', 60),
    ('tfrecord-00000-of-00150_2af8a17d6cee3f8.json.gz', 30),
    ('tfrecord-00000-of-01000_222.json.gz', 10),
    ('tfrecord-00000-of-01000_325.json.gz', 40),
    ('tfrecord-00001-of-01000_307.json.gz', 20),
    ('tfrecord-00002-of-01000_407.json.gz', 50),
)
GENERATED_STEP = 30
_LIGHT_BGR = {LightState.UNKNOWN: (160, 160, 160), LightState.STOP: (40, 40, 255),
              LightState.CAUTION: (0, 200, 255), LightState.GO: (60, 220, 60)}
_AGENT_BGR = {AgentType.VEHICLE: (230, 160, 80), AgentType.PEDESTRIAN: (40, 140, 255),
              AgentType.CYCLIST: (80, 220, 80)}


def bird_eye_view(scene: Scene, step: int, ego: np.ndarray, camera: CameraSpec,
                  size_px: int = 320, metres: float = 90.0) -> np.ndarray:
    """(size_px, size_px, 3) uint8 RGB, ego-centred and heading up, the ego 70 % down the image;
    ego = rear-axle x, y, yaw."""
    scale = size_px / metres
    x0, y0, yaw = float(ego[0]), float(ego[1]), float(ego[2])
    c, s = math.cos(yaw), math.sin(yaw)

    def pixels(points: np.ndarray) -> np.ndarray:
        rel = np.asarray(points, np.float64).reshape(-1, 2) - (x0, y0)
        fwd, left = rel @ (c, s), rel @ (-s, c)
        return np.stack([size_px / 2 - left * scale, 0.7 * size_px - fwd * scale], 1)

    def poly(points):
        return [np.round(pixels(points) * 16).astype(np.int32)]   # 4 fractional bits

    img = np.full((size_px, size_px, 3), 28, np.uint8)
    roads = scene.roads
    for r in range(roads.num_polylines):
        pts, kind = roads.polyline(r), roads.types[r]
        if kind == RoadType.LANE:
            cv2.polylines(img, poly(pts), False, (70, 70, 70), max(1, int(3.5 * scale)),
                          cv2.LINE_AA, 4)
    for r in range(roads.num_polylines):
        pts, kind = roads.polyline(r), roads.types[r]
        if kind == RoadType.LANE:
            cv2.polylines(img, poly(pts), False, (120, 95, 60), 1, cv2.LINE_AA, 4)
        elif kind == RoadType.ROAD_EDGE:
            cv2.polylines(img, poly(pts), False, (210, 210, 210), 1, cv2.LINE_AA, 4)
        elif kind == RoadType.ROAD_LINE:
            yellow = roads.line_colour[r] == LineColour.YELLOW
            cv2.polylines(img, poly(pts), False, (40, 190, 230) if yellow else (245, 245, 245), 1,
                          cv2.LINE_AA, 4)
        elif kind in (RoadType.CROSSWALK, RoadType.DRIVEWAY, RoadType.SPEED_BUMP):
            colour = {RoadType.CROSSWALK: (200, 200, 200), RoadType.DRIVEWAY: (90, 90, 90),
                      RoadType.SPEED_BUMP: (60, 170, 200)}[RoadType(kind)]
            cv2.polylines(img, poly(pts), True, colour, 1, cv2.LINE_AA, 4)
        elif kind == RoadType.STOP_SIGN:
            u, v = pixels(pts[:1])[0]
            cv2.circle(img, (int(u), int(v)), 3, (40, 40, 230), -1, cv2.LINE_AA)
    for k, stop in enumerate(scene.lights.stop_points):
        u, v = pixels(stop)[0]
        cv2.circle(img, (int(u), int(v)), 4, _LIGHT_BGR[LightState(scene.lights.states[k, step])],
                   -1, cv2.LINE_AA)
    a = scene.agents
    for i in np.nonzero(a.valid[:, step])[0]:
        if i == scene.ego_index:
            continue
        corners = _box(a.xy[i, step], a.yaw[i, step], a.length[i], a.width[i])
        cv2.fillPoly(img, poly(corners), _AGENT_BGR.get(AgentType(a.types[i]), (200, 120, 200)),
                     cv2.LINE_AA, 4)
    ego_centre = np.array([x0, y0]) + VehicleParams().rear_axle_offset * np.array([c, s])
    cv2.fillPoly(img, poly(_box(ego_centre, yaw, a.length[scene.ego_index],
                                a.width[scene.ego_index])), (40, 40, 230), cv2.LINE_AA, 4)
    eye = np.array([x0 + c * camera.x_m - s * camera.y_m, y0 + s * camera.x_m + c * camera.y_m])
    half = math.radians(camera.hfov_deg) / 2
    for side in (-half, half):
        h = yaw + camera.yaw_rad + side
        ray = np.stack([eye, eye + 60.0 * np.array([math.cos(h), math.sin(h)])])
        cv2.polylines(img, poly(ray), False, (0, 220, 255), 1, cv2.LINE_AA, 4)
    return img[:, :, ::-1].copy()


def _box(centre, yaw, length, width) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    half = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]]) * (0.5 * length, 0.5 * width)
    return np.asarray(centre) + half @ np.array([[c, s], [-s, c]])


def _examples(args) -> tuple[list[Scene], list[int], list[str]]:
    scenes, steps, notes = [], [], []
    for name, step in WOMD_EXAMPLES:
        scene = load_womd_file(Path(args.data) / name)[0]
        scenes.append(scene)
        steps.append(step)
        notes.append('WOMD')
    try:
        from opted_sim.scenes.generator import generate_corpus
        generated = generate_corpus('target', args.generated, 0)
    except Exception as exc:   # the generator is optional here: the sheet still shows WOMD
        print(f'generated scenes unavailable ({type(exc).__name__}: {exc}); WOMD only')
        generated = []
    for scene in generated:
        scenes.append(scene)
        steps.append(min(GENERATED_STEP, scene.num_steps - 1))
        notes.append('generated target')
    return scenes, steps, notes


def contact_sheet(scenes: list[Scene], steps: list[int], notes: list[str],
                  camera: CameraSpec, config: RasterConfig = RasterConfig(),
                  seed: int = 0) -> np.ndarray:
    """(rows * H, 2 W + H, 3) uint8 RGB: canonical frame, randomised frame, bird's-eye view."""
    bank = pack_scenes(scenes)
    renderer = Rasterizer(scenes, config)
    index = np.arange(len(scenes))
    step = np.array(steps)
    j = bank.ego_agent[index]
    yaw = bank.agent_yaw[j, step].astype(np.float64)
    rear = centre_to_rear_axle(bank.agent_xy[j, step].astype(np.float64), yaw, VehicleParams())
    ego = np.column_stack([rear, yaw])
    canonical = renderer.render(bank, index, step, ego, [camera])[:, 0]
    randomised = renderer.render(bank, index, step, ego, [camera],
                                 rng=np.random.default_rng(seed))[:, 0]
    rows = []
    for i, scene in enumerate(scenes):
        bev = bird_eye_view(scene, steps[i], ego[i], camera, size_px=camera.height_px)
        row = np.concatenate([canonical[i], randomised[i], bev], 1)
        label = f'{notes[i]}  {scene.scene_id}  step {steps[i]}'
        cv2.putText(row, label, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 3, cv2.LINE_AA)
        cv2.putText(row, label, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1,
                    cv2.LINE_AA)
        rows.append(row)
    return np.concatenate(rows, 0)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog='opted contact-sheet',
                                     description=__doc__.splitlines()[0])
    parser.add_argument('--out', default=str(REPO / 'docs' / 'render_contact_sheet.png'),
                        help='PNG to write')
    parser.add_argument('--data', default=str(WOMD_DIR), help='WOMD scene folder')
    parser.add_argument('--generated', type=int, default=4,
                        help='generated target-domain scenes to add (0: none)')
    parser.add_argument('--width', type=int, default=512, help='px, camera image width')
    parser.add_argument('--height', type=int, default=320, help='px, camera image height')
    parser.add_argument('--seed', type=int, default=0, help='seed of the randomised looks')
    parser.add_argument('--noise', action='store_true', help='show the sensor noise too')
    parser.add_argument('--ground-texture', type=float, default=0.0,
                        help="the camera's world-anchored ground texture contrast "
                             '(CameraSpec.ground_texture; 0: flat-shaded ground)')
    args = parser.parse_args(argv)
    scenes, steps, notes = _examples(args)
    camera = CameraSpec(width_px=args.width, height_px=args.height,
                        ground_texture=args.ground_texture)
    config = RasterConfig() if args.noise else RasterConfig(random_noise_std=0.0)
    sheet = contact_sheet(scenes, steps, notes, camera, config, args.seed)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), sheet[:, :, ::-1], [cv2.IMWRITE_PNG_COMPRESSION, 9]):
        raise OSError(f'could not write {out}')
    print(f'{len(scenes)} frames ({notes.count("WOMD")} WOMD, {len(scenes) - notes.count("WOMD")} '
          f'generated) at {args.width}x{args.height} -> {out}')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
