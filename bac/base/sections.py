"""The config's sections as frozen dataclasses: every key, its default, its rule and its doc.

Each field is declared with ``bac.base.fields.spec`` (type, range, choices, doc), so the
validation on load, the errors and ``--help`` all read the same rule. ``bac.base.config`` loads,
checks and serialises a ``Config`` made of these sections (and re-exports them).
"""

from __future__ import annotations

from dataclasses import dataclass

from bac.base.fields import spec as _spec  # the name every section's fields use

SECTIONS = ("env", "agent", "train", "log", "eval", "benchmark")
# The sections that make a run (its config hash); [benchmark] only steers `bac benchmark`.
RUN_SECTIONS = SECTIONS[:5]
# The uncertainty methods of `bac benchmark` (bac.eval.methods.METHODS; kept here so that
# loading a config needs no JAX).
BENCHMARK_METHODS = ("det", "bayes-moments", "bayes-sampling", "ensemble", "mc-dropout",
                     "det-augmented")
# agent.loss per agent.kind ("paper" is each kind's own standard surrogate; bac.rl.losses)
LOSSES_OF_KIND = {"bayes": ("paper", "authors", "pg"), "det": ("paper", "nll")}


@dataclass(frozen=True)
class EnvSection:
    """Which world to train in; ``overrides`` go to ``envs.make`` verbatim."""

    name: str = _spec("empty", choices=("circuit2", "empty", "maze"), doc="world name")
    overrides: tuple = ()  # ((key, value), ...) sorted; see env_overrides()


