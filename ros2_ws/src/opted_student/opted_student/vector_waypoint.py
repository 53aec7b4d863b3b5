"""The waypoint student of the vectorized study (paper Section IV-B, Table III): it reads the
simulator's vectorized observation, as the teacher does (no observability gap), and plans 8
waypoints at 0.5 s in `base_link`, which the MPC tracks.

- `VectorWaypointStudent`: the attention teacher's encoder (ego token cross-attending to agent and
  road-segment tokens, input normalisation inside; `opted_teacher.policy.AttentionTeacher.features`)
  and a linear head onto waypoint offsets from a constant-velocity prior (straight ahead at the
  observed speed), zero at initialisation.
- `VectorWaypointDriver`: plan -> `PlanTracker` (MPC) -> command, with the `act(sim)` interface
  every vectorized policy has, so `closed_loop.drive` scores it like the teacher.
- `pretrain_waypoint_student`: behaviour cloning on the logged human future of the pretrain domain
  (`scripts/opted pretrain-student --student waypoint`).
Checkpoints are self-contained (`torch.load(weights_only=True)`), format 'opted-vector-waypoint-1'.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import nn

from opted_common.checkpoint import load_payload, save_checkpoint
from opted_control.mpc import MPCConfig
from opted_control.plan_tracker import PlanTracker
from opted_sim.bank import BankConfig, SceneBank, pack_scenes
from opted_sim.closed_loop import drive, evaluate
from opted_sim.kernels import SPEED_SCALE
from opted_sim.simulator import SimConfig, Simulator
from opted_student.data import ade, constant_velocity, logged_continuation
from opted_student.models import weighted_l1
from opted_teacher.bc_init import fit_minibatches, logged_states
from opted_teacher.policy import AttentionTeacher, TeacherConfig
from opted_teacher.ppo import obs_to_torch

FORMAT = 'opted-vector-waypoint-1'
MAX_AGENTS, MAX_ROADS = 32, 64      # the teacher's observation size
EGO_SPEED = 2               # column of the observation's ego features: speed / SPEED_SCALE


def observed_speed(obs: dict) -> torch.Tensor:
    """(B,) ego speed, m/s, from the vectorized observation."""
    return obs['ego'][:, EGO_SPEED].float() * SPEED_SCALE


@dataclass(frozen=True)
class VectorWaypointConfig:
    width: int = field(default=64, metadata={'doc': 'token width of the attention encoder'})
    heads: int = field(default=4, metadata={'doc': 'attention heads'})
    waypoints: int = field(default=8, metadata={'doc': 'planned waypoints'})
    spacing_s: float = field(default=0.5, metadata={'doc': 's between waypoints'})
    offset_scale_m: float = field(default=5.0, metadata={
        'doc': 'm per unit of head output (offsets from the constant-velocity prior)'})

    def __post_init__(self):
        for name in ('width', 'heads', 'waypoints'):
            if getattr(self, name) < 1:
                raise ValueError(f'VectorWaypointConfig.{name} must be >= 1, got '
                                 f'{getattr(self, name)}')
        for name in ('spacing_s', 'offset_scale_m'):
            if not getattr(self, name) > 0:
                raise ValueError(f'VectorWaypointConfig.{name} must be positive, got '
                                 f'{getattr(self, name)}')

    @property
    def times(self) -> np.ndarray:
        return self.spacing_s * np.arange(1, self.waypoints + 1)


class VectorWaypointStudent(nn.Module):
    def __init__(self, config: VectorWaypointConfig = VectorWaypointConfig()):
        super().__init__()
        self.config = config
        # The encoder's own action and value heads are unused (a few hundred parameters).
        self.encoder = AttentionTeacher(TeacherConfig(width=config.width, heads=config.heads))
        self.head = nn.Linear(config.width, 2 * config.waypoints)
        nn.init.zeros_(self.head.weight)
        nn.init.zeros_(self.head.bias)
        self.register_buffer('times', torch.tensor(config.times, dtype=torch.float32))

    def update_normalisation(self, obs: dict):
        self.encoder.update_normalisation(obs)

    def forward(self, obs: dict) -> torch.Tensor:
        """(B, K, 2) waypoints in base_link, m."""
        b, k = len(obs['ego']), self.config.waypoints
        prior = torch.zeros(b, k, 2, dtype=torch.float32)
        prior[..., 0] = observed_speed(obs)[:, None] * self.times
        offsets = self.head(self.encoder.features(obs)).view(b, k, 2)
        return prior + self.config.offset_scale_m * offsets


def save_waypoint_student(path, model: VectorWaypointStudent, extra: dict | None = None):
    save_checkpoint(path, FORMAT, model, {
        'sim_config': {'max_agents': MAX_AGENTS, 'max_roads': MAX_ROADS}, **(extra or {})})


def load_waypoint_student(path) -> tuple[VectorWaypointStudent, dict]:
    payload = load_payload(path, FORMAT, 'vectorized waypoint student')
    model = VectorWaypointStudent(VectorWaypointConfig(**payload['config']))
    model.load_state_dict(payload['state_dict'])
    return model.eval(), payload


class VectorWaypointDriver:
    """Plans from the vectorized observation and tracks them with the MPC; `last` keeps the last
    step's observation and plan for OPTED's collection."""

    def __init__(self, model: VectorWaypointStudent, mpc_config: MPCConfig = MPCConfig()):
        self.model = model
        self.times = np.asarray(model.config.times, np.float64)
        self.tracker = PlanTracker(mpc_config)
        self.last: tuple[dict, np.ndarray] | None = None

    def reset(self, batch: int):
        self.tracker.reset(batch)

    @torch.inference_mode()
    def plan(self, sim: Simulator) -> np.ndarray:
        obs = obs_to_torch(sim.obs)
        self.model.eval()
        plans = self.model(obs).double().numpy()
        self.last = (obs, plans)
        return plans

    def act(self, sim: Simulator):
        actions = self.tracker.commands(sim, self.times, self.plan(sim))
        return actions, np.zeros_like(actions)


def score_waypoint_student(model, bank: SceneBank, sim_config: SimConfig,
                           metrics_config=None, mpc_config: MPCConfig = MPCConfig()) -> dict:
    """Closed-loop metrics of the student driving every scene of `bank` through the MPC, with the
    controller's fallbacks and refused plans counted."""
    from opted_sim.metrics import MetricsConfig
    driver = VectorWaypointDriver(model, mpc_config)
    out = evaluate(drive(bank, driver, sim_config), metrics_config or MetricsConfig())
    out['mpc_fallbacks'], out['plans_rejected'] = driver.tracker.fallbacks, driver.tracker.rejected
    return {k: float(v) for k, v in out.items() if isinstance(v, (int, float))}


