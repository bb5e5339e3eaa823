"""Put the repository root on ``sys.path`` so the scripts in ``experiments/`` import ``bac`` and
``envs`` from a plain checkout (``python experiments/bench_env.py``, PYTHONPATH unset, project
not installed). Import it before any project import; ``REPO`` is the root as a ``Path``.
"""

import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))
