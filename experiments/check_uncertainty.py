"""How good is the propagated uncertainty? Moment propagation vs Monte Carlo over sampled weights.

    python experiments/check_uncertainty.py                 # authors' layout, 10k samples
    python experiments/check_uncertainty.py --samples 2000 --levels 1e-3
    python experiments/check_uncertainty.py --softmax taylor,mean_field   # the two softmaxes

For a batch of observations, the actor's propagated predictive mean and variance of the action
probabilities are compared with Monte Carlo over posterior weight samples (each sample is a
deterministic network). Batch norm: "frozen" uses, for every weight sample, the batch statistics
of the mean pass (the model that moment propagation assumes, isolating the first-order Taylor and
mean-field errors); "live" lets every weight sample use its own batch statistics (the stochastic
network the posterior actually defines). Levels are posterior variances σ² (ρ = softplus⁻¹(σ²));
"authors" means ρ = −6.9 (σ² ≈ 1e-3). ``--softmax`` lists the softmax moment approximations to
compare against the same Monte Carlo draws: "taylor" (the paper's first order) and "mean_field"
(``bac.core.gaussian.softmax_mean_field``, variances bounded by p(1 − p)).

On a trained agent (``--run DIR``, a run directory): the observations are real, the first
``--batch`` starts of the evaluation spawn table (``bac.eval.sweep.make_eval_reset``), clean and
with the evaluation's Gaussian depth noise at each of ``--sigmas`` metres (one fixed draw per
level). For Taylor and mean-field it reports the propagated / Monte Carlo variance ratio over
every state × action (median, p10, p90) and the Spearman rank correlation over the states of
the greedy action's variance (how well each method orders the states' uncertainty), batch
norm frozen at the mean pass:

    python experiments/check_uncertainty.py --run experiments/results/pilot-cpu/train-bayes \
        --samples 2000 --batch 128 --sigmas 0,0.5,1,2
"""

from __future__ import annotations

import argparse
import functools
import time

import jax
import jax.numpy as jnp
import numpy as np
from _bench import spawn_observations  # experiments/_bench.py (the repository root on sys.path)

from bac.core import gaussian, variational
from bac.rl import networks


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", default=None, help="a trained run directory (real observations)")
    p.add_argument("--sigmas", default="0,0.5,1,2",
                   help="--run: Gaussian depth-noise levels in metres (0 = clean)")
    p.add_argument("--json", default=None, help="--run: also write the summary here (JSON)")
    p.add_argument("--layout", default="authors", choices=("authors", "paper"))
    p.add_argument("--samples", type=int, default=10_000)
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--chunk", type=int, default=250, help="weight samples per jitted chunk")
    p.add_argument("--levels", default="1e-5,authors,1e-2",
                   help="comma-separated posterior variances, or 'authors' (rho = -6.9)")
    p.add_argument("--bn", default="frozen,live", help="comma-separated: frozen, live")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--rows", type=int, default=6, help="observations shown in detail")
    p.add_argument("--softmax", default="taylor,mean_field",
                   help="comma-separated softmax moments: taylor, mean_field")
    args = p.parse_args(argv)
    for name in args.softmax.split(","):
        if name not in gaussian.SOFTMAX_MOMENTS:
            raise SystemExit(f"--softmax: unknown {name!r} ({', '.join(gaussian.SOFTMAX_MOMENTS)})")
    for mode in args.bn.split(","):
        if mode not in ("frozen", "live"):
            raise SystemExit(f"--bn: unknown mode {mode!r} (frozen, live)")
    return args


def observations(key, batch):
    """Depth-like images in [0, 1]: a random horizontal ramp, a random 'wall' band, noise."""
    k1, k2, k3, k4 = jax.random.split(key, 4)
    cols = jnp.linspace(0.0, 1.0, 32)
    slope = jax.random.uniform(k1, (batch, 1, 1), minval=-1, maxval=1)
    base = 0.5 + 0.4 * slope * (cols[None, None, :] - 0.5)
    start = jax.random.randint(k2, (batch, 1, 1), 0, 24)
    band = (cols[None, None, :] * 31 >= start) & (cols[None, None, :] * 31 < start + 8)
    near = jax.random.uniform(k3, (batch, 1, 1), minval=0.05, maxval=0.3)
    img = jnp.where(band, near, base) * jnp.ones((batch, 32, 32))
    img = img + 0.02 * jax.random.normal(k4, img.shape)
    return jnp.clip(img, 0.0, 1.0)[..., None]


@functools.partial(jax.jit, static_argnums=0)
def _mc_chunk(cfg, params, obs, bn_stats, keys):
    """Sums of the probabilities and of their squares over the weight samples of ``keys``."""
    def one(k):
        w = variational.sample(k, params)
        return networks.actor_forward(cfg, w, obs, bn_stats=bn_stats)[0]

    probs = jax.lax.map(one, keys)  # sequential: vmap over weights makes grouped convs
    return probs.sum(0), (probs * probs).sum(0)


