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
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path
from typing import Sequence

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
from opted_sim.ros.controller_node import ControllerNode
from opted_sim.ros.sim_node import SimNode
from opted_sim.ros.sync import LOCKSTEP_QOS
from opted_sim.scenes.model import Scene
from opted_student.models import load_student
from opted_student.ros.student_node import DEFAULT_CHECKPOINT, StudentNode
from opted_trainer.episode import Recording
from opted_trainer.ros.recorder import DEFAULT_TOPICS, INTERRUPTS, BagRecorder, image_topics

SIM_TO_STUDENT = ('odometry', 'acceleration', 'navigation_command')
SIM_TO_CONTROLLER = ('odometry', 'acceleration', 'steering')


def remap(pairs: list[tuple[str, str]]) -> list[str]:
    """Node-local `--ros-args -r from:=to` arguments."""
    args = ['--ros-args']
    for source, target in pairs:
        args += ['-r', f'{source}:={target}']
    return args


class EpisodeRecorder(Node):
    """Fills a Recording from the simulator's state and status and the student's plan."""

    def __init__(self, **kwargs):
        super().__init__('graph_recorder', **kwargs)
        self.recording = Recording()
        self.create_subscription(SceneState, '/sim/output/scene_state',
                                 self.recording.add_scene_state, LOCKSTEP_QOS)
        self.create_subscription(EpisodeStatus, '/sim/output/episode_status',
                                 self.recording.add_episode_status, LOCKSTEP_QOS)
        self.create_subscription(WaypointPlan, '/student/output/plan', self.recording.add_plan,
                                 LOCKSTEP_QOS)


