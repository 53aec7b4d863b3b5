"""Fast inference of a trained `AttentionTeacher`: its mean actions (and values) from the
simulator's observation, equal to the module's forward up to float32 rounding at under a third of
the cost (Lambda runs it 40 times per label, PPO's rollout once per step; `scripts/opted bench
teacher` times both).

The cost of the module is in its agent and road tokens (32 + 64 per state): a token MLP (Linear,
LayerNorm, GELU, Linear) and a single-query cross-attention over them. Rearranged, exactly:

- The first Linear over the normalised inputs and the road type's one-hot is z = A_z x' with
  x' = (x, one-hot) or (x, 1), 15 or 8 inputs. LayerNorm centres z over its w features (A: A_z
  with each column's mean over the features removed) and divides by s = sqrt(|A x'|^2 / w + eps)
  = sqrt(|R x'|^2 / w + eps) with A = QR, so LN(z) = gain * (A x') / s + bias, computed per token
  from its few inputs (valid tokens only: the others are masked out of the attention).
- The token MLP ends in a Linear and the attention's key, value and output projections are
  linear, so with one query they fold into per-query vectors: the score of token j in head h is
  <u_j, g_h(q)> + c_h(q) over the hidden features u_j = GELU(LN(z_j)) (the key bias adds the same
  to every token and cancels; the learned null token has its own score), and the output is
  M @ (sum_j p_hj u_j) plus bias terms weighted by the null token's probability. Per token that is
  2 x heads x w multiply-adds instead of the w x w and w x 2w products.

`_attend`, one numba kernel, runs that whole token path a state at a time: its token features
(n x w) stay in the core's L1 cache instead of passing through memory as (B, n, w) tensors
between torch operations, which bounded the speed of the step before. Its GELU uses a rational
erf (no exp, so it vectorises) within 4.3e-7 of erf; the ego encoder and the trunk keep torch's.
"""
from __future__ import annotations

import math

import numba
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from opted_teacher.fused import _gelu, _softmax_with_null
from opted_teacher.policy import (
    AGENT_FEATURES, ROAD_FEATURES, AttentionTeacher, CrossAttention, RunningNorm,
)


@numba.njit(cache=True, nogil=True, fastmath={'reassoc', 'contract', 'arcp'}, error_model='numpy')
def _attend(x, types, mask, root, first, bias, eps, categories, g, pooled, p_null):
    """The whole token path of one token set, a state at a time in the CPU's caches: for every
    valid token u = GELU(LayerNorm(first Linear)) (module docstring), its score in each head
    <u, g_h> + g_h[w], the softmax with the null token's score g_h[w + 1], and the pooled hidden
    features sum_j p_hj u_j. x: (B, n, f) raw inputs; types: (B, n) road types (categories > 0)
    or unused; root: (f + max(categories, 1), r) and first: (f + max(categories, 1), w), the rows
    of the inputs x'; g: (B, h, w + 2). Writes pooled (B, h, w) and p_null (B, h)."""
    b, n, f = x.shape
    r_dim, w, heads = root.shape[1], first.shape[1], g.shape[1]
    u = np.empty((n, w), np.float32)
    s = np.empty((heads, n), np.float32)
    bits = np.empty(n, np.int32)
    r = np.empty(r_dim, np.float32)
    acc = np.empty(w, np.float32)
    y = np.empty(w, np.float32)
    for i in range(b):
        count = 0
        for j in range(n):
            if not mask[i, j]:
                continue
            row = f + (min(max(int(types[i, j]), 0), categories - 1) if categories > 0 else 0)
            for c in range(r_dim):
                r[c] = root[row, c]
            for c in range(w):
                y[c] = first[row, c]
            for a in range(f):
                xa = x[i, j, a]
                if xa == 0.0:                 # (traffic-light flags are mostly off)
                    continue
                for c in range(r_dim):
                    r[c] += xa * root[a, c]
                for c in range(w):
                    y[c] += xa * first[a, c]
            var = np.float32(0.0)
            for c in range(r_dim):
                var += r[c] * r[c]
            scale = np.float32(1.0) / np.sqrt(var + eps)
            for c in range(w):
                u[count, c] = _gelu(y[c] * scale + bias[c])
            for h in range(heads):
                score = g[i, h, w]
                for c in range(w):
                    score += g[i, h, c] * u[count, c]
                s[h, count] = score
            count += 1
        for h in range(heads):
            p_null[i, h], inv = _softmax_with_null(s[h], count, g[i, h, w + 1], bits)
            for c in range(w):
                acc[c] = 0.0
            for k in range(count):
                pk = s[h, k] * inv
                for c in range(w):
                    acc[c] += pk * u[k, c]
            for c in range(w):
                pooled[i, h, c] = acc[c]


