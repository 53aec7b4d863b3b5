"""Trainer node (`/trainer`): OPTED fine-tuning of the student's decoder from the driving graph.

The node pairs, converts and schedules; the learning is `opted_trainer.opted`'s (OptedLearner,
`episode_rollout`, `logged_targets`), what `opted finetune` runs in process. The full behaviour,
topics and parameters: docs/graph.md ("OPTED through the graph", "... worker groups"). In short:

- Pairing: per state, the student's `StudentSample`, the simulator's `SceneState` and its
  `EpisodeStatus` with the same header stamp (StampSync), in step order; a stamp seen before in
  the episode is a repeat, an older one starts a new episode. Every state but the done one
  becomes one buffer entry, as in `opted.collect`.
- Labels: `opted` asks the teacher's LabelStates service (batched: a call once `label_batch`
  states wait, their episode ended or the oldest waited `label_wait_s`; asynchronous; a call
  unanswered after `label_timeout_s` is sent again, and while the service is gone the requests
  wait: no pair is lost; a refused state is kept with no valid waypoint, `unlabelled`). `bc` /
  `road`: the logged continuation (`opted.logged_targets`); RoaD's recovery on `~/output/plan`.
- Episodes: an ended episode whose labels are all in joins the buffer (mode `train`); the
  learner's cadence (`OptedLearner.due`) runs an update, the student is saved to
  `<run_dir>/student.pt` and the decoder is published as bytes on `~/output/decoder_weights`
  (DecoderWeights, latched); each group's student echoes the sha256 it loaded
  (`decoder_weights_loaded`, latched, counted once per group and publication; `weights_pending`
  until all have the latest). Mode `eval`: metrics only. Every finished episode goes to
  `~/output/episode` (JSON) and a row of `<run_dir>/log.csv`.
- Worker groups (`groups`, named by opted_trainer.ros.worker_groups): inputs, pairing and
  episodes per group; one buffer (rollouts tagged by group, scene, episode) and one weights topic.
- Resuming: `<run_dir>/checkpoint.pt`, saved atomically after every episode; a trainer started
  on it continues (same checkpoint, groups, `opted.*`, else refused by name), log.csv rewritten.

Parameters: TrainerNodeConfig below and `opted.*` (OptedConfig); `mode` may be set while running.
"""
from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from opted_interfaces.msg import (
    DecoderWeights, EpisodeStatus, SceneState, StateLabel, StudentSample, Waypoint, WaypointPlan,
)
from opted_interfaces.srv import LabelStates
from rcl_interfaces.msg import SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from std_msgs.msg import String

from opted_common.atomic import write_atomic
from opted_common.logs import rewrite_log, write_log_row
from opted_common.paths import repo_root
from opted_common.ros.lifecycle import run_node
from opted_common.ros.params import declare_config
from opted_common.ros.sync import LATCHED_INPUT_QOS, LATCHED_QOS, LOCKSTEP_QOS, StampSync
from opted_sim.scenes.model import Scene
from opted_student.models import (
    architecture_json, decoder_state_bytes, load_student, save_student, sha256_hex,
)
from opted_trainer.opted import (
    LearnerView, OptedConfig, OptedLearner, buffer_loss, episode_rollout, logged_targets,
    rollouts_loss,
)
from opted_trainer.ros.worker_groups import check_groups, group_topic

MODES = ('train', 'eval')
DEFAULT_CHECKPOINT = repo_root() / 'checkpoints' / 'student-ltf' / 'student.pt'
LOG_FIELDS = ('episode', 'mode', 'scene_id', 'states', 'unlabelled', 'label_timeouts',
              'episode_s', 'loss', 'plan_target_m', 'recovering_fraction', 'iteration',
              'loss_first', 'loss_last', 'buffer_loss_before', 'buffer_loss_after', 'update_s',
              'buffer_rollouts', 'buffer_states', 'group')