def monte_carlo(cfg, params, obs, key, samples, chunk, bn_stats):
    """Mean and variance over weight samples of the action probabilities: ([B, A], [B, A]).
    One compilation serves every call with the same shapes (obs is an argument)."""
    keys = jax.random.split(key, samples).reshape(-1, chunk, 2)
    s1 = s2 = 0.0
    for ks in keys:
        a, b = _mc_chunk(cfg, params, obs, bn_stats, ks)
        s1, s2 = s1 + np.asarray(a, np.float64), s2 + np.asarray(b, np.float64)
    mean = s1 / samples
    return mean, (s2 / samples - mean * mean) * samples / (samples - 1)


def rel(a, b):
    return np.abs(a - b) / np.maximum(np.abs(b), 1e-12)


def spearman(a, b) -> float:
    """Spearman rank correlation of two 1-D arrays (mid-ranks for ties)."""
    def ranks(x):
        _, inv, counts = np.unique(x, return_inverse=True, return_counts=True)
        return (np.cumsum(counts) - 0.5 * (counts - 1))[inv]
    ra, rb = ranks(np.asarray(a, np.float64)), ranks(np.asarray(b, np.float64))
    ra, rb = ra - ra.mean(), rb - rb.mean()
    denom = np.sqrt((ra * ra).sum() * (rb * rb).sum())
    return float((ra * rb).sum() / denom) if denom > 0 else float("nan")


def pick_all(a):
    return np.arange(len(a))


