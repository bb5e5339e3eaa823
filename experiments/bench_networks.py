"""Benchmark: Bayesian (moment-propagating) vs deterministic actor, forward and forward+backward.

    python experiments/bench_networks.py            # GPU default: B = 16 … 32768
    python experiments/bench_networks.py --quick    # CPU smoke run: small B, few repetitions

For each batch size: median wall time of the jitted forward pass and of the jitted gradient of the
actor loss (Bayes: ELBO-weighted advantage loss with KL; DET: −A log π), and peak memory from the
compiled executable's ``memory_analysis()`` (arguments + outputs + temporaries − aliased), for DET,
Bayes (separate mean/variance convs) and Bayes with the fused grouped conv. Then the authors'
full-covariance representation (per-channel spatial covariance [B, C, HW, HW]) at B = 16: its
compiled fwd+bwd memory, against the diagonal implementation.
"""

from __future__ import annotations

import argparse
import statistics
import time

import _repo_path  # noqa: F401  (repo root on sys.path)
import jax
import jax.numpy as jnp

from bac.core import gaussian, variational
from bac.rl import losses, networks

GPU_SIZES = (16, 64, 256, 1024, 4096, 16384, 32768)
QUICK_SIZES = (16, 64, 256)


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="CPU smoke run: small B, few reps")
    p.add_argument("--sizes", type=str, default=None, help="comma-separated batch sizes")
    p.add_argument("--layout", default="authors", choices=("authors", "paper"))
    p.add_argument("--reps", type=int, default=None, help="timed repetitions (median)")
    p.add_argument("--no-fused", action="store_true", help="skip the fused-conv Bayes variant")
    p.add_argument("--no-fullcov", action="store_true", help="skip the full-covariance reference")
    p.add_argument("--fullcov-batch", type=int, default=16)
    p.add_argument("--fullcov-time", action="store_true",
                   help="also run (not only compile) the full-covariance reference")
    args = p.parse_args(argv)
    if args.sizes:
        try:
            args.sizes = tuple(int(s) for s in args.sizes.split(","))
        except ValueError as e:
            raise SystemExit(f"--sizes: expected comma-separated integers ({e})") from None
    else:
        args.sizes = QUICK_SIZES if args.quick else GPU_SIZES
    if args.reps is None:
        args.reps = 3 if args.quick else 20
    return args


def peak_bytes(compiled) -> int:
    """Peak device memory of a compiled executable (arguments + outputs + temporaries)."""
    ma = compiled.memory_analysis()
    if ma is None:
        return -1
    return (ma.argument_size_in_bytes + ma.output_size_in_bytes + ma.temp_size_in_bytes
            - ma.alias_size_in_bytes)


def time_compiled(fn, args, reps) -> float:
    """Median seconds per call (after one warm-up call)."""
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def make_loss(net):
    """Scalar actor loss for fwd+bwd timing (the loss the trainer would use for this kind)."""

    def loss(params, obs, actions, adv):
        mean, cov = net.apply(params, obs)
        if net.kind == "det":
            return losses.det_actor_loss(mean, actions, adv)[0]
        return losses.bayes_actor_loss(mean, cov, actions, adv, variational.kl(params))[0]

    return loss


def measure(net, params, batch, reps):
    key = jax.random.PRNGKey(batch)
    obs = jax.random.uniform(key, (batch, 32, 32, 1), jnp.float32)
    actions = jax.random.randint(key, (batch,), 0, 3)
    adv = jax.random.normal(key, (batch,))
    fwd = jax.jit(net.apply).lower(params, obs).compile()
    grad = jax.jit(jax.grad(make_loss(net))).lower(params, obs, actions, adv).compile()
    return {
        "fwd": time_compiled(fwd, (params, obs), reps),
        "fb": time_compiled(grad, (params, obs, actions, adv), reps),
        "mem": peak_bytes(grad),
        "mem_fwd": peak_bytes(fwd),
    }


