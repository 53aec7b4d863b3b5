"""The attention teacher's token path as two numba kernels, forward and backward, for PPO.

A token set (32 agents or 64 road segments per state) runs, per valid token j,
    z_j = W1 x'_j + b1,  y_j = gain (z_j - mean z_j) / sqrt(var z_j + eps) + bias,  u_j = GELU(y_j)
(x'_j: the normalised features and, for roads, the type's one-hot), and then, per head h, the
single-query attention of `policy.CrossAttention.folded`: scores <g_h, u_j> + c_h for the valid
tokens and s_h for the null token, softmax p, outputs sum_j p_hj u_j and p_h0.

As torch operations the (B, n, w) features u and every intermediate of the MLP pass through
memory, forward and backward, at several MiB each: LayerNorm, GELU and their backwards took half of
a PPO update. `TokenPool` keeps one state's tokens in the core's caches instead: the forward kernel
saves only the softmax weights p (B, h, 1 + n), and the backward kernel recomputes each state's
features from its few inputs, then runs the softmax, GELU, LayerNorm and Linear backwards there.
Masked tokens are skipped (they get p = 0, so they add nothing to any gradient, as in torch).
The kernels run on the calling thread (they release the GIL): `policy.AttentionTeacher` takes this
path where that thread has one torch thread, as PPO's workers do (`workers.py`). Split over two
threads from a thread whose torch ops run on two, they were slower than torch's own parallel ops
on this machine (`fused` 6.1 against `folded` 5.2 ms for a forward of 256 states, best of 30).

GELU uses a rational erf (no exp, so the loops vectorise) and its backward the exact derivative of
that rational, so forward and backward are one function's. Float32 throughout, weight gradients
summed per state in float32 and over states in float64.
"""
from __future__ import annotations

import math

import numba
import numpy as np
import torch

# erf(z) ~ z P(z^2) / Q(z^2) on |z| <= 4 (|erf(z) - 1| < 2e-8 beyond): a (5, 5) rational fitted
# here by weighted least squares on the relative error; in float32 it is within 4.3e-7 of erf.
_ERF_P = (1.128379156e+00, 1.910448067e-01, 5.278536587e-02, 3.781334017e-03, 2.831547674e-04,
          2.016574255e-06)
_ERF_Q = (1.0, 5.026419170e-01, 1.143298178e-01, 1.500059231e-02, 1.162590844e-03,
          3.765748564e-05)
_P0, _P1, _P2, _P3, _P4, _P5 = (np.float32(c) for c in _ERF_P)
_Q0, _Q1, _Q2, _Q3, _Q4, _Q5 = (np.float32(c) for c in _ERF_Q)
_FAST = {'reassoc', 'contract', 'arcp'}


@numba.njit(cache=True, nogil=True, inline='always', error_model='numpy')
def _erf_parts(v):
    """For z = v / sqrt 2: (z, z clamped to [-4, 4], its square t, P(t), Q(t))."""
    z = v * np.float32(0.70710678)
    zc = min(max(z, np.float32(-4.0)), np.float32(4.0))
    t = zc * zc
    num = ((((_P5 * t + _P4) * t + _P3) * t + _P2) * t + _P1) * t + _P0
    den = ((((_Q5 * t + _Q4) * t + _Q3) * t + _Q2) * t + _Q1) * t + _Q0
    return z, zc, t, num, den


@numba.njit(cache=True, nogil=True, inline='always', error_model='numpy')
def _gelu(v):
    """GELU(v) = v (1 + erf(v / sqrt 2)) / 2 from the rational erf above: no exp, so a loop of
    these vectorises (libm's erf does not). Beyond |v / sqrt 2| = 4 it is v or 0 (within 1e-7 of
    GELU; 1 + erf there would only be float32 rounding)."""
    z, zc, t, num, den = _erf_parts(v)
    out = np.float32(0.5) * v * (np.float32(1.0) + zc * num / den)
    return v if z >= np.float32(4.0) else (np.float32(0.0) if z <= np.float32(-4.0) else out)


