"""Moment propagation primitives over (mean, var) and (mean, cov).

Every function maps the first two moments of its input to those of its output, assuming weights
and inputs are independent Gaussians with elementwise (diagonal) variances. Nonlinearities use a
first-order Taylor expansion: mu_z = f(mu_x), var_z = var_x * f'(mu_x)**2.

Conventions: images are NHWC, conv kernels HWIO, stated in every convolution's
``dimension_numbers`` (no transposes in the program). A variance argument may be ``None``, meaning
exactly zero (a deterministic input); this skips work rather than multiplying by zeros. ``w_var``
broadcasts against ``w_mean``: per weight (same shape) or per output kernel/unit (size 1 on every
axis but the last), the latter taking a cheaper path. This module knows nothing of RL.
The softmax's moments are ``bac.core.softmax`` (``softmax``, ``softmax_mean_field`` and
``SOFTMAX_MOMENTS`` are importable from here too).

Precision: ``compute_dtype`` (conv2d, dense, dense_cov) is the operand dtype of their
convolutions and matrix products only (``bac.core.linear``); every other step here stays in the
inputs' dtype. None computes everything in the inputs' dtype.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from bac.base import draws
from bac.core import linear
from bac.core.softmax import SOFTMAX_MOMENTS, softmax, softmax_mean_field  # noqa: F401

Padding = str | Sequence[tuple[int, int]]


def _is_per_output(w_var: jax.Array, w_ndim: int) -> bool:
    """True when ``w_var`` holds one variance per output unit (size 1 on all other axes)."""
    shape = (1,) * (w_ndim - np.ndim(w_var)) + tuple(np.shape(w_var))
    return all(s == 1 for s in shape[:-1])


def _per_output_vector(w_var: jax.Array) -> jax.Array:
    """Per-output variance [..., n_out] -> [n_out] (used after ``_is_per_output``)."""
    return jnp.reshape(w_var, (-1,)) if np.size(w_var) > 1 else jnp.reshape(w_var, ())


# ----------------------------------------------------------------------------- dense


def dense(x_mean, x_var, w_mean, w_var=None, compute_dtype=None):
    """Fully connected layer, diagonal in -> diagonal out.

    Args:
      x_mean, x_var: [..., n_in] (x_var may be None).
      w_mean: [n_in, n_out]; w_var broadcastable to it ([n_out] or [1, n_out]: per unit), or
        None for deterministic weights.
      compute_dtype: operand dtype of the matrix products (module docstring); None = inputs'.
    Returns:
      (mean, var), each [..., n_out] (var None when both variances are None):
      mean = x̄ W̄,  var = v_x W̄² + v_x v_W + x̄² v_W  (summed over n_in).
    """
    mm = functools.partial(linear.matmul, compute_dtype=compute_dtype)
    mean = mm(x_mean, w_mean)
    if w_var is None:
        return mean, (None if x_var is None else mm(x_var, w_mean * w_mean))
    sq = x_mean * x_mean if x_var is None else x_mean * x_mean + x_var
    if _is_per_output(w_var, 2):
        # sum_i (x̄_i² + v_i) σ_j²: one reduction instead of a matmul with a rank-1 matrix.
        var = jnp.sum(sq, axis=-1, keepdims=True) * _per_output_vector(w_var)
        if x_var is not None:
            var = var + mm(x_var, w_mean * w_mean)
    else:
        w_var = jnp.broadcast_to(w_var, w_mean.shape)
        var = mm(sq, w_var)
        if x_var is not None:
            var = var + mm(x_var, w_mean * w_mean)
    return mean, var


def dense_cov(x_mean, x_var, w_mean, w_var, compute_dtype=None):
    """Fully connected layer, diagonal in -> full output covariance.

    Outputs share the input, so they are correlated through it; different weights are
    independent, so weight variance only adds to the diagonal:
      cov = W̄ᵀ diag(v_x) W̄ + diag((x̄² + v_x) v_W).

    Args:
      x_mean, x_var: [..., n_in] (x_var may be None).
      w_mean: [n_in, n_out]; w_var broadcastable to it.
      compute_dtype: operand dtype of the matrix products (module docstring); None = inputs'.
    Returns:
      (mean [..., n_out], cov [..., n_out, n_out]).
    """
    mm = functools.partial(linear.matmul, compute_dtype=compute_dtype)
    n_in, n_out = w_mean.shape
    mean = mm(x_mean, w_mean)
    sq = x_mean * x_mean if x_var is None else x_mean * x_mean + x_var
    if _is_per_output(w_var, 2):
        diag = jnp.sum(sq, axis=-1, keepdims=True) * _per_output_vector(w_var)
    else:
        diag = mm(sq, jnp.broadcast_to(w_var, w_mean.shape))
    cov = diag[..., :, None] * jnp.eye(n_out, dtype=diag.dtype)
    if x_var is not None:
        # Σ_i v_i W̄_ij W̄_ik as one matrix product with the n_out² columns W̄_ij W̄_ik.
        outer = (w_mean[:, :, None] * w_mean[:, None, :]).reshape(n_in, n_out * n_out)
        cov = cov + mm(x_var, outer).reshape(x_var.shape[:-1] + (n_out, n_out))
    return mean, cov


# ----------------------------------------------------------------------------- conv2d


def _as_tuple2(v: int | Sequence[int]) -> tuple[int, int]:
    return (int(v), int(v)) if np.isscalar(v) else (int(v[0]), int(v[1]))


def _pads(in_hw, kernel_hw, strides, padding: Padding) -> list[tuple[int, int]]:
    """Explicit (low, high) spatial padding, as lax.conv would use."""
    if isinstance(padding, str):
        return list(lax.padtype_to_pads(in_hw, kernel_hw, strides, padding.upper()))
    return [(int(lo), int(hi)) for lo, hi in padding]


def box_sum(s, kernel_hw, strides, padding: Padding):
    """Sum of ``s`` [B, H, W] over every conv window (zero padding): a box filter."""
    pads = _pads(s.shape[1:3], kernel_hw, strides, padding)
    return lax.reduce_window(
        s, np.zeros((), s.dtype), lax.add, (1, *kernel_hw), (1, *strides), [(0, 0), *pads]
    )


def conv2d(x_mean, x_var, w_mean, w_var=None, stride=1, padding: Padding = "SAME", fuse="none",
           compute_dtype=None, impl="lax"):
    """2-D convolution (cross-correlation), diagonal in -> diagonal out.

    Per output position i and kernel k with input patch g:
      mean = Σ_g M_k x̄_g
      var  = Σ_g (M_k² + v_k) v_g + Σ_g v_k x̄_g²
    With a per-kernel variance σ_k² the second part is σ_k² · box(Σ_c (x̄² + v)): a channel
    sum and a box filter, not a conv with one output channel.

    Args:
      x_mean, x_var: [B, H, W, C] (x_var may be None: zero variance).
      w_mean: [kh, kw, C, O]; w_var broadcastable to it (per weight, or [O] / [1,1,1,O]), or
        None for deterministic weights (var is then None too when x_var is None).
      stride: int or (sh, sw). padding: "SAME", "VALID" or [(lo, hi), (lo, hi)].
      fuse: how the mean conv Σ M x̄ and the variance conv Σ M² v are computed when both exist
        (per-kernel variance, x_var given): "none" two convs; "grouped" one grouped conv (2
        groups) over [x̄ | v]; "block" one plain conv over the 2C channels [x̄, v] with the
        block-diagonal kernel [[M, 0], [0, M²]] (twice the MACs, ungrouped kernels). All three
        compute the same sums (zero blocks add exact zeros); experiments/bench_networks.py
        measures them (XLA:CPU's grouped-conv gradient is ~3× slower than two plain convs).
        True / False mean "grouped" / "none".
      compute_dtype: operand dtype of the convolutions (module docstring); None = inputs'.
      impl: "lax" (XLA's convolution) or "im2col" (patches @ kernel; ``linear.conv``).
    Returns:
      (mean, var), each [B, H', W', O].
    """
    linear.fuse_mode(fuse)  # checked even where it does not apply
    conv = functools.partial(linear.conv, compute_dtype=compute_dtype, impl=impl)
    kh, kw = w_mean.shape[:2]
    strides = _as_tuple2(stride)
    pads = _pads(x_mean.shape[1:3], (kh, kw), strides, padding)
    if w_var is None:
        mean = conv(x_mean, w_mean, strides, pads)
        return mean, (None if x_var is None else conv(x_var, w_mean * w_mean, strides, pads))
    sq = x_mean * x_mean if x_var is None else x_mean * x_mean + x_var
    if not _is_per_output(w_var, 4):
        w_var = jnp.broadcast_to(w_var, w_mean.shape)
        mean = conv(x_mean, w_mean, strides, pads)
        if x_var is None:
            return mean, conv(x_mean * x_mean, w_var, strides, pads)
        stacked_x = jnp.concatenate([x_var, sq], axis=-1)
        stacked_w = jnp.concatenate([w_mean * w_mean, w_var], axis=2)
        return mean, conv(stacked_x, stacked_w, strides, pads)

    sigma2 = _per_output_vector(w_var)
    box = box_sum(jnp.sum(sq, axis=-1), (kh, kw), strides, pads)[..., None]
    if x_var is None:
        return conv(x_mean, w_mean, strides, pads), sigma2 * box
    mean, var_w = linear.mean_and_var_conv(x_mean, x_var, w_mean, strides, pads, fuse,
                                           compute_dtype, impl)
    return mean, var_w + sigma2 * box


# ----------------------------------------------------------------------------- activations


def _elu(m):
    neg = jnp.minimum(m, 0.0)
    return jnp.where(m > 0, m, jnp.expm1(neg)), jnp.where(m > 0, 1.0, jnp.exp(neg))


def _relu(m):
    return jnp.maximum(m, 0.0), (m > 0).astype(m.dtype)


def _tanh(m):
    t = jnp.tanh(m)
    return t, 1.0 - t * t


_CLOSED_FORM: dict[str, Callable] = {"elu": _elu, "relu": _relu, "tanh": _tanh}
_BY_FUNCTION = {jax.nn.elu: "elu", jax.nn.relu: "relu", jnp.tanh: "tanh"}


def activation(fn, x_mean, x_var):
    """Elementwise nonlinearity by first-order Taylor: (f(m), v · f'(m)²).

    Args:
      fn: "elu" | "relu" | "tanh" (closed-form derivative, fast), ``jax.nn.elu`` /
        ``jax.nn.relu`` / ``jnp.tanh`` (mapped to the same), or any elementwise callable
        (derivative by ``jax.jvp`` with a tangent of ones). ELU uses alpha = 1; ReLU'(0) = 0.
      x_mean, x_var: same shape (x_var may be None, giving None).
    """
    name = fn if isinstance(fn, str) else _BY_FUNCTION.get(fn)
    if name is not None:
        if name not in _CLOSED_FORM:
            raise ValueError(f"activation: unknown fn {name!r}; use one of {list(_CLOSED_FORM)}")
        mean, grad = _CLOSED_FORM[name](x_mean)
    else:
        mean, grad = jax.jvp(fn, (x_mean,), (jnp.ones_like(x_mean),))
    return mean, (None if x_var is None else x_var * grad * grad)


# ----------------------------------------------------------------------------- pooling


def _window_views(x, window, strides, out_hw):
    """The window-offset views of padded ``x`` [B, H, W, C]: each [B, oh, ow, C]."""
    (kh, kw), (sh, sw), (oh, ow) = window, strides, out_hw
    if (kh, kw) == (sh, sw) and x.shape[1] == oh * kh and x.shape[2] == ow * kw:
        r = x.reshape(x.shape[0], oh, kh, ow, kw, x.shape[3])
        return [r[:, :, i, :, j, :] for i in range(kh) for j in range(kw)]
    views = []
    for i in range(kh):
        for j in range(kw):
            limit = (x.shape[0], i + sh * (oh - 1) + 1, j + sw * (ow - 1) + 1, x.shape[3])
            views.append(lax.slice(x, (0, i, j, 0), limit, (1, sh, sw, 1)))
    return views


def max_pool(x_mean, x_var, window=2, stride=None, padding: Padding = "SAME"):
    """Max-pool of the mean; the variance is taken at the argmax of the mean.

    Ties go to the first element of the window in row-major order (as argmax). Implemented as
    a running select over the kh·kw window offsets (strided slices, no gathers).

    Args:
      x_mean, x_var: [B, H, W, C]. window, stride: int or pair (stride defaults to window).
      padding: "SAME" (TF convention, pads at the end with -inf) or "VALID" or explicit pairs.
    Returns:
      (mean, var), each [B, H', W', C].
    """
    window = _as_tuple2(window)
    strides = window if stride is None else _as_tuple2(stride)
    pads = _pads(x_mean.shape[1:3], window, strides, padding)
    hw = [x_mean.shape[1 + a] + pads[a][0] + pads[a][1] for a in range(2)]
    out_hw = tuple((hw[a] - window[a]) // strides[a] + 1 for a in range(2))
    # Trim rows/cols no window touches, so the reshape path applies to VALID with odd sizes.
    full = [(out_hw[a] - 1) * strides[a] + window[a] for a in range(2)]
    cfg = [(0, 0), (pads[0][0], full[0] - x_mean.shape[1] - pads[0][0]),
           (pads[1][0], full[1] - x_mean.shape[2] - pads[1][0]), (0, 0)]
    m = lax.pad(x_mean, np.array(-np.inf, x_mean.dtype), [(lo, hi, 0) for lo, hi in cfg])
    m_views = _window_views(m, window, strides, out_hw)
    if x_var is None:
        best = m_views[0]
        for cand in m_views[1:]:
            best = jnp.maximum(best, cand)
        return best, None
    v = lax.pad(x_var, np.zeros((), x_var.dtype), [(lo, hi, 0) for lo, hi in cfg])
    v_views = _window_views(v, window, strides, out_hw)
    best_m, best_v = m_views[0], v_views[0]
    for cand_m, cand_v in zip(m_views[1:], v_views[1:], strict=True):
        take = cand_m > best_m
        best_m = jnp.where(take, cand_m, best_m)
        best_v = jnp.where(take, cand_v, best_v)
    return best_m, best_v


# ----------------------------------------------------------------------------- normalisation


def batch_stats(x_mean, axis=(0, 1, 2)):
    """Batch statistics of the mean activations: (mean, var), keepdims, over ``axis``."""
    mu = jnp.mean(x_mean, axis=axis, keepdims=True)
    var = jnp.mean(jnp.square(x_mean - mu), axis=axis, keepdims=True)
    return mu, var


def batch_norm(x_mean, x_var, eps=1e-4, axis=(0, 1, 2), stats=None):
    """The authors' batch norm: batch statistics, no scale or offset.

    mean' = (m − μ_b) / sqrt(σ_b² + eps) and var' = v / (σ_b² + eps), with (μ_b, σ_b²) the
    statistics of the *mean* activations over ``axis`` per channel. The statistics are treated as
    constants for the variance (the normalisation is an affine map per channel), which is what the
    authors do; the uncertainty of the statistics themselves is not propagated. Gradients do flow
    through the statistics.

    Args:
      x_mean, x_var: [B, H, W, C] (or any shape with ``axis`` the reduced axes).
      stats: optional (μ_b, σ_b²) to use instead of the batch's own (keepdims shapes).
    """
    mu, var = batch_stats(x_mean, axis) if stats is None else stats
    inv_var = 1.0 / (var + eps)
    mean = (x_mean - mu) * jnp.sqrt(inv_var)
    return mean, (None if x_var is None else x_var * inv_var)


def dropout(key, x_mean, x_var, rate):
    """Inverted dropout with one Bernoulli mask: (m·mask/(1−p), v·mask²/(1−p)²)."""
    if not 0.0 <= rate < 1.0:
        raise ValueError(f"dropout: rate must be in [0, 1), got {rate}")
    if rate == 0.0:
        return x_mean, x_var
    keep = draws.bernoulli(key, 1.0 - rate, x_mean.shape)
    scale = keep.astype(x_mean.dtype) / (1.0 - rate)
    return x_mean * scale, (None if x_var is None else x_var * scale * scale)
