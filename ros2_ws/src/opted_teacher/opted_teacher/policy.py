"""Privileged teacher policies over the simulator's vectorized observation.

- `AttentionTeacher` (the paper's, Sec. III-B): ego, agent and road-segment tokens; the ego token
  cross-attends separately to the agent tokens and to the map tokens (masked, with a learned
  always-valid null token so empty scenes are well defined); no recurrence; a diagonal Gaussian
  head over normalised (acceleration, steering) with a learned state-independent log-std; a value
  head. Input normalisation (running mean/std of every feature) lives inside the module. On a
  thread with one torch thread its forward runs the token MLPs and attentions in numba kernels
  (`fused.TokenPool`), elsewhere in torch with each token MLP's last Linear folded into the
  attention (`CrossAttention.folded`); `forward(..., path='reference')` is the literal form. One
  function (`AttentionTeacher.features`).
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

from opted_teacher.fused import TokenPool, masked_moments

ACTION_SCALE = (4.0, 0.25)     # m/s^2, rad per unit of normalised action
# Road-token types: 0 (padding), RoadType 1..7, and 8 for a route token (kernels.ROUTE_TOKEN_TYPE).
# Checkpoints from before route tokens have 8; `load_teacher` gives them a zero column for it.
NUM_ROAD_TYPES = 9
EGO_FEATURES, AGENT_FEATURES, ROAD_FEATURES = 9, 7, 7
PATHS = ('auto', 'fused', 'folded', 'reference')     # AttentionTeacher.features


@dataclass(frozen=True)
class TeacherConfig:
    kind: str = field(default='attention', metadata={'doc': "'attention' or 'puffer' (baseline)"})
    width: int = field(default=64, metadata={'doc': 'token embedding width'})
    heads: int = field(default=4, metadata={'doc': 'attention heads'})
    hidden: int = field(default=256, metadata={'doc': 'LSTM size of the PufferDrive baseline'})
    init_log_std: float = field(default=-0.5, metadata={'doc': 'initial log-std (normalised units)'})
    members: int = field(default=1, metadata={
        'doc': 'attention teachers acting as one (`TeacherEnsemble`, assembled from trained ones '
               'by `scripts/opted ensemble-teacher`; PPO trains one)'})


class RunningNorm(nn.Module):
    """Per-feature running mean/std (Chan et al. parallel update), applied as (x - mean) / std."""

    def __init__(self, features: int):
        super().__init__()
        self.register_buffer('mean', torch.zeros(features))
        self.register_buffer('var', torch.ones(features))
        self.register_buffer('count', torch.tensor(1e-4))

    @torch.no_grad()
    def update(self, x: torch.Tensor, mask: torch.Tensor | None = None):
        n, batch_mean, batch_var = masked_moments(x.cpu(), None if mask is None else mask.cpu())
        if n == 0:
            return
        batch_mean, batch_var = batch_mean.to(self.mean.device), batch_var.to(self.mean.device)
        total = self.count + n
        delta = batch_mean - self.mean
        self.mean += (delta * n / total).float()
        self.var = ((self.var * self.count + batch_var * n + delta ** 2 * self.count * n / total)
                    / total).float()
        self.count = total.float()

    def std(self, dtype: torch.dtype | None = None) -> torch.Tensor:
        var = self.var if dtype is None else self.var.to(dtype)
        return torch.sqrt(var + 1e-6)

    def fold(self, weight: torch.Tensor, bias: torch.Tensor):
        """(W', b') with W' x + b' = W forward(x) + b, for a Linear whose first f = len(mean)
        input columns read the normalised features (the others pass unchanged); computed in
        weight's dtype, differentiable in W and b."""
        f = self.mean.shape[0]
        scaled = weight[:, :f] / self.std(weight.dtype)
        return torch.cat([scaled, weight[:, f:]], 1), bias - scaled @ self.mean.to(weight.dtype)

    def forward(self, x):
        return (x - self.mean) / self.std()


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

    def folded(self, query, hidden, mask, last: nn.Linear):
        """forward(query, last(hidden), mask), the same function (equal up to float32 rounding)
        without the tokens: the tokens' last Linear and the key and value projections are linear
        and there is one query, so they fold into per-query vectors. The score of token t_j =
        W2 u_j + b2 in head h is <q_h, Wk_h t_j + bk_h> / sqrt(d) = <g_h, u_j> + c_h with
        g_h = W2^T Wk_h^T q_h / sqrt(d), and the head's output is Wv_h m_h + bv_h with
        m_h = sum_j p_hj t_j = W2 (sum_j p_hj u_j) + (1 - p_h0) b2 + p_h0 null (p_h0: the null
        token's probability). Per token that is two dot products of w per head instead of the
        w x w and w x 2w products (forward and backward about 2.5x faster in PPO's update).
        hidden: (B, n, w), the token MLP's features before `last`."""
        pooled, p_null = _PooledAttention.apply(hidden, *self._scores(query, last), mask)
        return self._mix(pooled, p_null, last)

    def fused(self, query, x, norm: RunningNorm, types, mask, encoder: nn.Sequential):
        """folded(query, hidden, mask, encoder[-1]) with hidden = encoder[:-1](x') computed inside
        one numba kernel pair (`fused.TokenPool`, the same function up to float32 rounding). x:
        the raw token inputs (B, n, f), whose normalisation `norm` is folded into encoder[0]
        here (W1 (x - m) / s = (W1 / s) x - (W1 / s) m: autograd takes the gradient through the
        fold; the kernels read x as it is, skipping its zeros, the traffic-light flags mostly);
        types: (B, n) road types whose one-hot completes the inputs of encoder[0], or None."""
        first, layer_norm, last = encoder[0], encoder[1], encoder[-1]
        w1, b1 = norm.fold(first.weight, first.bias)
        pooled, p_null = TokenPool.apply(x, types, mask, w1, b1, layer_norm.weight,
                                         layer_norm.bias, layer_norm.eps,
                                         *self._scores(query, last))
        return self._mix(pooled, p_null, last)

    def _scores(self, query, last: nn.Linear):
        """Per head: the score vector g_h over hidden features (B, h, w), the valid tokens'
        offset (B, h) and the null token's score (B, h) (`folded`). The key projection is
        multiplied into the last Linear once per call ((h, d, w) products of the weights), so a
        row costs h d w multiply-adds instead of h d w + h w w."""
        w, h = last.weight.shape[0], self.heads
        d = w // h
        wk, bk = self.kv.weight[:w].view(h, d, w), self.kv.bias[:w].view(h, d)
        q = self.q(query).view(-1, h, d) * (1.0 / math.sqrt(d))
        shift = (q * bk).sum(-1)                            # (B, h), every token's bk term
        g = torch.einsum('bhd,hdi->bhi', q, wk @ last.weight)
        return g, shift + (q * (wk @ last.bias)).sum(-1), \
            shift + (q * (wk @ self.null.reshape(w))).sum(-1)

    def _mix(self, pooled, p_null, last: nn.Linear):
        """The attention's output from the pooled hidden features (B, h, w) and the null token's
        weights (B, h) (`folded`): head h's value is Wv_h (W2 pooled_h + (1 - p_h0) b2 + p_h0
        null) + bv_h, with Wv_h W2 multiplied once per call (as in `_scores`)."""
        b, h, w = pooled.shape
        d = w // h
        wv, bv = self.kv.weight[w:].view(h, d, w), self.kv.bias[w:]
        p_null = p_null[..., None]                          # (B, h, 1)
        out = torch.einsum('bhi,hdi->bhd', pooled, wv @ last.weight) \
            + (1 - p_null) * (wv @ last.bias) + p_null * (wv @ self.null.reshape(w))
        return self.out(out.reshape(b, w) + bv)