class DrivingGraph:
    """The graph's nodes on one executor. `run` drives the episode; `close` destroys them."""

    def __init__(self, checkpoint: str | Path, scenes: str | Sequence[Scene] = 'womd:test',
                 scene_index: int = 0, teacher: str | Path | None = None, context=None,
                 bag: str | Path | None = None, bag_topics: Sequence[str] | None = None,
                 sim_parameters: Sequence[Parameter] = ()):
        """scenes: a scene set (scenes/sources.py) or the scenes themselves; bag: record into
        this folder (recorder.py; bag_topics: its topics, default DEFAULT_TOPICS);
        sim_parameters: more `/sim` parameters (e.g. mode)."""
        self.nodes: list[Node] = []
        try:
            self._build(checkpoint, scenes, scene_index, teacher, context, bag, bag_topics,
                        sim_parameters)
        except BaseException:
            for node in self.nodes:            # a bag folder already created gets closed
                node.destroy_node()
            raise

    def _build(self, checkpoint, scenes, scene_index, teacher, context, bag, bag_topics,
               sim_parameters):
        camera = load_student(checkpoint)[0].config.camera
        self.camera = camera
        sim_time = [Parameter('use_sim_time', value=True)]
        given = None if isinstance(scenes, str) else list(scenes)
        self.sim = SimNode(cameras=[camera], scenes=given, context=context, parameter_overrides=[
            Parameter('scenes', value=scenes if given is None else 'given in process'),
            Parameter('scene_index', value=scene_index),
            Parameter('autostart', value=False)] + list(sim_parameters),
            cli_args=remap([('/sim/input/control', '/controller/output/control')]))
        self.nodes.append(self.sim)
        image = f'{camera.name}/image'
        self.student = StudentNode(context=context, parameter_overrides=sim_time + [
            Parameter('checkpoint', value=str(checkpoint))], cli_args=remap(
            [(f'/student/input/{t}', f'/sim/output/{t}') for t in (image,) + SIM_TO_STUDENT]))
        self.controller = ControllerNode(context=context, parameter_overrides=sim_time,
                                         cli_args=remap(
            [(f'/controller/input/{t}', f'/sim/output/{t}') for t in SIM_TO_CONTROLLER]
            + [('/controller/input/plan', '/student/output/plan')]))
        self.nodes.append(self.student)
        self.nodes.append(self.controller)
        self.recorder = EpisodeRecorder(context=context, parameter_overrides=sim_time)
        self.nodes.append(self.recorder)
        self.labels = None
        if teacher is not None:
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

    def _teacher_nodes(self, teacher, context):
        from opted_sim.simulator import SimConfig, Simulator
        from opted_teacher.lambda_labeller import Lambda, TeacherLabeller, TorchTeacher
        from opted_teacher.policy import load_teacher
        from opted_teacher.ros.label_server import LabelServer
        from opted_trainer.ros.demo_graph import LabelClient
        model, payload = load_teacher(teacher)
        sim_cfg = payload.get('sim_config', {})
        config = SimConfig(max_agents=int(sim_cfg.get('max_agents', 63)),
                           max_roads=int(sim_cfg.get('max_roads', 200)))
        labeller = TeacherLabeller(Lambda(Simulator(self.sim.bank, 1, config),
                                          TorchTeacher(model), 40))
        self.labels = LabelClient('/sim/output/scene_state', '/teacher/label_state',
                                  times=self.student.times, context=context)
        return [LabelServer(labeller, context=context), self.labels]

    def _connected(self) -> bool:
        sim = self.sim
        need = [(sim.control_sub, 1, sim.count_publishers), (sim.odom_pub, 2, None),
                (sim.accel_pub, 2, None), (sim.steer_pub, 1, None), (sim.command_pub, 1, None),
                (sim.state_pub, 2 if self.labels else 1, None), (sim.status_pub, 1, None),
                (self.student.plan_pub, 2, None), (self.controller.command_pub, 1, None)] + [
                (p, 1, None) for p in sim.image_pubs]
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

    def _spin_until(self, predicate, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while not predicate() and time.monotonic() < deadline:
            self.executor.spin_once(timeout_sec=0.05)
        return predicate()

    def run(self, max_steps: int | None = None, stall_s: float = 60.0) -> Recording:
        """Drive the scene from step 0 to the end of its log (or to step `max_steps`)."""
        if not self._spin_until(self._connected, 30.0):
            raise RuntimeError('the driving graph did not connect within 30 s')
        self.sim.stop_at_step = max_steps              # the simulator stops there by itself
        self.sim.start_episode()
        recording = self.recorder.recording
        last, progress = -1, time.monotonic()
        while not recording.done and (max_steps is None or recording.steps <= max_steps):
            self.executor.spin_once(timeout_sec=0.05)
            if recording.steps != last:
                last, progress = recording.steps, time.monotonic()
            elif time.monotonic() - progress > stall_s:
                raise RuntimeError(f'lockstep stalled at step {last - 1} for {stall_s} s')
        self.sim.pause()                       # no step while the last messages drain
        if self.labels is not None:
            self._spin_until(lambda: len(self.labels.answers) >= recording.steps, 60.0)
        self.drain()
        return recording

    def drain(self, quiet_s: float = 0.25, timeout_s: float = 5.0) -> None:
        """Let the bag recorder take what is still queued for it (the episode recorder may have
        seen the last state first): spin until it got nothing new for quiet_s."""
        if self.bag is None:
            return
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and \
                time.monotonic() - self.bag.last_message_at < quiet_s:
            self.executor.spin_once(timeout_sec=0.02)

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


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog='opted graph', description=__doc__.splitlines()[0])
    parser.add_argument('--checkpoint', type=Path, default=DEFAULT_CHECKPOINT,
                        help='student checkpoint (.pt)')
    parser.add_argument('--scenes', default='womd:test', help='scene set (scenes/sources.py)')
    parser.add_argument('--scene-index', type=int, default=0, help='ego-episode of the set')
    parser.add_argument('--teacher', type=Path, default=None,
                        help='teacher checkpoint: also run the label service on every state')
    parser.add_argument('--steps', type=int, default=None, help='stop after this many steps')
    parser.add_argument('--threads', type=int, default=1, help='torch threads')
    parser.add_argument('--bag', type=Path, default=None,
                        help='record an MCAP bag into this folder (it must not exist): /clock, '
                             'odometry, plan, command, episode status, scene state')
    parser.add_argument('--bag-images', action='store_true',
                        help='also record the camera images and camera_info (large)')
    parser.add_argument('--bag-topic', action='append', default=[], metavar='TOPIC',
                        help='also record this topic (repeatable)')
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
    # Ctrl-C and SIGTERM interrupt the run where it is (rclpy's own handlers would shut the
    # context down under the executor, which then fails on its next call instead of stopping),
    # but never inside a bag write: the bag is closed with its summary either way.
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    previous = INTERRUPTS.install()
    graph, interrupted = None, False
    try:
        graph = DrivingGraph(args.checkpoint, args.scenes, args.scene_index, args.teacher,
                             bag=args.bag, bag_topics=bag_topics)
        graph.run(args.steps)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        if graph is not None:
            graph.close()
        INTERRUPTS.restore(previous)
        rclpy.try_shutdown()
    if graph is None:
        print('interrupted while the graph was being built')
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
