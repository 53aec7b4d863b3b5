"""`opted replay BAG`: score a recorded drive again from its bag alone (no ROS needed).

Reads a bag of `opted graph --bag` with rosbags (a bag cut short, or one whose recorder was
killed, is read up to its last complete message, with a warning), rebuilds the episode from its
SceneState / EpisodeStatus / WaypointPlan messages exactly as the graph's episode recorder does
(`opted_trainer.episode.Recording`), loads the scene named by the SceneState `scene_id` from the
scene set in the bag's metadata (or `--scenes`), and recomputes every metric with
`opted_sim.metrics` as `opted graph` printed them. Writes to `--out`: `metrics.json`,
`summary.png` (bird's-eye view of the whole drive: road polylines, the logged path, the driven
path, collisions and off-road steps marked) and `bev.mp4` (ego-centred bird's-eye video with the
student's plan of every step). `--relabel CKPT` labels every recorded state with that teacher
(Lambda, as the graph's label service does) and reports the mean distance between the student's
recorded plans and the teacher's labels.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from opted_common import json_io
from opted_sim import metrics
from opted_sim.bank import pack_scenes
from opted_sim.closed_loop import evaluate
from opted_sim.dynamics import VehicleParams, rear_axle_to_centre
from opted_sim.render.camera import CameraSpec
from opted_sim.scenes.model import RoadType, Scene
from opted_sim.simulator import SimConfig
from opted_trainer.bag import Bag, read_bag
from opted_trainer.episode import Recording

SCENE_STATE = 'opted_interfaces/msg/SceneState'
EPISODE_STATUS = 'opted_interfaces/msg/EpisodeStatus'
WAYPOINT_PLAN = 'opted_interfaces/msg/WaypointPlan'


@dataclass
class Replay:
    bag: Bag
    recording: Recording
    scene: Scene
    sim_config: SimConfig
    metrics: dict | None                 # None: not scorable (e.g. too few steps)
    not_scored: str = ''
    relabel: dict | None = None
    files: dict[str, Path] = field(default_factory=dict)

    @property
    def warnings(self) -> list[str]:
        return self.bag.warnings


def recordings_of(bag: Bag) -> list[Recording]:
    """Every episode in the bag, in order, as the graph's EpisodeRecorder filled each (by message
    type, so remapped topic names do not matter). Each type's stream is cut where its stamp goes
    back (a new episode starts at step 0; a re-sent state repeats its stamp) or, for SceneState,
    where the scene changes; the i-th piece of every stream is episode i (the topics of one step
    reach the recorder in no fixed order)."""
    from opted_trainer.episode import stamp_ns
    adders = {SCENE_STATE: Recording.add_scene_state, EPISODE_STATUS: Recording.add_episode_status,
              WAYPOINT_PLAN: Recording.add_plan}
    pieces: dict[str, list[list]] = {kind: [] for kind in adders}
    last: dict[str, tuple] = {}
    for m in bag.messages:
        if m.msgtype not in adders:
            continue
        key = (stamp_ns(m.msg.header.stamp), getattr(m.msg, 'scene_id', None))
        previous = last.get(m.msgtype)
        if previous is None or key[0] < previous[0] or key[1] != previous[1]:
            pieces[m.msgtype].append([])
        last[m.msgtype] = key
        pieces[m.msgtype][-1].append(m.msg)
    episodes = []
    for i in range(len(pieces[SCENE_STATE])):
        recording = Recording()
        for kind, add in adders.items():
            for msg in (pieces[kind][i] if i < len(pieces[kind]) else []):
                add(recording, msg)
        episodes.append(recording)
    return [e for e in episodes if e.steps > 0]


def recording_of(bag: Bag) -> Recording:
    """The episode of a one-episode bag (`opted graph --bag`)."""
    episodes = recordings_of(bag)
    if len(episodes) > 1:
        raise ValueError(f'{bag.path}: {len(episodes)} episodes (a bag of `opted graph --train`); '
                         'score it with `replay_run`')
    return episodes[0] if episodes else Recording()


def trainer_episodes(bag: Bag) -> list[dict]:
    """The trainer's per-episode reports (`/trainer/output/episode`, JSON rows of log.csv)."""
    return [json.loads(m.msg.data) for m in bag.messages
            if m.topic.endswith('/trainer/output/episode')]


