"""The OPTED loop (paper Section III-C) as a pure core: the trainer node and the experiments call it.

One iteration:
1. collect: the student drives `scenes_per_iteration` scenes closed loop, batched (render its
   camera -> plan -> MPC -> simulator step, 10 Hz, from the first log step to the log's end);
2. label: at every visited state Lambda syncs the frozen teacher to that state and rolls it out;
   its positions at the student's waypoint times are the labels (taken at collection time);
3. store: each episode's backbone latents (the backbone is frozen), measurements, command and
   labels go into a FIFO buffer of the `buffer_rollouts` most recent episodes;
4. update: `updates_per_iteration` minibatch steps on the planning decoder only, with the
   student's own loss (LTF: Eq. 3 weighted L1; VaVAM: its flow-matching loss) on the labels.

Loss weights alpha_k (`horizon_weights`): the MPC tracks 2 s ahead (20 steps of 0.1 s, tracking
from 1 s), so the waypoints it consumes, t <= 2 s, weigh `consumed_weight` times the later ones;
then each row is normalised over its valid waypoints. The baselines reuse collection, buffer and
update, and differ only in the targets: `bc` trains on the logged continuation at the logged
states (open loop, re-rendered), `road` on RoaD-style recovery trajectories at the student's own
states (`recovery_targets`).
"""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from opted_common.atomic import write_atomic
from opted_sim.bank import SceneBank
from opted_sim.metrics import MetricsConfig
from opted_sim.simulator import SimConfig, Simulator
from opted_student.data import logged_continuation
from opted_student.driver import CameraStudentDriver


METHODS = ('opted', 'bc', 'road')
DECODER_LOSSES = ('plan_l1', 'own')
LABEL_WINDOWS = ('episode', 'scored')


@dataclass(frozen=True)
class OptedConfig:
    method: str = field(default='opted', metadata={'doc': "'opted', 'bc' or 'road'"})
    scenes_per_iteration: int = field(default=32, metadata={'doc': 'episodes collected per iteration'})
    buffer_rollouts: int = field(default=512, metadata={'doc': 'FIFO capacity, episodes'})
    epochs: int = field(default=2, metadata={'doc': 'passes over the training scenes'})
    updates_per_iteration: int = field(default=40, metadata={'doc': 'decoder steps per iteration'})
    batch: int = field(default=256, metadata={'doc': 'states per decoder step'})
    lr: float = field(default=3e-4, metadata={'doc': 'AdamW learning rate of the decoder'})
    consumed_s: float = field(default=2.0, metadata={'doc': 's, waypoints the MPC consumes'})
    consumed_weight: float = field(default=2.0, metadata={
        'doc': 'alpha_k ratio of consumed waypoints to later ones'})
    road_threshold_m: float = field(default=3.0, metadata={
        'doc': 'm, RoaD-recovery: plan deviation from the log that triggers a recovery'})
    road_blend_s: float = field(default=2.0, metadata={
        'doc': 's, RoaD-recovery: the recovery joins the log over this time'})
    label_horizon_steps: int = field(default=40, metadata={'doc': 'Lambda rollout steps (4 s)'})
    label_window: str = field(default='episode', metadata={
        'doc': "'episode': every visited state (the paper); 'scored': the states of the scoring "
               "window only, up to the first collision, off-road or corridor exit"})
    label_goal_beyond_m: float = field(default=0.0, metadata={
        'doc': "m, Lambda's route goal at the end of the log is placed this far past it "
               "(SimConfig.goal_beyond_end_m; 0: where the teacher's checkpoint has it). On "
               "scenes with one goal, the log's end, a teacher trained with it there slows down "
               'to park on it, which a camera student cannot see'})
    decoder_loss: str = field(default='plan_l1', metadata={
        'doc': "'plan_l1': Eq. (3), the weighted L1 between the plan the student drives (VaVAM: "
               "its deterministic flow integration) and the targets, in metres; 'own': the "
               "student's pre-training loss (VaVAM: flow matching in its standardised units, "
               'whose scale the pretrain logs set; LTF: the same L1)'})
    train_backbone: bool = field(default=False, metadata={
        'doc': "also train the camera backbone (the paper's camera students keep it frozen): "
               "the buffer keeps every state's frames beside its latent and each update "
               're-encodes them (a diagnosis: memory grows with the frames, ~100 kB a state '
               'for one 128 x 256 frame)'})
    seed: int = field(default=0, metadata={'doc': 'scene order and minibatch seed'})

    @property
    def label_goal_override(self) -> float | None:
        """`label_goal_beyond_m` as lambda_from_checkpoint's override (None: the checkpoint's)."""
        return self.label_goal_beyond_m or None

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"OptedConfig.method: '{self.method}' is not one of {METHODS}")
        if self.decoder_loss not in DECODER_LOSSES:
            raise ValueError(f"OptedConfig.decoder_loss: '{self.decoder_loss}' is not one of "
                             f"{DECODER_LOSSES}")
        if self.label_window not in LABEL_WINDOWS:
            raise ValueError(f"OptedConfig.label_window: '{self.label_window}' is not one of "
                             f"{LABEL_WINDOWS}")