def check_run(args) -> list[dict]:
    """Propagated vs Monte Carlo variances of a trained Bayes actor on real observations."""
    import bac
    from bac.base.errors import UserError
    from bac.rl import perturb

    try:
        agent = bac.load(args.run)
    except UserError as e:
        raise SystemExit(f"--run: {e}") from None
    if agent.config.agent.kind != "bayes":
        raise SystemExit(f"--run {args.run}: holds a {agent.config.agent.kind!r} actor; "
                         "the check needs a Bayes actor")
    env = agent.make_env()
    cfg, params = agent.actor.config, agent.actor_params
    clean = spawn_observations(env, args.batch, args.seed)
    rows = []
    print(f"run={args.run} samples={args.samples} states={args.batch} "
          f"device={jax.devices()[0].platform}")
    print(f"{'sigma m':>7} {'method':>10} | {'prop/MC med':>11} {'p10':>9} {'p90':>9} | "
          f"{'Spearman':>8} | {'var prop med':>12} {'var MC med':>10}")
    clean_var = {}
    for i, sigma in enumerate(float(x) for x in args.sigmas.split(",")):
        obs = clean if sigma == 0 else perturb.gaussian_metres(
            jax.random.PRNGKey(1000 + i), clean, jnp.float32(sigma), env.max_depth)[0]
        logit_m, logit_c, stats = networks.actor_forward(cfg, params, obs, return_logits=True,
                                                         return_bn_stats=True)
        mc_p, mc_v = monte_carlo(cfg, params, obs, jax.random.PRNGKey(args.seed + 7),
                                 args.samples, args.chunk, stats)
        greedy = np.argmax(mc_p, axis=-1)
        p_act = np.asarray(gaussian.SOFTMAX_MOMENTS[cfg.softmax](logit_m, logit_c)[0])
        act = np.argmax(p_act, axis=-1)  # the greedy action the evaluation takes
        print(f"  sigma {sigma:g} m: greedy actions {np.bincount(act, minlength=3).tolist()}, "
              f"median max p {np.median(p_act.max(-1)):.4f}, "
              f"median logit var (greedy) "
              f"{np.median(np.asarray(logit_c)[pick_all(act), act, act]):.3g}")
        for name in ("taylor", "mean_field"):
            _, cov = gaussian.SOFTMAX_MOMENTS[name](logit_m, logit_c)
            var = np.asarray(jnp.diagonal(cov, axis1=1, axis2=2), np.float64)
            ratio = (var / np.maximum(mc_v, 1e-30)).ravel()
            pick = np.arange(var.shape[0])
            row = {"sigma_m": sigma, "method": name,
                   "ratio_median": float(np.median(ratio)),
                   "ratio_p10": float(np.quantile(ratio, 0.1)),
                   "ratio_p90": float(np.quantile(ratio, 0.9)),
                   "spearman": spearman(var[pick, greedy], mc_v[pick, greedy]),
                   "var_median": float(np.median(var)), "mc_var_median": float(np.median(mc_v))}
            row["greedy_var_median"] = float(np.median(var[pick, act]))
            if sigma == 0:
                clean_var[name] = var[pick, act]
            else:  # paired: the same states' clean greedy-action variance
                row["paired_auroc"] = float(np.mean(var[pick, act] > clean_var[name])
                                            + 0.5 * np.mean(var[pick, act] == clean_var[name]))
            rows.append(row)
            print(f"{sigma:>7g} {name:>10} | {row['ratio_median']:>11.3g} "
                  f"{row['ratio_p10']:>9.3g} {row['ratio_p90']:>9.3g} | "
                  f"{row['spearman']:>8.3f} | {row['var_median']:>12.3e} "
                  f"{row['mc_var_median']:>10.3e}")
    if "taylor" in clean_var and "mean_field" in clean_var:
        thr = agent.config.agent.override_threshold
        q = float(np.mean(clean_var["taylor"] <= thr))
        mf = float(np.quantile(clean_var["mean_field"], min(q, 1.0)))
        print(f"override: the Taylor threshold {thr:g} is the {100 * q:.1f}th percentile of the "
              f"clean greedy-action Taylor variance; that percentile of the mean-field one is "
              f"{mf:.3g}")
        rows.append({"override_threshold": thr, "taylor_quantile": q, "mean_field_at": mf})
    return rows


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.samples % args.chunk:
        raise SystemExit("--samples: must be a multiple of --chunk")
    if args.run is not None:
        rows = check_run(args)
        if args.json:
            import json
            from pathlib import Path

            Path(args.json).write_text(json.dumps(rows, indent=2) + "\n")
        return 0
    jax.config.update("jax_enable_x64", False)
    key = jax.random.PRNGKey(args.seed)
    k_obs, k_init, k_mc = jax.random.split(key, 3)
    obs = observations(k_obs, args.batch)
    print(f"layout={args.layout} samples={args.samples} batch={args.batch} "
          f"device={jax.devices()[0].platform}")
    summary = []
    variants = args.softmax.split(",")
    for level in args.levels.split(","):
        rho = -6.9 if level == "authors" else variational.softplus_inverse(float(level))
        nets = {v: networks.make_actor("bayes", args.layout, rho_init=rho, softmax=v)
                for v in variants}
        params = nets[variants[0]].init(k_init)  # the softmax choice does not change params
        var_w = float(jax.nn.softplus(rho))
        props = {}
        for v, net in nets.items():
            p, cov, stats = networks.actor_forward(net.config, params, obs,
                                                   return_bn_stats=True)
            props[v] = (np.asarray(p, np.float64),
                        np.asarray(jnp.diagonal(cov, axis1=1, axis2=2), np.float64))
        cfg0 = nets[variants[0]].config
        for mode in args.bn.split(","):
            t0 = time.time()
            mc_p, mc_v = monte_carlo(cfg0, params, obs, k_mc, args.samples, args.chunk,
                                     stats if mode == "frozen" else None)
            dt = time.time() - t0
            se = np.sqrt(mc_v / args.samples)  # standard error of the MC mean
            for v, (p, var) in props.items():
                e_mean, ratio = rel(p, mc_p), var / np.maximum(mc_v, 1e-30)
                print(f"\nσ²_w = {var_w:.3g} (rho {rho:.2f}), batch norm {mode}, softmax {v}, "
                      f"MC {dt:.0f} s")
                print(f"{'obs':>3} {'act':>3} | {'p prop':>8} {'p MC':>8} {'rel err':>8} | "
                      f"{'var prop':>10} {'var MC':>10} {'prop/MC':>8}")
                for i in range(min(args.rows, args.batch)):
                    for a in range(p.shape[1]):
                        print(f"{i:>3} {a:>3} | {p[i, a]:>8.4f} {mc_p[i, a]:>8.4f} "
                              f"{e_mean[i, a]:>8.3f} | {var[i, a]:>10.3e} {mc_v[i, a]:>10.3e} "
                              f"{ratio[i, a]:>8.3g}")
                summary.append((var_w, mode, v, np.median(e_mean), np.max(np.abs(p - mc_p)),
                                np.median(ratio), np.min(ratio), np.max(ratio),
                                np.max(np.abs(var - mc_v)), np.median(var), np.median(mc_v),
                                np.max(var), np.max(se)))
    print("\nsummary over all observations × actions (a probability's variance is ≤ 0.25)")
    print(f"{'σ²_w':>8} {'BN':>6} {'softmax':>10} | {'mean rel err med':>16} {'max |Δp|':>8} | "
          f"{'var prop/MC med':>15} {'min':>8} {'max':>8} {'max |Δvar|':>10} | "
          f"{'var prop med':>12} {'var MC med':>10} {'var prop max':>12} | {'MC se(p)':>8}")
    for r in summary:
        print(f"{r[0]:>8.3g} {r[1]:>6} {r[2]:>10} | {r[3]:>16.3g} {r[4]:>8.3g} | {r[5]:>15.3g} "
              f"{r[6]:>8.3g} {r[7]:>8.3g} {r[8]:>10.3g} | {r[9]:>12.3e} {r[10]:>10.3e} "
              f"{r[11]:>12.3e} | {r[12]:>8.2e}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