STATE_FILE = 'checkpoint.pt'


@dataclass(frozen=True)
class TrainerNodeConfig:
    checkpoint: str = field(default=str(DEFAULT_CHECKPOINT), metadata={
        'doc': "student checkpoint the decoder starts from (the student node's)"})
    mode: str = field(default='train', metadata={
        'doc': "train: buffer, updates, weights; eval: the episodes' metrics only"})
    run_dir: str = field(default='', metadata={
        'doc': 'folder for student.pt (the published weights) and log.csv; needed to train'})
    scenes: str = field(default='', metadata={
        'doc': 'scene set of the episodes (bc / road: the logged continuation)'})
    label_service: str = field(default='/teacher/label_states', metadata={
        'doc': "the teacher's LabelStates (batch) service (opted)"})
    label_batch: int = field(default=128, metadata={
        'doc': 'states per label call at most; a call goes out once this many wait, their '
               'episode has ended, or the oldest waited label_wait_s'})
    label_wait_s: float = field(default=0.5, metadata={
        'doc': 's of wall time a state waits for more to share its label call'})
    label_timeout_s: float = field(default=5.0, metadata={
        'doc': 's of wall time before an unanswered label call is sent again'})
    label_attempts: int = field(default=3, metadata={
        'doc': 'calls answered STATUS_ERROR before a state is kept unlabelled (timeouts retry '
               'without limit)'})
    episodes: int = field(default=0, metadata={
        'doc': "training episodes of the run (0: open-ended); the last one ends an iteration, as "
               "the shorter last iteration of `opted finetune` does"})
    groups: tuple[str, ...] = field(default=('',), metadata={
        'doc': "namespaces of the worker groups feeding the trainer, inputs "
               "~/input/<group>/<topic>; [''] (default): one group, inputs ~/input/<topic>"})


@dataclass(eq=False)
class _Episode:
    number: int
    group: str
    mode: str
    scene_id: str
    last_stamp: int
    started: float
    states: dict = field(default_factory=dict)       # step -> row (target None until labelled)
    stamps: dict = field(default_factory=dict)       # stamp -> executed plan (repeats)
    end: int | None = None                           # the done state's step, once seen
    timeouts: int = 0
    unlabelled: int = 0
    recovering: int = 0


@dataclass(eq=False)
class _Group:
    """One worker group as the trainer sees it: its pairing, its open episode, its student's
    acknowledgements and its RoaD plan output."""
    name: str
    sync: StampSync
    plan_pub: object = None
    current: _Episode | None = None
    confirmed: set = field(default_factory=set)      # sha256 of publications its student loaded

    @property
    def loaded(self) -> int:
        """Publications its student confirmed loading."""
        return len(self.confirmed)


@dataclass(eq=False)
class _Label:
    episode: _Episode
    step: int
    state: SceneState
    future: object = None                            # the batch call it travels in
    sent_at: float = 0.0
    queued_at: float = 0.0
    attempts: int = 0
    errors: int = 0


def plan_xy(plan: WaypointPlan) -> np.ndarray:
    return np.array([[w.x, w.y] for w in plan.waypoints], np.float64).reshape(-1, 2)