class _AbsorbedTokens:
    """One token set of a trained AttentionTeacher (its input norm, token MLP and cross-attention)
    rearranged for inference (module docstring), from a float64 snapshot of the weights."""

    def __init__(self, norm: RunningNorm, encoder: nn.Sequential, attention: CrossAttention,
                 features: int):
        first, ln, last = encoder[0], encoder[1], encoder[3]
        w, h = last.weight.shape[0], attention.heads
        d = w // h
        dbl = lambda t: t.detach().double()                                      # noqa: E731
        # The token MLP's first Linear and LayerNorm, kept to refold a new normalisation into.
        self._w1, self._b1 = dbl(first.weight).clone(), dbl(first.bias).clone()
        self._gain, self.ln_bias = dbl(ln.weight).clone(), dbl(ln.bias).float().numpy().copy()
        self.eps, self._features = np.float32(ln.eps), features
        self.categories = first.weight.shape[1] - features                  # road types, or 0
        self.fold_normalisation(norm)
        self.heads, self.dim = h, d
        self.wq, self.bq = attention.q.weight.detach().clone(), attention.q.bias.detach().clone()
        wk, wv = dbl(attention.kv.weight)[:w], dbl(attention.kv.weight)[w:]
        bv = dbl(attention.kv.bias)[w:]
        null = dbl(attention.null).reshape(w)
        w2, b2 = dbl(last.weight), dbl(last.bias)
        scale = 1.0 / math.sqrt(d)
        # Per head: score vector g_h = q_h @ key[h, :, :w], real tokens' offset <q_h, key[h, :, w]>
        # (the last Linear's bias), null token's score <q_h, key[h, :, w + 1]>.
        self.key = torch.cat([(scale * wk @ w2).reshape(h, d, w),
                              (scale * wk @ b2).reshape(h, d, 1),
                              (scale * wk @ null).reshape(h, d, 1)], 2).float().contiguous()
        wo = dbl(attention.out.weight).reshape(w, h, d)                    # out = sum_h wo_h v_h
        self.value = torch.einsum('ohd,hdi->hio', wo, wv.reshape(h, d, w) @ w2).reshape(
            h * w, w).float().contiguous()
        # Real tokens' share of the last bias, (1 - p_null_h) value_real_h, the null token's
        # value p_null_h value_null_h, and the value and output biases (the p sum to one).
        value_real = torch.einsum('ohd,hd->ho', wo, (wv @ b2).reshape(h, d))
        self.value_null = (torch.einsum('ohd,hd->ho', wo, (wv @ null).reshape(h, d))
                           - value_real).float().contiguous()
        self.bias = (dbl(attention.out.weight) @ bv + dbl(attention.out.bias)
                     + value_real.sum(0)).float()

    def fold_normalisation(self, norm: RunningNorm):
        """(Re)fold the input normalisation into the first Linear and the LayerNorm's rows (the
        part of the snapshot that depends on it; the attention's part does not)."""
        f, w = self._features, self._w1.shape[0]
        w1, b1 = norm.fold(self._w1, self._b1)
        extra = w1[:, f:] + b1[:, None] if self.categories else b1[:, None]
        a = torch.cat([w1[:, :f], extra], 1)                               # (w, inputs)
        a = a - a.mean(0, keepdim=True)
        root = (torch.linalg.qr(a).R / math.sqrt(w)).t().float()
        # Zero columns up to a multiple of 8 (whole vector registers; they add 0 to |R x'|^2).
        self.root = F.pad(root, (0, -root.shape[1] % 8)).contiguous().numpy()
        self.first = (a * self._gain[:, None]).t().float().contiguous().numpy()  # (inputs, w)

    def __call__(self, query, x, mask, types=None):
        b = x.shape[0]
        types = np.zeros((1, 1), np.int8) if types is None else types.numpy()
        q = F.linear(query, self.wq, self.bq).view(b, self.heads, self.dim)
        g = torch.bmm(q.transpose(0, 1), self.key).transpose(0, 1).contiguous()  # (B, h, w + 2)
        w = self.first.shape[1]
        pooled, p_null = torch.empty(b, self.heads, w), torch.empty(b, self.heads)
        _attend(x.numpy(), types, mask.numpy(), self.root, self.first, self.ln_bias, self.eps,
                self.categories, g.numpy(), pooled.numpy(), p_null.numpy())
        out = torch.addmm(self.bias, pooled.reshape(b, self.heads * w), self.value)
        return out.addmm_(p_null, self.value_null)