@dataclass(frozen=True)
class AgentConfig:
    kind: str = _spec("bayes", choices=("bayes", "det"), doc="Bayesian or deterministic actor")
    loss: str = _spec("paper", choices=("paper", "authors", "pg", "nll"),
                      doc="actor surrogate. bayes: paper (A * Gaussian NLL of the mean "
                      "probabilities, + KL), authors (their variant), pg (-A log p_mean, + KL); "
                      "det: paper (-A log pi, the standard A2C) or nll (A * Gaussian NLL "
                      "with S = jitter I, the Bayes surrogate without the Bayesian network)")
    actor_layout: str = _spec("authors", choices=("authors", "paper"), doc="actor CNN layout")
    critic_kind: str = _spec("det", choices=("det", "bayes"), doc="critic network kind")
    learning_rate: float = _spec(1e-3, lo=0.0, lo_open=True, hi=1.0, doc="actor Adam step size")
    critic_learning_rate: float = _spec(1e-3, lo=0.0, lo_open=True, hi=1.0,
                                        doc="critic Adam step size")
    lr_schedule: str = _spec("constant", choices=("constant", "linear", "cosine"),
                             doc="decay of both step sizes over the run")
    warmup_updates: int = _spec(0, lo=0, doc="linear warm-up length (updates)")
    adam_eps: float = _spec(1e-7, lo=0.0, lo_open=True, hi=1.0, doc="Adam epsilon")
    max_grad_norm: float = _spec(0.5, lo=0.0, doc="global-norm gradient clip; 0 disables")
    actor_max_grad_norm: float = _spec(-1.0, lo=-1.0,
                                       doc="the actor's own global-norm clip (the critic keeps "
                                       "agent.max_grad_norm); -1 = agent.max_grad_norm, 0 "
                                       "disables")
    gamma: float = _spec(0.99, lo=0.0, hi=1.0, doc="discount")
    rollout_steps: int = _spec(16, lo=1, hi=4096, doc="T: env steps per update (n of n-step)")
    advantage: str = _spec("nstep", choices=("nstep", "td"),
                           doc="n-step return minus V, or the one-step TD error")
    normalize_advantages: bool = _spec(False, doc="standardise advantages per batch")
    actor_channels: tuple = _spec([], lo=1, ints=True,
                                  doc="per-conv actor widths; [] = the layout's own")
    critic_channels: tuple = _spec([], lo=1, ints=True,
                                   doc="critic conv widths (3); [] = the authors' 32, 64, 64")
    critic_hidden: tuple = _spec([], lo=1, ints=True,
                                 doc="critic dense widths; [] = the authors' 400, 200")
    actor_batch_norm: bool = _spec(True, doc="batch norm after every actor conv (authors)")
    actor_init_std: float = _spec(0.05, lo=0.0, lo_open=True, doc="std of the weight-mean init")
    actor_rho_init: float = _spec(-6.9, doc="initial rho (variance softplus(rho)) of Bayes layers")
    actor_microbatches: int = _spec(1, lo=1, doc="split the update's T rollout steps into this "
                                    "many gradient-accumulated parts (memory); must divide T")
    compute_dtype: str = _spec("float32", choices=("float32", "bfloat16"),
                               doc="operands of the actor's and critic's convs and dense "
                               "products (float32 accumulation); variances, softmax, losses, "
                               "parameters and optimiser stay float32")
    conv_fusion: str = _spec("none", choices=("none", "grouped", "block"),
                             doc="Bayes convs: mean and variance as two convs, one grouped "
                             "conv, or one conv with a block-diagonal kernel (same sums)")
    conv_impl: str = _spec("lax", choices=("lax", "im2col"),
                           doc="how every actor and critic conv is computed: XLA's "
                           "convolution, or window patches @ kernel as one matrix product "
                           "(the same sums; faster on CPU for few-channel convs)")
    softmax_moments: str = _spec("taylor", choices=("taylor", "mean_field"),
                                 doc="Bayes actor softmax moments: first-order (paper) or "
                                 "mean-field (variances bounded by p(1-p))")
    kl_scale: str = _spec("per_datum", choices=("per_datum", "authors"),
                          doc="KL term: KL / transitions seen so far (per-datum ELBO) or "
                          "the authors' 1e-3 * KL; either times kl_weight")
    kl_weight: float = _spec(1.0, lo=0.0, doc="extra factor on the scaled KL term (Bayes)")
    nll_cov_gradient: bool = _spec(True, doc="Bayes paper loss: let the gradient flow through "
                                   "the predictive covariance S in the NLL (its log det and "
                                   "S^-1); false holds S constant there (an ablation: the "
                                   "advantage-weighted log det S then cannot shape the policy)")
    kl_mode: str = _spec("once", choices=("once", "literal"),
                         doc="paper loss: KL once, or inside the advantage weight (Eq. 2)")
    kl_form: str = _spec("closed", choices=("closed", "authors"),
                         doc="exact KL to N(0,1), or the authors' regulariser")
    entropy_coef: float = _spec(0.0, lo=0.0, doc="entropy bonus weight")
    entropy_anneal: str = _spec("constant", choices=("constant", "linear"),
                                doc="entropy bonus over the run: constant, or linearly to 0 at "
                                "the last update (the greedy policy is then the trained one)")
    rho_learning_rate: float = _spec(0.0, lo=0.0, hi=1.0,
                                     doc="Adam step size of the Bayes actor's rho (posterior "
                                     "variances); 0 = agent.learning_rate")
    dropout: float = _spec(0.0, lo=0.0, hi=0.9, doc="MC-dropout training (bac.rl.augment): "
                           "inverted dropout at this rate where the actor layout declares "
                           "dropout, in the rollout and in the update (the same masks); 0 = off")
    train_noise_sigma_max: float = _spec(0.0, lo=0.0, doc="noise-augmented training: Gaussian "
                                         "depth noise (metres, unclipped) on the actor's "
                                         "training images, sigma per env and episode from "
                                         "U[0, this]; 0 = off")
    input_noise_var: float = _spec(0.0, lo=0.0, doc="known variance of every actor input "
                                   "pixel (normalised units²), propagated from the first conv "
                                   "on (its output variance gains Σ w²·var); 0 = exact image")
    action_mode: str = _spec("sample", choices=("sample", "greedy"),
                             doc="action selection during training")
    uncertainty_override: bool = _spec(False, doc="authors' least-uncertain-action override")
    override_threshold: float = _spec(0.3, lo=0.0, doc="variance threshold of the override")


