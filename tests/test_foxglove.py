"""The shipped Foxglove layouts name only logged topics; and, where a Foxglove Studio checker is
at hand, the real client: a short run's MCAP and a tiny evaluation's MCAP opened in Foxglove
Studio (headless Chromium) with the shipped layouts, every panel showing data.

The checker is not part of this project: ``BAC_FOXGLOVE_CHECK`` names its ``run.sh`` (called as
``run.sh --mcap FILE --layout FILE --out DIR``; exit 0 pass, 1 fail, 2 setup error). Without it
the Studio tests skip; docs/foxglove.md describes the same check done by hand."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
# an external checker's run.sh (module docstring); unset: the Studio tests skip
CHECK = os.environ.get("BAC_FOXGLOVE_CHECK", "")
LAYOUT = REPO / "experiments" / "foxglove_layout.json"
EVAL_LAYOUT = REPO / "experiments" / "foxglove_eval_layout.json"


def _named_topics(layout: dict) -> set[str]:
    named = set()
    for cfg in layout["configById"].values():
        named |= set(cfg.get("topics", {}))
        for key in ("cameraTopic", "topicPath"):
            if key in cfg:
                named.add(cfg[key].split(".")[0])
        paths = [*cfg.get("paths", []), *([cfg["xAxisPath"]] if "xAxisPath" in cfg else [])]
        named |= {p["value"].split(".")[0] for p in paths}
    return named


@pytest.mark.parametrize("layout_path", [LAYOUT, EVAL_LAYOUT], ids=["train", "eval"])
def test_layout_names_only_logged_topics(layout_path):
    from bac.io.mcap_log import TOPICS
    from bac.report.results import EVAL_TOPICS

    topics = TOPICS if layout_path == LAYOUT else EVAL_TOPICS
    layout = json.loads(layout_path.read_text())
    named = _named_topics(layout)
    assert named and named <= set(topics), named - set(topics)
    kinds = {k.split("!")[0] for k in layout["configById"]}
    assert {"3D", "ImageViewPanel", "Plot"} <= kinds
    # every plot has a legend, and a title that says what its x axis is
    for k, cfg in layout["configById"].items():
        if k.startswith("Plot!"):
            assert cfg["showLegend"] and cfg["foxglovePanelTitle"], k


# Decided before the fixtures are set up: without a checker the Studio tests skip without
# building the shared run and evaluation they would open.
needs_checker = pytest.mark.skipif(
    not CHECK, reason="BAC_FOXGLOVE_CHECK is unset (a Foxglove Studio checker's run.sh); "
                      "docs/foxglove.md has the check by hand")


def _check(mcap: Path, layout: Path, out: Path) -> None:
    if not Path(CHECK).is_file():
        pytest.skip(f"BAC_FOXGLOVE_CHECK={CHECK}: no such file")
    r = subprocess.run([str(CHECK), "--mcap", str(mcap), "--layout", str(layout),
                        "--out", str(out)], capture_output=True, text=True, timeout=900)
    if r.returncode == 2:
        pytest.skip("foxglove-check setup failed (Chromium/npm unavailable): "
                    + (r.stderr.strip().splitlines() or ["?"])[-1])
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-2000:]
    assert "PASS" in r.stdout


@pytest.mark.slow
@needs_checker
def test_foxglove_studio_shows_every_panel(tmp_path, short_run):
    _check(sorted(short_run.glob("train-*.mcap"))[0], LAYOUT, tmp_path / "fox")


@pytest.mark.slow
@needs_checker
def test_foxglove_studio_shows_every_eval_panel(tmp_path, tiny_eval):
    out, _, proc = tiny_eval  # the sweep test_evaluate checks; one MCAP for this layout
    assert proc.returncode == 0, proc.stderr[-2000:]
    _check(out / "eval-000.mcap", EVAL_LAYOUT, tmp_path / "fox")
