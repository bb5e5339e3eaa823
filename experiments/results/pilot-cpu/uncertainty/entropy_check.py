import sys; sys.path.insert(0, "experiments")
import jax, jax.numpy as jnp, numpy as np, bac
from check_uncertainty import spawn_observations
from bac.rl import perturb
P = "experiments/results/pilot-cpu/"
b, d = bac.load(P + "train-bayes"), bac.load(P + "train-det")
env = b.make_env()
clean = spawn_observations(env, 64, 0)
def ent(p):
    p = np.clip(np.asarray(p, np.float64), 1e-12, 1); return -(p * np.log(p)).sum(-1)
for name, ag in (("bayes", b), ("det", d)):
    p0 = ag.actor.apply(ag.actor_params, clean)[0]
    e0 = ent(p0)
    for i, s in enumerate([0, 0.5, 1, 2, 4]):
        if s == 0: continue
        obs = perturb.gaussian_metres(jax.random.PRNGKey(1000 + i), clean, jnp.float32(s), env.max_depth)[0]
        p = ag.actor.apply(ag.actor_params, obs)[0]
        e = ent(p)
        print(name, s, "entropy paired AUROC %.3f" % (np.mean(e > e0) + 0.5 * np.mean(e == e0)),
              "greedy changed %.2f" % np.mean(np.argmax(p, -1) != np.argmax(p0, -1)),
              "median entropy clean %.3f noisy %.3f" % (np.median(e0), np.median(e)), flush=True)
