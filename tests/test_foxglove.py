"""The real client: a short run's MCAP opened in Foxglove Studio (headless Chromium) with the
shipped layout; every panel must show data. Skips only when the checker cannot be set up."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest
from _trainer_run import short_run

REPO = Path(__file__).resolve().parents[1]
CHECK = (REPO / ".." / "shared" / "foxglove-check" / "run.sh").resolve()
LAYOUT = REPO / "experiments" / "foxglove_layout.json"


def test_layout_names_only_logged_topics():
    from bac.mcap_log import TOPICS

    layout = json.loads(LAYOUT.read_text())
    named = set()
    for cfg in layout["configById"].values():
        named |= set(cfg.get("topics", {}))
        if "cameraTopic" in cfg:
            named.add(cfg["cameraTopic"])
        named |= {p["value"].split(".")[0] for p in cfg.get("paths", [])}
    assert named and named <= set(TOPICS), named - set(TOPICS)
    kinds = {k.split("!")[0] for k in layout["configById"]}
    assert {"3D", "ImageViewPanel", "Plot"} <= kinds


@pytest.mark.slow
def test_foxglove_studio_shows_every_panel(tmp_path):
    if not CHECK.is_file():
        pytest.skip(f"foxglove-check not found at {CHECK}")
    mcap = sorted(short_run().glob("train-*.mcap"))[0]
    r = subprocess.run([str(CHECK), "--mcap", str(mcap), "--layout", str(LAYOUT),
                        "--out", str(tmp_path / "fox")], capture_output=True, text=True,
                       timeout=900)
    if r.returncode == 2:
        pytest.skip("foxglove-check setup failed (Chromium/npm unavailable): "
                    + (r.stderr.strip().splitlines() or ["?"])[-1])
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-2000:]
    assert "PASS" in r.stdout
