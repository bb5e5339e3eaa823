"""The variational posterior learns the known answer of Bayesian linear regression.

y = X w + ε, ε ~ N(0, s²) (s known), prior w ~ N(0, I). The exact posterior is Gaussian with
precision Λ = I + XᵀX / s² and mean Λ⁻¹ Xᵀy / s². The mean-field Gaussian q(w) = Π N(μ_i, σ_i²)
that maximises the ELBO has μ = the exact posterior mean and σ_i² = 1 / Λ_ii (closed forms,
computed here with numpy). The ELBO is built from the project's own pieces: the expected
log-likelihood from ``gaussian.dense`` (moment propagation, exact for a linear model:
E[(y − xᵀw)²] = (y − xᵀμ)² + Σ x_i² σ_i²), the KL from ``variational.kl``, the posterior
parameters from ``variational.init`` and the actor's optimiser ``a2c.make_optimizer`` with a
separate ρ step size (``agent.rho_learning_rate``). A weight whose input column is all zero is
not constrained by the data: its posterior is the prior, σ² = 1.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax

from bac.base.config import Config
from bac.core import gaussian, variational
from bac.rl import a2c

STEPS = 3000


def _problem(n=60, d=4, s=0.5, seed=0):
    rng = np.random.default_rng(seed)
    x = rng.standard_normal((n, d))
    x[:, 1] *= 0.1  # weakly constrained weight
    x[:, 3] = 0.0  # no data on this weight
    w = rng.standard_normal(d)
    y = x @ w + s * rng.standard_normal(n)
    lam = np.eye(d) + x.T @ x / s**2
    mean = np.linalg.solve(lam, x.T @ y / s**2)
    return x.astype(np.float32), y.astype(np.float32), s, mean, 1.0 / np.diag(lam)


def _neg_elbo(params, x, y, s):
    lay = params["w"]
    m, v = gaussian.dense(x, None, lay["mean"], variational.variance(lay))
    expected_nll = 0.5 * jnp.sum(jnp.square(y - m[:, 0]) + v[:, 0]) / s**2
    return expected_nll + variational.kl(params, prior_var=1.0)


def test_mean_field_elbo_optimum_is_reached():
    """Tolerances: means within 2 % of the exact posterior std of each weight; variances
    within 3 % of 1/Λ_ii. The data-constrained variances shrink far below the prior (< 0.05)
    and the unconstrained one stays at the prior (1 ± 3 %), from the authors' ρ init −6.9."""
    x, y, s, want_mean, want_var = _problem()
    base = Config()
    steps_per_update = base.train.num_envs * base.agent.rollout_steps
    cfg = dataclasses.replace(
        base, agent=dataclasses.replace(base.agent, max_grad_norm=0.0, lr_schedule="cosine"),
        train=dataclasses.replace(base.train, total_env_steps=STEPS * steps_per_update))
    assert cfg.num_updates == STEPS
    tx = a2c.make_optimizer(0.05, cfg, rho_lr=0.05)
    params = {"w": variational.init(jax.random.PRNGKey(0), (x.shape[1], 1), variance="weight")}
    grad = jax.grad(_neg_elbo)

    def step(carry, _):
        p, opt = carry
        upd, opt = tx.update(grad(p, x, y, s), opt, p)
        return (optax.apply_updates(p, upd), opt), None

    (params, _), _ = jax.jit(lambda p: jax.lax.scan(step, (p, tx.init(p)), None, STEPS))(params)
    mean = np.asarray(params["w"]["mean"])[:, 0]
    var = np.asarray(variational.variance(params["w"]))[:, 0]
    assert np.all(np.abs(mean - want_mean) <= 0.02 * np.sqrt(want_var)), (mean, want_mean)
    np.testing.assert_allclose(var, want_var, rtol=0.03)
    assert np.all(var[[0, 2]] < 0.05) and var[1] < 0.5  # shrunk where the data constrain
    assert abs(var[3] - 1.0) < 0.03 and abs(mean[3]) < 0.02  # the prior where none do


def test_rho_learning_rate_moves_rho_faster():
    """The ρ step size is separate: with the main step size 1e-3 and ρ's 0.05, ρ moves ~50×
    farther in one Adam step (Adam's first step is ≈ its step size per coordinate)."""
    x, y, s, _, _ = _problem()
    cfg = dataclasses.replace(Config(), agent=dataclasses.replace(Config().agent,
                                                                 max_grad_norm=0.0))
    params = {"w": variational.init(jax.random.PRNGKey(0), (x.shape[1], 1), variance="weight")}
    g = jax.grad(_neg_elbo)(params, x, y, s)
    for rho_lr, want in ((0.0, 1e-3), (0.05, 0.05)):
        tx = a2c.make_optimizer(1e-3, cfg, rho_lr=rho_lr)
        upd, _ = tx.update(g, tx.init(params), params)
        step = np.abs(np.asarray(upd["w"]["rho"]))[:, 0]
        np.testing.assert_allclose(step[[0, 1, 2]], want, rtol=1e-3)
        np.testing.assert_allclose(np.abs(np.asarray(upd["w"]["mean"]))[[0, 2], 0], 1e-3,
                                   rtol=1e-3)


def test_posterior_metrics_against_numpy():
    """Per-layer σ² quantiles are numpy's quantiles of log(1 + e^ρ); the ρ step is the mean
    |Δρ| over every ρ of the tree; a tree without Bayes layers logs nothing."""
    rng = np.random.default_rng(1)
    old = {"conv1": {"mean": np.zeros((3, 3, 1, 8)), "rho": rng.normal(-6.9, 1, (1, 1, 1, 8))},
           "fc": {"mean": np.zeros((5, 3)), "rho": rng.normal(-3, 1, (1, 3))}}
    new = {k: {"mean": v["mean"], "rho": v["rho"] + rng.normal(0, 0.1, v["rho"].shape)}
           for k, v in old.items()}
    to_j = jax.tree.map(lambda a: jnp.asarray(a, jnp.float32), (old, new))
    got = a2c.posterior_metrics(*to_j, "")
    for name in ("conv1", "fc"):
        sig2 = np.log1p(np.exp(new[name]["rho"].ravel()))
        for q, tag in ((0.1, "p10"), (0.5, "median"), (0.9, "p90")):
            np.testing.assert_allclose(float(got[f"sigma2_{name}_{tag}"]),
                                       np.quantile(sig2, q), rtol=1e-4)
    steps = np.concatenate([np.abs(new[k]["rho"] - old[k]["rho"]).ravel() for k in old])
    np.testing.assert_allclose(float(got["rho_step_abs_mean"]), steps.mean(), rtol=1e-4)
    assert a2c.posterior_metrics({"conv1": {"w": jnp.zeros(2)}}, {"conv1": {"w": jnp.ones(2)}},
                                 "critic_") == {}
