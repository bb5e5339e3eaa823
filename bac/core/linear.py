"""The linear maps of moment propagation — matrix products and NHWC convolutions — at a chosen
operand precision, and the mean/variance convolution pair of a Bayesian conv, fused or not.

Precision (``compute_dtype``): the dtype of the operands of a product only; ``None`` computes in
the inputs' own dtype (no casts). With ``jnp.bfloat16`` the operands are rounded to bfloat16 (8
significant bits; float32's exponent range, so variances of 1e-30 … 1e30 stay representable),
the products accumulate into a float32 result (``preferred_element_type``), and the gradients are
computed from bfloat16 operands as well (``_lowp``). Callers keep every other quantity (squares,
sums of variances, nonlinearities, batch norm, softmax moments, losses) in float32.

Layout: every convolution is NHWC × HWIO → NHWC, stated in its ``dimension_numbers``.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import lax

DIMS = ("NHWC", "HWIO", "NHWC")
FUSE_MODES = ("none", "grouped", "block")
CONV_IMPLS = ("lax", "im2col")


@functools.partial(jax.custom_vjp, nondiff_argnums=(0, 3))
def _lowp(op, a, b, dtype):
    """``op(a, b)`` (bilinear: a conv or a matmul) on ``dtype`` operands, float32 result.

    Forward: a and b rounded to ``dtype``, products accumulated in float32
    (``preferred_element_type``). Backward: JAX's own transpose of a mixed-precision op promotes
    the bfloat16 operand to the float32 cotangent's dtype (float32 / TF32 kernels for the weight
    and input gradients, the most expensive convolutions of a training step), so the backward
    here is the vjp of ``op`` with every operand — the cotangent too — in ``dtype`` (XLA:GPU and
    cuDNN accumulate bfloat16 products in float32; the gradients are rounded to bfloat16 once,
    then cast back to a's and b's dtypes). The residuals kept are the ``dtype`` operands.
    """
    return op(a.astype(dtype), b.astype(dtype), preferred_element_type=jnp.float32)


def _lowp_fwd(op, a, b, dtype):
    a_low, b_low = a.astype(dtype), b.astype(dtype)
    out = op(a_low, b_low, preferred_element_type=jnp.float32)
    # Zero-size arrays carry a's and b's dtypes to the backward pass.
    return out, (a_low, b_low, jnp.zeros((0,), a.dtype), jnp.zeros((0,), b.dtype))


def _lowp_bwd(op, dtype, res, g):
    a_low, b_low, a_proto, b_proto = res
    _, vjp = jax.vjp(op, a_low, b_low)
    da, db = vjp(g.astype(dtype))
    return da.astype(a_proto.dtype), db.astype(b_proto.dtype)


_lowp.defvjp(_lowp_fwd, _lowp_bwd)


def _matmul_op(a, b, preferred_element_type=None):
    return jnp.matmul(a, b, preferred_element_type=preferred_element_type)


def matmul(a, b, compute_dtype=None):
    """``a @ b`` ([..., n] @ [n, m]); with ``compute_dtype``: its operands, float32 result."""
    if compute_dtype is None:
        return a @ b
    return _lowp(_matmul_op, a, b, jnp.dtype(compute_dtype))


def _conv_op(x, w, strides, pads, groups, preferred_element_type=None):
    return lax.conv_general_dilated(
        x, w, strides, pads, dimension_numbers=DIMS, feature_group_count=groups,
        preferred_element_type=preferred_element_type)


def patches(x, kernel_hw, strides, pads):
    """The conv windows of x [B, H, W, C] as rows: [B, H', W', kh·kw·C], feature index
    (i·kw + j)·C + c for window offset (i, j) and channel c (so HWIO kernels reshape to
    [kh·kw·C, O] to match). Zero padding; strided slices and one concatenation, no gathers."""
    (kh, kw), (sh, sw) = kernel_hw, strides
    x = lax.pad(x, jnp.zeros((), x.dtype), [(0, 0, 0), (*pads[0], 0), (*pads[1], 0), (0, 0, 0)])
    oh, ow = (x.shape[1] - kh) // sh + 1, (x.shape[2] - kw) // sw + 1
    if kh == kw == 1:
        return x[:, : (oh - 1) * sh + 1 : sh, : (ow - 1) * sw + 1 : sw, :]
    views = [lax.slice(x, (0, i, j, 0), (x.shape[0], i + sh * (oh - 1) + 1,
                                         j + sw * (ow - 1) + 1, x.shape[3]), (1, sh, sw, 1))
             for i in range(kh) for j in range(kw)]
    return jnp.concatenate(views, axis=-1)


def _im2col_op(x, w, strides, pads, groups, preferred_element_type=None):
    """The convolution of ``_conv_op`` as patches @ kernel: for the few-channel convs of a
    narrow network (C, O <= 8), one [B·H'·W', kh·kw·C] x [kh·kw·C, O] matrix product (and its
    transposes in the backward pass) costs XLA:CPU far less than its generic convolution."""
    kh, kw, c_in, n_out = w.shape
    cols = patches(x, (kh, kw), strides, pads)  # [B, H', W', kh·kw·C·groups]
    if groups == 1:
        return jnp.matmul(cols, w.reshape(kh * kw * c_in, n_out),
                          preferred_element_type=preferred_element_type)
    # group g reads channels g·C .. (g+1)·C of every window offset, writes outputs g·O/groups..
    cols = cols.reshape(cols.shape[:3] + (kh * kw, groups, c_in))
    wg = w.reshape(kh, kw, c_in, groups, n_out // groups)
    out = jnp.einsum("bhwkgc,kgco->bhwgo", cols,
                     wg.reshape(kh * kw, c_in, groups, -1).transpose(0, 2, 1, 3),
                     preferred_element_type=preferred_element_type)
    return out.reshape(out.shape[:3] + (n_out,))


_CONV_OPS = {"lax": _conv_op, "im2col": _im2col_op}


def conv(x, w, strides, pads, groups=1, compute_dtype=None, impl="lax"):
    """x [B, H, W, C] * w [kh, kw, C/groups, O] -> [B, H', W', O] (explicit (lo, hi) pads);
    with ``compute_dtype``: its operands, float32 result. ``impl``: "lax" (XLA's convolution)
    or "im2col" (window patches @ kernel, the same sums in another order)."""
    strides = tuple(int(s) for s in strides)
    pads = tuple((int(lo), int(hi)) for lo, hi in pads)
    if impl not in _CONV_OPS:
        raise ValueError(f"conv_impl: must be one of {CONV_IMPLS}, got {impl!r}")
    conv_op = _CONV_OPS[impl]
    if compute_dtype is None:
        return conv_op(x, w, strides, pads, groups)
    op = functools.partial(conv_op, strides=strides, pads=pads, groups=groups)
    return _lowp(op, x, w, jnp.dtype(compute_dtype))


def fuse_mode(fuse) -> str:
    """A ``FUSE_MODES`` name (True / False, the former flag, mean "grouped" / "none")."""
    if fuse is True or fuse is False:
        return "grouped" if fuse else "none"
    if fuse not in FUSE_MODES:
        raise ValueError(f"fuse: must be one of {FUSE_MODES}, got {fuse!r}")
    return fuse


def mean_and_var_conv(x_mean, x_var, w_mean, strides, pads, fuse="none", compute_dtype=None,
                      impl="lax"):
    """(x̄ * M, v * M²), each [B, H', W', O]: the two convolutions of a Bayesian conv layer.

    fuse: "none" two convs; "grouped" one grouped conv (2 groups) of [x̄ | v] with [M | M²];
    "block" one ungrouped conv of the 2C channels [x̄, v] with the block-diagonal kernel
    [[M, 0], [0, M²]] [kh, kw, 2C, 2O] (twice the MACs; plain kernels). The zero blocks add
    exact zeros, so all three compute the same sums (up to the order XLA sums them in).
    """
    mode = fuse_mode(fuse)
    w_sq = w_mean * w_mean
    conv_ = functools.partial(conv, compute_dtype=compute_dtype, impl=impl)
    if mode == "none":
        return conv_(x_mean, w_mean, strides, pads), conv_(x_var, w_sq, strides, pads)
    n_out = w_mean.shape[-1]
    x = jnp.concatenate([x_mean, x_var], axis=-1)
    if mode == "grouped":
        w = jnp.concatenate([w_mean, w_sq], axis=-1)
        both = conv_(x, w, strides, pads, groups=2)
    else:
        zero = jnp.zeros_like(w_mean)
        w = jnp.concatenate([jnp.concatenate([w_mean, zero], axis=-1),
                             jnp.concatenate([zero, w_sq], axis=-1)], axis=2)
        both = conv_(x, w, strides, pads)
    return both[..., :n_out], both[..., n_out:]
