"""Privileged teacher policies over the simulator's vectorized observation.

- `AttentionTeacher` (the paper's, Sec. III-B): ego, agent and road-segment tokens; the ego token
  cross-attends separately to the agent tokens and to the map tokens (masked, with a learned
  always-valid null token so empty scenes are well defined); no recurrence; a diagonal Gaussian
  head over normalised (acceleration, steering) with a learned state-independent log-std; a value
  head. Input normalisation (running mean/std of every feature) lives inside the module.
- `PufferBaseline` (the PufferDrive network): per-block Linear-LayerNorm-Linear encoders, max-pool
  over partners and roads, an LSTM cell of 256 carried across steps.

Actions are normalised: physical = normalised * ACTION_SCALE (the simulator clips to the vehicle
bounds). Observation tensors are the simulator's arrays: ego (B, 9), agents (B, M, 7),
agent_mask (B, M), roads (B, R, 7), road_type (B, R), road_mask (B, R).
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

ACTION_SCALE = (4.0, 0.25)     # m/s^2, rad per unit of normalised action
NUM_ROAD_TYPES = 8
EGO_FEATURES, AGENT_FEATURES, ROAD_FEATURES = 9, 7, 7


@dataclass(frozen=True)
class TeacherConfig:
    kind: str = field(default='attention', metadata={'doc': "'attention' or 'puffer' (baseline)"})
    width: int = field(default=64, metadata={'doc': 'token embedding width'})
    heads: int = field(default=4, metadata={'doc': 'attention heads'})
    hidden: int = field(default=256, metadata={'doc': 'LSTM size of the PufferDrive baseline'})
    init_log_std: float = field(default=-0.5, metadata={'doc': 'initial log-std (normalised units)'})


class RunningNorm(nn.Module):
    """Per-feature running mean/std (Chan et al. parallel update), applied as (x - mean) / std."""

    def __init__(self, features: int):
        super().__init__()
        self.register_buffer('mean', torch.zeros(features))
        self.register_buffer('var', torch.ones(features))
        self.register_buffer('count', torch.tensor(1e-4))

    @torch.no_grad()
    def update(self, x: torch.Tensor, mask: torch.Tensor | None = None):
        x = x.reshape(-1, x.shape[-1]).double()
        if mask is not None:
            x = x[mask.reshape(-1)]
        if len(x) == 0:
            return
        batch_mean, batch_var, n = x.mean(0), x.var(0, unbiased=False), len(x)
        total = self.count + n
        delta = batch_mean - self.mean
        self.mean += (delta * n / total).float()
        self.var = ((self.var * self.count + batch_var * n + delta ** 2 * self.count * n / total)
                    / total).float()
        self.count = total.float()

    def forward(self, x):
        return (x - self.mean) / torch.sqrt(self.var + 1e-6)


def token_mlp(inputs: int, width: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(inputs, width), nn.LayerNorm(width), nn.GELU(),
                         nn.Linear(width, width))


class CrossAttention(nn.Module):
    """One query (the ego) over masked key tokens, plus a learned null token."""

    def __init__(self, width: int, heads: int):
        super().__init__()
        self.heads = heads
        self.q = nn.Linear(width, width)
        self.kv = nn.Linear(width, 2 * width)
        self.out = nn.Linear(width, width)
        self.null = nn.Parameter(torch.zeros(1, 1, width))

    def forward(self, query, tokens, mask):
        b, n, w = tokens.shape
        tokens = torch.cat([self.null.expand(b, 1, w), tokens], 1)
        mask = torch.cat([torch.ones(b, 1, dtype=torch.bool, device=mask.device), mask], 1)
        h, d = self.heads, w // self.heads
        q = self.q(query).view(b, 1, h, d).transpose(1, 2)
        k, v = self.kv(tokens).view(b, n + 1, 2, h, d).permute(2, 0, 3, 1, 4)
        # Boolean mask with True = attend; the fast SDPA path (nn.MultiheadAttention's
        # key_padding_mask is ~60x slower on CPU, see shared/docs/ENVIRONMENT.md).
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask[:, None, None, :])
        return self.out(out.transpose(1, 2).reshape(b, w))


def _road_inputs(obs, norm):
    one_hot = F.one_hot(obs['road_type'].long().clamp(0, NUM_ROAD_TYPES - 1), NUM_ROAD_TYPES)
    return torch.cat([norm(obs['roads']), one_hot.to(obs['roads'].dtype)], -1)


class AttentionTeacher(nn.Module):
    def __init__(self, config: TeacherConfig = TeacherConfig()):
        super().__init__()
        w = config.width
        self.config = config
        self.ego_norm = RunningNorm(EGO_FEATURES)
        self.agent_norm = RunningNorm(AGENT_FEATURES)
        self.road_norm = RunningNorm(ROAD_FEATURES)
        self.ego_enc = token_mlp(EGO_FEATURES, w)
        self.agent_enc = token_mlp(AGENT_FEATURES, w)
        self.road_enc = token_mlp(ROAD_FEATURES + NUM_ROAD_TYPES, w)
        self.to_agents = CrossAttention(w, config.heads)
        self.to_roads = CrossAttention(w, config.heads)
        self.trunk = nn.Sequential(nn.Linear(3 * w, 2 * w), nn.GELU(), nn.Linear(2 * w, w),
                                   nn.GELU())
        self.mean = nn.Linear(w, 2)
        self.value = nn.Linear(w, 1)
        self.log_std = nn.Parameter(torch.full((2,), config.init_log_std))
        nn.init.zeros_(self.mean.weight)
        nn.init.zeros_(self.mean.bias)

    def update_normalisation(self, obs):
        self.ego_norm.update(obs['ego'])
        self.agent_norm.update(obs['agents'], obs['agent_mask'])
        self.road_norm.update(obs['roads'], obs['road_mask'])

    def features(self, obs):
        ego = self.ego_enc(self.ego_norm(obs['ego']))
        agents = self.agent_enc(self.agent_norm(obs['agents']))
        roads = self.road_enc(_road_inputs(obs, self.road_norm))
        a = self.to_agents(ego, agents, obs['agent_mask'].bool())
        r = self.to_roads(ego, roads, obs['road_mask'].bool())
        return self.trunk(torch.cat([ego, a, r], -1))

    def forward(self, obs, state=None):
        """-> (mean (B, 2), log_std (2,), value (B,), state); state is unused (no recurrence)."""
        h = self.features(obs)
        return self.mean(h), self.log_std, self.value(h).squeeze(-1), state

    def initial_state(self, batch: int):
        return None


class PufferBaseline(nn.Module):
    """PufferDrive's network: block encoders, max-pooling, an LSTM cell of `hidden` units."""

    def __init__(self, config: TeacherConfig = TeacherConfig(kind='puffer')):
        super().__init__()
        w, hdim = config.width, config.hidden
        self.config = config
        self.ego_norm = RunningNorm(EGO_FEATURES)
        self.agent_norm = RunningNorm(AGENT_FEATURES)
        self.road_norm = RunningNorm(ROAD_FEATURES)
        block = lambda n: nn.Sequential(nn.Linear(n, w), nn.LayerNorm(w), nn.Linear(w, w))  # noqa
        self.ego_enc = block(EGO_FEATURES)
        self.agent_enc = block(AGENT_FEATURES)
        self.road_enc = block(ROAD_FEATURES + NUM_ROAD_TYPES)
        self.project = nn.Sequential(nn.GELU(), nn.Linear(3 * w, hdim), nn.GELU())
        self.lstm = nn.LSTMCell(hdim, hdim)
        self.mean = nn.Linear(hdim, 2)
        self.value = nn.Linear(hdim, 1)
        self.log_std = nn.Parameter(torch.full((2,), config.init_log_std))
        nn.init.zeros_(self.mean.weight)
        nn.init.zeros_(self.mean.bias)

    update_normalisation = AttentionTeacher.update_normalisation

    def initial_state(self, batch: int):
        z = torch.zeros(batch, self.config.hidden)
        return (z, z.clone())

    def forward(self, obs, state):
        ego = self.ego_enc(self.ego_norm(obs['ego']))
        agents = self.agent_enc(self.agent_norm(obs['agents']))
        agents = agents.masked_fill(~obs['agent_mask'].bool()[..., None], -1e9).amax(1)
        agents = torch.where(obs['agent_mask'].bool().any(1, keepdim=True), agents, 0.0)
        roads = self.road_enc(_road_inputs(obs, self.road_norm))
        roads = roads.masked_fill(~obs['road_mask'].bool()[..., None], -1e9).amax(1)
        roads = torch.where(obs['road_mask'].bool().any(1, keepdim=True), roads, 0.0)
        x = self.project(torch.cat([ego, agents, roads], -1))
        h, c = self.lstm(x, state)
        return self.mean(h), self.log_std, self.value(h).squeeze(-1), (h, c)