class _PooledAttention(torch.autograd.Function):
    """Softmax attention of one query per head over hidden features u (B, n, w), scores
    <g_h, u_j> + c_h (g: (B, h, w), c: (B, h)) for the unmasked tokens and s_h (B, h) for an
    always-valid null token -> (sum_j p_hj u_j (B, h, w), the null token's p_h0 (B, h)). Its
    backward is autograd's, written out so that the gradient of u is one batched product."""

    @staticmethod
    def forward(ctx, hidden, g, shift, null_score, mask):
        scores = torch.bmm(hidden, g.transpose(1, 2)).transpose(1, 2) + shift[..., None]
        scores = scores.masked_fill_(~mask[:, None, :], -math.inf)
        p = torch.softmax(torch.cat([null_score[..., None], scores], -1), -1)   # (B, h, 1 + n)
        ctx.save_for_backward(hidden, g, p)
        return torch.bmm(p[:, :, 1:], hidden), p[:, :, 0]

    @staticmethod
    def backward(ctx, d_pooled, d_null):
        hidden, g, p = ctx.saved_tensors
        d_p = torch.cat([d_null[..., None], torch.bmm(d_pooled, hidden.transpose(1, 2))], -1)
        d_scores = p * (d_p - (p * d_p).sum(-1, keepdim=True))          # softmax backward
        d_real = d_scores[:, :, 1:]                                       # 0 where masked
        d_hidden = torch.bmm(torch.cat([p[:, :, 1:], d_real], 1).transpose(1, 2),
                             torch.cat([d_pooled, g], 1))
        return d_hidden, torch.bmm(d_real, hidden), d_real.sum(-1), d_scores[:, :, 0], None


