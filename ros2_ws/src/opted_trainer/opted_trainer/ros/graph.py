"""`scripts/opted graph`: the closed-loop driving graph in one process, one scene in lockstep.

Nodes on one SingleThreadedExecutor (deterministic): the simulator (`/sim`, the /clock source,
rendering the student's camera), the camera student (`/student`), the MPC controller
(`/controller`), optionally the teacher's label service (`/teacher`, Lambda with a teacher
checkpoint) with a client asking it to label every state, a recorder of the episode, and with
`--bag DIR` the MCAP bag recorder (recorder.py; `opted replay DIR` scores the bag again). The
simulator publishes step 0, and every command it receives for step t moves it to step t + 1,
until the log ends; then the closed-loop metrics of the episode are printed (opted_sim.metrics,
as `opted evaluate` reports them). Ctrl-C or SIGTERM stops the run cleanly (never inside a bag
write; the bag is closed with its summary) and scores the part driven.

`--train opted|bc|road` adds the trainer node (`/trainer`, trainer_node.py; for opted the
teacher's label service, which the trainer calls itself) and drives `--episodes` episodes over
`--scenes` one after the other (the simulator switches scenes between episodes), the decoder
updated and reloaded by the student between episodes; `--eval-scenes` are scored closed loop
before and after with the trainer in eval mode (the same metrics as one graph episode, over the
set). The run folder gets args.json, student.pt, log.csv (a row per episode), eval.json.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import rclpy
import torch
from opted_interfaces.msg import EpisodeStatus, SceneState, WaypointPlan
from opted_interfaces.srv import LabelState
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.signals import SignalHandlerOptions

from opted_sim import metrics
from opted_sim.closed_loop import evaluate
from opted_sim.paths import repo_root
from opted_sim.ros.controller_node import ControllerNode
from opted_sim.ros.sim_node import SimNode
from opted_sim.ros.sync import LOCKSTEP_QOS
from opted_sim.scenes.model import Scene
from opted_sim.scenes.sources import load_scene_set
from opted_student.models import load_student
from opted_student.ros.student_node import DEFAULT_CHECKPOINT, StudentNode
from opted_trainer.episode import Recording, driven_of
from opted_trainer.opted import METHODS, OptedConfig, episode_schedule
from opted_trainer.ros.recorder import DEFAULT_TOPICS, INTERRUPTS, BagRecorder, image_topics
from opted_trainer.ros.trainer_node import TrainerNode

SIM_TO_STUDENT = ('odometry', 'acceleration', 'navigation_command')
REPO = repo_root()
DEFAULT_TEACHER = REPO / 'checkpoints' / 'teacher-attention' / 'teacher.pt'
# What a bag of a training run records besides DEFAULT_TOPICS.
TRAINER_TOPICS = ('/trainer/output/episode', '/trainer/output/decoder_weights',
                  '/student/output/decoder_weights_loaded')
SIM_TO_CONTROLLER = ('odometry', 'acceleration', 'steering')


def remap(pairs: list[tuple[str, str]]) -> list[str]:
    """Node-local `--ros-args -r from:=to` arguments."""
    args = ['--ros-args']
    for source, target in pairs:
        args += ['-r', f'{source}:={target}']
    return args


class EpisodeRecorder(Node):
    """Fills a Recording from the simulator's state and status and the student's plan
    (`restart`: a new Recording for the next episode)."""

    def __init__(self, **kwargs):
        super().__init__('graph_recorder', **kwargs)
        self.recording = Recording()
        self.create_subscription(SceneState, '/sim/output/scene_state',
                                 lambda m: self.recording.add_scene_state(m), LOCKSTEP_QOS)
        self.create_subscription(EpisodeStatus, '/sim/output/episode_status',
                                 lambda m: self.recording.add_episode_status(m), LOCKSTEP_QOS)
        self.create_subscription(WaypointPlan, '/student/output/plan',
                                 lambda m: self.recording.add_plan(m), LOCKSTEP_QOS)

    def restart(self) -> Recording:
        self.recording = Recording()
        return self.recording


class DrivingGraph:
    """The graph's nodes on one executor. `run` drives the episode; `close` destroys them.

    With `trainer` (an OptedConfig) the trainer node joins (trainer_node.py): `drive` runs one
    episode of any scene of the set with the trainer in `train` or `eval` mode and returns once
    the trainer has finished it (labels in, update done, weights loaded by the student);
    `evaluate_scenes` scores scenes closed loop with the trainer in eval mode."""

    def __init__(self, checkpoint: str | Path, scenes: str | Sequence[Scene] = 'womd:test',
                 scene_index: int = 0, teacher=None, context=None,
                 bag: str | Path | None = None, bag_topics: Sequence[str] | None = None,
                 sim_parameters: Sequence[Parameter] = (), trainer: OptedConfig | None = None,
                 run_dir: str | Path | None = None,
                 trainer_parameters: Sequence[Parameter] = ()):
        """scenes: a scene set (scenes/sources.py) or the scenes themselves; teacher: a teacher
        checkpoint (Lambda) or a Labeller (labeller.py) for the label service; bag: record into
        this folder (recorder.py; bag_topics: its topics, default DEFAULT_TOPICS);
        sim_parameters: more `/sim` parameters (e.g. mode); trainer: add the trainer node with
        this OptedConfig (opted needs `teacher`), writing into run_dir; trainer_parameters: more
        `/trainer` parameters (e.g. label_timeout_s)."""
        self.nodes: list[Node] = []
        try:
            self._build(checkpoint, scenes, scene_index, teacher, context, bag, bag_topics,
                        sim_parameters, trainer, run_dir, trainer_parameters)
        except BaseException:
            for node in self.nodes:            # a bag folder already created gets closed
                node.destroy_node()
            raise

    def _build(self, checkpoint, scenes, scene_index, teacher, context, bag, bag_topics,
               sim_parameters, trainer, run_dir, trainer_parameters):
        camera = load_student(checkpoint)[0].config.camera
        self.camera = camera
        self.checkpoint = Path(checkpoint)
        sim_time = [Parameter('use_sim_time', value=True)]
        given = None if isinstance(scenes, str) else list(scenes)
        if trainer is not None and given is None:
            given = load_scene_set(scenes)         # the trainer and the teacher need them too
        road = trainer is not None and trainer.method == 'road'
        self.sim = SimNode(cameras=[camera], scenes=given, context=context, parameter_overrides=[
            Parameter('scenes', value=scenes if isinstance(scenes, str) else 'given in process'),
            Parameter('scene_index', value=scene_index),
            Parameter('autostart', value=False)] + list(sim_parameters),
            cli_args=remap([('/sim/input/control', '/controller/output/control')]))
        self.nodes.append(self.sim)
        image = f'{camera.name}/image'
        self.student = StudentNode(context=context, parameter_overrides=sim_time + [
            Parameter('checkpoint', value=str(checkpoint))], cli_args=remap(
            [(f'/student/input/{t}', f'/sim/output/{t}') for t in (image,) + SIM_TO_STUDENT]
            + ([('/student/input/decoder_weights', '/trainer/output/decoder_weights')]
               if trainer is not None else [])))
        # RoaD executes its recovery: the controller tracks the trainer's plan.
        plan_source = '/trainer/output/plan' if road else '/student/output/plan'
        self.controller = ControllerNode(context=context, parameter_overrides=sim_time,
                                         cli_args=remap(
            [(f'/controller/input/{t}', f'/sim/output/{t}') for t in SIM_TO_CONTROLLER]
            + [('/controller/input/plan', plan_source)]))
        self.nodes.append(self.student)
        self.nodes.append(self.controller)
        self.recorder = EpisodeRecorder(context=context, parameter_overrides=sim_time)
        self.nodes.append(self.recorder)
        self.labels = None
        self.teacher = None
        self.trainer = None
        if trainer is not None:
            if trainer.method == 'opted':
                if teacher is None:
                    raise ValueError("the 'opted' trainer needs a teacher (its label service)")
                self.teacher = self._label_server(teacher, context, given)
                self.nodes.append(self.teacher)
            self.trainer = TrainerNode(
                scenes=given, opted=trainer, context=context, parameter_overrides=[
                    Parameter('checkpoint', value=str(checkpoint)),
                    Parameter('run_dir', value=str(run_dir) if run_dir is not None else ''),
                    Parameter('mode', value='train' if run_dir is not None else 'eval')]
                + list(trainer_parameters),
                cli_args=remap([('/trainer/input/sample', '/student/output/sample'),
                                ('/trainer/input/scene_state', '/sim/output/scene_state'),
                                ('/trainer/input/episode_status', '/sim/output/episode_status'),
                                ('/trainer/input/decoder_weights_loaded',
                                 '/student/output/decoder_weights_loaded')]))
            self.nodes.append(self.trainer)
        elif teacher is not None:
            self.nodes += self._teacher_nodes(teacher, context)
        self.bag = None
        if bag is not None:
            sim_config = self.sim.sim.config
            self.bag = BagRecorder(bag, bag_topics, context=context, custom_data={
                'opted.scenes': self.sim.settings.scenes,
                'opted.scene_index': str(scene_index),
                'opted.scene_id': self.sim.bank.scene_ids[0],
                'opted.checkpoint': str(checkpoint),
                'opted.camera': json.dumps(dataclasses.asdict(camera)),
                'opted.sim_config': json.dumps(dataclasses.asdict(sim_config)),
                'opted.mode': self.sim.settings.mode,
            })
            self.nodes.append(self.bag)
        self.executor = SingleThreadedExecutor(context=context)
        for node in self.nodes:
            self.executor.add_node(node)

    @staticmethod
    def teacher_labeller(teacher: str | Path, bank):
        """Lambda with a teacher checkpoint over `bank`, as the Labeller of the label service."""
        from opted_teacher.lambda_labeller import TeacherLabeller, lambda_from_checkpoint
        return TeacherLabeller(lambda_from_checkpoint(teacher, bank, 40))

    def _label_server(self, teacher, context, scenes):
        """The teacher's label service over every scene the graph may drive."""
        from opted_sim.bank import pack_scenes
        from opted_teacher.ros.label_server import LabelServer
        if isinstance(teacher, (str, Path)):
            unique = list({s.scene_id: s for s in scenes}.values())
            teacher = self.teacher_labeller(teacher, pack_scenes(unique))
        self.labeller = teacher
        return LabelServer(teacher, context=context)

    def _teacher_nodes(self, teacher, context):
        from opted_teacher.ros.label_server import LabelServer
        from opted_trainer.ros.demo_graph import LabelClient
        labeller = self.teacher_labeller(teacher, self.sim.bank) \
            if isinstance(teacher, (str, Path)) else teacher
        self.labels = LabelClient('/sim/output/scene_state', '/teacher/label_state',
                                  times=self.student.times, context=context)
        return [LabelServer(labeller, context=context), self.labels]

    def _connected(self) -> bool:
        sim, trainer = self.sim, self.trainer
        road = trainer is not None and trainer.config.method == 'road'
        need = [(sim.control_sub, 1, sim.count_publishers), (sim.odom_pub, 2, None),
                (sim.accel_pub, 2, None), (sim.steer_pub, 1, None), (sim.command_pub, 1, None),
                (sim.state_pub, 1 + bool(self.labels) + bool(trainer), None),
                (sim.status_pub, 1 + bool(trainer), None),
                (self.student.plan_pub, 1 if road else 2, None),
                (self.controller.command_pub, 1, None)] + [
                (p, 1, None) for p in sim.image_pubs]
        if trainer is not None:
            need += [(self.student.sample_pub, 1, None), (self.student.loaded_pub, 1, None),
                     (trainer.weights_pub, 1, None)] + ([(trainer.plan_pub, 1, None)]
                                                        if road else [])
            if trainer.client is not None and not trainer.client.service_is_ready():
                return False
        recorded = set(self.bag.topics) if self.bag is not None else set()
        for entity, count, counter in need:
            if counter is None and entity.topic_name in recorded:
                count += 1                         # the bag recorder listens too
            have = counter(entity.topic_name) if counter else entity.get_subscription_count()
            if have < count:
                return False
        if self.bag is not None and not self.bag.ready():
            return False
        return self.labels is None or self.labels.client.service_is_ready()

    def _spin_once(self, timeout_s: float) -> None:
        """One executor turn with Ctrl-C / SIGTERM held until it returns: a KeyboardInterrupt
        raised inside rclpy's C++ take of a message reaches Python as a RuntimeError (measured:
        1 run in 5 of the graph Ctrl-C test), so the interrupt is raised between turns."""
        with INTERRUPTS.critical():
            self.executor.spin_once(timeout_sec=timeout_s)

    def _spin_until(self, predicate, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while not predicate() and time.monotonic() < deadline:
            self._spin_once(0.05)
        return predicate()

    def run(self, max_steps: int | None = None, stall_s: float = 60.0,
            watch: Callable[[Recording], None] | None = None,
            trainer_wait_s: float = 300.0) -> Recording:
        """Drive the scene from step 0 to the end of its log (or to step `max_steps`).

        watch: called between spins with the recording so far (tests inject faults here).
        With the trainer, return once it has finished the episode (all labels in, the update
        done and its weights loaded by the student), within trainer_wait_s."""
        if not self._spin_until(self._connected, 30.0):
            raise RuntimeError('the driving graph did not connect within 30 s')
        self.sim.stop_at_step = max_steps              # the simulator stops there by itself
        finished = self.trainer.episodes_finished if self.trainer is not None else 0
        self.sim.start_episode()
        recording = self.recorder.recording
        last, progress = -1, time.monotonic()
        while not recording.done and (max_steps is None or recording.steps <= max_steps):
            self._spin_once(0.05)
            if watch is not None:
                watch(recording)
            if recording.steps != last:
                last, progress = recording.steps, time.monotonic()
            elif time.monotonic() - progress > stall_s:
                raise RuntimeError(f'lockstep stalled at step {last - 1} for {stall_s} s')
        self.sim.pause()                       # no step while the last messages drain
        if self.labels is not None:
            self._spin_until(lambda: len(self.labels.answers) >= recording.steps, 60.0)
        if self.trainer is not None and recording.done:
            trainer = self.trainer

            def finished_episode():
                if watch is not None:
                    watch(recording)
                return trainer.episodes_finished > finished and trainer.idle
            if not self._spin_until(finished_episode, trainer_wait_s):
                raise RuntimeError(
                    f'the trainer did not finish the episode within {trainer_wait_s} s '
                    f'({len(trainer.labels)} labels outstanding, weights '
                    f'{"not yet loaded" if trainer.weights_pending else "loaded"})')
            # the student's plan of the last state, before the next episode's recording
            self._spin_until(lambda: recording.steps - 1 in recording.plans, 2.0)
        self.drain()
        return recording

    def drive(self, scene_index: int, mode: str = 'train', max_steps: int | None = None,
              watch: Callable[[Recording], None] | None = None) -> Recording:
        """One episode of scene `scene_index` with the trainer in `mode` (train / eval); with
        max_steps the episode is done at that step (the trainer learns from it all the same)."""
        if self.trainer is None:
            raise RuntimeError('drive: the graph has no trainer (DrivingGraph(trainer=...))')
        if self.trainer.mode != mode:
            self.trainer.set_parameters([Parameter('mode', value=mode)])
            if self.trainer.mode != mode:
                raise ValueError(f"drive: the trainer refused mode '{mode}'")
        self.sim.select_scene(scene_index)
        self.sim.max_episode_steps = max_steps or 0
        # BC learns at the logged states: the simulator puts the ego back on its log.
        self.sim.follow_log = mode == 'train' and self.trainer.config.method == 'bc'
        self.recorder.restart()
        return self.run(None, watch=watch)

    def evaluate_scenes(self, indices: Sequence[int], max_steps: int | None = None) -> dict:
        """Closed-loop metrics of the student over these scenes of the set (the trainer in eval
        mode: no update), as `opted graph` scores one episode, plus the trainer's mean loss of
        the student's decoder on their labels."""
        from opted_sim.bank import pack_scenes
        recordings = [self.drive(i, 'eval', max_steps) for i in indices]
        bank = pack_scenes([self.sim.scenes[i] for i in indices])
        driven = driven_of(recordings, bank, self.sim.sim.vehicle,
                           self.sim.sim.config.warmup_steps)
        result = evaluate(driven)
        episodes = self.trainer.history[-len(indices):]
        result['label_loss'] = float(np.mean([e['loss'] for e in episodes]))
        result['plan_label_m'] = float(np.nanmean([e['plan_target_m'] for e in episodes]))
        result['states'] = int(sum(e['states'] for e in episodes))
        return result

    def drain(self, quiet_s: float = 0.25, timeout_s: float = 5.0) -> None:
        """Let the bag recorder take what is still queued for it (the episode recorder may have
        seen the last state first): spin until it got nothing new for quiet_s."""
        if self.bag is None:
            return
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and \
                time.monotonic() - self.bag.last_message_at < quiet_s:
            self._spin_once(0.02)

    def close(self):
        # A signal now is not cut into the bag's close (and does not interrupt the shutdown).
        with INTERRUPTS.critical(raise_pending=False):
            if self.bag is not None:
                self.bag.close()
            self.executor.shutdown()
            for node in self.nodes:
                node.destroy_node()


def label_summary(recording: Recording, answers: dict) -> str:
    ok = {s: a for s, a in answers.items() if a.status == LabelState.Response.STATUS_OK}
    gaps = [np.linalg.norm(recording.plans[s] - np.array([[w.x, w.y] for w in a.plan.waypoints]),
                           axis=1).mean() for s, a in ok.items() if s in recording.plans]
    text = (f'teacher labels: {len(ok)}/{len(answers)} states labelled (Lambda drives 4 s: the '
            'last 4 s of a log get none)')
    if gaps:
        text += f'; mean distance student plan vs teacher label {np.mean(gaps):.2f} m'
    return text


def run_interruptibly(build: Callable[[], 'DrivingGraph'], body: Callable[['DrivingGraph'], None]
                      ) -> tuple['DrivingGraph | None', bool]:
    """rclpy up, build the graph, run body(graph), then close the graph and shut rclpy down.

    Ctrl-C and SIGTERM interrupt the run where it is (rclpy's own handlers would shut the context
    down under the executor, which then fails on its next call instead of stopping), but never
    inside a bag write: the bag is closed with its summary either way. Returns (graph, whether
    interrupted); graph is None, having said so, when interrupted while it was being built.
    """
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    previous = INTERRUPTS.install()
    graph, interrupted = None, False
    try:
        graph = build()
        body(graph)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        if graph is not None:
            graph.close()
        INTERRUPTS.restore(previous)
        rclpy.try_shutdown()
    if graph is None:
        print('interrupted while the graph was being built')
    return graph, interrupted


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog='opted graph', description=__doc__.splitlines()[0])
    parser.add_argument('--checkpoint', type=Path, default=DEFAULT_CHECKPOINT,
                        help='student checkpoint (.pt)')
    parser.add_argument('--scenes', default='womd:test', help='scene set (scenes/sources.py)')
    parser.add_argument('--scene-index', type=int, default=0, help='ego-episode of the set')
    parser.add_argument('--teacher', type=Path, default=None,
                        help='teacher checkpoint: also run the label service on every state')
    parser.add_argument('--steps', type=int, default=None,
                        help='stop after this many steps (--train: every episode is done there)')
    parser.add_argument('--threads', type=int, default=1, help='torch threads')
    parser.add_argument('--bag', type=Path, default=None,
                        help='record an MCAP bag into this folder (it must not exist): /clock, '
                             'odometry, plan, command, episode status, scene state')
    parser.add_argument('--bag-images', action='store_true',
                        help='also record the camera images and camera_info (large)')
    parser.add_argument('--bag-topic', action='append', default=[], metavar='TOPIC',
                        help='also record this topic (repeatable)')
    train = parser.add_argument_group(
        'training (--train)', 'OPTED fine-tuning through the graph: episodes over --scenes in '
        'lockstep with the trainer node in the loop, updating the decoder between episodes')
    train.add_argument('--train', choices=METHODS, default=None,
                       help='fine-tune the student with this method (opted: labels from the '
                            '--teacher service, default the shipped teacher)')
    train.add_argument('--episodes', type=int, default=0,
                       help='episodes to drive (0: --epochs passes over --scenes)')
    train.add_argument('--eval-scenes', default='',
                       help='score the student closed loop on this set before and after')
    train.add_argument('--run-dir', type=Path, default=None,
                       help='run folder (default runs/graph-<method>): student.pt, log.csv, '
                            'eval.json, args.json')
    train.add_argument('--label-timeout', type=float, default=5.0,
                       help='s before an unanswered label call is sent again')
    defaults = OptedConfig()
    for name in TRAIN_FLAGS:
        f = next(x for x in dataclasses.fields(OptedConfig) if x.name == name)
        default = GRAPH_DEFAULTS.get(name, getattr(defaults, name))
        train.add_argument('--' + name.replace('_', '-'), type=type(default), default=default,
                           help=f.metadata.get('doc'))
    args = parser.parse_args(argv)
    if not args.checkpoint.is_file():
        raise SystemExit(f'opted graph: no student checkpoint at {args.checkpoint} '
                         '(train one with `opted pretrain-student`, or pass --checkpoint)')
    bag_topics = None
    if args.bag is not None:
        if args.bag.exists():
            raise SystemExit(f'opted graph: {args.bag} exists; a bag is written into a new folder')
        camera = load_student(args.checkpoint)[0].config.camera.name
        bag_topics = list(dict.fromkeys(list(DEFAULT_TOPICS) + (
            list(image_topics([camera])) if args.bag_images else []) + args.bag_topic))
    torch.set_num_threads(args.threads)
    if args.train is not None:
        return train_main(args, bag_topics)
    graph, interrupted = run_interruptibly(
        lambda: DrivingGraph(args.checkpoint, args.scenes, args.scene_index, args.teacher,
                             bag=args.bag, bag_topics=bag_topics),
        lambda graph: graph.run(args.steps))
    if graph is None:
        return 0
    recording = graph.recorder.recording
    if recording.steps == 0:
        print('interrupted before the first step')
        return 0
    scene = graph.sim.bank.scene_ids[0]
    driven = recording.driven(graph.sim.bank, graph.sim.sim.vehicle,
                              graph.sim.sim.config.warmup_steps)
    counts = {s.name.lower(): n for s, n in graph.controller.counts.items()}
    print(f'{scene}: {recording.steps} states ({recording.steps - 1} steps) driven over ROS'
          + (' (interrupted)' if interrupted else '') + f'; controller commands {counts}')
    try:
        result = evaluate(driven)
    except ValueError as exc:                 # e.g. too few steps for the jerk comparison
        print(f'not scored: {exc}')
    else:
        print(metrics.markdown_table({Path(args.checkpoint).stem: {
            k: {'mean': v} for k, v in result.items() if isinstance(v, (int, float))}}))
    if graph.labels is not None:
        print(label_summary(recording, graph.labels.answers))
    if graph.bag is not None:
        print(f'bag: {graph.bag.writer.count} messages in {graph.bag.path} '
              f'(`opted replay {graph.bag.path}`)')
    return 0