class TrainerNode(Node, LearnerView):
    # what a checkpoint.pt keeps besides the tensors, the history and the episodes per group
    COUNTERS = ('started_episodes', 'episodes_finished', 'episodes_trained', 'iteration',
                'label_calls', 'label_timeouts')

    def __init__(self, scenes: Sequence[Scene] | None = None, opted: OptedConfig | None = None,
                 **kwargs):
        """scenes: the episodes' scenes in process (bc / road; else the `scenes` parameter);
        opted: defaults of the `opted.*` parameters."""
        super().__init__('trainer', **kwargs)
        self.settings = declare_config(self, TrainerNodeConfig)
        self.config = declare_config(self, OptedConfig, 'opted.', opted)
        if self.settings.mode not in MODES:
            raise ValueError(f"mode: '{self.settings.mode}', expected one of {MODES}")
        if self.config.label_window != 'episode':
            raise ValueError(f"opted.label_window: '{self.config.label_window}'; the trainer "
                             "node labels every visited state ('episode'), 'scored' is the "
                             "in-process loop's only (opted finetune --label-window)")
        if self.config.train_backbone:
            raise ValueError("opted.train_backbone: true; the trainer node publishes decoder "
                             "weights to frozen-backbone students, so the backbone stays frozen "
                             "here (opted finetune --train-backbone trains it in process)")
        self.mode = self.settings.mode
        self.run_dir = Path(self.settings.run_dir) if self.settings.run_dir else None
        if self.mode == 'train' and self.run_dir is None:
            raise ValueError("run_dir: training writes the published weights there; give one")
        if self.run_dir is not None:
            self.run_dir.mkdir(parents=True, exist_ok=True)
        self.model, _ = load_student(self.settings.checkpoint)
        self.times = np.asarray(self.model.config.times, np.float64)
        self.learner = OptedLearner(self.model, self.config)   # optimiser, buffer, RNG, updates
        self.bank = self.sim = None
        if self.config.method in ('bc', 'road'):
            self._load_bank(scenes)

        self.groups: dict[str, _Group] = {}
        for name in check_groups(self.settings.groups):
            group = self.groups[name] = _Group(name, StampSync(
                ('sample', 'scene_state', 'episode_status'),
                lambda stamp, msgs, g=name: self._on_state(g, stamp, msgs)))
            topic = f'~/input/{group_topic(name, "")}'
            self.create_subscription(StudentSample, topic + 'sample',
                                     group.sync.callback('sample'), LOCKSTEP_QOS)
            self.create_subscription(SceneState, topic + 'scene_state',
                                     group.sync.callback('scene_state'), LOCKSTEP_QOS)
            self.create_subscription(EpisodeStatus, topic + 'episode_status',
                                     group.sync.callback('episode_status'), LOCKSTEP_QOS)
            self.create_subscription(String, topic + 'decoder_weights_loaded',
                                     lambda msg, g=group: self._on_loaded(g, msg),
                                     LATCHED_INPUT_QOS)
            group.plan_pub = self.create_publisher(
                WaypointPlan, f'~/output/{group_topic(name, "plan")}', LOCKSTEP_QOS)
        self.weights_pub = self.create_publisher(DecoderWeights, '~/output/decoder_weights',
                                                 LATCHED_QOS)
        self.episode_pub = self.create_publisher(String, '~/output/episode', LOCKSTEP_QOS)
        self.client = self.create_client(LabelStates, self.settings.label_service) \
            if self.config.method == 'opted' else None
        self._calls: dict[int, tuple[object, list[_Label]]] = {}   # id(future) -> its labels
        # Wall time: sim time stands still between episodes and while labels are awaited.
        self.create_timer(0.05, self._service_labels, clock=Clock(clock_type=ClockType.STEADY_TIME))
        self.add_on_set_parameters_callback(self._on_parameters)

        self.closing: list[_Episode] = []      # ended, waiting for labels (in order)
        self.labels: dict[tuple[int, int], _Label] = {}
        self.started_episodes = 0
        self.episodes_finished = 0
        self.episodes_trained = 0
        self.trained = dict.fromkeys(self.groups, 0)  # training episodes finished per group
        self.weights_published = 0
        self.published: dict[str, int] = {}   # sha256 -> version, of the weights published
        self.weights_sha256 = ''              # ... the latest
        self.label_calls = 0
        self.label_timeouts = 0
        self.history: list[dict] = []
        self._waiting_logged = 0.0
        self.resumed = self.run_dir is not None and (self.run_dir / STATE_FILE).exists()
        if self.resumed:
            self._restore(self.run_dir / STATE_FILE)
        self.get_logger().info(
            f'{self.config.method} trainer ({self.mode}) for {self.settings.checkpoint}'
            + (f', groups {list(self.groups)}' if list(self.groups) != [''] else '')
            + (f', labels from {self.client.srv_name}' if self.client else '')
            + (f', run folder {self.run_dir}' if self.run_dir else '')
            + (f', resumed after {self.episodes_finished} episodes ({self.iteration} updates)'
               if self.resumed else ''))

    def _load_bank(self, scenes):
        from opted_sim.bank import pack_scenes
        from opted_sim.scenes.sources import load_scene_set
        from opted_sim.simulator import Simulator
        if scenes is None:
            if not self.settings.scenes:
                raise ValueError(f"scenes: method '{self.config.method}' needs the scene set "
                                 "for the logged continuation")
            scenes = load_scene_set(self.settings.scenes)
        unique = list({s.scene_id: s for s in scenes}.values())
        self.bank = pack_scenes(unique)
        self.sim = Simulator(self.bank, 1)
        self.scene_index = {sid: i for i, sid in enumerate(self.bank.scene_ids)}

    # ---------------------------------------------------------------------------- state
    @property
    def in_flight(self) -> int:
        """Label calls sent and not answered yet."""
        return sum(1 for r in self.labels.values() if r.future is not None)

    @property
    def weights_loaded(self) -> int:
        """Publications every group's student has confirmed loading (one the next superseded
        before a student took it may stay unconfirmed)."""
        return min(g.loaded for g in self.groups.values())

    @property
    def weights_pending(self) -> bool:
        """Some group's student has not confirmed loading the latest weights published."""
        return bool(self.weights_published) and any(
            self.weights_sha256 not in g.confirmed for g in self.groups.values())

    @property
    def idle(self) -> bool:
        """No episode open or waiting for labels, and every student has the latest weights."""
        return all(g.current is None for g in self.groups.values()) and not self.closing \
            and not self.weights_pending

    def _on_parameters(self, params):
        for p in params:
            if p.name == 'mode':
                if p.value not in MODES:
                    return SetParametersResult(successful=False,
                                               reason=f'mode: expected one of {MODES}')
                if p.value == 'train' and self.run_dir is None:
                    return SetParametersResult(successful=False, reason='run_dir is not set')
        for p in params:
            if p.name == 'mode':
                self.mode = p.value
        return SetParametersResult(successful=True)

    def _on_loaded(self, group: _Group, msg: String):
        """A student's echo of the sha256 it loaded: counted once per group and publication."""
        sha = msg.data
        if sha not in self.published:
            self.get_logger().info(f'{group_topic(group.name, "student")} confirmed weights '
                                   f'{sha[:12]} this trainer did not publish: ignored')
        else:
            group.confirmed.add(sha)

    # ---------------------------------------------------------------------------- pairing
    def _on_state(self, name: str, stamp: int, msgs: dict):
        sample, state, status = msgs['sample'], msgs['scene_state'], msgs['episode_status']
        group = self.groups[name]
        ep = group.current
        if ep is not None and stamp in ep.stamps:
            if ep.stamps[stamp] is not None:
                group.plan_pub.publish(ep.stamps[stamp])     # a repeated state: the same plan
            return
        if ep is None or stamp < ep.last_stamp or state.scene_id != ep.scene_id:
            if ep is not None:
                self.get_logger().warning(
                    f'episode {ep.number} ({ep.scene_id}) ended without its done state, after '
                    f'{len(ep.states)} states')
                self._end(ep, max(ep.states, default=-1) + 1)
            ep = group.current = _Episode(self.started_episodes, name, self.mode,
                                          state.scene_id, stamp, time.monotonic())
            self.started_episodes += 1
        ep.last_stamp = stamp
        executed = sample.plan
        if status.done:
            ep.stamps[stamp] = executed
            group.plan_pub.publish(executed)
            self._end(ep, int(status.step))
            return
        step = int(status.step)
        plan = plan_xy(sample.plan)
        row = {'latent': torch.tensor(np.asarray(sample.latent, np.float32)),
               'speed': float(sample.speed), 'accel': float(sample.acceleration),
               'command': int(sample.command), 'plan': plan, 'target': None, 'valid': None}
        ego = state.ego
        pose = np.array([[ego.x, ego.y, ego.yaw, ego.speed, ego.acceleration,
                          ego.steering_angle]])
        if self.config.method == 'opted':
            self._request_label(ep, step, state)
        else:
            scene = self.scene_index.get(state.scene_id)
            if scene is None:
                self.get_logger().error(f"scene '{state.scene_id}' is not among the trainer's "
                                        f'scenes: state {step} kept unlabelled')
                row['target'], row['valid'] = plan, np.zeros(len(self.times), bool)
                ep.unlabelled += 1
            else:
                target, valid, recovering = logged_targets(
                    self.config, self.bank, self.sim, np.array([scene]), np.array([step]),
                    self.times, pose, plan[None])
                row['target'], row['valid'] = target[0], valid[0]
                if recovering[0] and ep.mode == 'train':
                    ep.recovering += 1
                    executed = WaypointPlan(header=sample.plan.header, waypoints=[
                        Waypoint(t=float(t), x=float(x), y=float(y))
                        for t, (x, y) in zip(self.times, target[0])])
        ep.states[step] = row
        ep.stamps[stamp] = executed
        group.plan_pub.publish(executed)
        self._finish_ready()

    def _end(self, ep: _Episode, end: int):
        ep.end = end
        if self.client is not None:
            self._send_ready()                # its last labels go out without waiting
        self.closing.append(ep)
        group = self.groups[ep.group]
        if group.current is ep:
            group.current = None
        self._finish_ready()

    # ---------------------------------------------------------------------------- labels
    def _request_label(self, ep: _Episode, step: int, state: SceneState):
        label = _Label(ep, step, state, queued_at=time.monotonic())
        self.labels[(ep.number, step)] = label
        self._send_ready()

    def _send_ready(self, now: float | None = None) -> int:
        """Send the labels waiting for a call, in calls of at most `label_batch` states, once
        enough wait, their episode has ended or the oldest waited `label_wait_s`; returns how
        many still wait for the service."""
        queued = [label for label in self.labels.values() if label.future is None]
        if not queued:
            return 0
        now = time.monotonic() if now is None else now
        settings = self.settings
        due = len(queued) >= settings.label_batch or \
            any(label.episode.end is not None for label in queued) or \
            now - min(label.queued_at for label in queued) >= settings.label_wait_s
        if not due:
            return 0
        if not self.client.service_is_ready():
            return len(queued)
        times = [float(t) for t in self.times]
        for first in range(0, len(queued), settings.label_batch):
            labels = queued[first:first + settings.label_batch]
            future = self.client.call_async(LabelStates.Request(
                states=[label.state for label in labels], waypoint_times=times,
                allow_partial=True))
            for label in labels:
                label.future, label.sent_at = future, now
                label.attempts += 1
            self._calls[id(future)] = (future, labels)
            self.label_calls += 1
            future.add_done_callback(self._on_answer)
        return 0

    def _service_labels(self):
        """Send what waits (for company or for the service); drop and re-send calls past their
        timeout."""
        if not self.labels:
            return
        now = time.monotonic()
        late = []
        for key, (future, labels) in list(self._calls.items()):
            if not future.done() and now - labels[0].sent_at > self.settings.label_timeout_s:
                self.client.remove_pending_request(future)
                del self._calls[key]
                for label in labels:
                    if label.future is future:
                        label.future = None
                        label.queued_at = now - self.settings.label_wait_s   # due at once
                        label.episode.timeouts += 1
                        self.label_timeouts += 1
                        late.append(label)
        waiting = self._send_ready(now)
        if late:
            steps = [label.step for label in late]
            self.get_logger().warning(
                f'{len(late)} labels (states {min(steps)}..{max(steps)} of episode '
                f'{late[0].episode.number}) not answered within {self.settings.label_timeout_s} '
                f's: sent again' + (f' once {self.client.srv_name} is back' if waiting else ''))
        if waiting and now - self._waiting_logged > 2.0:
            self._waiting_logged = now
            self.get_logger().warning(f'{self.client.srv_name} is not available: {waiting} '
                                      'labels wait for it')

    def _on_answer(self, future):
        call = self._calls.pop(id(future), None)
        if call is None or call[0] is not future:
            return                                   # a call replaced by its re-send
        labels = call[1]
        response = future.result()
        if response is None:                         # cancelled: the timer sends them again
            for label in labels:
                if label.future is future:
                    label.future = None
            return
        if response.status != LabelStates.Response.STATUS_OK or \
                len(response.labels) != len(labels):
            answers = [StateLabel(status=StateLabel.STATUS_ERROR, message=response.message or
                                  f'{len(response.labels)} labels for {len(labels)} states')
                       ] * len(labels)
        else:
            answers = response.labels
        for label, answer in zip(labels, answers):
            if label.future is future:
                label.future = None
                self._apply(label, answer)
        self._finish_ready()

    def _apply(self, label: _Label, answer: StateLabel):
        key = (label.episode.number, label.step)
        row = label.episode.states[label.step]
        k = len(self.times)
        if answer.status == StateLabel.STATUS_OK and len(answer.plan.waypoints) == k:
            row['target'] = plan_xy(answer.plan)
            row['valid'] = np.asarray(answer.valid, bool) if len(answer.valid) == k else \
                np.ones(k, bool)
        elif answer.status == StateLabel.STATUS_ERROR and \
                label.errors + 1 < self.settings.label_attempts:
            label.errors += 1
            label.queued_at = time.monotonic() - self.settings.label_wait_s
            self.get_logger().warning(f'label of state {label.step}: {answer.message}; '
                                      'asking again')
            return
        else:
            self.get_logger().error(
                f'label of state {label.step} refused (status {answer.status}: '
                f'{answer.message}): kept with no valid waypoint')
            row['target'], row['valid'] = row['plan'], np.zeros(k, bool)
            label.episode.unlabelled += 1
        del self.labels[key]

    # ---------------------------------------------------------------------------- episodes
    def _finish_ready(self):
        while self.closing:
            ep = self.closing[0]
            if any(row['target'] is None for row in ep.states.values()):
                return
            self.closing.pop(0)
            self._finish(ep)

    def _finish(self, ep: _Episode):
        missing = [s for s in range(ep.end) if s not in ep.states]
        if missing:
            self.get_logger().error(f'episode {ep.number}: states {missing[:5]}... never paired '
                                    '(lost messages?)')
        if not ep.states:
            self.get_logger().warning(f'episode {ep.number}: no state to learn from')
            return
        rows = [ep.states[s] for s in sorted(ep.states)]
        rollout = episode_rollout(rows)
        valid = rollout['valid'].numpy()
        gap = np.linalg.norm(np.array([r['plan'] for r in rows]) - rollout['target'].numpy(),
                             axis=-1)
        stats = dict.fromkeys(LOG_FIELDS, '')
        stats.update({
            'episode': ep.number, 'mode': ep.mode, 'scene_id': ep.scene_id,
            'states': len(rows), 'unlabelled': ep.unlabelled, 'label_timeouts': ep.timeouts,
            'episode_s': round(time.monotonic() - ep.started, 3),
            'loss': rollouts_loss(self.model, [rollout], self.config),
            'plan_target_m': float(gap[valid].mean()) if valid.any() else math.nan,
            'recovering_fraction': ep.recovering / len(rows), 'group': ep.group})
        if ep.mode == 'train':
            self.buffer.add(rollout, {'group': ep.group, 'scene_id': ep.scene_id,
                                      'episode': ep.number})
            self.episodes_trained += 1
            self.trained[ep.group] += 1
            if self.learner.due(self.episodes_trained, self.settings.episodes):
                stats.update(self._update())
        self.history.append(stats)
        self.episodes_finished += 1
        if self.run_dir is not None:
            write_log_row(self.run_dir / 'log.csv', stats)
            self._save()
        self.episode_pub.publish(String(data=json.dumps(stats)))
        self.get_logger().info(
            f"episode {ep.number} ({ep.mode}, {group_topic(ep.group, ep.scene_id)}): "
            f"{len(rows)} states, loss "
            f"{stats['loss']:.3f}" + (f", update {stats['iteration']}: buffer loss "
                                      f"{stats['buffer_loss_before']:.3f} -> "
                                      f"{stats['buffer_loss_after']:.3f}"
                                      if stats['iteration'] != '' else ''))

    def _update(self) -> dict:
        before = buffer_loss(self.model, self.buffer, self.config)
        done = self.learner.update()
        after = buffer_loss(self.model, self.buffer, self.config)
        self.publish_weights()
        return {'iteration': done['iteration'], 'loss_first': done['loss_first'],
                'loss_last': done['loss_last'], 'buffer_loss_before': before,
                'buffer_loss_after': after, 'update_s': round(done['update_s'], 3),
                'buffer_rollouts': done['buffer_rollouts'], 'buffer_states': done['buffer_states']}

    def publish_weights(self):
        """Save the student to `<run_dir>/student.pt` and send every group's student the decoder
        (DecoderWeights, version = the update count; after each update, and once more when the
        graph starts on a resumed run, for the new students)."""
        save_student(self.run_dir / 'student.pt', self.model, {
            'finetuned_from': self.settings.checkpoint, 'method': self.config.method,
            'episodes': self.episodes_trained, 'iteration': self.iteration})
        data = decoder_state_bytes(self.model)
        msg = DecoderWeights(version=self.iteration, student_config=architecture_json(
            self.model.config), sha256=sha256_hex(data), data=data)
        msg.header.stamp = self.get_clock().now().to_msg()
        self.weights_published += 1
        self.published[msg.sha256] = self.iteration
        self.weights_sha256 = msg.sha256
        self.weights_pub.publish(msg)

    # ---------------------------------------------------------------------------- resuming
    def _settings(self) -> dict:
        """What a resumed run must have been started with."""
        return {'checkpoint': self.settings.checkpoint, 'groups': list(self.groups),
                **{f'opted.{k}': v for k, v in dataclasses.asdict(self.config).items()}}

    def _save(self):
        state = {'settings': self._settings(), **self.learner.state_dict(),
                 'torch_rng': torch.get_rng_state(),
                 'history': self.history, 'trained': self.trained, 'counters': {
                     k: getattr(self, k) for k in self.COUNTERS}}
        write_atomic(self.run_dir / STATE_FILE, lambda f: torch.save(state, f))

    def _restore(self, path: Path):
        state = torch.load(path, map_location='cpu', weights_only=True)
        for key, value in self._settings().items():
            if state['settings'].get(key) != value:
                raise ValueError(f"{path}: the run was started with {key}="
                                 f"{state['settings'].get(key)!r}, not {value!r}")
        self.learner.load_state_dict(state)
        torch.set_rng_state(state['torch_rng'])
        self.history = list(state['history'])
        self.trained = dict(state['trained'])
        for key in self.COUNTERS:
            setattr(self, key, int(state['counters'][key]))
        # log.csv again from the history: a row appended after the last save goes
        rewrite_log(self.run_dir / 'log.csv', self.history, list(LOG_FIELDS))


def main(args=None):
    return run_node(TrainerNode, args)
