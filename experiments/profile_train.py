"""Where the time of one training update goes: its parts timed side by side, plus a trace.

  python experiments/profile_train.py --config experiments/paper_bayes.toml --num-envs 4096 \
      --json out.json [--trace DIR]

Parts, each jitted alone on the same data and timed after compilation (median of repeats):
env step x T (random actions), actor forward x T (the rollout's share), rollout (env + actor +
critic on final_obs), critic value-and-grad, actor value-and-grad, and the whole update. With
``--trace DIR`` a ``jax.profiler`` trace of a few updates is written (Perfetto JSON) and its device
ops are summed by name, so the hottest kernels are listed too.

Each part also gets XLA's own operation count of its compiled program (``cost_analysis``
flops) and the rate it ran at, next to the rate of one large float32 matrix product measured
in the same run (``matmul_gflops``): how far a part is from what the cores can do arithmetically.
XLA counts a loop's body once, so the parts that loop over the T rollout steps report one step's
flops; ``update_gflop_loops_counted`` adds the other T - 1.
"""

from __future__ import annotations

import argparse
import gzip
import json
import statistics
import sys
import time
from collections import defaultdict
from pathlib import Path

import jax
import jax.numpy as jnp

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bac import build  # noqa: E402
from bac.base import config  # noqa: E402
from bac.rl import a2c  # noqa: E402
from bac.rl import rollout as rollout_mod  # noqa: E402


def _time(fn, *args, repeats: int = 5) -> tuple[float, float, float | None]:
    """(compile+first call seconds, median seconds of ``repeats`` further calls, XLA's flop
    count of the compiled program or None where the backend gives none)."""
    t = time.perf_counter()
    compiled = fn.lower(*args).compile()
    jax.block_until_ready(compiled(*args))
    first = time.perf_counter() - t
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - t)
    return first, statistics.median(times), _flops(compiled)


def _flops(compiled) -> float | None:
    cost = compiled.cost_analysis()
    if isinstance(cost, list | tuple):  # older JAX: one dict per program
        cost = cost[0] if cost else None
    flops = (cost or {}).get("flops")
    return float(flops) if flops is not None and flops >= 0 else None


def matmul_gflops(n: int = 1024, repeats: int = 5) -> float:
    """GFLOP/s of one float32 [n, n] @ [n, n] product (2 n³ flops), best of ``repeats``."""
    a = jax.random.normal(jax.random.PRNGKey(0), (n, n), jnp.float32)
    mm = jax.jit(lambda x: x @ x)
    jax.block_until_ready(mm(a))
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(mm(a))
        best = min(best, time.perf_counter() - t)
    return 2 * n**3 / best / 1e9


