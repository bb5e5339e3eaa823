"""World geometry as data: wall tables, procedural mazes, and spawn sampling.

Walls are float32 rows (x, y, yaw, length, thickness) in the world frame (metres, radians),
1 m high. A world has a fixed number of wall slots K, so one MJX model serves all its layouts.

- ``circuit2``: gym-gazebo's Circuit 2 (the paper's track), spawns drawn from a precomputed table of
  free points in the corridors (flood-filled from the start, at least ``clearance`` from walls).
- ``empty``: a closed square room of interior side ``size`` centred at the origin.
- ``maze``: an ``n x n`` grid of cells whose interior walls are the edges *not* in a random
  spanning tree of the cell graph (Kruskal on random edge weights). A spanning tree of n^2
  cells keeps n^2 - 1 of the 2 n (n - 1) interior edges open, so every layout has exactly
  (n - 1)^2 interior walls plus 4 outer ones, and every cell is reachable from every other.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

THICKNESS = 0.15

# Circuit 2 in its model frame: (x, y, yaw deg, length); thickness 0.15 m (its world file).
_CIRCUIT2_MODEL = (
    (-4.6, 1.725, -90.0, 5.75),
    (-2.675, -1.075, 0.0, 4.0),
    (-3.036, 1.559, -90.0, 2.25),
    (-1.111, 0.509, 0.0, 4.0),
    (0.814, -1.291, -90.0, 3.75),
    (1.9, -3.091, 0.0, 2.25),
    (3.0215, -0.1735, 89.85, 5.985),
    (-0.02, 2.744, 180.0, 6.2),
    (-0.75, -2.875, -90.0, 3.7),
    (1.925, -4.675, 0.0, 5.5),
    (4.6, 0.0, 90.0, 9.5),
    (0.05, 4.675, 180.0, 9.25),
)
_CIRCUIT2_PLACEMENT = (0.0, -3.85, 1.567)  # model frame in the world: x, y, yaw


def wrap_angle(a):
    """Angle(s) wrapped to [-pi, pi)."""
    return (a + math.pi) % (2 * math.pi) - math.pi


def circuit2_walls() -> np.ndarray:
    """Circuit 2 walls [12, 5] in the world frame."""
    px, py, pyaw = _CIRCUIT2_PLACEMENT
    c, s = math.cos(pyaw), math.sin(pyaw)
    rows = []
    for x, y, yaw_deg, length in _CIRCUIT2_MODEL:
        wx, wy = px + c * x - s * y, py + s * x + c * y
        rows.append((wx, wy, wrap_angle(math.radians(yaw_deg) + pyaw), length, THICKNESS))
    return np.asarray(rows, np.float32)


def room_walls(size: float) -> np.ndarray:
    """Four walls [4, 5] enclosing a square of interior side ``size`` centred at the origin."""
    off = size / 2 + THICKNESS / 2
    length = size + 2 * THICKNESS  # overlap at the corners so they are closed
    return np.asarray(
        [
            (0.0, off, 0.0, length, THICKNESS),
            (0.0, -off, 0.0, length, THICKNESS),
            (off, 0.0, math.pi / 2, length, THICKNESS),
            (-off, 0.0, math.pi / 2, length, THICKNESS),
        ],
        np.float32,
    )


def wall_distance(points: np.ndarray, walls: np.ndarray) -> np.ndarray:
    """Distance (metres) from each point [P, 2] to the nearest wall box footprint; [P]."""
    d = np.full(points.shape[0], np.inf)
    for x, y, yaw, length, thickness in walls:
        if length <= 0:
            continue
        c, s = math.cos(yaw), math.sin(yaw)
        dx, dy = points[:, 0] - x, points[:, 1] - y
        lx, ly = c * dx + s * dy, -s * dx + c * dy
        ex = np.maximum(np.abs(lx) - length / 2, 0.0)
        ey = np.maximum(np.abs(ly) - thickness / 2, 0.0)
        d = np.minimum(d, np.hypot(ex, ey))
    return d


def extent(walls: np.ndarray) -> tuple[float, float, float, float]:
    """Bounding box (xmin, xmax, ymin, ymax) of the walls' footprints, metres."""
    corners = []
    for x, y, yaw, length, thickness in walls:
        if length <= 0:
            continue
        c, s = math.cos(yaw), math.sin(yaw)
        for u in (-length / 2, length / 2):
            for v in (-thickness / 2, thickness / 2):
                corners.append((x + c * u - s * v, y + s * u + c * v))
    pts = np.asarray(corners)
    return (float(pts[:, 0].min()), float(pts[:, 0].max()),
            float(pts[:, 1].min()), float(pts[:, 1].max()))


