"""Uncertainty methods for the benchmark, each one ``bac.eval.sweep.Model`` (same interface).

A method is a builder returning a ``Model``: ``apply(params, obs [B, H, W, C]) -> (probs_mean
[B, A], probs_cov [B, A, A])``, the greedy ``select`` and the ``attack_apply`` that FGSM / PGD
differentiate. The sweep reads nothing else, so adding a method never touches it. Every
uncertainty number of the evaluation (chosen-action variance, the paired noise-detection
AUROC) reads ``probs_cov``; the policy is the argmax of ``probs_mean``.

- ``det``: the deterministic A2C actor; zero covariance (no uncertainty of its own).
- ``bayes-moments``: the paper's moment-propagating Bayes actor; it acts on its own trained
  mean probabilities, and the covariance is the mean-field softmax moments of its propagated
  logits (``bac.eval.moments``, each variance ≤ p̄(1 − p̄)).
- ``bayes-sampling``: the same posterior evaluated by K weight samples (``benchmark.samples``):
  policy = the mean of the K sampled networks' softmaxes, uncertainty = their unbiased sample
  covariance (``moments.sample_moments``, the estimator of ``moments.mc_moments``, with the
  same draws from a fixed key). The K samples come from ONE fixed key, drawn once per training
  seed, so every step, clean or corrupted, sees the same K networks (common random numbers: a
  clean-vs-corrupted difference is the image's, not a new draw's). Batch norm (when the actor
  has it): every sample is normalised with the statistics of the mean network's pass on the
  same batch, as ``eval.uncertainty_moments = "mc"`` does. The attacks differentiate this
  sampled mean.
- ``ensemble``: the N DET seeds of one multi-seed run as one model (parameters stacked on a
  leading member axis): policy = the members' mean probabilities, uncertainty = the unbiased
  covariance across members; identical members give exactly zero covariance
  (``moments.sample_moments``). The attacks differentiate the members' mean.
- ``mc-dropout``: a DET actor trained with dropout on (``agent.dropout`` = p > 0,
  ``bac.rl.augment``) evaluated with K = ``benchmark.samples`` dropout masks: policy = the mean
  of the K masked networks' softmaxes, uncertainty = their unbiased sample covariance
  (``moments.sample_moments``). The K mask keys come from ONE fixed key (MC_DROPOUT_KEY), so
  every step, clean or corrupted, sees the same K masks for its batch shape (common random
  numbers, as bayes-sampling). A run trained without dropout is refused (its masks would only
  be a further corruption). The attacks differentiate the masked mean.
- ``det-augmented``: the DET actor of a run trained with Gaussian depth noise
  (``agent.train_noise_sigma_max`` > 0, ``bac.rl.augment``), evaluated as ``det`` (zero
  covariance): the augmentation baseline. A run trained without it is refused.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp

from bac.base.config import BENCHMARK_METHODS
from bac.base.errors import UserError
from bac.core import variational
from bac.eval.moments import sample_moments
from bac.eval.sweep import EVAL_ACTION_MODE, Model
from bac.rl import networks, policy

METHODS = BENCHMARK_METHODS  # the names benchmark.methods accepts (bac.base.config)
SAMPLING_KEY = 0x5A3B  # the fixed key of bayes-sampling's K weight samples
MC_DROPOUT_KEY = 0xD2A0  # the fixed key of mc-dropout's K masks
SUMMARY = ("Methods: det = the deterministic actor (no uncertainty); bayes-moments = the "
           "moment-propagating Bayes actor acting on its own mean probabilities, mean-field "
           "softmax moments as its uncertainty; bayes-sampling = K posterior weight samples "
           "from one fixed key (the same K networks at every step, clean or corrupted), policy "
           "= their mean softmax, uncertainty = their sample covariance; ensemble = the DET "
           "training seeds together, policy = their mean probabilities, uncertainty = the "
           "covariance across members (its CI is over episodes: it is one model); mc-dropout = "
           "a DET actor trained with dropout, K fixed dropout masks, policy = their mean "
           "softmax, uncertainty = their sample covariance; det-augmented = the DET actor "
           "trained on noisy depth (sigma per episode from U[0, agent.train_noise_sigma_max] "
           "m), no uncertainty.")
NOT_OFFERED: dict[str, str] = {}
# The run each method reads (its CLI flag), and the actor kind that run must hold.
NEEDS = {"det": "det", "ensemble": "det", "bayes-moments": "bayes", "bayes-sampling": "bayes",
         "mc-dropout": "dropout", "det-augmented": "augmented"}
RUN_KIND = {"bayes": "bayes", "det": "det", "dropout": "det", "augmented": "det"}


def _select(threshold: float, override: bool) -> Callable:
    """The evaluation's action rule: argmax of the mean probabilities (plus the authors'
    least-uncertain override when ``override``, at ``threshold``)."""

    def select(key, probs_mean, probs_cov):
        return policy.select_action(key, probs_mean, probs_cov, mode=EVAL_ACTION_MODE,
                                    uncertainty_override=override, threshold=threshold)

    return select


def _no_input_var(apply: Callable) -> Callable:
    """apply that refuses a known input variance (eval.propagate_noise): sampled weights and
    ensemble members take the image as exact."""

    def wrapped(params, obs, input_var=None):
        if input_var is not None:
            raise UserError("eval.propagate_noise: only det and bayes-moments take a known "
                            "input variance; set it to false for the benchmark")
        return apply(params, obs)

    return wrapped


def _kind(agent, want: str, method: str) -> None:
    kind = agent.actor.kind
    if kind != want:
        raise UserError(f"{method}: needs a {want!r} actor, {agent.run_dir} holds {kind!r}")


def det(agent, override: bool = False) -> Model:
    """The deterministic actor as it is (zero covariance)."""
    _kind(agent, "det", "det")
    return Model.from_agent("det", agent, override)


def bayes_moments(agent, override: bool = False) -> Model:
    """The moment-propagating Bayes actor, mean-field moments for its uncertainty."""
    _kind(agent, "bayes", "bayes-moments")
    return Model.from_agent("bayes-moments", agent, override, moments="mean_field")


def draw_samples(params: Any, samples: int) -> Any:
    """The K = ``samples`` weight samples of a Bayes actor's posterior ``params`` from the fixed
    SAMPLING_KEY, stacked on a leading axis (the same draws as ``moments.mc_moments`` makes
    from that key). Drawn once per training seed, not at every step: the key is fixed, so the
    samples are too."""
    keys = jax.random.split(jax.random.PRNGKey(SAMPLING_KEY), samples)
    return jax.jit(jax.vmap(variational.sample, in_axes=(0, None)))(keys, params)


def bayes_sampling(agent, samples: int = 8, override: bool = False) -> Model:
    """The Bayes posterior by ``samples`` weight samples from the fixed SAMPLING_KEY: policy =
    mean of the sampled softmaxes, uncertainty = their sample covariance (module docstring).

    Model.params = {"posterior": the actor's parameters, "samples": ``draw_samples`` of them};
    the sampled networks run side by side (vmap: on a CPU half the time of one after another)."""
    _kind(agent, "bayes", "bayes-sampling")
    if samples < 2:
        raise UserError(f"benchmark.samples: must be >= 2 (a covariance needs two samples), "
                        f"got {samples}")
    cfg = agent.actor.config

    def apply(params, obs):
        stats = None
        if cfg.batch_norm:  # the mean network's batch statistics for every sample
            stats = networks.actor_forward(cfg, params["posterior"], obs,
                                           return_bn_stats=True)[-1]
        probs = jax.vmap(lambda w: networks.actor_forward(cfg, w, obs, bn_stats=stats)[0])(
            params["samples"])  # [K, B, A]
        return sample_moments(probs)

    return Model("bayes-sampling", _no_input_var(apply),
                 sampling_params(agent.actor_params, samples),
                 _select(agent.config.agent.override_threshold, override), attack_apply=apply)


def sampling_params(params: Any, samples: int) -> dict:
    """bayes-sampling's parameters of one training seed (see ``bayes_sampling``)."""
    return {"posterior": params, "samples": draw_samples(params, samples)}


def stack_members(params: Sequence[Any]) -> Any:
    """One pytree of N members' parameters stacked on a new leading axis; a UserError when the
    members' architectures differ."""
    ref = jax.tree.structure(params[0])
    shapes = [x.shape for x in jax.tree.leaves(params[0])]
    for i, p in enumerate(params[1:], start=1):
        if jax.tree.structure(p) != ref or [x.shape for x in jax.tree.leaves(p)] != shapes:
            raise UserError(f"ensemble: member {i} has a different architecture from member 0")
    return jax.tree.map(lambda *xs: jnp.stack(xs), *params)


def ensemble(agents: Sequence[Any], override: bool = False) -> Model:
    """The DET seeds ``agents`` (>= 2, one architecture) as one model: mean of the members'
    probabilities, covariance across members."""
    if len(agents) < 2:
        raise UserError(f"ensemble: needs at least 2 DET training seeds, got {len(agents)}")
    for a in agents:
        _kind(a, "det", "ensemble")
    actor = agents[0].actor

    def apply(params, obs):
        # members in turn (lax.map), each by the same program: identical members give
        # bitwise identical probabilities (a vmap batches the convs and rounds per member)
        probs = jax.lax.map(lambda p: actor.apply(p, obs, train=False)[0], params)  # [N, B, A]
        return sample_moments(probs)

    return Model("ensemble", _no_input_var(apply),
                 stack_members([a.actor_params for a in agents]),
                 _select(agents[0].config.agent.override_threshold, override),
                 attack_apply=apply)


def load_run(flag: str, run_dir) -> Any:
    """The agent of one training seed's run directory given as ``--flag``; its actor must be
    of the flag's kind (RUN_KIND). Every failure is one UserError naming the flag and run."""
    from bac.agent import load

    try:
        agent = load(run_dir)
    except UserError as e:
        raise UserError(f"--{flag} {run_dir}: {e}") from None
    kind, want = agent.config.agent.kind, RUN_KIND[flag]
    if kind != want:
        raise UserError(f"--{flag} {run_dir}: holds a {kind!r} actor, expected {want!r}")
    return agent


def load_runs(given: dict) -> dict[str, list]:
    """{flag: [agent per training seed]} of the benchmark's run flags (``load_run`` each)."""
    from bac.eval.harness import expand_run_dirs

    return {flag: [load_run(flag, d) for d in expand_run_dirs(flag, paths)]
            for flag, paths in given.items()}


def _trained_with(agent, key: str, method: str) -> None:
    """UserError naming the run and the key when ``agent`` was trained with agent.<key> = 0."""
    if not getattr(agent.config.agent, key) > 0:
        raise UserError(f"{method}: {agent.run_dir} was trained without it (agent.{key} = 0); "
                        f"train that run with --set agent.{key}=...")


def mc_dropout(agent, samples: int = 8, override: bool = False) -> Model:
    """A DET actor trained with dropout, by ``samples`` fixed dropout masks (module docstring).
    Model.params = the actor's parameters; the K masked networks run side by side (vmap)."""
    _kind(agent, "det", "mc-dropout")
    _trained_with(agent, "dropout", "mc-dropout")
    if samples < 2:
        raise UserError(f"benchmark.samples: must be >= 2 (a covariance needs two samples), "
                        f"got {samples}")
    actor = agent.actor
    keys = jax.random.split(jax.random.PRNGKey(MC_DROPOUT_KEY), samples)

    def apply(params, obs):
        probs = jax.vmap(lambda k: actor.apply(params, obs, key=k, train=True)[0])(keys)
        return sample_moments(probs)  # [K, B, A] -> mean, sample covariance

    return Model("mc-dropout", _no_input_var(apply), agent.actor_params,
                 _select(agent.config.agent.override_threshold, override), attack_apply=apply)


def det_augmented(agent, override: bool = False) -> Model:
    """The DET actor of a noise-augmented run, as ``det``."""
    _kind(agent, "det", "det-augmented")
    _trained_with(agent, "train_noise_sigma_max", "det-augmented")
    return Model.from_agent("det-augmented", agent, override)


def check_runs(method: str, runs: dict) -> None:
    """Every agent of the run ``method`` reads was trained the way it needs (UserError naming
    the run and the key): loading only, nothing compiles."""
    key = {"mc-dropout": "dropout", "det-augmented": "train_noise_sigma_max"}.get(method)
    for agent in runs.get(NEEDS[method], []) if key else []:
        _trained_with(agent, key, method)


def build(method: str, bayes: Sequence[Any], det_agents: Sequence[Any], samples: int = 8,
          override: bool = False, dropout: Sequence[Any] = (),
          augmented: Sequence[Any] = ()) -> tuple[Model, list[Any]]:
    """(Model, parameters of each training seed) of ``method`` from the loaded agents of the
    Bayes and the DET run, and of the dropout-trained and noise-augmented DET runs (one agent
    per training seed). The ensemble is ONE model of all DET seeds (a list of one parameter
    tree)."""
    if method not in METHODS:
        why = NOT_OFFERED.get(method)
        raise UserError(f"benchmark.methods: {method!r} " + (
            f"is not offered: {why}" if why else f"is not a method (known: {', '.join(METHODS)})"))
    if method == "ensemble":
        model = ensemble(det_agents, override)
        return model, [model.params]
    flag = NEEDS[method]
    agents = {"det": det_agents, "bayes": bayes, "dropout": dropout,
              "augmented": augmented}[flag]
    if not agents:
        raise UserError(f"{method}: needs the --{flag} run")
    check_runs(method, {flag: agents})
    one = {"det": lambda a: det(a, override),
           "bayes-moments": lambda a: bayes_moments(a, override),
           "bayes-sampling": lambda a: bayes_sampling(a, samples, override),
           "mc-dropout": lambda a: mc_dropout(a, samples, override),
           "det-augmented": lambda a: det_augmented(a, override)}[method]
    model = one(agents[0])
    if method == "bayes-sampling":
        return model, [model.params] + [sampling_params(a.actor_params, samples)
                                        for a in agents[1:]]
    return model, [a.actor_params for a in agents]