@dataclass(frozen=True)
class TrainConfig:
    num_envs: int = _spec(16, lo=1, hi=1 << 20, doc="parallel environments")
    total_env_steps: int = _spec(200_000, lo=1, doc="env steps of the run (all envs together); at "
                                 "least one update (num_envs x rollout_steps), rounded up to "
                                 "whole updates, and config.toml records the rounded value")
    seed: int = _spec(0, lo=0, hi=2**31 - 1, doc="PRNG seed (first seed when seeds > 1)")
    seeds: int = _spec(1, lo=1, hi=1024, doc="seeds trained together in one program")
    seeds_loop: str = _spec("auto", choices=("auto", "vmap", "map"),
                            doc="how the seeds share the program: vmap (one batched op per layer; "
                            "XLA:CPU turns the per-seed weights into grouped convolutions) or map "
                            "(one seed after another, plain convolutions); auto = map on CPU, "
                            "vmap elsewhere")
    checkpoint_every_updates: int = _spec(200, lo=1, doc="periodic checkpoint interval (updates)")
    keep_checkpoints: int = _spec(3, lo=1, doc="periodic checkpoints kept (the final one always)")
    # Placement (bac.base.parallel): where the run executes, not what it computes, so these stay out
    # of the config hash and a run may resume on another device count.
    devices: int = _spec(0, lo=0, doc="devices the envs are sharded over; 0 = every device")
    coordinator_address: str = _spec("", doc="multi-host: host:port of process 0 ('' = one host)")
    num_processes: int = _spec(0, lo=0, doc="multi-host: process count (0 = from environment)")
    process_id: int = _spec(-1, lo=-1, doc="multi-host: this process (-1 = from environment)")


@dataclass(frozen=True)
class LogConfig:
    every_updates: int = _spec(10, lo=1, doc="updates per host chunk: MCAP frames, progress, "
                               "CSV (at most: the largest divisor of the run's remaining "
                               "updates, so one chunk program compiles; config.toml records "
                               "the value used)")
    mcap: bool = _spec(True, doc="write MCAP logs")
    image_every_updates: int = _spec(1, lo=1, doc="env-0 depth frame + trajectory every K updates")
    segment_updates: int = _spec(2000, lo=1, doc="updates per MCAP segment file")
    trajectory_points: int = _spec(400, lo=2, hi=100_000, doc="points kept in /robot/trajectory")
    moving_average: float = _spec(0.05, lo=0.0, lo_open=True, hi=1.0,
                                  doc="EMA rate of moving_average_reward (per update)")


