"""The driving graph's nodes in one process: `DrivingGraph` (simulator, camera student, MPC
controller, optionally the label service, the trainer and worker groups on one executor),
`WorkerGroup`, `GroupDriver` and `EpisodeRecorder`; what `scripts/opted graph` builds (graph.py
says how it runs)."""
from __future__ import annotations

import dataclasses
import gc
import json
import time
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
from opted_interfaces.msg import EpisodeStatus, SceneState, WaypointPlan
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter

from opted_common.paths import repo_root
from opted_common.ros.sync import LOCKSTEP_QOS
from opted_control.ros.controller_node import ControllerNode
from opted_sim.closed_loop import evaluate
from opted_sim.ros.sim_node import SimNode
from opted_sim.scenes.model import Scene
from opted_sim.scenes.sources import load_scene_set
from opted_sim.simulator import SimConfig
from opted_student.models import load_student
from opted_student.ros.student_node import StudentNode
from opted_trainer.episode import Recording, driven_of
from opted_trainer.opted import OptedConfig
from opted_trainer.ros.recorder import INTERRUPTS, BagRecorder
from opted_trainer.ros.trainer_node import TrainerNode
from opted_trainer.ros.worker_groups import check_groups, group_clock, group_topic, in_group


SIM_TO_STUDENT = ('odometry', 'acceleration', 'navigation_command')
REPO = repo_root()
DEFAULT_TEACHER = REPO / 'checkpoints' / 'teacher-attention' / 'teacher.pt'
# What a bag of a training run records besides DEFAULT_TOPICS.
TRAINER_TOPICS = ('/trainer/output/episode', '/trainer/output/decoder_weights',
                  '/student/output/decoder_weights_loaded')
SIM_TO_CONTROLLER = ('odometry', 'acceleration', 'steering')
SIM_TIME = [Parameter('use_sim_time', value=True)]
# The trainer's inputs per worker group and what feeds them inside the group.
TRAINER_INPUTS = {'sample': 'student/output/sample', 'scene_state': 'sim/output/scene_state',
                  'episode_status': 'sim/output/episode_status',
                  'decoder_weights_loaded': 'student/output/decoder_weights_loaded'}


def remap(pairs: list[tuple[str, str]]) -> list[str]:
    """Node-local `--ros-args -r from:=to` arguments."""
    args = ['--ros-args']
    for source, target in pairs:
        args += ['-r', f'{source}:={target}']
    return args


class WorkerGroup:
    """One rollout worker group: the simulator, the camera student and the MPC controller in
    namespace `name` ('': the root namespace, the names of the single group). The group's topics
    stay inside it (relative remaps, and its own `<name>/clock`); towards the trainer its student
    reloads from `/trainer/output/decoder_weights` (DecoderWeights, the decoder as bytes), and
    with RoaD its controller tracks `/trainer/output/<name>/plan`. `opted graph --worker-group
    NAME` runs one in a process of its own; DrivingGraph builds the local ones on its executor."""

    def __init__(self, name: str, checkpoint: str | Path, scenes: str | Sequence[Scene],
                 scene_index: int = 0, context=None, sim_parameters: Sequence[Parameter] = (),
                 method: str | None = None):
        """scenes: a scene set or the scenes themselves (a group driven by a graph elsewhere
        must hold the graph's list: scene_index counts in it); method: the trainer's (None: no
        trainer)."""
        self.name = name
        self.camera = load_student(checkpoint)[0].config.camera
        given = None if isinstance(scenes, str) else list(scenes)
        self.nodes: list[Node] = []
        clock = group_clock(name)
        try:
            self.sim = SimNode(cameras=[self.camera], scenes=given, context=context,
                               namespace=name, parameter_overrides=[
                Parameter('scenes', value=scenes if given is None else 'given in process'),
                Parameter('scene_index', value=scene_index),
                Parameter('autostart', value=False)] + list(sim_parameters),
                cli_args=remap([('~/input/control', 'controller/output/control')] + clock))
            self.nodes.append(self.sim)
            image = f'{self.camera.name}/image'
            self.student = StudentNode(context=context, namespace=name,
                                       parameter_overrides=SIM_TIME + [
                Parameter('checkpoint', value=str(checkpoint))], cli_args=remap(
                [(f'~/input/{t}', f'sim/output/{t}') for t in (image,) + SIM_TO_STUDENT]
                + ([('~/input/decoder_weights', '/trainer/output/decoder_weights')]
                   if method is not None else []) + clock))
            self.nodes.append(self.student)
            # RoaD executes its recovery: the controller tracks the trainer's plan.
            plan_source = f'/trainer/output/{group_topic(name, "plan")}' if method == 'road' \
                else 'student/output/plan'
            self.controller = ControllerNode(context=context, namespace=name,
                                             parameter_overrides=SIM_TIME, cli_args=remap(
                [(f'~/input/{t}', f'sim/output/{t}') for t in SIM_TO_CONTROLLER]
                + [('~/input/plan', plan_source)] + clock))
            self.nodes.append(self.controller)
        except BaseException:
            self.close()
            raise

    def close(self):
        for node in self.nodes:
            node.destroy_node()