def free_points(walls: np.ndarray, start: tuple[float, float], clearance: float,
                spacing: float = 0.05) -> np.ndarray:
    """Grid points [P, 2] reachable from ``start`` whose disc of radius ``clearance`` +
    spacing/sqrt(2) is clear of every wall, so any point within spacing/2 (per axis) of one of
    them is at least ``clearance`` from every wall. Reachability is a 4-connected flood fill over
    such points, so the table covers the corridors connected to the start and nothing outside.
    """
    xmin, xmax, ymin, ymax = extent(walls)
    xs = np.arange(xmin, xmax + spacing, spacing)
    ys = np.arange(ymin, ymax + spacing, spacing)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    pts = np.stack([gx.ravel(), gy.ravel()], axis=1)
    free = (wall_distance(pts, walls) >= clearance + spacing / math.sqrt(2)).reshape(gx.shape)
    i0 = int(np.argmin(np.abs(xs - start[0])))
    j0 = int(np.argmin(np.abs(ys - start[1])))
    if not free[i0, j0]:
        raise ValueError(f"bad value for env override 'clearance': {clearance} m is more than the "
                         f"start {tuple(start)}'s distance to the nearest wall")
    return pts[flood_fill(free, (i0, j0)).ravel()].astype(np.float32)


def flood_fill(free: np.ndarray, seed: tuple[int, int]) -> np.ndarray:
    """Cells of the boolean grid ``free`` 4-connected to ``seed`` through free cells (host)."""
    reached = np.zeros_like(free, dtype=bool)
    reached[seed] = True
    while True:  # dilate inside the free set until nothing changes
        grown = reached.copy()
        grown[1:] |= reached[:-1]
        grown[:-1] |= reached[1:]
        grown[:, 1:] |= reached[:, :-1]
        grown[:, :-1] |= reached[:, 1:]
        grown &= free
        if np.array_equal(grown, reached):
            return reached
        reached = grown


def sample_from_table(key, table, spacing: float = 0.05):
    """A pose [3] (x, y, yaw) at a random table point, jittered within spacing/2, random yaw."""
    k_idx, k_jit, k_yaw = jax.random.split(key, 3)
    idx = jax.random.randint(k_idx, (), 0, table.shape[0])
    xy = table[idx] + jax.random.uniform(k_jit, (2,), minval=-spacing / 2, maxval=spacing / 2)
    yaw = jax.random.uniform(k_yaw, (), minval=-math.pi, maxval=math.pi)
    return jnp.concatenate([xy, yaw[None]])


@dataclass(frozen=True)
class MazeLayout:
    """Static geometry of an n x n maze of square cells (cell side ``cell``), centred at 0.

    edges: [E, 2] int, the two cell indices (i * n + j) each interior edge separates.
    edge_walls: [E, 5] float32, the wall that closes each interior edge.
    outer: [4, 5] float32, the enclosing walls.
    """

    n: int
    cell: float
    edges: np.ndarray
    edge_walls: np.ndarray
    outer: np.ndarray

    @property
    def num_walls(self) -> int:
        return 4 + (self.n - 1) ** 2

    def cell_centre(self, idx):
        """Centre (x, y) of cell index ``idx`` (i along x, j along y)."""
        i, j = idx // self.n, idx % self.n
        lo = -self.n * self.cell / 2
        return jnp.stack([lo + (i + 0.5) * self.cell, lo + (j + 0.5) * self.cell])


def maze_layout(n: int, cell: float) -> MazeLayout:
    """Precompute the edge table of an n x n maze (see module docstring)."""
    lo = -n * cell / 2
    length = cell + THICKNESS  # closes the junctions between segments
    edges, walls = [], []
    for i in range(n):
        for j in range(n):
            if i + 1 < n:  # neighbour along +x: a wall parallel to y at x = lo + (i+1) cell
                edges.append((i * n + j, (i + 1) * n + j))
                walls.append((lo + (i + 1) * cell, lo + (j + 0.5) * cell, math.pi / 2, length,
                              THICKNESS))
            if j + 1 < n:  # neighbour along +y: a wall parallel to x
                edges.append((i * n + j, i * n + j + 1))
                walls.append((lo + (i + 0.5) * cell, lo + (j + 1) * cell, 0.0, length,
                              THICKNESS))
    return MazeLayout(n=n, cell=cell, edges=np.asarray(edges, np.int32),
                      edge_walls=np.asarray(walls, np.float32), outer=room_walls(n * cell))


