"""Uses of a model's uncertainty at test time, as the benchmark applies them: the authors'
override and the cautious fallback, each at a threshold that is a quantile of the model's own
clean chosen-action variance.

- override (``eval.uncertainty_override`` with ``eval.override_quantile`` = q > 0): where the
  greedy action's variance exceeds the threshold while the least uncertain action's is below
  it, that action instead (``bac.rl.policy.select_action``).
- fallback (``eval.fallback_quantile`` = q > 0): where the greedy action is forward and its
  variance exceeds the threshold, the more probable turn instead
  (``bac.rl.policy.cautious_fallback``; the paper's action set has no turn in place, its turns
  are the slow actions).

The threshold is ``levels.clean_variance_quantile``: the q-quantile over the first image of 256
evaluation starts, every training seed of the method pooled, so the rule fires on about a share
1 - q of clean start states whatever the scale of a method's variances. A model without
uncertainty (DET: zero covariance) gets threshold 0 and the rule never fires. One q per run:
experiments/benchmark_competent.py runs one benchmark per rule and q.
"""

from __future__ import annotations

from collections.abc import Callable

from bac.eval.sweep import EVAL_ACTION_MODE, Model
from bac.rl import policy


def rule_of(settings) -> tuple[str, float] | None:
    """("override" | "fallback", q) of the settings, or None (no rule, or the override at the
    agents' own agent.override_threshold: q = 0)."""
    if settings.fallback_quantile > 0:
        return "fallback", float(settings.fallback_quantile)
    if settings.uncertainty_override and settings.override_quantile > 0:
        return "override", float(settings.override_quantile)
    return None


def select(rule: str, threshold: float) -> Callable:
    """The evaluation's greedy action rule with ``rule`` at ``threshold``."""
    fallback = rule == "fallback"

    def sel(key, probs_mean, probs_cov):
        return policy.select_action(key, probs_mean, probs_cov, mode=EVAL_ACTION_MODE,
                                    uncertainty_override=not fallback, threshold=threshold,
                                    fallback=fallback)

    return sel


def with_rule(model: Model, rule: str, threshold: float) -> Model:
    """``model`` acting by ``rule`` at ``threshold`` (same moments, same attacks)."""
    return model._replace(select=select(rule, threshold))


def apply_rule(env, built: dict, settings, say=None) -> tuple[dict, dict]:
    """(built with every method's rule at its own quantile threshold, {method: threshold});
    ``built`` {method: (Model, seed parameters)} unchanged when the settings set no rule."""
    from bac.eval.levels import clean_variance_quantile

    rule = rule_of(settings)
    if rule is None:
        return built, {}
    name, q = rule
    out, thresholds = {}, {}
    for method, (model, seeds) in built.items():
        thresholds[method] = clean_variance_quantile(env, model, seeds, q)
        out[method] = (with_rule(model, name, thresholds[method]), seeds)
        if say:
            say(f"{method}: {name} threshold {thresholds[method]:.4g} = the {q:g} quantile of "
                "the clean start states' chosen-action variance")
    return out, thresholds


def note(settings, thresholds: dict) -> str:
    """The benchmark.md sentence naming the action rule."""
    rule = rule_of(settings)
    if rule is None:
        return ("Action: greedy, with the authors' override at each agent's "
                "agent.override_threshold." if settings.uncertainty_override
                else "Action: greedy on the mean probabilities, no override or fallback.")
    name, q = rule
    what = ("the authors' override (the least uncertain action where the greedy one's "
            "variance exceeds the threshold and its own is below it)" if name == "override"
            else "the cautious fallback (the more probable turn where the greedy action is "
            "forward and its variance exceeds the threshold)")
    return (f"Action: greedy with {what}; threshold = the {q:g} quantile of each method's clean "
            "start-state variance: " + ", ".join(f"{m} {t:.4g}" for m, t in thresholds.items())
            + ". override_rate in benchmark.csv: the share of steps at which the rule fired.")