def _road_inputs(obs, norm):
    one_hot = F.one_hot(obs['road_type'].long().clamp(0, NUM_ROAD_TYPES - 1), NUM_ROAD_TYPES)
    return torch.cat([norm(obs['roads']), one_hot.to(obs['roads'].dtype)], -1)


def _hidden(encoder: nn.Sequential, x):
    """A token MLP's features before its last Linear."""
    for layer in encoder[:-1]:
        x = layer(x)
    return x


def with_route_type_column(saved: torch.Tensor, current: torch.Tensor) -> torch.Tensor:
    """`saved`, a road encoder's first-layer tensor (weight, or an optimiser moment of it) from
    before the route-token type, with a zero input column for that type where `current` has one
    column more; otherwise `saved` as it is."""
    if (saved.dim() == 2 and current.dim() == 2 and saved.shape[0] == current.shape[0]
            and saved.shape[1] == current.shape[1] - 1):
        return torch.cat([saved, saved.new_zeros(saved.shape[0], 1)], 1)
    return saved


class _RoadTypesUpgrade:
    """A network whose `road_enc` takes the road-token types one-hot: a state dict saved when
    there were 8 types (before the route token) loads with a zero input column for the ninth, so
    the network is the same function on observations without route tokens. Every loader gets it
    (teachers, the vectorized waypoint student's encoder, PPO resumes)."""

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        for name, param in self.road_enc.named_parameters():
            key = f'{prefix}road_enc.{name}'
            if key in state_dict:
                state_dict[key] = with_route_type_column(state_dict[key], param)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)


class AttentionTeacher(_RoadTypesUpgrade, nn.Module):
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

    def features(self, obs, path: str = 'auto'):
        """The trunk's output (B, w). path: 'fused', the token MLPs and cross-attentions in numba
        kernels on the calling thread (`CrossAttention.fused`; float32 CPU tensors, otherwise
        'folded'); 'folded', the cross-attentions over the token MLPs' hidden features in torch
        (`CrossAttention.folded`); 'reference', over the tokens themselves
        (`CrossAttention.forward`); 'auto', 'fused' where the calling thread has one torch thread
        (PPO's workers), else 'folded' (`fused` module docstring). One function, equal up to
        float32 rounding, gradients included."""
        if path not in PATHS:
            raise ValueError(f"path must be one of {PATHS}, got '{path}'")
        ego = self.ego_enc(self.ego_norm(obs['ego']))
        agent_mask, road_mask = obs['agent_mask'].bool(), obs['road_mask'].bool()
        if path == 'auto':
            path = 'fused' if torch.get_num_threads() == 1 else 'folded'
        if path == 'fused' and (ego.dtype != torch.float32 or ego.device.type != 'cpu'):
            path = 'folded'
        if path == 'fused':
            types = obs['road_type'].long().clamp(0, NUM_ROAD_TYPES - 1)
            a = self.to_agents.fused(ego, obs['agents'], self.agent_norm, None, agent_mask,
                                     self.agent_enc)
            r = self.to_roads.fused(ego, obs['roads'], self.road_norm, types, road_mask,
                                    self.road_enc)
            return self.trunk(torch.cat([ego, a, r], -1))
        agents = _hidden(self.agent_enc, self.agent_norm(obs['agents']))
        roads = _hidden(self.road_enc, _road_inputs(obs, self.road_norm))
        if path == 'folded':
            a = self.to_agents.folded(ego, agents, agent_mask, self.agent_enc[-1])
            r = self.to_roads.folded(ego, roads, road_mask, self.road_enc[-1])
        else:
            a = self.to_agents(ego, self.agent_enc[-1](agents), agent_mask)
            r = self.to_roads(ego, self.road_enc[-1](roads), road_mask)
        return self.trunk(torch.cat([ego, a, r], -1))

    def forward(self, obs, state=None, path: str = 'auto'):
        """-> (mean (B, 2), log_std (2,), value (B,), state); state is unused (no recurrence).
        path: see `features`."""
        h = self.features(obs, path)
        return self.mean(h), self.log_std, self.value(h).squeeze(-1), state

    def initial_state(self, batch: int):
        return None