# ----------------------------------------------------------------------------- full covariance


def _diag_embed(v):
    """[B, H, W, C] variances -> [B, C, HW, HW] per-channel spatial covariance (diagonal)."""
    b, h, w, c = v.shape
    flat = jnp.transpose(v.reshape(b, h * w, c), (0, 2, 1))
    return flat[..., :, None] * jnp.eye(h * w, dtype=v.dtype)


def _cov_diag(cov, hw_c):
    b, c = cov.shape[:2]
    h, w = hw_c
    return jnp.transpose(jnp.diagonal(cov, axis1=2, axis2=3), (0, 2, 1)).reshape(b, h, w, c)


def fullcov_actor(cfg, params, obs):
    """The authors' representation: every layer stores [B, C, HW, HW]; convs read its diagonal.

    Elementwise maps scale it by g gᵀ, batch norm by 1/(σ_b² + eps), pooling selects rows and
    columns at the argmax of the mean (one-hot selection matrices). Eval mode (no dropout).
    """
    m = obs
    b = obs.shape[0]
    cov = jnp.zeros((b, 1, 32 * 32, 32 * 32), obs.dtype)
    for i, s in enumerate(cfg.convs):
        lay = params[f"conv{i + 1}"]
        v = _cov_diag(cov, m.shape[1:3]) if i else None
        m, v = gaussian.conv2d(m, v, lay["mean"], variational.variance(lay), s.stride, s.padding)
        cov = _diag_embed(v)
        neg = jnp.minimum(m, 0.0)
        g = jnp.where(m > 0, 1.0, jnp.exp(neg))
        m = jnp.where(m > 0, m, jnp.expm1(neg))
        gf = jnp.transpose(g.reshape(b, -1, g.shape[-1]), (0, 2, 1))
        cov = cov * gf[..., :, None] * gf[..., None, :]
        mu, var = gaussian.batch_stats(m)
        m = (m - mu) / jnp.sqrt(var + cfg.bn_eps)
        cov = cov / (var.reshape(1, -1, 1, 1) + cfg.bn_eps)
        if s.pool:
            h, w, c = m.shape[1:]
            pm, _ = gaussian.max_pool(m, m, 2, 2, "SAME")
            oh, ow = pm.shape[1:3]
            # One-hot selection S[b, c, out, in] of the argmax position within each window.
            pos = jnp.arange(h * w).reshape(1, h, w, 1).astype(m.dtype)
            _, src = gaussian.max_pool(m, jnp.broadcast_to(pos, m.shape), 2, 2, "SAME")
            src = jnp.transpose(src.reshape(b, oh * ow, c), (0, 2, 1)).astype(jnp.int32)
            sel = jax.nn.one_hot(src, h * w, dtype=m.dtype)
            cov = jnp.einsum("bcoi,bcij,bcpj->bcop", sel, cov, sel)
            m = pm
    x = m.reshape(b, -1)
    v = _cov_diag(cov, m.shape[1:3]).reshape(b, -1)
    fc = params["fc"]
    lm, lc = gaussian.dense_cov(x, v, fc["mean"], variational.variance(fc))
    return gaussian.softmax(lm, lc)


def fullcov_memory(layout, batch, run):
    net = networks.make_actor("bayes", layout)
    params = net.init(jax.random.PRNGKey(0))
    obs = jax.random.uniform(jax.random.PRNGKey(1), (batch, 32, 32, 1))
    actions, adv = jnp.zeros((batch,), jnp.int32), jnp.ones((batch,))

    def loss(p, o):
        mean, cov = fullcov_actor(net.config, p, o)
        return losses.bayes_actor_loss(mean, cov, actions, adv, variational.kl(p))[0]

    fwd = jax.jit(lambda p, o: fullcov_actor(net.config, p, o)).lower(params, obs).compile()
    grad = jax.jit(jax.grad(loss)).lower(params, obs).compile()
    out = {"mem": peak_bytes(grad), "mem_fwd": peak_bytes(fwd)}
    if run:
        out["fb"] = time_compiled(grad, (params, obs), 3)
        diag_p, diag_c = jax.jit(net.apply)(params, obs)
        ref_p, ref_c = fwd(params, obs)
        out["max_abs_diff_cov"] = float(jnp.max(jnp.abs(diag_c - ref_c)))
        out["max_abs_diff_p"] = float(jnp.max(jnp.abs(diag_p - ref_p)))
    return out