def build_teacher(config: TeacherConfig) -> nn.Module:
    if config.kind == 'attention':
        return AttentionTeacher(config)
    if config.kind == 'puffer':
        return PufferBaseline(config)
    raise ValueError(f"TeacherConfig.kind must be 'attention' or 'puffer', got '{config.kind}'")


def gaussian_log_prob(mean, log_std, actions):
    std = log_std.exp()
    return (-0.5 * ((actions - mean) / std) ** 2 - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)


def gaussian_entropy(log_std, batch: int):
    return (log_std + 0.5 * math.log(2 * math.pi * math.e)).sum().expand(batch)


def to_physical(actions: torch.Tensor) -> torch.Tensor:
    return actions * torch.tensor(ACTION_SCALE, dtype=actions.dtype, device=actions.device)


def save_teacher(path, model: nn.Module, extra: dict | None = None):
    """Self-contained checkpoint (config + tensors), written atomically."""
    from opted_sim.atomic import write_atomic
    payload = {'format': 'opted-teacher-1', 'config': dataclasses.asdict(model.config),
               'state_dict': model.state_dict(), **(extra or {})}
    write_atomic(path, lambda stream: torch.save(payload, stream))


def load_teacher(path) -> tuple[nn.Module, dict]:
    import pickle
    try:
        payload = torch.load(path, map_location='cpu', weights_only=True)
    except (OSError, RuntimeError, EOFError, pickle.UnpicklingError) as exc:
        raise ValueError(f'{path}: not a readable teacher checkpoint: {exc}') from exc
    if not isinstance(payload, dict) or payload.get('format') != 'opted-teacher-1':
        raise ValueError(f"{path}: not an OPTED teacher checkpoint (field 'format')")
    model = build_teacher(TeacherConfig(**payload['config']))
    model.load_state_dict(payload['state_dict'])
    model.eval()
    return model, payload
