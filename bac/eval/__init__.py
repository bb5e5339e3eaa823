"""The evaluation engine: a trained model's episodes under each perturbation and level.

``settings`` (EvalSettings from the ``[eval]`` section) -> ``sweep`` (the pure jitted episodes of
one model under a perturbation; ``episode`` holds its per-episode plumbing) -> ``levels`` (every
perturbation and level of a model, as LevelResult) -> ``harness`` (run directories, the output
folder, the sweeps side by side). ``methods``, ``moments`` and ``uses`` are the uncertainty
methods of ``bac benchmark`` and the rules that act on their uncertainty. Turning the results
into tables, tests and figures is ``bac.report``'s job, one layer up. The names below are the
package's API.
"""

from bac.eval.levels import LevelResult, episode_keys, evaluate_constant, evaluate_model
from bac.eval.settings import MAP_COLUMNS, MODELS, PERTURBATIONS, EvalSettings, settings_from
from bac.eval.sweep import Model, eval_spawn_poses, make_eval_reset, make_evaluator

__all__ = ["MAP_COLUMNS", "MODELS", "PERTURBATIONS", "EvalSettings", "LevelResult", "Model",
           "episode_keys", "eval_spawn_poses", "evaluate_constant", "evaluate_model",
           "make_eval_reset", "make_evaluator", "settings_from"]
