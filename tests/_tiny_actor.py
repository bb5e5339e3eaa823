"""A stand-in Bayesian actor for objective tests: cheap to compile, its outputs written out.

Its one Bayes layer ``{"mean": w [3], "rho": [3]}`` (so ``bac.core.variational.kl`` sees it)
maps each image's mean pixel, centred on the batch's mean (a batch coupling, as batch norm),
to logits ``x w``; probabilities p = softmax, covariance s (diag p - p p^T) with
s = mean(softplus(rho)) (so cov 1 = 0, as for a softmax's moments). ``moments`` is the same
in numpy, the reference."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


class TinyBayes:
    def init(self, key):
        return {"layer": {"mean": jnp.array([2.0, -1.0, 0.5]),
                          "rho": jnp.array([-1.0, -2.0, -1.5])}}

    def apply(self, params, obs, *, key=None, train=False):
        x = jnp.mean(obs, axis=(1, 2, 3))
        x = x - jnp.mean(x)
        lay = params["layer"]
        p = jax.nn.softmax(x[:, None] * lay["mean"][None])
        s = jnp.mean(jax.nn.softplus(lay["rho"]))
        return p, s * (jax.vmap(jnp.diag)(p) - p[:, :, None] * p[:, None, :])


def moments(params, obs) -> tuple[np.ndarray, np.ndarray]:
    """TinyBayes.apply in numpy (float64) for one batch obs [B, ...]."""
    x = np.asarray(obs, np.float64).mean(axis=(1, 2, 3))
    x = x - x.mean()
    w = np.asarray(params["layer"]["mean"], np.float64)
    z = x[:, None] * w[None]
    p = np.exp(z - z.max(-1, keepdims=True))
    p /= p.sum(-1, keepdims=True)
    s = np.mean(np.log1p(np.exp(np.asarray(params["layer"]["rho"], np.float64))))
    return p, s * (np.einsum("bi,ij->bij", p, np.eye(3)) - p[:, :, None] * p[:, None, :])