def main(argv=None) -> int:
    args = parse_args(argv)
    dev = jax.devices()[0]
    print(f"device: {dev.platform} {dev.device_kind}  jax {jax.__version__}  layout={args.layout}")
    variants = [("det", networks.make_actor("det", args.layout)),
                ("bayes", networks.make_actor("bayes", args.layout, fuse=False))]
    if not args.no_fused:
        variants.append(("bayes_fused", networks.make_actor("bayes", args.layout, fuse=True)))
    params = {name: net.init(jax.random.PRNGKey(0)) for name, net in variants}
    header = (f"{'B':>6} | {'fwd ms det':>10} {'bayes':>8} {'ratio':>6} | {'fwd+bwd det':>11} "
              f"{'bayes':>8} {'ratio':>6} | {'mem MB det':>10} {'bayes':>8} {'ratio':>6}")
    if not args.no_fused:
        header += f" | {'fused fwd':>9} {'fb':>6} {'mem':>6} (ratios)"
    header += f" | {'det ksamp/s fwd':>15} {'fb':>8}"
    print(header)
    print("-" * len(header))
    results = {}
    for batch in args.sizes:
        res = {name: measure(net, params[name], batch, args.reps) for name, net in variants}
        results[batch] = res
        d, b = res["det"], res["bayes"]
        line = (f"{batch:>6} | {1e3 * d['fwd']:>10.3f} {1e3 * b['fwd']:>8.3f} "
                f"{b['fwd'] / d['fwd']:>6.2f} | {1e3 * d['fb']:>11.3f} {1e3 * b['fb']:>8.3f} "
                f"{b['fb'] / d['fb']:>6.2f} | {d['mem'] / 2**20:>10.1f} {b['mem'] / 2**20:>8.1f} "
                f"{b['mem'] / d['mem']:>6.2f}")
        if not args.no_fused:
            f = res["bayes_fused"]
            line += (f" | {f['fwd'] / d['fwd']:>9.2f} {f['fb'] / d['fb']:>6.2f} "
                     f"{f['mem'] / d['mem']:>6.2f}         ")
        line += f" | {batch / d['fwd'] / 1e3:>15.1f} {batch / d['fb'] / 1e3:>8.1f}"
        print(line, flush=True)

    if not args.no_fullcov:
        fb = args.fullcov_batch
        ref = fullcov_memory(args.layout, fb, args.fullcov_time)
        mine = results.get(fb, {}).get("bayes") or measure(variants[1][1], params["bayes"], fb, 3)
        print(f"\nfull-covariance reference at B={fb}: fwd+bwd peak {ref['mem'] / 2**20:.1f} MB "
              f"(fwd {ref['mem_fwd'] / 2**20:.1f} MB) vs diagonal {mine['mem'] / 2**20:.2f} MB "
              f"(fwd {mine['mem_fwd'] / 2**20:.2f} MB): {ref['mem'] / mine['mem']:.0f}× less "
              f"fwd+bwd, {ref['mem_fwd'] / mine['mem_fwd']:.0f}× less fwd")
        if "fb" in ref:
            print(f"  full-cov fwd+bwd {1e3 * ref['fb']:.1f} ms vs diagonal {1e3 * mine['fb']:.3f} "
                  f"ms; max |Δp| {ref['max_abs_diff_p']:.2e}, max |Δcov| "
                  f"{ref['max_abs_diff_cov']:.2e}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