@dataclass(frozen=True)
class EvalConfig:
    """Noise-robustness evaluation (the authors' published noise-evaluation defaults)."""

    episodes: int = _spec(200, lo=1, doc="episodes per noise level")
    max_steps: int = _spec(1000, lo=1, doc="step cap per episode")
    gaussian_sigmas: tuple = _spec([1e-4, 1e-3, 0.1, 0.2, 0.3, 0.4, 0.5], lo=0.0,
                                   doc="std of additive Gaussian observation noise, in "
                                   "eval.noise_space units (metres by default); 0 always added")
    fgsm_epsilons: tuple = _spec([1e-4, 1e-3, 0.01, 0.05, 0.1, 0.2], lo=0.0,
                                 doc="FGSM L-inf budgets (normalised [0, 1] units)")
    pgd_epsilons: tuple = _spec([1e-3, 0.01, 0.05, 0.1], lo=0.0,
                                doc="PGD L-inf budgets (normalised [0, 1] units)")
    dropped_pixels_levels: tuple = _spec([], lo=0.0, hi=1.0,
                                         doc="depth-sensor corruption (bac.eval.corrupt): "
                                         "fraction of pixels reading 0 or max range (glass, "
                                         "black, shiny surfaces); [] = off")
    range_noise_levels: tuple = _spec([], lo=0.0,
                                      doc="depth-sensor corruption: k in 1/m of a range-"
                                      "squared Gaussian error, sigma = k d^2 metres at depth d "
                                      "(structured light, stereo); [] = off")
    row_blur_levels: tuple = _spec([], lo=0.0,
                                   doc="depth-sensor corruption: causal box blur along the "
                                   "image rows, length in pixels (<= 1: none); [] = off")
    occlusion_levels: tuple = _spec([], lo=0.0, hi=1.0,
                                    doc="depth-sensor corruption: centred square patch "
                                    "reading 0 (lens smudge), side as a fraction of the "
                                    "image width; [] = off")
    pgd_steps: int = _spec(10, lo=1, doc="PGD iterations")
    pgd_step_size: float = _spec(0.25, lo=0.0, lo_open=True,
                                 doc="PGD step as a fraction of epsilon")
    seeds: int = _spec(5, lo=1, hi=1024, doc="evaluation seeds (held out from training)")
    noise_space: str = _spec("metres", choices=("metres", "normalised"),
                             doc="units of gaussian_sigmas: metres on the raw depth (authors', "
                             "unclipped) or the [0, 1] normalised image")
    clip: bool = _spec(True, doc="noise_space = normalised only: clip noisy images to [0, 1]")
    attack_loss: str = _spec("ce", choices=("ce", "nll"),
                             doc="attack objective: -log p(a*) or Gaussian NLL")
    pgd_random_start: bool = _spec(True, doc="PGD starts from a random point in the ball")
    batch_stats: str = _spec("across_envs", choices=("per_env", "across_envs"),
                             doc="batch-norm statistics per observation or over all envs")
    uncertainty_override: bool = _spec(
        False, doc="test-time action: false (the paper's text): greedy on the mean "
        "probabilities; true (the authors' code): greedy, and where the greedy action's variance "
        "exceeds the agent's agent.override_threshold while the least-uncertain action's is "
        "below it, that action instead")
    override_quantile: float = _spec(
        0.0, lo=0.0, hi=1.0, doc="with uncertainty_override: the override's threshold is this "
        "quantile of the model's chosen-action variance on clean images (the eval spawn "
        "table's starts, every training seed pooled; the same moments as every uncertainty "
        "number), in place of agent.override_threshold; 0 = agent.override_threshold")
    fallback_quantile: float = _spec(
        0.0, lo=0.0, hi=1.0, doc="`bac benchmark`: the cautious fallback (bac.eval.uses): "
        "where the greedy action is forward and its variance exceeds this quantile of the "
        "model's clean chosen-action variance, the more probable turn instead; 0 = off")
    dither: bool = _spec(True, doc="random-dither control: clean images with the greedy action "
                         "replaced by a random other one at each Gaussian level's measured "
                         "action-change rate (a reward change it reproduces is no robustness "
                         "effect)")
    dither_rule: str = _spec("flip_matrix", choices=("flip_matrix", "uniform"),
                             doc="how the dither replaces an action: flip_matrix draws the new "
                             "action from the training seed's own flip matrix measured at that "
                             "Gaussian level (P(noisy greedy = b | clean greedy = a): as often "
                             "and towards the same actions as the noise); uniform: a uniformly "
                             "drawn other action at the measured change rate")
    gate_min_swap_change: float = _spec(0.10, lo=0.0, hi=1.0,
                                        doc="competence gate: least image_swap_change (share "
                                        "of states whose greedy action changes when their "
                                        "image is swapped for another state's)")
    gate_max_forward_clone: float = _spec(0.20, lo=0.0, hi=1.0,
                                          doc="competence gate: most forward_clone_rate (share "
                                          "of clean episodes driven straight ahead throughout)")
    gate_max_action_share: float = _spec(0.95, lo=0.0, hi=1.0,
                                         doc="competence gate: a seed giving more of its steps "
                                         "to one action is flagged as collapsed")
    gate_min_seed_share: float = _spec(0.8, lo=0.0, hi=1.0,
                                       doc="competence gate: share of training seeds that must "
                                       "pass parts 2-4 for the model to pass")
    uncertainty_moments: str = _spec(
        "mean_field", choices=("mean_field", "mc", "taylor"),
        doc="moments behind every uncertainty number of the evaluation (action_variance*, the "
        "detection AUROCs, the override): mean_field (bounded, gaussian.softmax_mean_field), "
        "mc (eval.mc_samples weight samples, batch norm frozen at the mean pass) or taylor (the "
        "paper's first order, unbounded); acting uses the actor's own mean probabilities")
    mc_samples: int = _spec(32, lo=2, hi=4096, doc="weight samples per step, "
                            "uncertainty_moments = mc")
    propagate_noise: bool = _spec(False, doc="Gaussian levels: give the actor the level's "
                                  "noise variance (sigma / max_depth)² as a known input "
                                  "variance (agent.input_noise_var's path)")
    levels_per_batch: int = _spec(0, lo=0, doc="noise levels per vmapped batch; 0 = all")
    ma_window: int = _spec(20, lo=1, doc="moving-average window (episodes) for Fig. 3")
    fig3_sigma: float = _spec(0.5, lo=0.0, doc="noise sigma of the noisy Fig. 3 curve")


