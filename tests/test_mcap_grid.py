"""foxglove.Grid occupancy messages (bac.io.mcap_grid) against Foxglove's published JSON Schema."""

from __future__ import annotations

import base64
import json
from pathlib import Path

import jsonschema
import numpy as np
import pytest

from bac.io import mcap_grid

SCHEMA = json.loads((Path(__file__).parent / "schemas" / "Grid.json").read_text())


@pytest.fixture
def grid():
    rng = np.random.default_rng(0)
    prob = rng.uniform(0, 1, (7, 5))
    prob[0, 0] = np.nan  # must not leak into the JSON
    observed = rng.uniform(size=(7, 5)) > 0.3
    return prob, observed


def test_grid_msg_validates_against_foxglove_schema(grid):
    prob, observed = grid
    msg = mcap_grid.grid_msg(1_500_000_123, prob, observed, origin=(-3.2, 1.5), cell_size=0.05)
    text = json.dumps(msg, allow_nan=False)  # Foxglove's parser rejects NaN/Infinity
    jsonschema.validate(json.loads(text), SCHEMA)
    assert msg["timestamp"] == {"sec": 1, "nsec": 500_000_123}
    assert msg["column_count"] == 5 and msg["cell_stride"] == 5 and msg["row_stride"] == 25
    assert msg["pose"]["position"] == {"x": -3.2, "y": 1.5, "z": 0.002}
    assert msg["cell_size"] == {"x": 0.05, "y": 0.05}
    names = [f["name"] for f in msg["fields"]]
    assert names == ["red", "green", "blue", "alpha", "occupancy"]
    assert [f["offset"] for f in msg["fields"]] == [0, 1, 2, 3, 4]


def test_grid_bytes_are_row_major_from_the_corner(grid):
    prob, observed = grid
    msg = mcap_grid.grid_msg(0, prob, observed, origin=(0, 0), cell_size=0.1)
    raw = np.frombuffer(base64.b64decode(msg["data"]), np.uint8)
    assert raw.size == 7 * msg["row_stride"]
    for i, j in [(0, 1), (3, 4), (6, 0), (5, 2)]:  # row i (y), column j (x)
        cell = raw[i * msg["row_stride"] + j * msg["cell_stride"]:][:5]
        p = 0.5 if np.isnan(prob[i, j]) else prob[i, j]
        if observed[i, j]:
            assert cell[4] == round(100 * p)
            grey = 255 - 80 * p / 0.5 if p <= 0.5 else 80 * (1 - p) / 0.5
            assert cell[0] == cell[1] == cell[2] == round(grey)
            assert (cell[0] >= 175) == (p <= 0.5)  # free reads light, occupied dark
            assert cell[3] == mcap_grid.SEEN_ALPHA
        else:
            assert cell[4] == 255 and tuple(cell[:4]) == mcap_grid.UNKNOWN_RGBA


def test_bad_inputs_raise():
    with pytest.raises(ValueError, match="observed"):
        mcap_grid.grid_msg(0, np.zeros((3, 3)), np.zeros((3, 2), bool), (0, 0), 0.1)
    with pytest.raises(ValueError, match="cell_size"):
        mcap_grid.grid_msg(0, np.zeros((3, 3)), np.zeros((3, 3), bool), (0, 0), 0.0)