# OptedConfig fields added after runs were recorded without them, with the value those runs had.
IMPLIED_CONFIG = {'train_backbone': False}


def horizon_weights(times: np.ndarray, consumed_s: float, consumed_weight: float) -> np.ndarray:
    """(K,) alpha_k, summing to 1: `consumed_weight` for t <= consumed_s, 1 beyond."""
    w = np.where(np.asarray(times) <= consumed_s + 1e-9, consumed_weight, 1.0)
    return w / w.sum()


def recovery_targets(plan: np.ndarray, log: np.ndarray, times: np.ndarray, threshold_m: float,
                     blend_s: float) -> tuple[np.ndarray, np.ndarray]:
    """RoaD-recovery targets at B student states (all in base_link of the state).

    plan: (B, K, 2) the student's prediction; log: (B, K, 2) the logged continuation at the same
    times (from the log position nearest the state). Where the plan departs from the log by more
    than `threshold_m` at some waypoint, the target is the plan blended linearly onto the log over
    the first `blend_s` seconds, w(t) = min(t / blend_s, 1): target = (1 - w) plan + w log; else
    it is the log. Returns (targets, recovering (B,) bool).
    """
    recovering = np.linalg.norm(plan - log, axis=-1).max(axis=1) > threshold_m
    w = np.minimum(np.asarray(times) / blend_s, 1.0)[None, :, None]
    blended = (1.0 - w) * plan + w * log
    return np.where(recovering[:, None, None], blended, log), recovering


class RolloutBuffer:
    """FIFO of the most recent episodes (oldest evicted first), persisted atomically.
    `rollouts` is read-only outside: it changes through `add` and `load_state_dict`; `tags[i]`
    says where `rollouts[i]` came from (the graph's trainer: its worker group, scene, episode)."""

    FIELDS = ('latent', 'speed', 'accel', 'command', 'target', 'valid')

    def __init__(self, capacity: int, fields: tuple[str, ...] | None = None):
        if capacity < 1:
            raise ValueError('RolloutBuffer: capacity must be >= 1')
        self.capacity = capacity
        self.FIELDS = tuple(fields) if fields is not None else type(self).FIELDS
        self.rollouts: list[dict[str, torch.Tensor]] = []
        self.tags: list[dict] = []
        self.added = 0          # episodes ever added (ids of the kept ones: added - len .. added)
        self._states: dict[str, torch.Tensor] | None = None    # every field over all rollouts

    def add(self, rollout: dict[str, torch.Tensor], tag: dict | None = None):
        """tag: str / int / float values only (the buffer is saved with weights_only)."""
        missing = [f for f in self.FIELDS if f not in rollout]
        if missing:
            raise ValueError(f'RolloutBuffer.add: rollout lacks {missing}')
        n = len(rollout[self.FIELDS[0]])
        if any(len(rollout[f]) != n for f in self.FIELDS):
            raise ValueError('RolloutBuffer.add: fields of a rollout differ in length')
        self.rollouts.append({f: rollout[f] for f in self.FIELDS})
        self.tags.append(dict(tag or {}))
        self._states = None
        self.added += 1
        if len(self.rollouts) > self.capacity:
            self.rollouts.pop(0)
            self.tags.pop(0)

    def __len__(self) -> int:
        return len(self.rollouts)

    @property
    def states(self) -> int:
        return sum(len(r[self.FIELDS[0]]) for r in self.rollouts)

    def sample(self, batch: int, rng: np.random.Generator) -> dict[str, torch.Tensor]:
        """`batch` states drawn uniformly from all states in the buffer."""
        if self._states is None:     # joined once per change, not once per decoder step
            self._states = {f: torch.cat([r[f] for r in self.rollouts]) for f in self.FIELDS}
        rows = torch.from_numpy(rng.integers(0, len(self._states[self.FIELDS[0]]), batch))
        return {f: v[rows] for f, v in self._states.items()}

    def state_dict(self) -> dict:
        return {'capacity': self.capacity, 'added': self.added, 'fields': list(self.FIELDS),
                'rollouts': self.rollouts, 'tags': self.tags}

    def load_state_dict(self, state: dict):
        self.capacity, self.added = int(state['capacity']), int(state['added'])
        self.FIELDS = tuple(state.get('fields', self.FIELDS))
        self.rollouts = [dict(r) for r in state['rollouts']]
        self.tags = [dict(t) for t in state.get('tags', [{}] * len(self.rollouts))]
        self._states = None


