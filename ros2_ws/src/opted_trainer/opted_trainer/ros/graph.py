"""`scripts/opted graph`: the closed-loop driving graph in one process, one scene in lockstep.

Nodes on one SingleThreadedExecutor (deterministic): the simulator (`/sim`, the /clock source,
rendering the student's camera), the camera student (`/student`), the MPC controller
(`/controller`), optionally the teacher's label service (`/teacher`, Lambda with a teacher
checkpoint) with a client asking it to label every state, and a recorder of the episode. The
simulator publishes step 0, and every command it receives for step t moves it to step t + 1,
until the log ends; then the closed-loop metrics of the episode are printed (opted_sim.metrics,
as `opted evaluate` reports them). Ctrl-C stops the run cleanly and scores the part driven.
"""
from __future__ import annotations

import argparse
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path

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
from opted_sim.closed_loop import Driven, evaluate
from opted_sim.dynamics import rear_axle_to_centre
from opted_sim.ros.controller_node import ControllerNode
from opted_sim.ros.sim_node import SimNode
from opted_sim.ros.sync import LOCKSTEP_QOS, StampSync, stamp_ns
from opted_student.models import load_student
from opted_student.ros.student_node import DEFAULT_CHECKPOINT, StudentNode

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

    def __init__(self, checkpoint: str | Path, scenes: str = 'womd:test', scene_index: int = 0,
                 teacher: str | Path | None = None, context=None):
        camera = load_student(checkpoint)[0].config.camera
        sim_time = [Parameter('use_sim_time', value=True)]
        self.sim = SimNode(cameras=[camera], context=context, parameter_overrides=[
            Parameter('scenes', value=scenes), Parameter('scene_index', value=scene_index),
            Parameter('autostart', value=False)],
            cli_args=remap([('/sim/input/control', '/controller/output/control')]))
        image = f'{camera.name}/image'
        self.student = StudentNode(context=context, parameter_overrides=sim_time + [
            Parameter('checkpoint', value=str(checkpoint))], cli_args=remap(
            [(f'/student/input/{t}', f'/sim/output/{t}') for t in (image,) + SIM_TO_STUDENT]))
        self.controller = ControllerNode(context=context, parameter_overrides=sim_time,
                                         cli_args=remap(
            [(f'/controller/input/{t}', f'/sim/output/{t}') for t in SIM_TO_CONTROLLER]
            + [('/controller/input/plan', '/student/output/plan')]))
        self.recorder = EpisodeRecorder(context=context, parameter_overrides=sim_time)
        self.nodes = [self.sim, self.student, self.controller, self.recorder]
        self.labels = None
        if teacher is not None:
            self.nodes += self._teacher_nodes(teacher, context)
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
                (self.student.plan_pub, 2, None)] + [(p, 1, None) for p in sim.image_pubs]
        for entity, count, counter in need:
            have = counter(entity.topic_name) if counter else entity.get_subscription_count()
            if have < count:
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
        self.sim.start_episode()
        recording = self.recorder.recording
        last, progress = -1, time.monotonic()
        while not recording.done and (max_steps is None or recording.steps <= max_steps):
            self.executor.spin_once(timeout_sec=0.05)
            if recording.steps != last:
                last, progress = recording.steps, time.monotonic()
            elif time.monotonic() - progress > stall_s:
                raise RuntimeError(f'lockstep stalled at step {last - 1} for {stall_s} s')
        if self.labels is not None:
            self._spin_until(lambda: len(self.labels.answers) >= recording.steps, 60.0)
        return recording

    def close(self):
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


def _interrupt(signum, frame):
    raise KeyboardInterrupt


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
    args = parser.parse_args(argv)
    if not args.checkpoint.is_file():
        raise SystemExit(f'opted graph: no student checkpoint at {args.checkpoint} '
                         '(train one with `opted pretrain-student`, or pass --checkpoint)')
    torch.set_num_threads(args.threads)
    # Ctrl-C and SIGTERM interrupt the run where it is (rclpy's own handlers would shut the
    # context down under the executor, which then fails on its next call instead of stopping).
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    previous = signal.signal(signal.SIGTERM, _interrupt)
    graph, interrupted = None, False
    try:
        graph = DrivingGraph(args.checkpoint, args.scenes, args.scene_index, args.teacher)
        graph.run(args.steps)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        signal.signal(signal.SIGTERM, previous)
        if graph is not None:
            graph.close()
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
    return 0