def maze_walls(key, layout: MazeLayout):
    """Walls [4 + (n-1)^2, 5] of a random maze: outer walls, then the closed interior edges.

    Kruskal's algorithm on random edge weights with a label-relabelling union-find; a fixed
    number of iterations (one per edge), so it is jit/vmap-able.
    """
    n_cells, n_edges = layout.n**2, layout.edges.shape[0]
    edges = jnp.asarray(layout.edges)
    order = jnp.argsort(jax.random.uniform(key, (n_edges,)))

    def visit(k, carry):
        labels, is_open = carry
        e = order[k]
        la, lb = labels[edges[e, 0]], labels[edges[e, 1]]
        join = la != lb
        labels = jnp.where(join & (labels == lb), la, labels)
        return labels, is_open.at[e].set(join)

    init = (jnp.arange(n_cells), jnp.zeros(n_edges, bool))
    _, is_open = jax.lax.fori_loop(0, n_edges, visit, init, unroll=True)
    closed = jnp.nonzero(~is_open, size=(layout.n - 1) ** 2, fill_value=0)[0]
    interior = jnp.asarray(layout.edge_walls)[closed]
    return jnp.concatenate([jnp.asarray(layout.outer), interior], axis=0)


def maze_spawn(key, layout: MazeLayout, clearance: float):
    """A pose [3] uniformly in a random cell, at least ``clearance`` from the cell's boundary
    walls (so from every wall), with a random yaw."""
    k_cell, k_off, k_yaw = jax.random.split(key, 3)
    idx = jax.random.randint(k_cell, (), 0, layout.n**2)
    half = layout.cell / 2 - THICKNESS / 2 - clearance
    xy = layout.cell_centre(idx) + jax.random.uniform(k_off, (2,), minval=-half, maxval=half)
    yaw = jax.random.uniform(k_yaw, (), minval=-math.pi, maxval=math.pi)
    return jnp.concatenate([xy, yaw[None]])


@dataclass(frozen=True)
class World:
    """A world's static description and its two samplers.

    slot_sizes: [K, 2] (length, thickness) per wall slot (fixed in the MJX model).
    fixed_walls: [K, 5] for worlds with one layout, else None.
    start: (x, y, yaw) start pose. extent: (xmin, xmax, ymin, ymax) metres.
    walls(key) -> [K, 5]; spawn(key, walls) -> pose [3] clear of those walls.
    """

    name: str
    slot_sizes: np.ndarray
    fixed_walls: np.ndarray | None
    start: tuple[float, float, float]
    extent: tuple[float, float, float, float]
    walls: Callable[[jax.Array], jax.Array]
    spawn: Callable[[jax.Array, jax.Array], jax.Array]


SPAWN_SPACING = 0.05


def fixed_world(name: str, walls: np.ndarray, start, clearance: float) -> World:
    """A world with one wall layout; spawns come from its free-point table."""
    table = jnp.asarray(free_points(walls, start[:2], clearance, SPAWN_SPACING))
    const = jnp.asarray(walls)
    return World(
        name=name, slot_sizes=walls[:, 3:5].copy(), fixed_walls=walls, start=tuple(start),
        extent=extent(walls), walls=lambda key: const,
        spawn=lambda key, _walls: sample_from_table(key, table, SPAWN_SPACING),
    )


def maze_world(n: int, cell: float, clearance: float) -> World:
    """The procedural maze: a new layout per key, spawns in random cells."""
    layout = maze_layout(n, cell)
    slots = np.concatenate([layout.outer[:, 3:5], layout.edge_walls[: (n - 1) ** 2, 3:5]])
    c0 = -n * cell / 2 + cell / 2
    return World(
        name="maze", slot_sizes=slots, fixed_walls=None, start=(c0, c0, 0.0),
        extent=extent(layout.outer), walls=lambda key: maze_walls(key, layout),
        spawn=lambda key, _walls: maze_spawn(key, layout, clearance),
    )