class EpisodeRecorder(Node):
    """Fills a Recording from a worker group's simulator state and status and its student's plan
    (`restart`: a new Recording for the next episode)."""

    def __init__(self, group: str = '', **kwargs):
        super().__init__('graph_recorder', namespace=group,
                         cli_args=remap(group_clock(group)), **kwargs)
        self.recording = Recording()
        self.inputs = [
            self.create_subscription(SceneState, 'sim/output/scene_state',
                                     lambda m: self.recording.add_scene_state(m), LOCKSTEP_QOS),
            self.create_subscription(EpisodeStatus, 'sim/output/episode_status',
                                     lambda m: self.recording.add_episode_status(m),
                                     LOCKSTEP_QOS),
            self.create_subscription(WaypointPlan, 'student/output/plan',
                                     lambda m: self.recording.add_plan(m), LOCKSTEP_QOS)]

    def restart(self) -> Recording:
        self.recording = Recording()
        return self.recording


class GroupDriver:
    """How the graph drives one worker group's episodes: its recorder and its simulator's episode
    settings and start, in process (`local`: the group's nodes are on the graph's executor) or
    over ROS (the parameter services and `~/reset` of `<name>/sim`, for a group in another
    process: `opted graph --worker-group NAME`)."""

    def __init__(self, name: str, local: WorkerGroup | None, context=None):
        from rclpy.parameter_client import AsyncParameterClient
        from std_srvs.srv import Trigger
        self.name, self.local = name, local
        self.recorder = EpisodeRecorder(name, context=context, parameter_overrides=SIM_TIME)
        if local is None:
            self.parameters = AsyncParameterClient(self.recorder, in_group(name, 'sim'))
            self.reset = self.recorder.create_client(Trigger, in_group(name, 'sim/reset'))

    def remote_ready(self, trainer: TrainerNode | None) -> bool:
        """A group in another process: its simulator's services, and its topics to the recorder
        and (with a trainer) from the trainer's inputs, are there (the group's own links are
        its process's; a state lost while they connect is published again after resend_s)."""
        inputs = list(self.recorder.inputs)
        if trainer is not None:
            ours = {in_group(self.name, source) for source in TRAINER_INPUTS.values()}
            inputs += [s for s in trainer.subscriptions if s.topic_name in ours]
        graph = self.recorder
        road = trainer is not None and trainer.config.method == 'road'   # tracks the trainer's
        return self.parameters.services_are_ready() and self.reset.service_is_ready() and \
            all(s.get_publisher_count() >= 1 for s in inputs) and \
            graph.count_publishers(in_group(self.name, 'controller/output/control')) >= 1 and \
            graph.count_subscribers(in_group(self.name, 'student/output/plan')) >= 2 - road

    def start(self, spin_until, settings: list[Parameter], stop_at_step: int | None = None
              ) -> Recording:
        """Apply the episode settings (scene_index, max_episode_steps, follow_log) and publish
        step 0; returns the episode's (new) recording."""
        recording = self.recorder.restart()
        if self.local is not None:
            sim = self.local.sim
            sim.stop_at_step = stop_at_step              # the simulator stops there by itself
            for result in sim.set_parameters(settings):
                if not result.successful:
                    raise ValueError(f'{self.name or "sim"}: {result.reason}')
            sim.start_episode()
            return recording
        where = in_group(self.name, 'sim')
        answer = self.parameters.set_parameters_atomically(settings)
        if not spin_until(answer.done, 10.0):
            raise RuntimeError(f'{where} did not answer the episode settings within 10 s')
        if not answer.result().result.successful:
            raise ValueError(f'{where}: {answer.result().result.reason}')
        from std_srvs.srv import Trigger
        started = self.reset.call_async(Trigger.Request())
        if not spin_until(started.done, 10.0):
            raise RuntimeError(f'{where}/reset did not answer within 10 s')
        return recording