@numba.njit(cache=True, nogil=True, inline='always', error_model='numpy')
def _gelu_and_grad(v):
    """(`_gelu`(v), its derivative): (1 + E(z)) / 2 + v E'(z) / (2 sqrt 2), z = v / sqrt 2, with E
    the rational erf and E' its derivative (GELU' within 3e-6 of the exact one);
    (v, 1) or (0, 0) beyond |z| = 4, where `_gelu` is v or 0."""
    z, zc, t, num, den = _erf_parts(v)
    d_num = (((np.float32(5.0) * _P5 * t + np.float32(4.0) * _P4) * t
              + np.float32(3.0) * _P3) * t + np.float32(2.0) * _P2) * t + _P1
    d_den = (((np.float32(5.0) * _Q5 * t + np.float32(4.0) * _Q4) * t
              + np.float32(3.0) * _Q3) * t + np.float32(2.0) * _Q2) * t + _Q1
    ratio = num / den
    half = np.float32(1.0) + zc * num / den          # as `_gelu` rounds it
    d_erf = (num + np.float32(2.0) * t * (d_num - ratio * d_den)) / den
    out = np.float32(0.5) * v * half
    slope = np.float32(0.5) * half + np.float32(0.35355339) * v * d_erf
    if z >= np.float32(4.0):
        return v, np.float32(1.0)
    if z <= np.float32(-4.0):
        return np.float32(0.0), np.float32(0.0)
    return out, slope


# 2^f = e^(f ln 2) on |f| <= 1/2: its Taylor polynomial to degree 7 (relative error < 6e-9).
_E0, _E1, _E2, _E3, _E4, _E5, _E6, _E7 = (np.float32(math.log(2.0) ** k / math.factorial(k))
                                          for k in range(8))
_LOG2E = np.float32(1.0 / math.log(2.0))


@numba.njit(cache=True, nogil=True, inline='always', fastmath=_FAST, error_model='numpy')
def _softmax_with_null(s, count, null, bits):
    """One head's softmax over the null token's score `null` and the tokens' scores s[:count]:
    s[:count] becomes exp(s - max); returns (the null token's weight, 1 / the sum), so token k's
    weight is s[k] times the second. The exponentials as 2^n 2^f, n = round(t), t = (s - max)
    log2 e, with 2^f a polynomial and 2^n the float32 whose exponent bits are n + 127 (written to
    `bits`, (count,) int32 scratch): libm's exp, called once per token and head, does not
    vectorise. Against a float64 softmax the weights are within 7.4e-6 relative (libm's float32
    exp: 4.0e-6; 2,000 random heads of up to 64 scores up to +-150, ad hoc); t stops at -126,
    where a weight is below 1e-38."""
    top = null
    for k in range(count):
        top = max(top, s[k])
    for k in range(count):
        t = max((s[k] - top) * _LOG2E, np.float32(-126.0))
        n = np.floor(t + np.float32(0.5))
        f = t - n
        s[k] = ((((((_E7 * f + _E6) * f + _E5) * f + _E4) * f + _E3) * f + _E2) * f + _E1) * f \
            + _E0
        bits[k] = (np.int32(n) + np.int32(127)) << 23
    two_n = bits[:count].view(np.float32)
    e_null = np.exp(null - top)
    total = e_null
    for k in range(count):
        s[k] *= two_n[k]
        total += s[k]
    inv = np.float32(1.0) / total
    return e_null * inv, inv


