"""Settings of the noise-robustness evaluation, from one source: the ``[eval]`` config section.

``EvalSettings`` is ``bac.base.config.EvalConfig`` (same fields, defaults and rules, checked by the
same field specs) with ``seeds`` resolved from a count to the seeds themselves; ``settings_from``
builds it from a loaded config. Also the sweep's fixed names (perturbations, models, salts).
"""

from __future__ import annotations

import dataclasses
from typing import Any

from bac.base.config import EvalConfig, check_value
from bac.base.errors import UserError
from bac.eval import corrupt
from bac.rl import perturb

# "dither" is the random-dither control: clean images, and with probability q the greedy action
# replaced by a random other action, q being the action-change rate measured at a Gaussian level
# (its levels are set at run time from those rates; see bac.eval.levels.evaluate_model).
# The depth-sensor corruptions (bac.eval.corrupt.FAMILIES) follow, each with its own levels
# (eval.<family>_levels, default empty) in the units of CORRUPTION_UNITS.
PERTURBATIONS = ("gaussian", "fgsm", "pgd", "dither", "dropped_pixels", "range_noise",
                 "row_blur", "occlusion")
CORRUPTIONS = PERTURBATIONS[4:]  # the same names, in the same order, as corrupt.FAMILIES
# level_space of each corruption's levels: what one unit of its level is.
CORRUPTION_UNITS = {
    "dropped_pixels": "fraction",  # of the pixels
    "range_noise": "per_metre",  # k in 1/m: sigma = k d^2 metres at depth d
    "row_blur": "pixels",  # box length along a row
    "occlusion": "width_fraction",  # side of the centred patch / image width
}
assert CORRUPTIONS == corrupt.FAMILIES
# Short unit of each level_space, for labels ("σ = 0.5 m", "level = 0.1 1/m").
LEVEL_UNITS = {"metres": "m", "normalised": "(normalised)", "fraction": "(fraction of pixels)",
               "per_metre": "1/m (σ = k·d² m)", "pixels": "px", "width_fraction": "(of width)"}
MODELS = ("bayes", "det")
BATCH_STATS = ("per_env", "across_envs")
# Mixed into the user's seeds so evaluation streams differ from the training ones.
EVAL_SALT = 0x5EED_E7A1 % (2**31)
# Key family of the evaluation spawn table (training's table is drawn from jax.random.key(0)
# in envs/env.py `Env._spawn_table`), so evaluation starts are poses training never started at.
EVAL_SPAWN_SALT = 0x57A2_7E5A % (2**31)
NOISE_SPACES = perturb.NOISE_SPACES
# Per-call overhead of an evaluation call, in units of one gaussian level's compute.
_CALL_COST = 4.0
# Columns that exist only when the env keeps a map (info has them); None elsewhere.
MAP_COLUMNS = ("explored_fraction", "map_accuracy")


