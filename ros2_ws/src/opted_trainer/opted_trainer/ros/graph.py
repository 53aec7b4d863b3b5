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
set). The run folder gets args.json, student.pt, log.csv (a row per episode), eval.json and
checkpoint.pt (the trainer's state after every episode): re-running with the same --run-dir and
settings resumes from the next episode (a larger --episodes goes on; other settings are refused,
naming the one that differs; a 'before' already in eval.json is not scored again).

`--groups N` runs N rollout worker groups (WorkerGroup: simulator, student and controller in
the namespaces /group0 .. /group<N-1>, each on its own topics and its own /<group>/clock) on the
one executor, feeding the one teacher and trainer: group k drives episodes k, k + N, ... of the
schedule, the groups drive at the same time, and every group's student reloads every update.
`--remote-group NAME` says a group's nodes run in another process, `opted graph --worker-group
NAME` (this machine or another on the ROS domain), which this graph drives over ROS: the
simulator's parameter services set the episode (scene_index, max_episode_steps, follow_log) and
its `~/reset` starts it. The trainer sends the decoder itself (DecoderWeights, bytes; latched, so
a student that subscribes after an update gets the current one), so the worker's machine needs
no access to the run folder; an episode starts only once every group's student has confirmed
the latest weights.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path
from typing import Callable

import numpy as np
import rclpy
import torch
from opted_common import json_io
from opted_interfaces.srv import LabelState
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.signals import SignalHandlerOptions

from opted_common.config_flags import add_config_flags, config_values
from opted_common.ros import network
from opted_common.run_folder import pin_settings
from opted_sim import metrics
from opted_sim.closed_loop import evaluate
from opted_sim.scenes.sources import load_scene_set
from opted_student.models import load_student
from opted_student.ros.student_node import DEFAULT_CHECKPOINT
from opted_trainer.episode import Recording
from opted_trainer.opted import METHODS, OptedConfig, episode_schedule
from opted_trainer.ros.driving_graph import (
    DEFAULT_TEACHER, REPO, TRAINER_TOPICS, DrivingGraph, WorkerGroup)
from opted_trainer.ros.recorder import DEFAULT_TOPICS, INTERRUPTS, image_topics
from opted_trainer.ros.worker_groups import check_groups, group_names, group_topic


def label_summary(recording: Recording, answers: dict) -> str:
    ok = {s: a for s, a in answers.items() if a.status == LabelState.Response.STATUS_OK}
    gaps = [np.linalg.norm(recording.plans[s] - np.array([[w.x, w.y] for w in a.plan.waypoints]),
                           axis=1).mean() for s, a in ok.items() if s in recording.plans]
    text = (f'teacher labels: {len(ok)}/{len(answers)} states labelled (Lambda drives 4 s: the '
            'last 4 s of a log get none)')
    if gaps:
        text += f'; mean distance student plan vs teacher label {np.mean(gaps):.2f} m'
    return text


def run_interruptibly(build: Callable[[], 'DrivingGraph'], body: Callable[['DrivingGraph'], None],
                      net: network.NetworkConfig = network.NetworkConfig()
                      ) -> tuple['DrivingGraph | None', bool]:
    """rclpy up (DDS discovery as `net` says), build the graph, run body(graph), then close the
    graph and shut rclpy down.

    Ctrl-C and SIGTERM interrupt the run where it is (rclpy's own handlers would shut the context
    down under the executor, which then fails on its next call instead of stopping), but never
    inside a bag write: the bag is closed with its summary either way. Returns (graph, whether
    interrupted); graph is None, having said so, when interrupted while it was being built.
    """
    network.init(net, signal_handler_options=SignalHandlerOptions.NO)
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
    parser.add_argument('--scenes', default=None,
                        help="scene set (docs/scenes.md); default 'womd:test' to drive, "
                             "'womd:train' with --train (a fine-tune never defaults to a test "
                             'split)')
    parser.add_argument('--scene-index', type=int, default=0, help='ego-episode of the set')
    parser.add_argument('--teacher', type=Path, default=None,
                        help='teacher checkpoint: also run the label service on every state')
    parser.add_argument('--steps', type=int, default=None,
                        help='stop after this many steps (--train: every episode is done there)')
    parser.add_argument('--threads', type=int, default=1, help='torch threads')
    parser.add_argument('--realtime', action='store_true',
                        help="drive at 10 Hz of wall time (the simulator's realtime mode: a "
                             'step whose command is late is counted missed) instead of lockstep')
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
    train.add_argument('--groups', type=int, default=1,
                       help='rollout worker groups (simulator, student, controller) feeding the '
                            'one teacher and trainer, in namespaces /group0 .. /group<N-1> '
                            '(1: the root namespace); group i drives episodes i, i + N, ...')
    train.add_argument('--remote-group', action='append', default=[], metavar='NAME',
                       help="this group's nodes run in another process (`opted graph "
                            "--worker-group NAME`), driven from here over ROS (repeatable)")
    train.add_argument('--worker-group', default=None, metavar='NAME',
                       help="start only this group's nodes and serve the graph that drives it "
                            '(give the run\'s --train, --checkpoint, --scenes, --eval-scenes)')
    network.add_arguments(parser)
    add_config_flags(train, OptedConfig, TRAIN_FLAGS, defaults=GRAPH_DEFAULTS)
    args = parser.parse_args(argv)
    if args.scenes is None:
        args.scenes = 'womd:train' if args.train or args.worker_group is not None else 'womd:test'
    args.network = network.from_arguments(args)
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
    if args.worker_group is not None:
        return worker_main(args)
    if args.train is not None:
        if args.realtime:
            raise SystemExit('opted graph: --realtime drives one episode; --train runs in lockstep')
        return train_main(args, bag_topics)
    graph, interrupted = run_interruptibly(
        lambda: DrivingGraph(args.checkpoint, args.scenes, args.scene_index, args.teacher,
                             bag=args.bag, bag_topics=bag_topics, sim_parameters=[
                                 Parameter('mode', value='realtime')] if args.realtime else []),
        lambda graph: graph.run(args.steps), args.network)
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


