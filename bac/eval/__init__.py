"""The noise-robustness evaluation (``python -m bac eval-noise``), one idea per module.

``settings`` (EvalSettings from the ``[eval]`` section) -> ``sweep`` (the pure jitted episodes of
one model under a perturbation) -> ``levels`` (every perturbation and level of a model, as
LevelResult) -> ``verdict`` (with ``stats``: summary rows, paired comparisons, sanity checks,
the verdict) -> ``report`` (with ``figures``, ``replay`` and ``columns``: CSV, results.md,
figures, the eval MCAP) -> ``harness`` (run directories, the output, the sweeps side by side)
-> ``cli`` and ``benchmark``. The names below are the package's API.
"""

from bac.eval.columns import CSV_COLUMNS, TEXT_COLUMNS
from bac.eval.levels import LevelResult, episode_keys, evaluate_constant, evaluate_model
from bac.eval.replay import EVAL_TOPICS, write_mcap
from bac.eval.report import write_csv, write_episodes_csv, write_figures, write_markdown
from bac.eval.settings import MAP_COLUMNS, MODELS, PERTURBATIONS, EvalSettings, settings_from
from bac.eval.sweep import Model, eval_spawn_poses, make_eval_reset, make_evaluator
from bac.eval.verdict import compare_models, sanity_checks, summarise, verdict

__all__ = ["CSV_COLUMNS", "EVAL_TOPICS", "MAP_COLUMNS", "MODELS", "PERTURBATIONS", "TEXT_COLUMNS",
           "EvalSettings", "LevelResult", "Model", "compare_models", "episode_keys",
           "eval_spawn_poses", "evaluate_constant", "evaluate_model", "make_eval_reset",
           "make_evaluator", "sanity_checks", "settings_from", "summarise", "verdict",
           "write_csv", "write_episodes_csv", "write_figures", "write_markdown", "write_mcap"]