def tensor_versions(tensors) -> tuple:
    """A key that changes whenever one of `tensors` is replaced or modified in place."""
    return tuple((id(t), t._version) for t in tensors)


def _detached(module: nn.Module) -> list[torch.Tensor]:
    return [p.detach().clone() for p in module.parameters()]


class AttentionInference:
    """Mean actions (normalised), log-std and values of a trained AttentionTeacher, from a
    snapshot of its weights, without autograd. Rebuild it after the weights change; after only
    the input normalisation changed, `fold_normalisation` takes the new statistics."""

    def __init__(self, model: AttentionTeacher):
        with torch.no_grad():
            self.ego_enc = _detached(model.ego_enc)          # Linear, LayerNorm, Linear
            self.ego_eps = model.ego_enc[1].eps
            self.agents = _AbsorbedTokens(model.agent_norm, model.agent_enc, model.to_agents,
                                          AGENT_FEATURES)
            self.roads = _AbsorbedTokens(model.road_norm, model.road_enc, model.to_roads,
                                         ROAD_FEATURES)
            self.fold_normalisation(model)
            self.trunk = _detached(model.trunk)
            self.mean_head, self.value_head = _detached(model.mean), _detached(model.value)
            self.log_std = model.log_std.detach().clone()

    @torch.no_grad()
    def fold_normalisation(self, model: AttentionTeacher):
        """Take the model's current input normalisation (its weights stay the snapshot's)."""
        self.ego_mean = model.ego_norm.mean.clone()
        self.ego_std = model.ego_norm.std()
        self.agents.fold_normalisation(model.agent_norm)
        self.roads.fold_normalisation(model.road_norm)

    @torch.inference_mode()
    def __call__(self, obs):
        """obs: the simulator's observation as CPU tensors (`ppo.obs_to_torch`) ->
        (mean (B, 2), log_std (2,)), normalised."""
        return F.linear(self._features(obs), *self.mean_head), self.log_std

    @torch.inference_mode()
    def mean_and_value(self, obs):
        """-> (mean (B, 2) normalised, value (B,)), the module's forward without its state."""
        h = self._features(obs)
        return F.linear(h, *self.mean_head), F.linear(h, *self.value_head).squeeze(-1)

    def _features(self, obs):
        w1, b1, ln_w, ln_b, w2, b2 = self.ego_enc
        x = (obs['ego'] - self.ego_mean) / self.ego_std
        h = F.gelu(F.layer_norm(F.linear(x, w1, b1), (w1.shape[0],), ln_w, ln_b, self.ego_eps))
        ego = F.linear(h, w2, b2)
        a = self.agents(ego, obs['agents'], obs['agent_mask'])
        r = self.roads(ego, obs['roads'], obs['road_mask'], obs['road_type'])
        t1, c1, t2, c2 = self.trunk
        return F.gelu(F.linear(F.gelu(F.linear(torch.cat([ego, a, r], -1), t1, c1)), t2, c2))
