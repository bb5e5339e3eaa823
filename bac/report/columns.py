"""The columns of results.csv (one row per model x perturbation x level; ``summarise``'s rows):
the report writes them, the eval MCAP's /eval/metrics schema types them."""

from __future__ import annotations

CSV_COLUMNS = (
    "model",
    "perturbation",
    "level",
    "level_space",
    "train_seeds",
    "episodes",
    "mean_reward",
    "ci95",
    "ci_method",
    "episode_ci95",
    "reward_std",
    "seed_std",
    "drop",
    "drop_ci95",
    "collision_rate",
    "collision_ci95",
    "episode_length",
    "truncated_rate",
    "snr_db",
    "action_variance",
    "override_rate",
    "action_variance_median",
    "action_variance_p90",
    "clean_variance_median",
    "action_change_rate",
    "prob_shift",
    "noise_detection_auroc",
    "survival_rate",
    "survival_ci95",
    "survival_mcnemar_p",
    "forward_share",
    "forward_clone_rate",
    "dither_rate",
    "noise_detection_auroc_pooled",
    "entropy_detection_auroc",
    "entropy_detection_auroc_pooled",
    "explored_fraction",
    "map_accuracy",
)
# Text columns (the rest are numbers or empty).
TEXT_COLUMNS = ("model", "perturbation", "level_space", "ci_method")