def logged_waypoint_dataset(sim: Simulator, times: np.ndarray, stride: int = 2):
    """(obs dict of tensors, targets (M, K, 2)) at the logged states whose logged future reaches
    the last waypoint: the human's rear-axle positions `times` later, in base_link at the state."""
    obs_parts, target_parts = [], []
    for obs, scenes, steps in logged_states(sim, stride):
        target, valid = logged_continuation(sim.bank, sim, scenes, steps, times,
                                            sim.log_ego_state(scenes, steps))
        keep = torch.from_numpy(np.nonzero(valid.all(axis=1))[0])
        obs_parts.append({k: v[keep] for k, v in obs.items()})
        target_parts.append(torch.from_numpy(target[keep.numpy()]).float())
    obs = {k: torch.cat([o[k] for o in obs_parts]) for k in obs_parts[0]}
    return obs, torch.cat(target_parts)


def _waypoint_l1(model, obs: dict, targets: torch.Tensor) -> torch.Tensor:
    return weighted_l1(model(obs), targets)


def behaviour_clone(model: VectorWaypointStudent, obs: dict, targets: torch.Tensor, epochs: int,
                    batch: int = 512, lr: float = 1e-3, seed: int = 0) -> list[float]:
    """L1 over waypoints (Eq. 3 with uniform weights), m; returns the loss per epoch."""
    return fit_minibatches(model, obs, targets, _waypoint_l1, epochs, batch, lr, seed)


def open_loop_ade(model: VectorWaypointStudent, obs: dict, targets: torch.Tensor,
                  horizon_s: float = 3.0) -> float:
    with torch.no_grad():
        pred = torch.cat([model({k: v[i:i + 2048] for k, v in obs.items()})
                          for i in range(0, len(targets), 2048)])
    return ade(pred.numpy(), targets.numpy(), model.config.times, horizon_s)


def pretrain_waypoint_student(args) -> int:
    """`pretrain-student --student waypoint`: BC on the pretrain domain's logs, then held-out
    open-loop ADE@3 s and closed-loop metrics on the pretrain and target domains."""
    from opted_sim.scenes.sources import load_scene_set
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    started = time.perf_counter()
    sim_config = SimConfig(max_agents=MAX_AGENTS, max_roads=MAX_ROADS)
    cells = BankConfig(cell_segments=MAX_ROADS)
    model = VectorWaypointStudent(VectorWaypointConfig(width=args.width))
    times = model.config.times
    bank = pack_scenes(load_scene_set(args.scenes, progress=True), cells)
    obs, targets = logged_waypoint_dataset(Simulator(bank, 256, sim_config), times, stride=2)
    losses = behaviour_clone(model, obs, targets, args.epochs, lr=args.lr, seed=args.seed)
    print(f'behaviour cloning on {len(targets):,} logged states: L1 (m) per epoch '
          + ', '.join(f'{x:.3f}' for x in losses))
    del obs, targets
    model.eval()
    results = {}
    for name, spec in (('pretrain', args.eval_scenes), ('target', args.target_scenes)):
        eval_bank = pack_scenes(load_scene_set(spec), cells)
        results[name] = score_waypoint_student(model, eval_bank, sim_config)
        eobs, etargets = logged_waypoint_dataset(Simulator(eval_bank, 256, sim_config), times)
        results[name]['ade_3s_m'] = open_loop_ade(model, eobs, etargets)
        results[name]['ade_3s_constant_velocity_m'] = ade(
            constant_velocity(observed_speed(eobs).numpy(), times), etargets.numpy(), times)
        r = results[name]
        print(f"{name} ({spec}): score {r['scene_score']:.3f}, km/infr "
              f"{r['km_per_infraction']:.2f}, ADE@3 s {r['ade_3s_m']:.2f} m (constant velocity "
              f"{r['ade_3s_constant_velocity_m']:.2f} m)")
    run = args.run_dir
    run.mkdir(parents=True, exist_ok=True)
    save_waypoint_student(run / 'student.pt', model, {
        'role': 'waypoint-student', 'trained_on': args.scenes, 'bc_epochs': args.epochs,
        'bc_losses': losses, 'eval': results})
    print(f'{time.perf_counter() - started:.0f} s; student: {run / "student.pt"}')
    return 0
