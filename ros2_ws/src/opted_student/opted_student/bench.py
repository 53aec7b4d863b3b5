"""`scripts/opted bench student`: planning latency per control step of the camera students on CPU.

Times what a student does each step at batch 1 under torch.inference_mode: encode the observation
(frames -> latent) and plan (latent, speed, accel, command -> waypoints), for the LTF and the VaVAM
student, on one observation rendered from the first shipped WOMD test scene at the camera size the
student was built for. The students come from their checkpoints where present (--ltf, --vavam),
else they are freshly built from ltf_config() / vavam_config() (same architecture and cost, random
weights; the output says which). The render time of one camera frame is reported separately
(a closed-loop observer renders one new frame per step; the video student reuses its history).
Prints readable lines, then one JSON object as the last line (keys ltf_ms, vavam_ms, render_ms,
threads, runs, and where the models came from).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from opted_common.paths import repo_root
from opted_common.timing import median_ms
from opted_student.models import measurements_to_tensors

DEFAULTS = {'ltf': 'checkpoints/student-ltf/student.pt',
            'vavam': 'checkpoints/student-vavam/student.pt'}


def planning_latency_ms(model, obs, runs: int, warmup: int) -> tuple[float, float]:
    """(median, 90th percentile) ms of one planning step, encode + plan, on `obs`."""
    def step():
        with torch.inference_mode():
            model.plan(model.encode(obs.frames), *measurements_to_tensors(obs))
    return median_ms(step, runs, warmup)


def _student(kind: str, path: Path | None):
    """(model, where it came from) for kind 'ltf' or 'vavam'."""
    from opted_student.models import build_student, load_student, ltf_config, vavam_config
    if path is not None and path.is_file():
        model, _ = load_student(path)
        if model.config.kind != kind:
            raise ValueError(f'{path}: a {model.config.kind} student, not {kind}')
        return model, str(path)
    model = build_student(ltf_config() if kind == 'ltf' else vavam_config()).eval()
    return model, 'fresh'


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog='opted bench student',
                                     description=__doc__.splitlines()[0])
    root = repo_root()
    for kind in ('ltf', 'vavam'):
        parser.add_argument(f'--{kind}', type=Path, default=root / DEFAULTS[kind],
                            help=f'{kind} student checkpoint (default: <repo>/{DEFAULTS[kind]}; '
                                 'a freshly built model where it does not exist)')
    parser.add_argument('--threads', type=int, default=1, help='torch threads')
    parser.add_argument('--runs', type=int, default=100, help='timed runs per model (>= 50)')
    parser.add_argument('--warmup', type=int, default=10, help='untimed runs before timing')
    parser.add_argument('--scenes', default='womd:test',
                        help='scene set; the observation is rendered from its first scene')
    args = parser.parse_args(argv)
    if args.runs < 50:
        parser.error('--runs must be at least 50')
    torch.set_num_threads(args.threads)

    from opted_sim.bank import pack_scenes
    from opted_sim.render.rasterizer import Rasterizer
    from opted_sim.scenes.sources import load_scene_set
    from opted_sim.simulator import Simulator
    from opted_student.observation import CameraObservation, navigation_command

    models = {}
    for kind in ('ltf', 'vavam'):
        try:
            models[kind] = _student(kind, getattr(args, kind))
        except ValueError as exc:
            print(f'bench student: {exc}', file=sys.stderr)
            return 2
        source = models[kind][1]
        if source == 'fresh':
            print(f'{kind}: no checkpoint at {getattr(args, kind)}; timing a freshly built '
                  f'{kind}_config() model (same cost, random weights)')
        else:
            print(f'{kind}: checkpoint {source}')

    scene = load_scene_set(args.scenes)[0]
    bank = pack_scenes([scene])
    renderer = Rasterizer([scene])
    sim = Simulator(bank, 1)
    scene_index = np.array([0])
    valid = bank.agent_valid[bank.ego_agent[0], :int(bank.num_steps[0])]

    result = {}
    renders = {}
    for kind, (model, source) in models.items():
        config = model.config
        history = config.frame_stride * np.arange(config.frames - 1, -1, -1)   # oldest first
        steps = [t for t in range(int(history[0]), len(valid)) if valid[t - history].all()]
        if not steps:
            print(f'bench student: {scene.scene_id} has no logged ego stretch of '
                  f'{config.frames} frames', file=sys.stderr)
            return 2
        t = steps[len(steps) // 2]
        camera = config.camera
        frames = np.stack([renderer.render(bank, scene_index, np.array([t - h]),
                                           sim.log_ego_state(scene_index, np.array([t - h])),
                                           [camera]) for h in history], axis=1)
        ego = sim.log_ego_state(scene_index, np.array([t]))
        obs = CameraObservation(frames, ego[:, 3], ego[:, 4],
                                navigation_command(bank, scene_index, ego))

        size = (camera.width_px, camera.height_px)
        if size not in renders:
            pose = sim.log_ego_state(scene_index, np.array([t]))
            out = np.empty((1, 1, camera.height_px, camera.width_px, 3), np.uint8)
            renders[size] = median_ms(
                lambda: renderer.render(bank, scene_index, np.array([t]), pose, [camera],
                                        out=out), args.runs, args.warmup)

        with torch.inference_mode():
            waypoints = model.plan(model.encode(obs.frames), *measurements_to_tensors(obs))
        median, p90 = planning_latency_ms(model, obs, args.runs, args.warmup)
        params = sum(p.numel() for p in model.parameters())
        print(f'{kind:>5}: {median:7.2f} ms median, {p90:7.2f} ms p90 per step (encode + plan, '
              f'{config.frames} frame(s) of {size[0]}x{size[1]}, {params / 1e6:.2f} M params) '
              f'-> {tuple(waypoints.shape[1:])} waypoints')
        result[f'{kind}_ms'] = round(median, 3)
        result[f'{kind}_p90_ms'] = round(p90, 3)
        result[f'{kind}_source'] = source
        result[f'{kind}_camera'] = f'{size[0]}x{size[1]}'
        result[f'{kind}_frames'] = config.frames
        result[f'{kind}_params'] = params

    for i, (size, (median, p90)) in enumerate(renders.items()):
        key = 'render_ms' if i == 0 else f'render_{size[0]}x{size[1]}_ms'
        print(f'render: {median:7.2f} ms median, {p90:7.2f} ms p90 per frame ({size[0]}x{size[1]},'
              f' one camera, batch 1, {scene.scene_id})')
        result[key] = round(median, 3)
        result[key.replace('_ms', '_p90_ms')] = round(p90, 3)
    result.update(threads=args.threads, runs=args.runs, scene=scene.scene_id)
    print(json.dumps(result))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
