"""The report side: the evaluation engine's results (``bac.eval``) as tables, tests and figures.

``stats`` (intervals and tests, no SciPy) -> ``gate`` (is each agent competent enough to
compare?) -> ``verdict`` (summary rows, paired comparisons, sanity checks, the verdict) ->
``results`` (with ``columns``, ``figures`` and ``replay``: results.csv, results.md, the
figures, the eval MCAP). ``mechanism`` (per-step margins and flips: mechanism.csv), ``benchmark``
(the uncertainty-method table of ``bac benchmark``) and ``arms`` (the ablation's table over
training seeds) read the same results. The names below are the package's API.
"""

from bac.report.columns import CSV_COLUMNS, TEXT_COLUMNS
from bac.report.replay import EVAL_TOPICS, write_mcap
from bac.report.results import write_csv, write_episodes_csv, write_figures, write_markdown
from bac.report.verdict import compare_models, sanity_checks, summarise, verdict

__all__ = ["CSV_COLUMNS", "EVAL_TOPICS", "TEXT_COLUMNS", "compare_models", "sanity_checks",
           "summarise", "verdict", "write_csv", "write_episodes_csv", "write_figures",
           "write_markdown", "write_mcap"]
