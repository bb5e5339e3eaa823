"""Benchmark: Bayesian (moment-propagating) vs deterministic actor, forward and forward+backward.

    python experiments/bench_networks.py            # GPU default: B = 16 … 32768
    python experiments/bench_networks.py --quick    # CPU smoke run: small B, few repetitions
    python experiments/bench_networks.py --compute-dtypes float32,bfloat16 \
        --fusions none,grouped,block --sizes 1024,4096 --json out.json

For each batch size: median wall time of the jitted forward pass and of the jitted gradient of the
actor loss (Bayes: ELBO-weighted advantage loss with KL; DET: −A log π), and peak memory from the
compiled executable's ``memory_analysis()`` (arguments + outputs + temporaries − aliased), for DET
and for Bayes with each way of computing the mean and variance convs (``--fusions``: "none" two
convs, "grouped" one grouped conv, "block" one block-diagonal conv; ``agent.conv_fusion``), each
in every ``--compute-dtypes`` (``agent.compute_dtype``). Every variant of a batch size is compiled
first and the timed calls go round the variants in turn, so a load that comes and goes on a shared
machine touches all of them alike; the ratios (vs DET, vs float32, vs unfused) are of medians
measured side by side. Then the authors' full-covariance representation (per-channel spatial
covariance [B, C, HW, HW]) at B = 16: its compiled fwd+bwd memory, against the diagonal
implementation.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import _bench  # noqa: F401  (repo root on sys.path)
import jax
import jax.numpy as jnp

from bac.core import gaussian, variational
from bac.rl import convnet, losses, networks

GPU_SIZES = (16, 64, 256, 1024, 4096, 16384, 32768)
FUSIONS = ("none", "grouped", "block")
QUICK_SIZES = (16, 64, 256)


def _names(text: str, allowed: tuple, flag: str) -> tuple:
    names = tuple(x.strip() for x in text.split(",") if x.strip())
    bad = [x for x in names if x not in allowed]
    if bad or not names:
        raise SystemExit(f"{flag}: expected a comma list of {', '.join(allowed)}, got {text!r}")
    return names


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="CPU smoke run: small B, few reps")
    p.add_argument("--sizes", type=str, default=None, help="comma-separated batch sizes")
    p.add_argument("--layout", default="authors", choices=("authors", "paper"))
    p.add_argument("--reps", type=int, default=None, help="timed repetitions (median)")
    p.add_argument("--compute-dtypes", default="float32",
                   help="comma list of agent.compute_dtype values measured side by side "
                   "(float32,bfloat16)")
    p.add_argument("--fusions", default="none,grouped",
                   help="comma list of Bayes conv fusions (agent.conv_fusion): none,grouped,block")
    p.add_argument("--no-fused", action="store_true", help="only the unfused Bayes variant")
    p.add_argument("--no-fullcov", action="store_true", help="skip the full-covariance reference")
    p.add_argument("--fullcov-batch", type=int, default=16)
    p.add_argument("--fullcov-time", action="store_true",
                   help="also run (not only compile) the full-covariance reference")
    p.add_argument("--json", default=None, metavar="PATH", help="also write the numbers as JSON")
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
    args.compute_dtypes = _names(args.compute_dtypes, tuple(convnet.COMPUTE_DTYPES),
                                 "--compute-dtypes")
    args.fusions = ("none",) if args.no_fused else _names(args.fusions, FUSIONS, "--fusions")
    if "none" not in args.fusions:
        args.fusions = ("none", *args.fusions)  # the unfused variant is every ratio's baseline
    return args


def peak_bytes(compiled) -> int:
    """Peak device memory of a compiled executable (arguments + outputs + temporaries)."""
    ma = compiled.memory_analysis()
    if ma is None:
        return -1
    return (ma.argument_size_in_bytes + ma.output_size_in_bytes + ma.temp_size_in_bytes
            - ma.alias_size_in_bytes)


def make_loss(net):
    """Scalar actor loss for fwd+bwd timing (the loss the trainer would use for this kind)."""

    def loss(params, obs, actions, adv):
        mean, cov = net.apply(params, obs)
        if net.kind == "det":
            return losses.det_actor_loss(mean, actions, adv)[0]
        return losses.bayes_actor_loss(mean, cov, actions, adv, variational.kl(params))[0]

    return loss


def _call(fn, args) -> float:
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    return time.perf_counter() - t0


def time_compiled(fn, args, reps) -> float:
    """Median seconds per call (after one warm-up call)."""
    jax.block_until_ready(fn(*args))
    return statistics.median(_call(fn, args) for _ in range(reps))


def compile_variant(net, params, batch):
    """The compiled forward and gradient of ``net`` at ``batch``, with their arguments."""
    key = jax.random.PRNGKey(batch)
    obs = jax.random.uniform(key, (batch, 32, 32, 1), jnp.float32)
    actions = jax.random.randint(key, (batch,), 0, 3)
    adv = jax.random.normal(key, (batch,))
    fwd = jax.jit(net.apply).lower(params, obs).compile()
    grad = jax.jit(jax.grad(make_loss(net))).lower(params, obs, actions, adv).compile()
    return {"fwd": (fwd, (params, obs)), "fb": (grad, (params, obs, actions, adv)),
            "mem": peak_bytes(grad), "mem_fwd": peak_bytes(fwd)}


def measure_side_by_side(compiled: dict, reps: int) -> dict:
    """{variant: {"fwd", "fb" (median s), "mem", "mem_fwd"}}: each round times every variant
    once, in turn (after one warm-up call each)."""
    times = {name: {"fwd": [], "fb": []} for name in compiled}
    for c in compiled.values():
        for part in ("fwd", "fb"):
            jax.block_until_ready(c[part][0](*c[part][1]))
    for _ in range(reps):
        for name, c in compiled.items():
            for part in ("fwd", "fb"):
                times[name][part].append(_call(*c[part]))
    return {name: {"fwd": statistics.median(t["fwd"]), "fb": statistics.median(t["fb"]),
                   "mem": compiled[name]["mem"], "mem_fwd": compiled[name]["mem_fwd"]}
            for name, t in times.items()}


def measure(net, params, batch, reps):
    """One variant alone (the full-covariance comparison's diagonal side)."""
    return measure_side_by_side({"one": compile_variant(net, params, batch)}, reps)["one"]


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


def make_variants(args) -> dict:
    """{name: (net, params, meta)}: DET and Bayes (each fusion) in every compute dtype; the
    parameters are float32 and shared by every dtype and fusion of a kind."""
    params = {kind: networks.make_actor(kind, args.layout).init(jax.random.PRNGKey(0))
              for kind in ("det", "bayes")}
    variants = {}
    for dtype in args.compute_dtypes:
        for kind, fusion in [("det", "none")] + [("bayes", f) for f in args.fusions]:
            name = kind if kind == "det" else f"bayes-{fusion}"
            net = networks.make_actor(kind, args.layout, fuse=fusion, compute_dtype=dtype)
            variants[f"{name}/{dtype}"] = (net, params[kind], {
                "variant": name, "kind": kind, "fusion": fusion, "compute_dtype": dtype})
    return variants


def _ratio(a, b):
    return round(a / b, 3) if b else None


def rows_with_ratios(batch: int, res: dict, variants: dict, dtype0: str) -> list[dict]:
    """One row per variant: times, memory, and the ratios of its time to DET in the same dtype,
    to the same variant in ``dtype0`` (the first dtype) and to unfused Bayes in the same dtype."""
    rows = []
    for name, r in res.items():
        meta = variants[name][2]
        dt, var = meta["compute_dtype"], meta["variant"]
        ref = {"det": res[f"det/{dt}"], "f32": res[f"{var}/{dtype0}"],
               "unfused": res.get(f"bayes-none/{dt}") if meta["kind"] == "bayes" else None}
        row = {"batch": batch, **meta, "fwd_ms": round(1e3 * r["fwd"], 4),
               "fb_ms": round(1e3 * r["fb"], 4), "mem_mb": round(r["mem"] / 2**20, 2),
               "mem_fwd_mb": round(r["mem_fwd"] / 2**20, 2),
               "fb_ksamples_per_s": round(batch / r["fb"] / 1e3, 2)}
        for key, base in ref.items():
            for part in ("fwd", "fb"):
                row[f"{part}_vs_{key}"] = None if base is None else _ratio(r[part], base[part])
        row["mem_vs_det"] = _ratio(r["mem"], ref["det"]["mem"])
        rows.append(row)
    return rows


def _fmt(x, spec):
    return f"{'—':>{spec.split('.')[0]}}" if x is None else f"{x:{spec}}"


def print_rows(rows: list[dict], dtype0: str) -> None:
    for r in rows:
        print(f"{r['batch']:>6} {r['variant']:>13} {r['compute_dtype']:>8} | "
              f"{r['fwd_ms']:>9.3f} {r['fb_ms']:>10.3f} {r['mem_mb']:>8.1f} | "
              f"{r['fwd_vs_det']:>6.2f} {r['fb_vs_det']:>6.2f} {r['mem_vs_det']:>6.2f} | "
              f"{_fmt(r['fwd_vs_f32'], '6.2f')} {_fmt(r['fb_vs_f32'], '6.2f')} | "
              f"{_fmt(r['fwd_vs_unfused'], '6.2f')} {_fmt(r['fb_vs_unfused'], '6.2f')} | "
              f"{r['fb_ksamples_per_s']:>8.2f}", flush=True)


def main(argv=None) -> int:
    args = parse_args(argv)
    dev = jax.devices()[0]
    dtype0 = args.compute_dtypes[0]
    print(f"device: {dev.platform} {dev.device_kind}  jax {jax.__version__}  layout={args.layout}"
          f"  (median of {args.reps} side-by-side rounds)")
    variants = make_variants(args)
    header = (f"{'B':>6} {'variant':>13} {'dtype':>8} | {'fwd ms':>9} {'fwd+bwd ms':>10} "
              f"{'mem MB':>8} | {'÷ DET (same dtype) fwd, fb, mem':>20} | "
              f"{'÷ ' + dtype0 + ' fwd, fb':>13} | {'÷ unfused fwd, fb':>13} | "
              f"{'fb ksamp/s':>8}")
    print(header)
    print("-" * len(header))
    results = {"device": f"{dev.platform} {dev.device_kind}", "jax": jax.__version__,
               "layout": args.layout, "reps": args.reps, "compute_dtypes": args.compute_dtypes,
               "fusions": args.fusions, "rows": []}
    medians = {}
    for batch in args.sizes:
        compiled = {name: compile_variant(net, params, batch)
                    for name, (net, params, _) in variants.items()}
        res = measure_side_by_side(compiled, args.reps)
        del compiled
        medians[batch] = res
        rows = rows_with_ratios(batch, res, variants, dtype0)
        print_rows(rows, dtype0)
        results["rows"] += rows
        if args.json:  # after every batch size: a run cut short keeps what it measured
            Path(args.json).write_text(json.dumps(results, indent=1) + "\n")

    if not args.no_fullcov:
        fb = args.fullcov_batch
        ref = fullcov_memory(args.layout, fb, args.fullcov_time)
        name = f"bayes-none/{dtype0}"
        mine = medians.get(fb, {}).get(name) or measure(*variants[name][:2], fb, 3)
        print(f"\nfull-covariance reference at B={fb}: fwd+bwd peak {ref['mem'] / 2**20:.1f} MB "
              f"(fwd {ref['mem_fwd'] / 2**20:.1f} MB) vs diagonal ({dtype0}) "
              f"{mine['mem'] / 2**20:.2f} MB (fwd {mine['mem_fwd'] / 2**20:.2f} MB): "
              f"{ref['mem'] / mine['mem']:.0f}× less fwd+bwd, "
              f"{ref['mem_fwd'] / mine['mem_fwd']:.0f}× less fwd")
        if "fb" in ref:
            print(f"  full-cov fwd+bwd {1e3 * ref['fb']:.1f} ms vs diagonal {1e3 * mine['fb']:.3f} "
                  f"ms; max |Δp| {ref['max_abs_diff_p']:.2e}, max |Δcov| "
                  f"{ref['max_abs_diff_cov']:.2e}")
        results["fullcov"] = {"batch": fb, **{k: v for k, v in ref.items()},
                              "diagonal_mem": mine["mem"], "diagonal_mem_fwd": mine["mem_fwd"]}
        if args.json:
            Path(args.json).write_text(json.dumps(results, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