@numba.njit(cache=True, nogil=True, inline='always', fastmath=_FAST, error_model='numpy')
def _token(x, i, j, row, first, b1, gain, bias, eps, z, z_hat, u, slope, k, with_slope):
    """Token j of state i: its features from x[i, j] (f,) inputs, `row` the one-hot's
    row of first (f + C, w) or -1. Writes z_hat[k] (the normalised z), u[k] = GELU(y) and, with
    `with_slope`, slope[k] = GELU'(y); returns 1 / sqrt(var z + eps); z: (w,) scratch. Inlined
    and indexed (no views of x, z_hat, u or slope): as separate functions over row views each
    token paid numba's reference counting on every array it passed, about as much as its
    arithmetic (the backward kernel over 512 states of 64 roads, ad hoc: 13.7-14.5 against
    11.5-11.8 ms, the same gradients to the bit)."""
    w = z.shape[0]
    for c in range(w):
        z[c] = b1[c]
    if row >= 0:
        for c in range(w):
            z[c] += first[row, c]
    for a in range(x.shape[2]):
        xa = x[i, j, a]
        if xa == 0.0:
            continue
        for c in range(w):
            z[c] += xa * first[a, c]
    inv_w = np.float32(1.0) / np.float32(w)      # (an int divisor would promote to float64)
    mean = np.float32(0.0)
    for c in range(w):
        mean += z[c]
    mean *= inv_w
    var = np.float32(0.0)
    for c in range(w):
        d = z[c] - mean
        var += d * d
    inv_std = np.float32(1.0) / np.sqrt(var * inv_w + eps)
    if with_slope:
        for c in range(w):
            zh = (z[c] - mean) * inv_std
            z_hat[k, c] = zh
            u[k, c], slope[k, c] = _gelu_and_grad(gain[c] * zh + bias[c])
    else:
        for c in range(w):
            zh = (z[c] - mean) * inv_std
            z_hat[k, c] = zh
            u[k, c] = _gelu(gain[c] * zh + bias[c])
    return inv_std


@numba.njit(cache=True, nogil=True, inline='always')
def _row(types, i, j, f, categories):
    return f + min(max(int(types[i, j]), 0), categories - 1) if categories > 0 else -1


@numba.njit(cache=True, nogil=True, fastmath=_FAST, error_model='numpy')
def _forward(x, types, mask, first, b1, gain, bias, eps, categories, g, c_real, c_null, pooled,
             p):
    """x (B, n, f); types (B, n) (categories > 0); first (f + categories, w) =
    W1^T; g (B, h, w); c_real, c_null (B, h). Writes pooled (B, h, w) and p (B, h, 1 + n): the
    null token's weight, then every token's (0 where masked; p is zero on entry)."""
    n, f = x.shape[1], x.shape[2]
    w, heads = first.shape[1], g.shape[1]
    u = np.empty((n, w), np.float32)
    z_hat = np.empty((n, w), np.float32)            # (not needed after the token)
    z = np.empty(w, np.float32)
    acc = np.empty(w, np.float32)
    s = np.empty((heads, n), np.float32)
    bits = np.empty(n, np.int32)
    idx = np.empty(n, np.int64)
    for i in range(x.shape[0]):
        count = 0
        for j in range(n):
            if not mask[i, j]:
                continue
            _token(x, i, j, _row(types, i, j, f, categories), first, b1, gain, bias, eps, z,
                   z_hat, u, u, count, False)
            for h in range(heads):
                score = c_real[i, h]
                for c in range(w):
                    score += g[i, h, c] * u[count, c]
                s[h, count] = score
            idx[count] = j
            count += 1
        for h in range(heads):
            p[i, h, 0], inv = _softmax_with_null(s[h], count, c_null[i, h], bits)
            for c in range(w):
                acc[c] = 0.0
            for k in range(count):
                pk = s[h, k] * inv
                p[i, h, 1 + idx[k]] = pk
                for c in range(w):
                    acc[c] += pk * u[k, c]
            for c in range(w):
                pooled[i, h, c] = acc[c]