# OptedConfig fields `opted graph --train` takes as flags, with OptedConfig's defaults: an update
# every 32 episodes and after the run's last, as `opted finetune` (an update after every episode,
# --scenes-per-iteration 1, over-fitted the first episodes: womd:train:16 went 60.2 % -> 34.3 %).
TRAIN_FLAGS = ('scenes_per_iteration', 'buffer_rollouts', 'epochs', 'updates_per_iteration',
               'batch', 'lr', 'consumed_s', 'consumed_weight', 'road_threshold_m',
               'road_blend_s', 'label_goal_beyond_m', 'seed')


GRAPH_DEFAULTS: dict = {}


def train_main(args, bag_topics) -> int:
    """`opted graph --train`: episodes over the scenes with the trainer in the loop; re-running
    with the same --run-dir and settings resumes (a larger --episodes goes on further)."""
    config = OptedConfig(method=args.train, **config_values(args, OptedConfig, TRAIN_FLAGS))
    run = args.run_dir or REPO / 'runs' / f'graph-{args.train}'
    if args.groups < 1:
        raise SystemExit(f'opted graph: --groups {args.groups}; at least one worker group')
    groups = group_names(args.groups)
    unknown = [g for g in args.remote_group if g not in groups]
    if unknown:
        raise SystemExit(f'opted graph: --remote-group {unknown[0]} is not one of the '
                         f'{list(groups)} of --groups {args.groups}')
    if bag_topics is not None and args.groups > 1:
        raise SystemExit('opted graph: --bag records one worker group (--groups 1)')
    teacher = (args.teacher or DEFAULT_TEACHER) if args.train == 'opted' else None
    if teacher is not None and not Path(teacher).is_file():
        raise SystemExit(f'opted graph: no teacher checkpoint at {teacher} (--teacher)')
    train_scenes = load_scene_set(args.scenes)
    eval_scenes = load_scene_set(args.eval_scenes) if args.eval_scenes else []
    episodes = args.episodes or config.epochs * len(train_scenes)
    epochs = -(-episodes // len(train_scenes))
    # a prefix of a longer run's schedule (one seeded permutation per epoch): --episodes may grow
    schedule = episode_schedule(len(train_scenes), epochs, config.seed)[:episodes]
    eval_indices = [len(train_scenes) + j for j in range(len(eval_scenes))]
    # Pinned: what the episodes so far were driven and learnt with (not --episodes: how far).
    settings = {'student': str(args.checkpoint), 'teacher': str(teacher) if teacher else None,
                'scenes': args.scenes, 'eval_scenes': args.eval_scenes, 'steps': args.steps,
                'groups': args.groups, **dataclasses.asdict(config)}
    if not pin_settings(run, settings, 'opted graph'):
        return 2
    results = json_io.read_json(run / 'eval.json') if (run / 'eval.json').exists() else {}
    if bag_topics is not None:
        bag_topics = list(dict.fromkeys(bag_topics + list(TRAINER_TOPICS)))
    walls: list[float] = []
    resumed_rows = []                          # the history this session began with
    started = time.perf_counter()

    def build():
        return DrivingGraph(args.checkpoint, train_scenes + eval_scenes, int(schedule[0]),
                            teacher, bag=args.bag, bag_topics=bag_topics, trainer=config,
                            run_dir=run, trainer_parameters=[
                                Parameter('label_timeout_s', value=args.label_timeout),
                                Parameter('episodes', value=episodes)],
                            groups=groups, remote_groups=args.remote_group)

    def next_episodes(trainer) -> dict[str, int]:
        """Each group's next scene: group k drives episodes k, k + N, ... of the schedule (the
        trainer's training episodes per group say how far each got, resumed or not)."""
        return {g: int(schedule[trainer.trained[g] * len(groups) + k])
                for k, g in enumerate(groups) if trainer.trained[g] * len(groups) + k < episodes}

    def train(graph):
        trainer = graph.trainer
        resumed_rows.append(len(trainer.history))
        if trainer.resumed:
            print(f'resumed {run} after {trainer.episodes_trained} training episodes '
                  f'({trainer.iteration} updates)', flush=True)
        if graph.bag is not None:
            graph.bag.set_custom_data('opted.train', json.dumps({**settings,
                                                                 'episodes': episodes}))
        if eval_indices and 'before' not in results:
            results['before'] = graph.evaluate_scenes(eval_indices, args.steps)
            print(f"before: scene score {results['before']['scene_score']:.3f}, label loss "
                  f"{results['before']['label_loss']:.3f} on {args.eval_scenes}")
            json_io.write_json(run / 'eval.json', results)
        while scenes := next_episodes(trainer):
            t0 = time.perf_counter()
            recordings = graph.drive_groups(scenes, 'train', args.steps)
            walls.append(time.perf_counter() - t0)
            rows = trainer.history[-len(scenes):]
            for k, stats in enumerate(rows, trainer.episodes_trained - len(rows) + 1):
                name = group_topic(stats['group'], stats['scene_id'])
                print(f"episode {k}/{episodes} {name}: {recordings[stats['group']].steps} states, "
                      f"{stats['states']} labelled, in {walls[-1]:.1f} s, loss "
                      f"{stats['loss']:.3f}" + (f", update {stats['iteration']}: buffer loss "
                                                f"{stats['buffer_loss_before']:.3f} -> "
                                                f"{stats['buffer_loss_after']:.3f}"
                                                if stats['iteration'] != '' else ''), flush=True)
        if eval_indices and results.get('episodes') != trainer.episodes_trained:
            results['after'] = graph.evaluate_scenes(eval_indices, args.steps)
            results['episodes'] = trainer.episodes_trained
            json_io.write_json(run / 'eval.json', results)

    graph, interrupted = run_interruptibly(build, train, args.network)
    if graph is None:
        return 0
    trainer = graph.trainer
    session = trainer.history[resumed_rows[0] if resumed_rows else len(trainer.history):]
    states = sum(h['states'] for h in session if h['mode'] == 'train')
    wall = sum(walls)
    print(f'{trainer.episodes_trained} training episodes ({states} labelled states this session, '
          f'{states / max(wall, 1e-9):.1f} states/s with labels and updates), '
          f'{trainer.iteration} updates, {trainer.label_timeouts} labels re-sent after a timeout'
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


def worker_main(args) -> int:
    """`opted graph --worker-group NAME`: only that worker group's simulator, student and
    controller, in namespace /NAME, until Ctrl-C; the graph of `opted graph --train ...
    --remote-group NAME` (this machine or another one on the ROS domain) drives its episodes."""
    if args.train is None:
        raise SystemExit('opted graph: --worker-group joins a training run; give its --train')
    try:
        name = check_groups((args.worker_group,))[0]
    except ValueError as exc:
        raise SystemExit(f'opted graph: --worker-group: {exc}')
    # the driving graph's list: the scene indices it sends count in it
    scenes = load_scene_set(args.scenes) + (load_scene_set(args.eval_scenes)
                                            if args.eval_scenes else [])

    def serve(group: WorkerGroup):
        executor = SingleThreadedExecutor()
        for node in group.nodes:
            executor.add_node(node)
        print(f'worker group /{name}: simulator, student and controller up ({len(scenes)} '
              f'scenes); waiting for `opted graph --train {args.train} --remote-group {name}`',
              flush=True)
        try:
            while True:
                with INTERRUPTS.critical():
                    executor.spin_once(timeout_sec=0.1)
        finally:
            executor.shutdown()

    group, _ = run_interruptibly(
        lambda: WorkerGroup(name, args.checkpoint, scenes, method=args.train), serve,
        args.network)
    if group is not None:
        student = group.student
        print(f'worker group /{name}: {group.sim.commands_applied} commands applied in its '
              f'last episode, decoder weights loaded {student.decoder_loads} times'
              + (f' (last: version {student.decoder_version})' if student.decoder_loads else '')
              + (f', {student.decoder_refusals} refused' if student.decoder_refusals else '')
              + '; stopped')
    return 0