@dataclasses.dataclass(frozen=True)
class EvalSettings(EvalConfig):
    """Static settings of the sweep (Python scalars / tuples only): the ``[eval]`` config
    section's fields, defaults and rules (``bac.base.config.EvalConfig``), with ``seeds`` resolved
    from a count to the evaluation seeds themselves.

    pgd_step_size is a fraction of epsilon (alpha = pgd_step_size * eps).
    seeds: evaluation seeds; episodes are split evenly over them (episodes = total per level).
    noise_space: "metres": gaussian_sigmas in metres added to the raw depth, then the env's
    own normalisation (depth / max_depth, unclipped; the authors' setting); "normalised": sigma
    on the [0, 1] observation, clipped to [0, 1] when `clip` (clip is used only there).
    FGSM / PGD epsilons are always in normalised units (L-inf on the [0, 1] observation).
    """

    seeds: tuple[int, ...] = tuple(range(EvalConfig.seeds))

    def __post_init__(self):
        self.validate()

    def validate(self) -> None:
        """Raise a one-line UserError naming the first bad key: each field by its config rule
        (as a config file's value would be), then the rules across fields."""
        for f in dataclasses.fields(EvalConfig):
            if f.name != "seeds":
                object.__setattr__(self, f.name,
                                   check_value("eval", f.name, getattr(self, f.name)))
        if not (self.gaussian_sigmas or self.fgsm_epsilons or self.pgd_epsilons
                or any(getattr(self, f"{c}_levels") for c in CORRUPTIONS)):
            raise UserError("eval: no levels to evaluate (all level lists are empty)")
        if len(self.seeds) < 1:
            raise UserError("eval.seeds must name at least one seed")
        if self.fallback_quantile > 0 and self.uncertainty_override:
            raise UserError("eval.fallback_quantile: one action rule at a time; set "
                            "eval.uncertainty_override = false to use the fallback")
        if len(self.seeds) > self.episodes:
            raise UserError(
                f"eval.episodes ({self.episodes}) must be >= the number of eval.seeds "
                f"({len(self.seeds)}): every evaluation seed plays at least one episode"
            )
        if self.episodes % len(self.seeds):
            raise UserError(
                f"eval.episodes ({self.episodes}) must be a multiple of the number of "
                f"eval.seeds ({len(self.seeds)}): the episodes are split evenly over them"
            )

    @property
    def clean_sigmas(self) -> tuple[float, ...]:
        """Gaussian levels with sigma = 0 prepended when missing (the clean baseline)."""
        sig = tuple(float(s) for s in self.gaussian_sigmas)
        return sig if 0.0 in sig else (0.0, *sig)

    def levels(self, perturbation: str) -> tuple[float, ...]:
        """The levels evaluated for one perturbation (gaussian always includes sigma = 0)."""
        if perturbation == "gaussian":
            return self.clean_sigmas
        if perturbation == "dither":  # mirrors the perturbed Gaussian levels (rates at run time)
            return tuple(s for s in self.clean_sigmas if s > 0) if self.dither else ()
        if perturbation in CORRUPTIONS:
            return tuple(float(v) for v in getattr(self, f"{perturbation}_levels"))
        return tuple(float(e) for e in getattr(self, f"{perturbation}_epsilons"))

    def level_space(self, perturbation: str) -> str:
        """Units of a perturbation's levels: "metres" (raw depth) or "normalised" ([0, 1]);
        a corruption's own unit (CORRUPTION_UNITS)."""
        if perturbation in CORRUPTION_UNITS:
            return CORRUPTION_UNITS[perturbation]
        return self.noise_space if perturbation in ("gaussian", "dither") else "normalised"

    @property
    def batch_levels(self) -> int:
        """Levels per vmapped call; the same for every perturbation so one compile serves all.

        levels_per_batch if set, else the size minimising a rough cost: padded slots weighted
        by their per-step forward/backward passes (gaussian, dither and the corruptions 1,
        fgsm 2, pgd steps + 2) plus a
        fixed per-call overhead of _CALL_COST slots (a call is latency-bound on a GPU).
        """
        if self.levels_per_batch:
            return self.levels_per_batch
        weights = {"gaussian": 1.0, "fgsm": 2.0, "pgd": self.pgd_steps + 2.0, "dither": 1.0,
                   **dict.fromkeys(CORRUPTIONS, 1.0)}
        counts = {p: len(self.levels(p)) for p in PERTURBATIONS}

        def cost(c: int) -> float:
            calls = {p: -(-n // c) for p, n in counts.items()}
            return sum(calls[p] * (_CALL_COST + weights[p] * c) for p in PERTURBATIONS)

        return min(range(max(counts.values()), 0, -1), key=cost)


def _as_seeds(value: Any) -> tuple[int, ...]:
    """eval.seeds as given: an int n (seeds 0..n-1) or a sequence of ints."""
    if isinstance(value, bool):
        raise UserError(f"eval.seeds must be an int or a list of ints, got {value!r}")
    if isinstance(value, int):
        if value < 1:
            raise UserError(f"eval.seeds must be >= 1, got {value}")
        return tuple(range(value))
    try:
        return tuple(int(s) for s in value)
    except (TypeError, ValueError):
        raise UserError(f"eval.seeds must be an int or a list of ints, got {value!r}") from None


def settings_from(section: Any) -> EvalSettings:
    """EvalSettings from the ``[eval]`` config section (an ``EvalConfig`` or a mapping of its
    keys); keys a mapping lacks keep the defaults."""
    get = section.get if isinstance(section, dict) else lambda k, d: getattr(section, k, d)
    kwargs = {f.name: get(f.name, None) for f in dataclasses.fields(EvalSettings)}
    kwargs = {k: v for k, v in kwargs.items() if v is not None}
    if "seeds" in kwargs:
        kwargs["seeds"] = _as_seeds(kwargs["seeds"])
    return EvalSettings(**kwargs)