@numba.njit(cache=True, nogil=True, fastmath=_FAST, error_model='numpy')
def _backward(x, types, mask, first, b1, gain, bias, eps, categories, g, p, d_pooled, d_null,
              d_g, d_c_real, d_c_null, d_first, d_b1, d_gain, d_bias):
    """The gradients of `_forward`'s inputs from its outputs' (d_pooled (B, h, w), d_null
    (B, h)) and the saved p: writes d_g (B, h, w), d_c_real and d_c_null (B, h); adds the weight
    gradients to d_first (f + categories, w), d_b1, d_gain and d_bias (float64)."""
    n, f = x.shape[1], x.shape[2]
    w, heads = first.shape[1], g.shape[1]
    u = np.empty((n, w), np.float32)
    z_hat = np.empty((n, w), np.float32)
    slope = np.empty((n, w), np.float32)
    inv_std = np.empty(n, np.float32)
    idx = np.empty(n, np.int64)
    d_s = np.empty((heads, n), np.float32)
    d_u = np.empty(w, np.float32)
    d_z = np.empty(w, np.float32)
    z = np.empty(w, np.float32)
    acc_g = np.empty(w, np.float32)
    acc_first = np.empty(d_first.shape, np.float32)
    acc_b1 = np.empty(w, np.float32)
    acc_gain = np.empty(w, np.float32)
    acc_bias = np.empty(w, np.float32)
    inv_w = np.float32(1.0) / np.float32(w)
    for i in range(x.shape[0]):
        count = 0
        for j in range(n):
            if mask[i, j]:
                inv_std[count] = _token(x, i, j, _row(types, i, j, f, categories), first, b1,
                                        gain, bias, eps, z, z_hat, u, slope, count, True)
                idx[count] = j
                count += 1
        # Softmax backward: d s_hk = p_hk (d p_hk - sum_m p_hm d p_hm), d p_hk = <d pooled_h, u_k>.
        for h in range(heads):
            p0 = p[i, h, 0]
            total = p0 * d_null[i, h]
            for k in range(count):
                dp = np.float32(0.0)
                for c in range(w):
                    dp += d_pooled[i, h, c] * u[k, c]
                d_s[h, k] = dp
                total += p[i, h, 1 + idx[k]] * dp
            d_c_null[i, h] = p0 * (d_null[i, h] - total)
            real = np.float32(0.0)
            for c in range(w):
                acc_g[c] = 0.0
            for k in range(count):
                ds = p[i, h, 1 + idx[k]] * (d_s[h, k] - total)
                d_s[h, k] = ds
                real += ds
                for c in range(w):
                    acc_g[c] += ds * u[k, c]
            for c in range(w):
                d_g[i, h, c] = acc_g[c]
            d_c_real[i, h] = real
        acc_first[:] = 0.0
        acc_b1[:] = 0.0
        acc_gain[:] = 0.0
        acc_bias[:] = 0.0
        for k in range(count):
            for c in range(w):
                d_u[c] = 0.0
            for h in range(heads):
                pk, ds = p[i, h, 1 + idx[k]], d_s[h, k]
                for c in range(w):
                    d_u[c] += pk * d_pooled[i, h, c] + ds * g[i, h, c]
            # GELU and LayerNorm backward: d z = (d z_hat - mean d z_hat - z_hat mean(d z_hat
            # z_hat)) / std, with d z_hat = gain d y.
            m1 = np.float32(0.0)
            m2 = np.float32(0.0)
            for c in range(w):
                dy = d_u[c] * slope[k, c]
                acc_gain[c] += dy * z_hat[k, c]
                acc_bias[c] += dy
                d_z[c] = dy * gain[c]
                m1 += d_z[c]
                m2 += d_z[c] * z_hat[k, c]
            m1 *= inv_w
            m2 *= inv_w
            for c in range(w):
                d_z[c] = (d_z[c] - m1 - z_hat[k, c] * m2) * inv_std[k]
                acc_b1[c] += d_z[c]
            row = _row(types, i, idx[k], f, categories)
            if row >= 0:
                for c in range(w):
                    acc_first[row, c] += d_z[c]
            for a in range(f):
                xa = x[i, idx[k], a]
                if xa == 0.0:
                    continue
                for c in range(w):
                    acc_first[a, c] += xa * d_z[c]
        d_first += acc_first
        d_b1 += acc_b1
        d_gain += acc_gain
        d_bias += acc_bias