def phases_of(recordings: list[Recording], reports: list[dict]) -> list[tuple[str, list[int]]]:
    """Consecutive episodes of one trainer mode as (name, episode indices): e.g. an evaluation
    before training, the training episodes, the evaluation after. Reports pair with recordings
    in order, checked by scene id; without reports every episode is one phase 'episodes'."""
    if not reports:
        return [('episodes', list(range(len(recordings))))]
    if len(reports) < len(recordings):
        recordings = recordings[:len(reports)]        # an episode cut off before its report
    phases: list[tuple[str, list[int]]] = []
    for i, (recording, report) in enumerate(zip(recordings, reports)):
        if report.get('scene_id') != recording.scene_id:
            raise ValueError(f"episode {i}: the trainer reported scene '{report.get('scene_id')}'"
                             f" where the bag drove '{recording.scene_id}'")
        mode = report.get('mode', 'episodes')
        if not phases or phases[-1][0].split(' ')[0] != mode:
            same = sum(name.split(' ')[0] == mode for name, _ in phases)
            phases.append((f'{mode} {same + 1}' if same else mode, []))
        phases[-1][1].append(i)
    return phases


def _bag(bag: str | Path | Bag) -> Bag:
    """A bag already read, or read from its path."""
    return bag if isinstance(bag, Bag) else read_bag(bag)


def replay_run(bag_path: str | Path | Bag, scenes: str | None = None,
               out: str | Path | None = None) -> dict:
    """Score every phase of a several-episode bag (`opted graph --train --bag`, `opted demo`) from
    the bag alone: {phase: metrics over its episodes}, as the graph's `evaluate_scenes` scores a
    set; with `out`, also metrics.json there."""
    from opted_sim.scenes.sources import load_scene_set
    from opted_trainer.episode import driven_of
    bag = _bag(bag_path)
    recordings = recordings_of(bag)
    if not recordings:
        raise ValueError(f'{bag.path}: no complete state (SceneState + EpisodeStatus of step 0)')
    spec = scenes or bag.custom_data.get('opted.scenes')
    if spec in (None, 'given in process'):
        spec = 'womd:all'
    by_id = {s.scene_id: s for s in load_scene_set(spec)}
    missing = sorted({r.scene_id for r in recordings} - set(by_id))
    if missing:
        raise ValueError(f"scenes {missing[:3]} are not in the scene set '{spec}' (--scenes)")
    config = sim_config_of(bag)
    result = {'bag': str(bag.path), 'complete': bag.complete, 'warnings': bag.warnings,
              'episodes': len(recordings), 'phases': {}}
    for name, indices in phases_of(recordings, trainer_episodes(bag)):
        chosen = [recordings[i] for i in indices if recordings[i].done]
        if not chosen:
            continue
        bank = pack_scenes([by_id[r.scene_id] for r in chosen])
        scored = evaluate(driven_of(chosen, bank, config.vehicle, config.warmup_steps))
        result['phases'][name] = {'episodes': len(chosen), 'metrics': {
            k: float(v) for k, v in scored.items() if isinstance(v, (int, float))}}
    if out is not None:
        Path(out).mkdir(parents=True, exist_ok=True)
        json_io.write_json(Path(out) / 'metrics.json', result)
    return result


def _dataclass_from(kind, values: dict):
    """A config dataclass from its asdict() JSON (fields it no longer has are dropped)."""
    names = {f.name for f in dataclasses.fields(kind)}
    return kind(**{k: _dataclass_from(VehicleParams, v) if k == 'vehicle' else v
                   for k, v in values.items() if k in names})


def sim_config_of(bag: Bag) -> SimConfig:
    text = bag.custom_data.get('opted.sim_config')
    return _dataclass_from(SimConfig, json.loads(text)) if text else SimConfig()


def camera_of(bag: Bag) -> CameraSpec:
    text = bag.custom_data.get('opted.camera')
    return _dataclass_from(CameraSpec, json.loads(text)) if text else CameraSpec()


def find_scene(scene_id: str, spec: str | None) -> Scene:
    """The scene `scene_id` of set `spec` (None: a real scene is looked for in womd:all, a
    generated one of a named domain is generated again)."""
    from opted_sim.scenes.sources import load_scene_set
    if spec is None and scene_id.startswith('gen-'):
        from opted_sim.scenes import generator
        name, seed, index = scene_id.split('#')[0][4:].rsplit('-', 2)
        if name in generator.DOMAINS:
            scene = generator.generate_scene(generator.DOMAINS[name], int(seed), int(index))
            if scene.scene_id == scene_id:
                return scene
        raise ValueError(f"scene '{scene_id}': not a scene of a named domain; pass --scenes")
    for scene in load_scene_set(spec or 'womd:all'):
        if scene.scene_id == scene_id:
            return scene
    raise ValueError(f"scene '{scene_id}' is not in the scene set '{spec or 'womd:all'}'")


