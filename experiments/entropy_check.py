"""Does the entropy of the mean probabilities detect depth noise? Paired AUROC on the pilot
agents, over the 64 spawn states and noise draws of check_uncertainty.py --run (its keys):

    python experiments/entropy_check.py

The table is in experiments/results/pilot-cpu/uncertainty/README.md.
"""

import _bench  # noqa: F401  (the repository root on sys.path)
import jax
import jax.numpy as jnp
import numpy as np
from _bench import spawn_observations

import bac
from bac.rl import perturb

P = str(_bench.REPO / "experiments/results/pilot-cpu") + "/"


def entropy(p):
    p = np.clip(np.asarray(p, np.float64), 1e-12, 1.0)
    return -(p * np.log(p)).sum(-1)


def main():
    agents = {"bayes": bac.load(P + "train-bayes"), "det": bac.load(P + "train-det")}
    env = agents["bayes"].make_env()
    clean = spawn_observations(env, 64, 0)
    for name, ag in agents.items():
        p0 = ag.actor.apply(ag.actor_params, clean)[0]
        e0 = entropy(p0)
        for i, s in enumerate([0, 0.5, 1, 2, 4]):
            if s == 0:
                continue
            obs = perturb.gaussian_metres(jax.random.PRNGKey(1000 + i), clean, jnp.float32(s),
                                          env.max_depth)[0]
            p = ag.actor.apply(ag.actor_params, obs)[0]
            e = entropy(p)
            auroc = np.mean(e > e0) + 0.5 * np.mean(e == e0)
            changed = np.mean(np.argmax(p, -1) != np.argmax(p0, -1))
            print(f"{name} {s} entropy paired AUROC {auroc:.3f} greedy changed {changed:.2f} "
                  f"median entropy clean {np.median(e0):.3f} noisy {np.median(e):.3f}")


if __name__ == "__main__":
    main()