# OptedConfig fields `opted graph --train` takes as flags; in the graph an update follows every
# episode unless --scenes-per-iteration says otherwise (`opted finetune` collects 32 first).
TRAIN_FLAGS = ('scenes_per_iteration', 'buffer_rollouts', 'epochs', 'updates_per_iteration',
               'batch', 'lr', 'consumed_s', 'consumed_weight', 'road_threshold_m',
               'road_blend_s', 'seed')
GRAPH_DEFAULTS = {'scenes_per_iteration': 1}


def train_main(args, bag_topics) -> int:
    """`opted graph --train`: episodes over the scenes with the trainer in the loop."""
    config = OptedConfig(method=args.train, **{k: getattr(args, k) for k in TRAIN_FLAGS})
    run = args.run_dir or REPO / 'runs' / f'graph-{args.train}'
    if (run / 'log.csv').exists():
        raise SystemExit(f'opted graph: {run} holds a training run already (graph training '
                         'does not resume); use another --run-dir')
    teacher = (args.teacher or DEFAULT_TEACHER) if args.train == 'opted' else None
    if teacher is not None and not Path(teacher).is_file():
        raise SystemExit(f'opted graph: no teacher checkpoint at {teacher} (--teacher)')
    train_scenes = load_scene_set(args.scenes)
    eval_scenes = load_scene_set(args.eval_scenes) if args.eval_scenes else []
    episodes = args.episodes or config.epochs * len(train_scenes)
    epochs = -(-episodes // len(train_scenes))
    schedule = episode_schedule(len(train_scenes), epochs, config.seed)[:episodes]
    eval_indices = [len(train_scenes) + j for j in range(len(eval_scenes))]
    run.mkdir(parents=True, exist_ok=True)
    settings = {'student': str(args.checkpoint), 'teacher': str(teacher) if teacher else None,
                'scenes': args.scenes, 'eval_scenes': args.eval_scenes, 'episodes': episodes,
                'steps': args.steps, **dataclasses.asdict(config)}
    (run / 'args.json').write_text(json.dumps(settings, indent=1))
    if bag_topics is not None:
        bag_topics = list(dict.fromkeys(bag_topics + list(TRAINER_TOPICS)))
    results: dict = {}
    walls: list[float] = []
    started = time.perf_counter()

    def build():
        return DrivingGraph(args.checkpoint, train_scenes + eval_scenes, int(schedule[0]),
                            teacher, bag=args.bag, bag_topics=bag_topics, trainer=config,
                            run_dir=run, trainer_parameters=[
                                Parameter('label_timeout_s', value=args.label_timeout)])

    def train(graph):
        if graph.bag is not None:
            graph.bag.set_custom_data('opted.train', json.dumps(settings))
        if eval_indices:
            results['before'] = graph.evaluate_scenes(eval_indices, args.steps)
            print(f"before: scene score {results['before']['scene_score']:.3f}, label loss "
                  f"{results['before']['label_loss']:.3f} on {args.eval_scenes}")
            metrics.write_json(run / 'eval.json', results)
        for k, index in enumerate(schedule):
            t0 = time.perf_counter()
            recording = graph.drive(int(index), 'train', args.steps)
            walls.append(time.perf_counter() - t0)
            stats = graph.trainer.history[-1]
            print(f"episode {k + 1}/{episodes} {stats['scene_id']}: {recording.steps} states, "
                  f"{stats['states']} labelled, in {walls[-1]:.1f} s, loss {stats['loss']:.3f}"
                  + (f", update {stats['iteration']}: buffer loss "
                     f"{stats['buffer_loss_before']:.3f} -> {stats['buffer_loss_after']:.3f}"
                     if stats['iteration'] != '' else ''), flush=True)
        if eval_indices:
            results['after'] = graph.evaluate_scenes(eval_indices, args.steps)
            results['episodes'] = episodes
            metrics.write_json(run / 'eval.json', results)

    graph, interrupted = run_interruptibly(build, train)
    if graph is None:
        return 0
    trainer = graph.trainer
    states = sum(h['states'] for h in trainer.history if h['mode'] == 'train')
    wall = sum(walls)
    print(f'{trainer.episodes_trained} training episodes ({states} labelled states, '
          f'{states / max(wall, 1e-9):.1f} states/s with labels and updates), '
          f'{trainer.iteration} updates, {trainer.label_timeouts} label calls re-sent'
          + (' (interrupted)' if interrupted else '')
          + f'; {time.perf_counter() - started:.0f} s in all')
    for key in ('before', 'after'):
        if key in results:
            print(f"{key}: scene score {results[key]['scene_score']:.3f}, km/infr "
                  f"{results[key]['km_per_infraction']:.2f}, label loss "
                  f"{results[key]['label_loss']:.3f} on {args.eval_scenes}")
    if trainer.iteration:
        print(f'student: {run / "student.pt"}; log: {run / "log.csv"}')
    if graph.bag is not None:
        print(f'bag: {graph.bag.writer.count} messages in {graph.bag.path}')
    return 0