def replay(bag_path: str | Path | Bag, out: str | Path | None = None, scenes: str | None = None,
           relabel: str | Path | None = None, video: bool = True) -> Replay:
    bag = _bag(bag_path)
    recording = recording_of(bag)
    if recording.steps == 0:
        raise ValueError(f'{bag.path}: no complete state (SceneState + EpisodeStatus of step 0)')
    spec = scenes or bag.custom_data.get('opted.scenes')
    if spec == 'given in process':
        spec = None
    scene = find_scene(recording.scene_id, spec)
    bank = pack_scenes([scene])
    config = sim_config_of(bag)
    driven = recording.driven(bank, config.vehicle, config.warmup_steps)
    result = Replay(bag, recording, scene, config, None)
    try:
        result.metrics = evaluate(driven)
    except ValueError as exc:                      # as `opted graph`: too few steps to score
        result.not_scored = str(exc)
    if relabel is not None:
        result.relabel = relabel_states(recording, bank, relabel)
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        result.files['metrics'] = out / 'metrics.json'
        json_io.write_json(result.files['metrics'], {
            'bag': str(bag.path), 'scene_id': scene.scene_id, 'states': recording.steps,
            'complete': bag.complete, 'warnings': bag.warnings, 'metrics': result.metrics,
            'not_scored': result.not_scored or None, 'relabel': result.relabel})
        result.files['summary'] = out / 'summary.png'
        write_summary(result.files['summary'], scene, recording, config.vehicle, result.metrics)
        if video:
            path = out / 'bev.mp4'
            if write_video(path, scene, recording, camera_of(bag)):
                result.files['video'] = path
    return result


# ------------------------------------------------------------------------------- relabelling
def relabel_states(recording: Recording, bank, checkpoint: str | Path) -> dict:
    """Label every recorded state that has a plan with the teacher (Lambda, K = 40, the graph's
    label service setup) at the plan's waypoint times; mean distance plan vs label (m) over the
    states whose whole label lies inside the log (the last 4 s of a log get none)."""
    from opted_teacher.labeller import StudentStates
    from opted_teacher.lambda_labeller import TeacherLabeller, lambda_from_checkpoint
    labeller = TeacherLabeller(lambda_from_checkpoint(checkpoint, bank, 40))
    last = int(bank.num_steps[0]) - 1
    steps = [s for s in range(recording.steps) if s in recording.plans and s < last
             and recording.plan_times[s].max() <= labeller.max_horizon_s + 1e-9]
    out = {'teacher': str(checkpoint), 'states': recording.steps, 'labelled': 0,
           'mean_label_displacement_m': None, 'per_step_m': {}}
    if not steps:
        return out
    gaps = {}
    for s in steps:
        # One state per call, as the service is called: the teacher network's float32 round-off
        # depends on the batch size (batched labels differ by ~1e-5 m).
        ego = np.array([[getattr(recording.states[s].ego, k) for k in (
            'x', 'y', 'yaw', 'speed', 'acceleration', 'steering_angle')]], np.float64)
        batch = labeller.label(StudentStates((recording.scene_id,), np.array([s]), ego),
                               recording.plan_times[s][None])
        if batch.valid[0].all():
            gaps[s] = float(np.linalg.norm(recording.plans[s] - batch.waypoints[0],
                                           axis=1).mean())
    out.update(labelled=len(gaps), per_step_m=gaps,
               mean_label_displacement_m=float(np.mean(list(gaps.values()))) if gaps else None)
    return out


# ------------------------------------------------------------------------------- pictures
_ROAD_BGR = {RoadType.LANE: (110, 90, 60), RoadType.ROAD_EDGE: (210, 210, 210),
             RoadType.ROAD_LINE: (150, 150, 150), RoadType.CROSSWALK: (120, 120, 120),
             RoadType.SPEED_BUMP: (60, 170, 200), RoadType.DRIVEWAY: (80, 80, 80)}
LOG_BGR, DRIVEN_BGR = (80, 200, 80), (60, 60, 240)
AT_FAULT_BGR, NOT_AT_FAULT_BGR, OFFROAD_BGR = (0, 0, 255), (0, 200, 255), (230, 60, 230)


