"""``foxglove.Grid`` messages for occupancy maps (host side, numpy in, JSON-able dict out).

Knows nothing of ``envs``: it takes an occupancy probability per cell and the grid geometry.
Each cell packs five uint8 bytes: ``red``, ``green``, ``blue``, ``alpha`` (Foxglove's 3D panel
colours the grid by these when present: "rgba-fields" mode) and ``occupancy`` (percent, 255 =
unknown) for inspection. Colours follow the ROS map convention with a little shading: free cells
(p <= 0.5) white to light grey as confidence falls, occupied cells black to dark grey, unknown
cells a translucent blue-grey, so one observation already reads as free or occupied.
Rows run along +y from the grid's corner at (xmin, ymin), as ``foxglove.Grid`` expects
(row-major, y-major).
"""

from __future__ import annotations

import base64

import numpy as np

UINT8 = 1  # foxglove.NumericType
FIELDS = [{"name": n, "offset": i, "type": UINT8}
          for i, n in enumerate(("red", "green", "blue", "alpha", "occupancy"))]
CELL_STRIDE = len(FIELDS)
UNKNOWN_RGBA = (110, 120, 140, 140)
SEEN_ALPHA = 230
SHADE = 80  # grey levels between a certain cell and p = 0.5


def grid_cells(probability: np.ndarray, observed: np.ndarray) -> np.ndarray:
    """Packed cell bytes [H, W, 5] uint8 from occupancy ``probability`` [H, W] in [0, 1] and
    ``observed`` [H, W] bool."""
    p = np.clip(np.nan_to_num(np.asarray(probability, np.float64), nan=0.5), 0.0, 1.0)
    seen = np.asarray(observed, bool)
    if p.ndim != 2 or seen.shape != p.shape:
        raise ValueError(f"probability and observed must be [H, W] alike, got {p.shape} and "
                         f"{seen.shape}")
    shade = np.where(p <= 0.5, 255 - SHADE * p / 0.5, SHADE * (1 - p) / 0.5)
    shade = np.round(shade).astype(np.uint8)  # free: 255..175, occupied: 80..0
    out = np.empty(p.shape + (CELL_STRIDE,), np.uint8)
    for c in range(3):
        out[..., c] = np.where(seen, shade, UNKNOWN_RGBA[c])
    out[..., 3] = np.where(seen, SEEN_ALPHA, UNKNOWN_RGBA[3])
    out[..., 4] = np.where(seen, np.round(100 * p).astype(np.uint8), 255)
    return out


def grid_msg(ns: int, probability: np.ndarray, observed: np.ndarray, origin, cell_size: float,
             frame_id: str = "world", z: float = 0.002) -> dict:
    """A ``foxglove.Grid`` dict for one occupancy map.

    ns: timestamp (ns). probability / observed: [H, W] (see :func:`grid_cells`).
    origin: (xmin, ymin) of the grid's corner in ``frame_id``, metres. cell_size: metres.
    z: height of the grid plane, metres (just above the floor, so it is drawn under the robot).
    """
    cells = grid_cells(probability, observed)
    rows, cols, _ = cells.shape
    if not (np.isfinite(cell_size) and cell_size > 0):
        raise ValueError(f"cell_size must be > 0, got {cell_size}")
    x0, y0 = (float(v) for v in origin)
    return {
        "timestamp": {"sec": int(ns) // 1_000_000_000, "nsec": int(ns) % 1_000_000_000},
        "frame_id": frame_id,
        "pose": {"position": {"x": x0, "y": y0, "z": float(z)},
                 "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}},
        "column_count": int(cols),
        "cell_size": {"x": float(cell_size), "y": float(cell_size)},
        "row_stride": int(cols * CELL_STRIDE),
        "cell_stride": CELL_STRIDE,
        "fields": [dict(f) for f in FIELDS],
        "data": base64.b64encode(cells.tobytes()).decode("ascii"),
    }