def fill_invalid(target: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Invalid waypoints take the last valid one before them (their loss weight is 0 anyway)."""
    out = target.copy()
    for k in range(1, target.shape[1]):
        bad = ~valid[:, k]
        out[bad, k] = out[bad, k - 1]
    return out


def logged_targets(config: OptedConfig, bank: SceneBank, sim: Simulator, scenes: np.ndarray,
                   steps: np.ndarray, times: np.ndarray, ego: np.ndarray, plan: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The baselines' targets at B states (scenes, log steps, (B, 6) ego; plan (B, K, 2) the
    student's): 'bc' the logged continuation; 'road' RoaD's recovery onto it where the plan left
    it. Returns (target, valid, recovering (B,) bool: the states whose recovery is executed)."""
    if config.method not in ('bc', 'road'):
        raise ValueError(f"logged_targets: method '{config.method}' has no logged target")
    target, valid = logged_continuation(bank, sim, scenes, steps, times, ego)
    recovering = np.zeros(len(scenes), bool)
    if config.method == 'road':
        target, recovering = recovery_targets(plan, target, times, config.road_threshold_m,
                                              config.road_blend_s)
    return target, valid, recovering


def episode_rollout(states: list[dict]) -> dict[str, torch.Tensor]:
    """One episode's visited states, each a dict of latent (L,), speed, accel, command, target
    (K, 2), valid (K,), in visiting order -> the buffer's rollout (invalid waypoints filled)."""
    if not states:
        raise ValueError('episode_rollout: an episode without a labelled state')
    target = np.array([np.asarray(q['target'], np.float64) for q in states])
    valid = np.array([np.asarray(q['valid'], bool) for q in states])
    frames = {'frames': torch.from_numpy(np.stack([q['frames'] for q in states]))} \
        if 'frames' in states[0] else {}
    return {
        **frames,
        'latent': torch.stack([torch.as_tensor(q['latent']) for q in states]).float(),
        'speed': torch.tensor(np.array([q['speed'] for q in states]), dtype=torch.float32),
        'accel': torch.tensor(np.array([q['accel'] for q in states]), dtype=torch.float32),
        'command': torch.tensor(np.array([q['command'] for q in states]), dtype=torch.int64),
        'target': torch.tensor(fill_invalid(target, valid), dtype=torch.float32),
        'valid': torch.tensor(valid, dtype=torch.bool)}


def collect(driver: CameraStudentDriver, labeller, bank: SceneBank, rows: np.ndarray,
            config: OptedConfig, sim_config: SimConfig = SimConfig()) -> tuple[list[dict], dict]:
    """Drive scenes `rows` of `bank` closed loop with the student, labelling every visited state.

    labeller: an `opted_teacher.lambda_labeller.Lambda` over the same bank (used by 'opted').
    OPTED's labels do not change what the student executes, so the states are labelled in one
    batch when the drive ends (Lambda's workers get whole parts of it; the labels do not depend
    on the batching beyond float32 rounding). RoaD's targets are executed: they are made at once.
    Returns one rollout dict per scene (tensors over its labelled steps) and collection stats.
    """
    times = driver.times
    sim = Simulator(bank, len(rows), sim_config)
    sim.reset(rows)
    driver.reset(len(rows))
    steps = int(bank.num_steps[rows].max())
    parts: list[list[dict]] = [[] for _ in rows]
    label_s = recovering = 0.0
    states = 0
    ended = np.zeros(len(rows), bool)        # label_window 'scored': past the window's last state
    cut = np.zeros(len(rows), bool)          # the state now is the window's last (kept)
    corridor_m = MetricsConfig().corridor_m
    visited: list[tuple] = []                # 'opted': (scenes, steps, ego) to label after
    unlabelled: list[dict] = []              # ... and their rollout entries, in that order
    started = time.perf_counter()
    for t in range(steps - 1):
        st = sim.state
        if config.method == 'bc':
            # Behaviour cloning sees the logged states only: the ego is put back on its log.
            t_log = np.minimum(st.t, bank.num_steps[st.scene] - 1)
            sim.set_ego_state(np.arange(len(rows)), st.scene, t_log,
                              sim.log_ego_state(st.scene, t_log), reset_episode=False)
            st = sim.state
        live = np.nonzero((st.t < bank.num_steps[st.scene] - 1) & ~ended)[0]
        ended |= cut
        step = driver.plan(sim)
        executed = step.plan
        if len(live):
            scenes, tsteps, ego = st.scene[live], st.t[live], st.ego[live]
            t0 = time.perf_counter()
            if config.method == 'opted':
                visited.append((scenes, tsteps, ego))
                target = valid = [None] * len(live)          # labelled after the drive
            else:
                target, valid, rec = logged_targets(config, bank, sim, scenes, tsteps, times,
                                                    ego, step.plan[live])
                if config.method == 'road':
                    recovering += float(rec.sum())
                    # RoaD executes the recovery: the car is steered back onto the log.
                    executed = step.plan.copy()
                    executed[live[rec]] = target[rec]
            label_s += time.perf_counter() - t0
            obs = step.obs
            for j, i in enumerate(live):
                parts[i].append({'latent': step.latent[i], 'speed': obs.speed[i],
                                 'accel': obs.accel[i], 'command': obs.command[i],
                                 'target': target[j], 'valid': valid[j],
                                 **({'frames': obs.frames[i]} if config.train_backbone else {})})
            if config.method == 'opted':
                unlabelled.extend(parts[i][-1] for i in live)
            states += len(live)
        if config.method == 'bc':
            actions = np.zeros((len(rows), 2))     # the next step puts the ego back on its log
        else:
            actions, _ = driver.control(sim, executed)
        sim.step(actions)
        if config.label_window == 'scored' and config.method != 'bc':
            cut = window_ends(sim.measurements, corridor_m)
    if visited:
        t0 = time.perf_counter()
        labels = labeller.label(*(np.concatenate(x) for x in zip(*visited)), times)
        for part, target, valid in zip(unlabelled, labels.waypoints, labels.valid):
            part['target'], part['valid'] = target, valid
        label_s += time.perf_counter() - t0
    rollouts = [episode_rollout(p) for p in parts if p]
    total = time.perf_counter() - started
    return rollouts, {'states': states, 'collect_s': total - label_s, 'label_s': label_s,
                      'recovering_fraction': recovering / max(states, 1)}


def window_ends(m, corridor_m: float) -> np.ndarray:
    """(N,) bool: the step these Measurements describe ends opted_sim.metrics' scoring window (a
    collision, off-road or a corridor exit)."""
    return (m.collision != 0) | m.offroad | (m.route_distance >= corridor_m)


def trained_parameters(model, config: OptedConfig) -> list:
    return list(model.parameters()) if config.train_backbone else model.decoder_parameters


def buffer_fields(config: OptedConfig) -> tuple[str, ...]:
    """What the buffer keeps per state: the frames too when the backbone trains."""
    return RolloutBuffer.FIELDS + (('frames',) if config.train_backbone else ())


def episode_schedule(num_scenes: int, epochs: int, seed: int) -> np.ndarray:
    """Scene order of a run: a seeded permutation of the scenes per epoch."""
    order = np.random.default_rng(seed).permutation
    return np.concatenate([order(num_scenes) for _ in range(epochs)])


def camera_batch_loss(model, config: OptedConfig):
    """The camera students' loss of a buffer minibatch: `decoder_loss` on the labels, weighted by
    alpha_k over the valid waypoints."""
    alpha = torch.as_tensor(horizon_weights(model.config.times, config.consumed_s,
                                            config.consumed_weight), dtype=torch.float32)

    def loss(b: dict) -> torch.Tensor:
        weights = alpha[None] * b['valid'].float()
        # With the backbone trained, the cached latents are stale: the frames are re-encoded.
        latent = model.encode(b['frames'].numpy()) if config.train_backbone else b['latent']
        return decoder_loss(model, config)(latent, b['speed'], b['accel'], b['command'],
                                           b['target'], weights)
    return loss


def buffer_loss(model, buffer: RolloutBuffer, config: OptedConfig) -> float:
    """The decoder's loss on every state of the buffer (deterministic for LTF)."""
    return rollouts_loss(model, buffer.rollouts, config)


@torch.no_grad()
def rollouts_loss(model, rollouts: list[dict], config: OptedConfig) -> float:
    """The decoder's loss on every state of these rollouts (deterministic for LTF)."""
    alpha = torch.as_tensor(horizon_weights(model.config.times, config.consumed_s,
                                            config.consumed_weight), dtype=torch.float32)
    cat = {f: torch.cat([r[f] for r in rollouts]) for f in buffer_fields(config)}
    if config.train_backbone:      # re-encoded in chunks: the frames as floats are 4x larger
        cat['latent'] = torch.cat([model.encode(chunk.numpy())
                                   for chunk in cat['frames'].split(256)])
    torch.manual_seed(0)
    return float(decoder_loss(model, config)(cat['latent'], cat['speed'], cat['accel'],
                                             cat['command'], cat['target'],
                                             alpha[None] * cat['valid'].float()))


def decoder_loss(model, config: OptedConfig):
    """The loss the decoder updates minimise (`OptedConfig.decoder_loss`)."""
    return model.plan_loss if config.decoder_loss == 'plan_l1' else model.loss


class OptedLearner:
    """The learning half of an OPTED run, one implementation for every loop: the camera students'
    in process (`OptedTrainer`, `opted finetune`) and through the graph (the trainer node), and
    the vectorized students' (`opted_action.VectorOptedLoop`). It holds the optimiser (AdamW),
    the FIFO buffer, the minibatch RNG and the update count, runs the update, says when one is
    due, and gives their checkpoint state. `loss(batch)` and `parameters` default to the camera
    students': `camera_batch_loss` on the planning decoder (every parameter with
    `train_backbone`)."""

    def __init__(self, model, config: OptedConfig, loss=None, parameters=None,
                 fields: tuple[str, ...] | None = None):
        self.model, self.config = model, config
        if parameters is None:
            # the decoder only (the backbone is frozen: its latents are cached), or every
            # parameter with `train_backbone`
            model.freeze_backbone(not config.train_backbone)
            parameters = trained_parameters(model, config)
        self.parameters = list(parameters)
        self.optimiser = torch.optim.AdamW(self.parameters, lr=config.lr, weight_decay=1e-4)
        self.loss = loss or camera_batch_loss(model, config)
        self.buffer = RolloutBuffer(config.buffer_rollouts, fields or buffer_fields(config))
        self.rng = np.random.default_rng(config.seed)
        self.iteration = 0

    def steps(self) -> list[float]:
        """`updates_per_iteration` minibatch steps on the buffer; the loss of each."""
        self.model.train()
        losses = []
        for _ in range(self.config.updates_per_iteration):
            loss = self.loss(self.buffer.sample(self.config.batch, self.rng))
            self.optimiser.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(self.parameters, 1.0)
            self.optimiser.step()
            losses.append(loss.item())
        self.model.eval()
        return losses

    def due(self, episodes: int, last: int | None = None) -> bool:
        """Whether an update follows the `episodes`-th training episode: after every
        `scenes_per_iteration` of them, and after the run's `last`."""
        return episodes % self.config.scenes_per_iteration == 0 or episodes == last

    def update(self) -> dict:
        """`updates_per_iteration` decoder steps on the buffer; the update's figures."""
        t0 = time.perf_counter()
        losses = self.steps()
        seconds = time.perf_counter() - t0
        self.iteration += 1
        return {'iteration': self.iteration, 'loss_first': losses[0], 'loss_last': losses[-1],
                'update_s': seconds, 'buffer_rollouts': len(self.buffer),
                'buffer_states': self.buffer.states}

    def state_dict(self) -> dict:
        """Tensors and RNG state (the update count is the caller's: its checkpoints keep it)."""
        return {'model': self.model.state_dict(), 'optimiser': self.optimiser.state_dict(),
                'buffer': self.buffer.state_dict(), 'rng': self.rng.bit_generator.state}

    def load_state_dict(self, state: dict):
        self.model.load_state_dict(state['model'])
        self.optimiser.load_state_dict(state['optimiser'])
        self.buffer.load_state_dict(state['buffer'])
        self.rng.bit_generator.state = state['rng']


class LearnerView:
    """What a loop shows of its OptedLearner (`self.learner`): the buffer and the update count."""

    @property
    def buffer(self) -> RolloutBuffer:
        return self.learner.buffer

    @property
    def iteration(self) -> int:
        """Updates so far (the version of the decoder weights the trainer node publishes)."""
        return self.learner.iteration

    @iteration.setter
    def iteration(self, value: int):
        self.learner.iteration = value


class EpisodeLoop(LearnerView):
    """A loop over the training scenes in the run's order (`episode_schedule`), iterations of
    `scenes_per_iteration` episodes (the in-process loops; the graph's order is the same)."""

    def start_schedule(self, num_scenes: int, config: OptedConfig):
        self.episodes = 0
        self.schedule = episode_schedule(num_scenes, config.epochs, config.seed)

    @property
    def total_iterations(self) -> int:
        return -(-len(self.schedule) // self.config.scenes_per_iteration)


class OptedTrainer(EpisodeLoop):
    """Iterations over the training scenes (shuffled per epoch, seeded); resumable."""

    def __init__(self, model, driver: CameraStudentDriver, labeller, bank: SceneBank,
                 config: OptedConfig, sim_config: SimConfig = SimConfig()):
        self.model, self.driver, self.labeller, self.bank = model, driver, labeller, bank
        self.config, self.sim_config = config, sim_config
        self.learner = OptedLearner(model, config)
        self.start_schedule(bank.num_scenes, config)

    def train_iteration(self) -> dict:
        k = self.config.scenes_per_iteration
        rows = self.schedule[self.iteration * k:(self.iteration + 1) * k]
        rollouts, stats = collect(self.driver, self.labeller, self.bank, rows, self.config,
                                  self.sim_config)
        for r in rollouts:
            self.buffer.add(r)
        done = self.learner.update()
        self.episodes += len(rows)
        return {'iteration': done['iteration'], 'episodes': self.episodes, **stats,
                'update_s': done['update_s'], 'loss_first': done['loss_first'],
                'loss_last': done['loss_last'], 'buffer_rollouts': done['buffer_rollouts'],
                'buffer_states': done['buffer_states']}

    def save(self, path: Path):
        write_atomic(path, lambda f: torch.save({
            **self.learner.state_dict(), 'iteration': self.iteration, 'episodes': self.episodes,
            'config': dataclasses.asdict(self.config)}, f))

    def restore(self, path: Path):
        state = torch.load(path, map_location='cpu', weights_only=True)
        if {**IMPLIED_CONFIG, **state['config']} != dataclasses.asdict(self.config):
            raise ValueError(f'{path}: the run was started with another OptedConfig')
        self.learner.load_state_dict(state)
        self.iteration, self.episodes = state['iteration'], state['episodes']