def write_summary(path: Path, scene: Scene, recording: Recording, vehicle: VehicleParams,
                  scores: dict | None, size_px: int = 900) -> None:
    """Whole-drive bird's-eye view: roads, log path (green), driven path (red, box centre),
    collisions (crosses: red at fault, amber not), off-road steps (magenta)."""
    import cv2
    n = recording.steps
    pose = recording.rear_axle()
    driven = rear_axle_to_centre(pose[:, :2], pose[:, 2], vehicle)
    j = scene.ego_index
    log = scene.agents.xy[j][scene.agents.valid[j]].astype(np.float64)
    points = np.concatenate([driven, log])
    lo, hi = points.min(0) - 25.0, points.max(0) + 25.0
    span = hi - lo
    header = 70
    scale = min(size_px / span[0], (size_px - header) / span[1])
    width, height = int(math.ceil(span[0] * scale)), int(math.ceil(span[1] * scale)) + header

    def px(xy):
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        u = (xy[:, 0] - lo[0]) * scale
        v = header + (hi[1] - xy[:, 1]) * scale            # north up
        return np.round(np.stack([u, v], 1) * 16).astype(np.int32)

    img = np.full((height, width, 3), 28, np.uint8)
    roads = scene.roads
    for r in range(roads.num_polylines):
        kind = int(roads.types[r])
        if kind == RoadType.STOP_SIGN:
            continue
        closed = kind in (RoadType.CROSSWALK, RoadType.SPEED_BUMP, RoadType.DRIVEWAY)
        cv2.polylines(img, [px(roads.polyline(r))], closed, _ROAD_BGR.get(RoadType(kind),
                      (90, 90, 90)), 1, cv2.LINE_AA, 4)
    cv2.polylines(img, [px(log)], False, LOG_BGR, 2, cv2.LINE_AA, 4)
    cv2.polylines(img, [px(driven)], False, DRIVEN_BGR, 2, cv2.LINE_AA, 4)
    u, v = px(driven[:1])[0] // 16
    cv2.circle(img, (int(u), int(v)), 5, (255, 255, 255), 1, cv2.LINE_AA)
    for t in range(n):
        status = recording.status[t]
        (u, v), = px(driven[t]) // 16
        if status.offroad:
            cv2.circle(img, (int(u), int(v)), 3, OFFROAD_BGR, -1, cv2.LINE_AA)
        if status.collision:
            colour = AT_FAULT_BGR if status.at_fault else NOT_AT_FAULT_BGR
            cv2.drawMarker(img, (int(u), int(v)), colour, cv2.MARKER_TILTED_CROSS, 14, 2)
    text = [f'{scene.scene_id}: {n} states ({(n - 1) * scene.dt:.1f} s)   green log, red driven, '
            'x collision, magenta off-road']
    if scores:
        text.append(f"score {100 * scores['scene_score']:.1f} %   progress "
                    f"{100 * scores['progress']:.1f} %   at-fault "
                    f"{scores['collision_at_fault_rate']:.0%}   off-road {scores['offroad_rate']:.0%}   corridor "
                    f"{scores['corridor_exit_rate']:.0%}   {1000 * scores['distance_km']:.1f} m")
    for k, line in enumerate(text):
        cv2.putText(img, line, (8, 22 + 26 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (235, 235, 235),
                    1, cv2.LINE_AA)
    if not cv2.imwrite(str(path), img):
        raise OSError(f'{path}: could not write the PNG')


def write_video(path: Path, scene: Scene, recording: Recording, camera: CameraSpec,
                size_px: int = 400, metres: float = 80.0, fps: float = 10.0) -> bool:
    """Ego-centred bird's-eye video (heading up) of every recorded state, the student's plan
    (cyan), the log ahead (green) and the driven path (red). False: no mp4 encoder here."""
    import cv2
    from opted_sim.render.contact_sheet import bird_eye_view
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*'mp4v'), fps, (size_px, size_px))
    if not writer.isOpened():
        print(f'warning: {path}: OpenCV has no mp4v encoder here; no video', file=sys.stderr)
        return False
    scale = size_px / metres
    pose = recording.rear_axle()
    j = scene.ego_index
    log, valid = scene.agents.xy[j].astype(np.float64), scene.agents.valid[j]
    last = scene.agents.xy.shape[1] - 1
    try:
        for t in range(recording.steps):
            x0, y0, yaw = pose[t]
            frame = bird_eye_view(scene, min(t, last), pose[t], camera, size_px, metres)
            frame = np.ascontiguousarray(frame[:, :, ::-1])        # RGB -> BGR
            c, s = math.cos(yaw), math.sin(yaw)

            def px(xy):
                rel = np.asarray(xy, np.float64).reshape(-1, 2) - (x0, y0)
                fwd, left = rel @ (c, s), rel @ (-s, c)
                return np.round(np.stack([size_px / 2 - left * scale,
                                          0.7 * size_px - fwd * scale], 1) * 16).astype(np.int32)

            ahead = log[t:][valid[t:]]
            if len(ahead) > 1:
                cv2.polylines(frame, [px(ahead)], False, LOG_BGR, 1, cv2.LINE_AA, 4)
            if t > 0:
                cv2.polylines(frame, [px(pose[:t + 1, :2])], False, DRIVEN_BGR, 2, cv2.LINE_AA, 4)
            if t in recording.plans:
                for u, v in recording.plans[t]:              # base_link: x forward, y left
                    cv2.circle(frame, (int(size_px / 2 - v * scale),
                                       int(0.7 * size_px - u * scale)), 3, (255, 255, 0), -1,
                               cv2.LINE_AA)
            status = recording.status[t]
            line = f't {t * scene.dt:4.1f} s  v {recording.states[t].ego.speed:4.1f} m/s'
            if status.collision:
                line += '  COLLISION' + (' at fault' if status.at_fault else '')
            if status.offroad:
                line += '  OFF-ROAD'
            cv2.putText(frame, line, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1,
                        cv2.LINE_AA)
            writer.write(frame)
    finally:
        writer.release()
    return True