@numba.njit(cache=True, nogil=True)
def _moments(x, mask):
    """Per feature of the rows of x (N, f) where mask (N,) holds: (count, mean, variance), in
    float64, two passes (the variance from the deviations, as torch's)."""
    n, f = x.shape
    count = 0
    mean = np.zeros(f)
    for i in range(n):
        if mask[i]:
            count += 1
            for a in range(f):
                mean[a] += x[i, a]
    var = np.zeros(f)
    if count == 0:
        return 0, mean, var
    mean /= count
    for i in range(n):
        if mask[i]:
            for a in range(f):
                d = x[i, a] - mean[a]
                var[a] += d * d
    return count, mean, var / count


def masked_moments(x: torch.Tensor, mask: torch.Tensor | None):
    """(count, mean (f,), variance (f,)) float64 over the rows of x (..., f) where mask (...)
    holds (all rows for None): `policy.RunningNorm.update`'s batch statistics in one pass of a
    kernel, without the float64 copy and the masked gather."""
    rows = _np(x.reshape(-1, x.shape[-1]).float())
    keep = np.ones(len(rows), np.bool_) if mask is None else _np(mask.reshape(-1).bool())
    count, mean, var = _moments(rows, keep)
    return count, torch.from_numpy(mean), torch.from_numpy(var)


def _np(t: torch.Tensor) -> np.ndarray:
    return t.detach().contiguous().numpy()


class TokenPool(torch.autograd.Function):
    """(x (B, n, f) inputs, types (B, n) road types or None, mask (B, n) bool, the token MLP's
    first Linear (W1 (w, f + categories), b1; `policy.CrossAttention.fused` folds the inputs'
    normalisation into them), its LayerNorm (gain, bias, eps), the
    attention's g (B, h, w), c_real and c_null (B, h)) -> (pooled (B, h, w), p_null (B, h)): the
    module docstring's token path, float32 on the CPU. No gradient for x, types or mask."""

    @staticmethod
    def forward(ctx, x, types, mask, w1, b1, gain, bias, eps, g, c_real, c_null):
        b, n, f = x.shape
        heads, w = g.shape[1], w1.shape[0]
        categories = w1.shape[1] - f
        types = torch.zeros(1, 1, dtype=torch.int8) if types is None else types
        arrays = [_np(x), _np(types), _np(mask), _np(w1.t()), _np(b1), _np(gain), _np(bias)]
        g, c_real, c_null = g.contiguous(), c_real.contiguous(), c_null.contiguous()
        pooled = torch.empty(b, heads, w)
        p = torch.zeros(b, heads, 1 + n)
        _forward(*arrays, np.float32(eps), categories, g.numpy(), c_real.numpy(), c_null.numpy(),
                 pooled.numpy(), p.numpy())
        ctx.arrays, ctx.eps, ctx.categories = arrays, eps, categories
        ctx.save_for_backward(g, p)
        return pooled, p[:, :, 0].clone()

    @staticmethod
    def backward(ctx, d_pooled, d_null):
        g, p = ctx.saved_tensors
        b, heads, w = g.shape
        d_pooled = torch.zeros(b, heads, w) if d_pooled is None else d_pooled.contiguous()
        d_null = torch.zeros(b, heads) if d_null is None else d_null.contiguous()
        rows = ctx.arrays[3].shape[0]
        d_g, d_c_real, d_c_null = torch.empty(b, heads, w), torch.empty(b, heads), \
            torch.empty(b, heads)
        acc = (np.zeros((rows, w)), np.zeros(w), np.zeros(w), np.zeros(w))
        _backward(*ctx.arrays, np.float32(ctx.eps), ctx.categories, g.numpy(), p.numpy(),
                  d_pooled.numpy(), d_null.numpy(), d_g.numpy(), d_c_real.numpy(),
                  d_c_null.numpy(), *acc)
        d_first, d_b1, d_gain, d_bias = (torch.from_numpy(a).float() for a in acc)
        return (None, None, None, d_first.t().contiguous(), d_b1, d_gain, d_bias, None, d_g,
                d_c_real, d_c_null)