def parts(cfg: config.Config, repeats: int) -> dict:
    comp = build.build(cfg)
    trainer = a2c.make_train(cfg, comp.env, comp.actor, comp.critic)
    ts = jax.jit(trainer.init)(jax.random.PRNGKey(0))
    a = cfg.agent
    rollout = rollout_mod.make_rollout(cfg, comp.env, comp.actor, comp.critic)
    step_envs = jax.vmap(comp.env.step)
    n, t_len = cfg.train.num_envs, a.rollout_steps

    @jax.jit
    def env_only(env_state, key):
        def body(s, k):
            act = jax.random.randint(k, (n,), 0, comp.env.num_actions)
            s, obs, r, d, info = step_envs(s, act)
            return s, r
        return jax.lax.scan(body, env_state, jax.random.split(key, t_len))[1]

    @jax.jit
    def actor_fwd(params, obs):
        return jax.lax.map(lambda o: comp.actor.apply(params, o), obs)

    roll = jax.jit(rollout)
    roll_args = (ts.actor_params, ts.critic_params, ts.env_state, ts.obs, ts.key)
    first, med, flops = _time(roll, *roll_args, repeats=repeats)
    out = {"rollout": _part(first, med, flops)}
    _, _, traj = roll(*roll_args)
    flat_obs = traj.obs.reshape((-1,) + traj.obs.shape[2:])
    targets = jnp.zeros(flat_obs.shape[0], jnp.float32)
    adv = jnp.ones(traj.action.shape, jnp.float32)
    critic_loss = a2c.make_critic_loss(cfg, comp.critic)
    actor_grads = a2c.make_actor_grads(cfg, comp.actor)

    # The rollout's arrays are arguments, not closed-over constants: XLA would constant-fold
    # the first layers over them (minutes of compilation, and a program that is not the
    # trainer's).
    @jax.jit
    def critic_grad(params, flat_obs, targets):
        return jax.value_and_grad(lambda p: critic_loss(p, flat_obs, targets, jnp.float32(0.0)),
                                  has_aux=True)(params)

    @jax.jit
    def actor_grad(params, obs, action, adv):
        return actor_grads(params, obs, action, adv, (jnp.float32(0.0), jnp.float32(0.0)))

    update = jax.jit(trainer.update)
    for name, fn, args in (
        ("env_step_x_T", env_only, (ts.env_state, ts.key)),
        ("actor_forward_x_T", actor_fwd, (ts.actor_params, traj.obs)),
        ("critic_value_and_grad", critic_grad, (ts.critic_params, flat_obs, targets)),
        ("actor_value_and_grad", actor_grad, (ts.actor_params, traj.obs, traj.action, adv)),
        ("update", update, (ts,)),
    ):
        out[name] = _part(*_time(fn, *args, repeats=repeats))
        gflops = out[name]["gflop_per_s"]
        print(f"{name:24s} compile+first {out[name]['first_call_s']:7.2f} s   median "
              f"{out[name]['median_s'] * 1e3:9.2f} ms"
              + ("" if gflops is None else f"   {gflops:7.2f} GFLOP/s"), flush=True)
    total = out["update"]["median_s"]
    for name in out:
        out[name]["share_of_update"] = out[name]["median_s"] / total
    out["matmul_gflops"] = matmul_gflops()
    if out["update"]["gflop"] is not None:
        # XLA counts a loop's body once: the rollout's T steps (env step + actor forward) are
        # added T - 1 more times from the two per-step parts (each also one loop body).
        step = out["env_step_x_T"]["gflop"] + out["actor_forward_x_T"]["gflop"]
        gflop = out["update"]["gflop"] + (t_len - 1) * step
        out["update_gflop_loops_counted"] = gflop
        out["update_gflop_per_s"] = gflop / total
        out["update_arithmetic_floor_s"] = gflop / out["matmul_gflops"]  # at the matmul's rate
        print(f"update: {gflop:.3f} GFLOP (XLA's count, loops unrolled), "
              f"{gflop / total:.2f} GFLOP/s against {out['matmul_gflops']:.1f} for a float32 "
              "matmul on the same cores", flush=True)
    out["env_steps_per_update"] = n * t_len
    out["update_env_steps_per_s"] = n * t_len / total
    return out, (update, ts)


def _part(first: float, median: float, flops: float | None) -> dict:
    return {"first_call_s": first, "median_s": median, "gflop": None if flops is None
            else flops / 1e9, "gflop_per_s": None if flops is None else flops / median / 1e9}


def trace_summary(update, ts, trace_dir: Path, updates: int = 3, top: int = 30) -> list:
    """Trace ``updates`` updates; device ops summed by name (ms per update), hottest first."""
    jax.block_until_ready(update(ts))
    with jax.profiler.trace(str(trace_dir), create_perfetto_trace=True):
        for _ in range(updates):
            ts, m, _ = update(ts)
        jax.block_until_ready(m)
    files = sorted(trace_dir.rglob("perfetto_trace.json.gz"))
    if not files:
        return []
    with gzip.open(files[-1], "rt") as f:
        data = json.load(f)
    events = data["traceEvents"] if isinstance(data, dict) else data
    pids = {e["pid"]: e.get("args", {}).get("name", "") for e in events
            if e.get("ph") == "M" and e.get("name") == "process_name"}
    device = {p for p, name in pids.items() if "GPU" in name or "TPU" in name}
    totals: dict[str, float] = defaultdict(float)
    for e in events:
        if e.get("ph") == "X" and (not device or e.get("pid") in device):
            totals[e.get("name", "?")] += float(e.get("dur", 0.0))
    ranked = sorted(totals.items(), key=lambda kv: -kv[1])[:top]
    return [{"op": k, "ms_per_update": v / 1e3 / updates} for k, v in ranked]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default=str(REPO / "experiments/paper_bayes.toml"))
    p.add_argument("--num-envs", type=int, default=4096)
    p.add_argument("--set", action="append", default=[], dest="overrides")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--json", type=Path)
    p.add_argument("--trace", type=Path)
    args = p.parse_args()
    cfg = config.load(args.config, [f"train.num_envs={args.num_envs}", *args.overrides])
    result, (update, ts) = parts(cfg, args.repeats)
    result["device"] = str(jax.devices()[0])
    result["config"] = args.config
    if args.trace is not None:
        result["top_ops"] = trace_summary(update, ts, args.trace)
        for row in result["top_ops"][:15]:
            print(f"  {row['ms_per_update']:8.2f} ms  {row['op'][:90]}")
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