# ------------------------------------------------------------------------------- command
def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog='opted replay', description=__doc__.splitlines()[0])
    parser.add_argument('bag', type=Path, help='bag folder of `opted graph --bag` (or its .mcap)')
    parser.add_argument('--out', type=Path, default=None,
                        help='folder for metrics.json, summary.png, bev.mp4 (default: '
                             '<bag>-replay beside the bag)')
    parser.add_argument('--scenes', default=None,
                        help="scene set holding the bag's scene (default: the one in the bag's "
                             'metadata)')
    parser.add_argument('--relabel', type=Path, default=None, metavar='CKPT',
                        help='teacher checkpoint: label every recorded state, report the mean '
                             'plan-vs-label distance')
    parser.add_argument('--no-video', action='store_true', help='skip bev.mp4')
    parser.add_argument('--threads', type=int, default=1, help='torch threads (--relabel)')
    args = parser.parse_args(argv)
    if not args.bag.exists():
        raise SystemExit(f'opted replay: no bag at {args.bag}')
    if args.relabel is not None:
        import torch
        torch.set_num_threads(args.threads)
    folder = args.bag.parent if args.bag.is_file() else args.bag
    out = args.out or folder.with_name(folder.name + '-replay')
    try:
        bag = read_bag(args.bag)                  # read once, for either kind of bag
        if len(recordings_of(bag)) > 1:
            return _main_run(args, bag, out)
        result = replay(bag, out, args.scenes, args.relabel, video=not args.no_video)
    except (ValueError, FileNotFoundError) as exc:
        raise SystemExit(f'opted replay: {exc}') from None
    bag, recording = result.bag, result.recording
    print(f'{folder}: {len(bag.messages)} messages on {len(bag.topics)} topics'
          + ('' if bag.complete else ' (incomplete bag)'))
    for text in bag.warnings:
        print(f'warning: {text}')
    n = recording.steps
    print(f'{result.scene.scene_id}: {n} states ({n - 1} steps) replayed from the bag'
          + ('' if recording.done else ' (the episode did not reach its end)'))
    if result.metrics is None:
        print(f'not scored: {result.not_scored}')
    else:
        label = Path(bag.custom_data.get('opted.checkpoint', folder.name)).stem
        print(metrics.markdown_table({label: {k: {'mean': v} for k, v in result.metrics.items()
                                              if isinstance(v, (int, float))}}))
    if result.relabel is not None:
        r = result.relabel
        text = f"teacher relabel: {r['labelled']}/{r['states']} states labelled"
        if r['mean_label_displacement_m'] is not None:
            text += (f"; mean distance recorded plan vs teacher label "
                     f"{r['mean_label_displacement_m']:.2f} m")
        print(text)
    for name, path in result.files.items():
        print(f'{name}: {path}')
    return 0


def _main_run(args, bag: Bag, out: Path) -> int:
    """A several-episode bag: the metrics of each phase (evaluation before, training, after)."""
    if args.relabel is not None:
        raise ValueError('--relabel takes a one-episode bag')
    result = replay_run(bag, args.scenes, out)
    print(f"{args.bag}: {result['episodes']} episodes replayed from the bag"
          + ('' if result['complete'] else ' (incomplete bag)'))
    for text in result['warnings']:
        print(f'warning: {text}')
    print(metrics.markdown_table({f"{name} ({phase['episodes']} episodes)": {
        k: {'mean': v} for k, v in phase['metrics'].items()}
        for name, phase in result['phases'].items()}))
    print(f"metrics: {out / 'metrics.json'} (summary.png and bev.mp4 are written for a "
          'one-episode bag)')
    return 0