@dataclass(frozen=True)
class BenchmarkConfig:
    """`python -m bac benchmark`: which uncertainty methods, and the level of each perturbation
    that its table states (each must be one of the [eval] section's levels of that kind)."""

    methods: tuple = _spec(list(BENCHMARK_METHODS[:4]), choices=BENCHMARK_METHODS, words=True,
                           doc="uncertainty methods to compare (bac.eval.methods; "
                           "mc-dropout needs --dropout, det-augmented --augmented)")
    samples: int = _spec(8, lo=2, hi=4096, doc="bayes-sampling: posterior weight samples per "
                         "step, mc-dropout: dropout masks (K forward passes)")
    gaussian_level: float = _spec(1.0, lo=0.0, doc="the table's Gaussian sigma (eval.noise_space "
                                  "units, metres by default), one of eval.gaussian_sigmas")
    dropped_pixels_level: float = _spec(0.1, lo=0.0, hi=1.0, doc="the table's dropped-pixel "
                                        "fraction, one of eval.dropped_pixels_levels")
    range_noise_level: float = _spec(0.02, lo=0.0, doc="the table's range-noise k (1/m; sigma = "
                                     "k d^2 m), one of eval.range_noise_levels")
    row_blur_level: float = _spec(4.0, lo=0.0, doc="the table's row-blur length (pixels), one "
                                  "of eval.row_blur_levels")
    occlusion_level: float = _spec(0.25, lo=0.0, hi=1.0, doc="the table's occlusion patch side "
                                   "(fraction of the width), one of eval.occlusion_levels")
    fgsm_level: float = _spec(0.05, lo=0.0, doc="the table's FGSM epsilon (normalised), one of "
                              "eval.fgsm_epsilons")
    pgd_level: float = _spec(0.05, lo=0.0, doc="the table's PGD epsilon (normalised), one of "
                             "eval.pgd_epsilons when those are on")
    cost_batch: int = _spec(50, lo=1, hi=1 << 16, doc="observations per timed call of each "
                            "method's compiled forward pass (the cost column)")
    cost_repeats: int = _spec(20, lo=1, hi=100_000, doc="timed calls per method, after a "
                              "warm-up; the median call is the cost")