class DrivingGraph:
    """The graph's nodes on one executor. `run` drives the episode; `close` destroys them.

    With `trainer` (an OptedConfig) the trainer node joins (trainer_node.py): `drive` runs one
    episode of any scene of the set with the trainer in `train` or `eval` mode and returns once
    the trainer has finished it (labels in, update done, weights loaded by the student);
    `evaluate_scenes` scores scenes closed loop with the trainer in eval mode.

    `groups`: the rollout worker groups (WorkerGroup) feeding the one teacher and trainer, by
    namespace: ('',) the single group with the root names; `remote_groups` among them run in
    other processes (`opted graph --worker-group NAME`, this graph drives them over ROS).
    `drive_groups` runs one episode on each of several groups at once."""

    def __init__(self, checkpoint: str | Path, scenes: str | Sequence[Scene] = 'womd:test',
                 scene_index: int = 0, teacher=None, context=None,
                 bag: str | Path | None = None, bag_topics: Sequence[str] | None = None,
                 sim_parameters: Sequence[Parameter] = (), trainer: OptedConfig | None = None,
                 run_dir: str | Path | None = None,
                 trainer_parameters: Sequence[Parameter] = (), groups: Sequence[str] = ('',),
                 remote_groups: Sequence[str] = ()):
        """scenes: a scene set (scenes/sources.py) or the scenes themselves; teacher: a teacher
        checkpoint (Lambda) or a Labeller (labeller.py) for the label service; bag: record into
        this folder (recorder.py; bag_topics: its topics, default DEFAULT_TOPICS);
        sim_parameters: more `/sim` parameters (e.g. mode); trainer: add the trainer node with
        this OptedConfig (opted needs `teacher`), writing into run_dir; trainer_parameters: more
        `/trainer` parameters (e.g. label_timeout_s)."""
        self.nodes: list[Node] = []
        try:
            self._build(checkpoint, scenes, scene_index, teacher, context, bag, bag_topics,
                        sim_parameters, trainer, run_dir, trainer_parameters,
                        check_groups(groups), tuple(remote_groups))
        except BaseException:
            for node in self.nodes:            # a bag folder already created gets closed
                node.destroy_node()
            raise

    def _build(self, checkpoint, scenes, scene_index, teacher, context, bag, bag_topics,
               sim_parameters, trainer, run_dir, trainer_parameters, groups, remote):
        if not set(remote) <= set(groups):
            raise ValueError(f'remote_groups: {list(remote)} are not all among {list(groups)}')
        if (len(groups) > 1 or remote) and trainer is None:
            raise ValueError('worker groups feed a trainer: DrivingGraph(trainer=...)')
        if bag is not None and groups != ('',):
            raise ValueError('a bag records the single group (groups [\'\'])')
        self.camera = load_student(checkpoint)[0].config.camera
        self.checkpoint = Path(checkpoint)
        given = None if isinstance(scenes, str) else list(scenes)
        if given is None and (trainer is not None or remote):
            given = load_scene_set(scenes)         # the trainer and the teacher need them too
        method = trainer.method if trainer is not None else None
        self.workers: list[WorkerGroup] = []
        for name in groups:
            if name not in remote:
                self.workers.append(WorkerGroup(name, checkpoint, given or scenes, scene_index,
                                                context, sim_parameters, method))
                self.nodes += self.workers[-1].nodes
        local = {w.name: w for w in self.workers}
        self.groups = [GroupDriver(name, local.get(name), context) for name in groups]
        self.nodes += [g.recorder for g in self.groups]
        first = self.workers[0] if self.workers else None
        # the first local group's nodes, by the names of the single group
        self.sim = first.sim if first else None
        self.student = first.student if first else None
        self.controller = first.controller if first else None
        self.recorder = self.groups[0].recorder
        self.scenes = given if given is not None else self.sim.scenes
        self.sim_config = self.sim.sim_config if first else SimConfig()
        self.labels = None
        self.teacher = None
        self.trainer = None
        if trainer is not None:
            if trainer.method == 'opted':
                if teacher is None:
                    raise ValueError("the 'opted' trainer needs a teacher (its label service)")
                self.teacher = self._label_server(teacher, context, given,
                                                  trainer.label_goal_override)
                self.nodes.append(self.teacher)
            inputs = [(f'/trainer/input/{group_topic(g, t)}', in_group(g, source))
                      for g in groups for t, source in TRAINER_INPUTS.items()]
            self.trainer = TrainerNode(
                scenes=given, opted=trainer, context=context, parameter_overrides=[
                    Parameter('checkpoint', value=str(checkpoint)),
                    Parameter('run_dir', value=str(run_dir) if run_dir is not None else ''),
                    Parameter('mode', value='train' if run_dir is not None else 'eval'),
                    Parameter('groups', value=list(groups))]
                + list(trainer_parameters), cli_args=remap(inputs))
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
                'opted.camera': json.dumps(dataclasses.asdict(self.camera)),
                'opted.sim_config': json.dumps(dataclasses.asdict(sim_config)),
                'opted.mode': self.sim.settings.mode,
            })
            self.nodes.append(self.bag)
        self.executor = SingleThreadedExecutor(context=context)
        for node in self.nodes:
            self.executor.add_node(node)

    @staticmethod
    def teacher_labeller(teacher: str | Path, bank, goal_beyond_end_m: float | None = None):
        """Lambda with a teacher checkpoint over `bank`, as the Labeller of the label service
        (`goal_beyond_end_m`: OptedConfig.label_goal_override)."""
        from opted_teacher.lambda_labeller import TeacherLabeller, lambda_from_checkpoint
        return TeacherLabeller(lambda_from_checkpoint(teacher, bank, 40, goal_beyond_end_m))

    def _label_server(self, teacher, context, scenes, goal_beyond_end_m: float | None = None):
        """The teacher's label service over every scene the graph may drive."""
        from opted_sim.bank import pack_scenes
        from opted_teacher.ros.label_server import LabelServer
        if isinstance(teacher, (str, Path)):
            unique = list({s.scene_id: s for s in scenes}.values())
            teacher = self.teacher_labeller(teacher, pack_scenes(unique), goal_beyond_end_m)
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
        trainer = self.trainer
        if trainer is not None:
            if trainer.client is not None and not trainer.client.service_is_ready():
                return False
            weights = trainer.weights_pub
            students = len(self.groups) + (self.bag is not None
                                           and weights.topic_name in self.bag.topics)
            if weights.get_subscription_count() < students:
                return False                       # every group's student (and the bag)
        if not all(self._worker_connected(w) for w in self.workers):
            return False
        if not all(g.remote_ready(trainer) for g in self.groups if g.local is None):
            return False
        if self.bag is not None and not self.bag.ready():
            return False
        return self.labels is None or self.labels.client.service_is_ready()

    def _worker_connected(self, worker: WorkerGroup) -> bool:
        sim, student, trainer = worker.sim, worker.student, self.trainer
        road = trainer is not None and trainer.config.method == 'road'
        need = [(sim.control_sub, 1, sim.count_publishers), (sim.odom_pub, 2, None),
                (sim.accel_pub, 2, None), (sim.steer_pub, 1, None), (sim.command_pub, 1, None),
                (sim.state_pub, 1 + bool(self.labels) + bool(trainer), None),
                (sim.status_pub, 1 + bool(trainer), None),
                (student.plan_pub, 1 if road else 2, None),
                (worker.controller.command_pub, 1, None)] + [
                (p, 1, None) for p in sim.image_pubs]
        if trainer is not None:
            need += [(student.sample_pub, 1, None), (student.loaded_pub, 1, None)] + (
                [(trainer.groups[worker.name].plan_pub, 1, None)] if road else [])
        recorded = set(self.bag.topics) if self.bag is not None else set()
        for entity, count, counter in need:
            if counter is None and entity.topic_name in recorded:
                count += 1                         # the bag recorder listens too
            have = counter(entity.topic_name) if counter else entity.get_subscription_count()
            if have < count:
                return False
        return True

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
        return self._run({self.groups[0].name: []}, max_steps, stall_s, watch,
                         trainer_wait_s)[self.groups[0].name]

    def _run(self, episodes: dict[str, list[Parameter]], max_steps: int | None = None,
             stall_s: float = 60.0, watch: Callable[[Recording], None] | None = None,
             trainer_wait_s: float = 300.0) -> dict[str, Recording]:
        """One episode on each named group with these simulator settings, at once."""
        if not self._spin_until(self._connected, 30.0):
            raise RuntimeError('the driving graph did not connect within 30 s')
        trainer = self.trainer
        if trainer is not None and trainer.iteration and not trainer.weights_published:
            # resumed: the students start from the checkpoint, the trainer from its last update
            trainer.publish_weights()
        if trainer is not None and trainer.weights_pending:
            # no episode on older weights (resumed: the decoder the trainer resumed with)
            if not self._spin_until(lambda: not trainer.weights_pending, 30.0):
                late = [g.name or 'student' for g in trainer.groups.values()
                        if trainer.weights_sha256 not in g.confirmed]
                raise RuntimeError(f'the students of {late} did not confirm the decoder of '
                                   f'update {trainer.iteration} within 30 s (refused? see '
                                   'their log)')
        finished = trainer.episodes_finished if trainer is not None else 0
        # What exists now (scenes, models, compiled kernels) lives for the whole run: freeze it out
        # of the cyclic collector, whose full passes over it stalled a real-time step by ~80 ms
        # (bench graph: 1-2 of 200 steps missed with the collector, 0 of 200 without it).
        gc.collect()
        gc.freeze()
        drivers = {g.name: g for g in self.groups}
        recordings = {name: drivers[name].start(self._spin_until, settings, max_steps)
                      for name, settings in episodes.items()}

        def done(recording):
            return recording.done or (max_steps is not None and recording.steps > max_steps)
        progress = {name: (-1, time.monotonic()) for name in recordings}
        while not all(done(r) for r in recordings.values()):
            self._spin_once(0.05)
            for name, recording in recordings.items():
                if watch is not None:
                    watch(recording)
                last, since = progress[name]
                if recording.steps != last:
                    progress[name] = recording.steps, time.monotonic()
                elif not done(recording) and time.monotonic() - since > stall_s:
                    raise RuntimeError(f'lockstep stalled at step {last - 1} for {stall_s} s'
                                       + (f' in group {name}' if name else ''))
        for name in recordings:
            if drivers[name].local is not None:
                drivers[name].local.sim.pause()    # no step while the last messages drain
        recording = recordings[self.groups[0].name] if len(recordings) == 1 else None
        if self.labels is not None:
            self._spin_until(lambda: len(self.labels.answers) >= recording.steps, 60.0)
        ended = [r for r in recordings.values() if r.done]
        if trainer is not None and ended:

            def finished_episodes():
                if watch is not None:
                    for r in recordings.values():
                        watch(r)
                return trainer.episodes_finished >= finished + len(ended) and trainer.idle
            if not self._spin_until(finished_episodes, trainer_wait_s):
                weights = 'not yet loaded (refused? see the students\' log)' \
                    if trainer.weights_pending else 'loaded'
                raise RuntimeError(
                    f'the trainer did not finish the episodes within {trainer_wait_s} s '
                    f'({len(trainer.labels)} labels outstanding, weights {weights})')
            # the students' plans of the last states, before the next episodes' recordings
            self._spin_until(lambda: all(r.steps - 1 in r.plans for r in ended), 2.0)
        self.drain()
        return recordings

    def drive(self, scene_index: int, mode: str = 'train', max_steps: int | None = None,
              watch: Callable[[Recording], None] | None = None) -> Recording:
        """One episode of scene `scene_index` with the trainer in `mode` (train / eval); with
        max_steps the episode is done at that step (the trainer learns from it all the same).
        With several groups the first one drives it."""
        name = self.groups[0].name
        return self.drive_groups({name: scene_index}, mode, max_steps, watch)[name]

    def drive_groups(self, scene_indices: dict[str, int], mode: str = 'train',
                     max_steps: int | None = None,
                     watch: Callable[[Recording], None] | None = None) -> dict[str, Recording]:
        """One episode on each of these groups at once ({group: scene index}), as `drive`; the
        trainer learns from them as they end (an update after an episode of one group reloads
        the students of the others between two of their steps). Returns {group: Recording}."""
        if self.trainer is None:
            raise RuntimeError('drive: the graph has no trainer (DrivingGraph(trainer=...))')
        if self.trainer.mode != mode:
            self.trainer.set_parameters([Parameter('mode', value=mode)])
            if self.trainer.mode != mode:
                raise ValueError(f"drive: the trainer refused mode '{mode}'")
        # BC learns at the logged states: the simulator puts the ego back on its log.
        follow_log = mode == 'train' and self.trainer.config.method == 'bc'
        recordings = self._run({name: [Parameter('scene_index', value=int(index)),
                                       Parameter('max_episode_steps', value=max_steps or 0),
                                       Parameter('follow_log', value=follow_log)]
                                for name, index in scene_indices.items()}, watch=watch)
        for name, index in scene_indices.items():
            first, wanted = recordings[name].states.get(0), self.scenes[index].scene_id
            if first is not None and first.scene_id != wanted:   # a group with other scenes
                raise RuntimeError(f'group {name} drove {first.scene_id} as scene {index}, not '
                                   f'{wanted}: start it with the same --scenes, --eval-scenes')
        return recordings

    def evaluate_scenes(self, indices: Sequence[int], max_steps: int | None = None) -> dict:
        """Closed-loop metrics of the student over these scenes of the set (the trainer in eval
        mode: no update), as `opted graph` scores one episode, plus the trainer's mean loss of
        the student's decoder on their labels. With several groups they drive them together."""
        from opted_sim.bank import pack_scenes
        names = [g.name for g in self.groups]
        recordings = []
        for first in range(0, len(indices), len(names)):
            chunk = dict(zip(names, indices[first:first + len(names)]))
            got = self.drive_groups(chunk, 'eval', max_steps)
            recordings += [got[name] for name in chunk]
        bank = pack_scenes([self.scenes[i] for i in indices])
        driven = driven_of(recordings, bank, self.sim_config.vehicle,
                           self.sim_config.warmup_steps)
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
