"""Figure cosmetics (issue 25): integer episode ticks, the moving-average window no longer
than the episodes shown, rate axes within [0, 1]."""

import numpy as np
import pytest

figures = pytest.importorskip("bac.report.figures")
pytest.importorskip("matplotlib")


@pytest.fixture
def kept_figures(monkeypatch):
    """pyplot whose close() keeps the figure, so the test can read its axes."""
    plt = figures._pyplot()
    plt.close("all")
    monkeypatch.setattr(plt, "close", lambda *a, **k: None)
    yield plt
    monkeypatch.undo()
    plt.close("all")


def test_fig3_window_and_integer_ticks(kept_figures, tmp_path):
    plt = kept_figures
    rewards = np.array([4.0, 0.0, 2.0, 6.0, 3.0])  # 5 episodes, window 20 asked
    figures.fig3({("bayes", "clean"): rewards, ("bayes", "noisy"): rewards - 1.0}, "σ = 0.5",
                 tmp_path / "ma.png", tmp_path / "cum.png", window=20)
    ma = plt.figure(plt.get_fignums()[0]).axes[0]
    assert "window 5" in ma.get_ylabel()
    clean = next(ln for ln in ma.lines if ln.get_label() == "clean")
    # window 5 over 5 episodes: the running mean, by hand
    np.testing.assert_allclose(clean.get_ydata(), [4.0, 2.0, 2.0, 3.0, 3.0])
    lo, hi = ma.get_xlim()
    ticks = [t for t in ma.get_xticks() if lo <= t <= hi]
    assert ticks and all(float(t).is_integer() for t in ticks), ticks


def test_rate_axis_stays_within_zero_and_one(kept_figures, tmp_path):
    plt = kept_figures
    rows = [{"model": m, "perturbation": "gaussian", "level": lv, "mean_reward": 1.0,
             "ci95": 0.1, "collision_rate": rate, "collision_ci95": 0.0, "episodes": 10,
             "train_seeds": 1, "level_space": "metres"}
            for m in ("bayes", "det") for lv, rate in ((0.0, 0.0), (0.3, 1.0))]
    figures.robustness_vs_level(rows, tmp_path / "rob.png")
    ax = next(a for a in plt.figure(plt.get_fignums()[0]).axes
              if a.get_ylabel().startswith("collision rate"))
    lo, hi = ax.get_ylim()
    assert lo == 0.0 and hi == 1.0