class PufferBaseline(_RoadTypesUpgrade, nn.Module):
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
        z = torch.zeros(batch, self.config.hidden, device=self.log_std.device)
        return (z, z.clone())

    def forward(self, obs, state):
        h, c = self.lstm(self._features(obs), state)
        return self.mean(h), self.log_std, self.value(h).squeeze(-1), (h, c)

    def unroll(self, obs, state, resets):
        """Run L steps of k sequences, back-propagating through the LSTM state (PufferDrive's
        sequence PPO). obs: tensors (k, L, ...); state: each sequence's state before its first
        step; resets: (k, L) bool, the state restarts from zero before that step (an episode
        ended at the step before). Returns mean (k, L, 2), log_std, value (k, L), last state."""
        k, steps = resets.shape
        x = self._features({name: v.reshape(k * steps, *v.shape[2:]) for name, v in obs.items()})
        x = x.reshape(k, steps, -1)
        keep = (~resets).to(x.dtype)[..., None]
        h, c = state
        out = []
        for j in range(steps):
            h, c = self.lstm(x[:, j], (h * keep[:, j], c * keep[:, j]))
            out.append(h)
        hs = torch.stack(out, 1)
        return self.mean(hs), self.log_std, self.value(hs).squeeze(-1), (h, c)

    def _features(self, obs):
        ego = self.ego_enc(self.ego_norm(obs['ego']))
        agents = self.agent_enc(self.agent_norm(obs['agents']))
        agents = agents.masked_fill(~obs['agent_mask'].bool()[..., None], -1e9).amax(1)
        agents = torch.where(obs['agent_mask'].bool().any(1, keepdim=True), agents, 0.0)
        roads = self.road_enc(_road_inputs(obs, self.road_norm))
        roads = roads.masked_fill(~obs['road_mask'].bool()[..., None], -1e9).amax(1)
        roads = torch.where(obs['road_mask'].bool().any(1, keepdim=True), roads, 0.0)
        return self.project(torch.cat([ego, agents, roads], -1))


class TeacherEnsemble(nn.Module):
    """Attention teachers that act as one: its mean action, log-std and value are the averages of
    its members' (each member sees the same observation through its own normalisation). Still
    Markov: no state between steps. Built from trained teachers (`ensemble_of`), not trained."""

    def __init__(self, config: TeacherConfig):
        super().__init__()
        if config.kind != 'attention' or config.members < 2:
            raise ValueError(f'TeacherEnsemble: needs kind attention and members >= 2, got '
                             f"'{config.kind}' x {config.members}")
        self.config = config
        one = dataclasses.replace(config, members=1)
        self.members = nn.ModuleList(AttentionTeacher(one) for _ in range(config.members))

    def initial_state(self, batch: int):
        return None

    def forward(self, obs, state=None, path: str = 'auto'):
        outs = [member(obs, None, path) for member in self.members]
        mean, log_std, value = (torch.stack(x).mean(0) for x in list(zip(*outs))[:3])
        return mean, log_std, value, None


def ensemble_of(teachers: list[nn.Module], names: list[str] | None = None) -> TeacherEnsemble:
    """A TeacherEnsemble holding copies of trained AttentionTeachers of one network config;
    `names` (e.g. their files) name the one refused."""
    names = names or [f'teacher {k}' for k in range(len(teachers))]
    if len(teachers) < 2:
        raise ValueError(f'ensemble_of: needs two or more attention teachers, got {len(teachers)}')
    for name, teacher in zip(names, teachers):
        if type(teacher) is not AttentionTeacher:
            raise ValueError(f'{name}: a {type(teacher).__name__}, not an attention teacher')
        if teacher.config != teachers[0].config:
            raise ValueError(f'{name}: network config {teacher.config} differs from '
                             f"{names[0]}'s {teachers[0].config}")
    ensemble = TeacherEnsemble(dataclasses.replace(teachers[0].config, members=len(teachers)))
    for member, teacher in zip(ensemble.members, teachers):
        member.load_state_dict(teacher.state_dict())
    return ensemble.eval()


def build_teacher(config: TeacherConfig) -> nn.Module:
    if config.members != 1:
        return TeacherEnsemble(config)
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
    from opted_common.checkpoint import save_checkpoint
    save_checkpoint(path, 'opted-teacher-1', model, extra)


def load_teacher(path) -> tuple[nn.Module, dict]:
    from opted_common.checkpoint import load_payload
    payload = load_payload(path, 'opted-teacher-1', 'teacher')
    model = build_teacher(TeacherConfig(**payload['config']))
    model.load_state_dict(payload['state_dict'])
    model.eval()
    return model, payload
