"""The env's settings: ``EnvConfig`` with one rule per field, and ``resolve_config``.

Each field's rule (range, choices, the worlds it applies to, a one-line doc) is its dataclass
metadata, read by ``resolve_config`` for the errors and by ``describe_overrides`` for ``--help``:
the same field-spec style as ``bac.base.config``'s ``_spec`` (envs knows nothing of bac). Errors are
``ValueError``s naming the override.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from envs import rewards, robot, sensors, worlds

# (v m/s, omega rad/s) per action: 0 forward, 1 left, 2 right.
ACTION_PRESETS = {
    "paper": ((0.10, 0.0), (0.05, 0.3), (0.05, -0.3)),
    "gym-gazebo-camera": ((0.20, 0.0), (0.05, 0.2), (0.05, -0.2)),
}
WORLDS = ("circuit2", "empty", "maze")


def _rule(default, *, lo=None, hi=None, lo_open=False, choices=None, worlds=None, doc=""):
    """A field with its rule as metadata: ints and floats lie in [lo, hi] ((lo, hi] with
    ``lo_open``), strings in ``choices``; ``worlds``: the only worlds it applies to."""
    return field(default=default, metadata={"lo": lo, "hi": hi, "lo_open": lo_open,
                                            "choices": choices, "worlds": worlds, "doc": doc})


@dataclass(frozen=True)
class EnvConfig:
    """Resolved environment settings (every field can be overridden in ``envs.make``).

    world: "circuit2" | "empty" | "maze". actions / rewards: preset names.
    max_steps: episode length cap (truncation), in 0.1 s control steps.
    substeps: physics steps per 0.1 s control step.
    action_repeat: control steps one ``env.step`` holds its action for (Brax's action repeat,
    Atari's frame skip): the rewards of those steps are summed, the episode ends at the first
    collision or at max_steps control steps, and the observation is the last one. The agent
    then decides every 0.1 s x action_repeat and its discount spans that time per step; the
    episode itself (metres driven, reward scale) is the same as with action_repeat = 1.
    spawn: "random" (sampled free pose) | "start" (the world's start pose).
    clearance: minimum distance (m) from a spawned robot centre to any wall.
    collision_distance: lidar range (m) below which the step is a collision.
    lidar_beams / lidar_max_range: beam count over 270 degrees, max range (m).
    spawn_table: fixed worlds only: number of random spawn poses drawn once (seed 0) with their
    observations rendered once, so a reset costs no rendering (0: sample and render each reset).
    size: interior side (m) of the ``empty`` room. maze_cells / maze_cell: grid cells per side
    and cell side (m) of the ``maze``. World-specific keys only apply to their world.
    mapping: keep an occupancy map per env (``envs.mapping``; its entropy is the paper reward's
    H and ``info`` gains map_entropy, explored_fraction, map_accuracy, pose_error,
    map_info_gain); False drops the map state, those keys, and the cost.
    map_cell_size: map cell side (m); the grid covers the world's extent, one byte per cell per
    env. Default 0.1 m (circuit2: 94 x 96 cells), not envs.mapping's 0.05 m: the dense update
    costs O(cells in the window) per step, and at 0.05 m (188 x 191) it is several times the
    physics + sensor step on CPU (experiments/bench_mapping.py measures both). 0.1 m still
    resolves the 0.15 m walls and the ~1.6 m corridors. map_range: the range (m) the map uses
    of each beam (0: lidar_max_range); returns at or beyond it mark free space up to it (as
    gmapping's maxUrange). The update's window is sized by it: 2 ceil(1.001 map_range /
    map_cell_size + 1.35) + 1 cells a side, clipped to the grid (at 8 m every stock world fits
    in it, so the window is the grid). map_update: "window" recomputes only that window and
    keeps the map's metrics by increments (a window that is the grid is recounted); "full"
    (the reference) recomputes every cell and recounts the grid each step; both give the
    same map and metrics. odometry_noise: relative
    std of the odometry increments the map is built at (0 = the true pose).
    physics: "mjx" (default) steps MuJoCo MJX (``mjx.step``: the velocity actuators, the
    Euler integrator and the chassis-wall contacts); "kinematic" computes what ``mjx.step``
    computes for this base in free space, in closed form: its dead-beat actuators (kv = inertia /
    timestep, ``envs.robot``) reach the commanded joint velocity in every substep, so each
    substep is qvel = target, qpos += timestep * qvel. It has no contact forces: driving into a
    wall the lidar sees ends the episode (collision_distance 0.21 m) before the 0.18 m chassis
    touches it, so the two differ only where the chassis meets a wall the lidar cannot see (its
    90-degree blind sector, or between beams). An env step compiles in about half the time on a
    CPU (no mjx.step in the program); tests that check plumbing rather than physics use it.
    sensors: how depth and lidar are cast (``envs.sensors``): "planar" (default) the exact 2-D
    column/beam test for level sensors among vertical wall boxes on a flat floor (the env
    refuses a model that is not such a world), "mjx" ``vmap(mjx.ray)`` per pixel and beam (any
    model; the reference, several times slower). Both return the same values.
    """

    world: str
    actions: str = _rule("paper", choices=tuple(ACTION_PRESETS),
                         doc="action preset (forward / left / right twists)")
    rewards: str = _rule("paper", choices=tuple(rewards.PRESETS), doc="reward preset")
    max_steps: int = _rule(1000, lo=1, hi=10**7, doc="episode length cap (truncation)")
    substeps: int = _rule(2, lo=1, hi=20, doc="physics steps per 0.1 s control step")
    action_repeat: int = _rule(1, lo=1, hi=100, doc="0.1 s control steps per env.step (the "
                               "action held, rewards summed; max_steps counts control steps)")
    spawn: str = _rule("random", choices=("random", "start"),
                       doc="random free pose, or the world's start pose")
    clearance: float = _rule(0.4, lo=0.0, hi=5.0, lo_open=True,
                             doc="min distance (m) of a spawn from any wall")
    collision_distance: float = _rule(0.21, lo=0.0, hi=1.0, lo_open=True,
                                      doc="lidar range (m) below which a step is a collision")
    lidar_beams: int = _rule(100, lo=8, hi=2000, doc="lidar beams over 270 degrees")
    lidar_max_range: float = _rule(8.0, lo=0.5, hi=100.0, lo_open=True,
                                   doc="lidar max range (m)")
    spawn_table: int = _rule(1024, lo=0, hi=65536, worlds=("circuit2", "empty"),
                             doc="spawn poses rendered once (0: sample each reset)")
    size: float = _rule(6.0, lo=1.0, hi=100.0, lo_open=True, worlds=("empty",),
                        doc="interior side (m) of the room")
    maze_cells: int = _rule(4, lo=2, hi=10, worlds=("maze",), doc="maze cells per side")
    maze_cell: float = _rule(1.5, lo=0.8, hi=10.0, lo_open=True, worlds=("maze",),
                             doc="maze cell side (m)")
    mapping: bool = _rule(True, doc="keep an occupancy map (the paper reward's H)")
    map_cell_size: float = _rule(0.1, lo=0.0, hi=1.0, lo_open=True, doc="map cell side (m)")
    map_range: float = _rule(0.0, lo=0.0, hi=100.0,
                             doc="range (m) the map uses of each beam (0: lidar_max_range)")
    map_update: str = _rule("window", choices=("window", "full"),
                            doc="update only the window the scan can reach, or every cell "
                            "(reference)")
    odometry_noise: float = _rule(0.05, lo=0, hi=10.0,
                                  doc="relative std of the odometry the map is built at")
    physics: str = _rule("mjx", choices=("mjx", "kinematic"),
                         doc="mjx.step with robot-wall contacts, or the base's free-space "
                         "motion in closed form (no contacts; faster to compile and run)")
    sensors: str = _rule("planar", choices=sensors.SENSORS,
                         doc="how depth and lidar are cast: exact 2-D test, or mjx.ray "
                         "(reference)")


_FIELDS = {f.name: f for f in dataclasses.fields(EnvConfig) if f.name != "world"}


def _allowed(f: dataclasses.Field) -> str:
    """The allowed values of a field, as ``--help`` shows them."""
    m = f.metadata
    if f.type == "bool":
        return "true|false"
    if m["choices"] is not None:
        return "{" + "|".join(m["choices"]) + "}"
    if f.type == "int":
        return f"int in [{m['lo']}, {m['hi']}]"
    return f"number in {'(' if m['lo_open'] else '['}{m['lo']}, {m['hi']}]"


def describe_overrides() -> list[tuple[str, Any, str, str]]:
    """(key, default, allowed values, meaning) of every ``make`` override, for help texts."""
    rows = []
    for k, f in _FIELDS.items():
        doc, only = f.metadata["doc"], f.metadata["worlds"]
        if only is not None:
            doc += f" ({', '.join(only)} only)"
        rows.append((k, f.default, _allowed(f), doc))
    return rows


def _check_value(key: str, value: Any) -> Any:
    """Type/range check of one override by its field's rule; returns the normalised value or
    raises ValueError naming the key."""
    f = _FIELDS[key]
    m = f.metadata
    bad = f"bad value for env override {key!r}: {value!r}; "
    if f.type == "bool":
        if not isinstance(value, bool | np.bool_):
            raise ValueError(bad + "expected a bool")
        return bool(value)
    if m["choices"] is not None:
        if value not in m["choices"]:
            raise ValueError(bad + f"choose one of {m['choices']}")
        return value
    lo, hi = m["lo"], m["hi"]
    if f.type == "int":
        is_int = isinstance(value, int | np.integer) and not isinstance(value, bool)
        if not is_int or not lo <= value <= hi:
            raise ValueError(bad + f"expected an int in [{lo}, {hi}]")
        return int(value)
    number = not isinstance(value, bool) and isinstance(value, int | float | np.number) \
        and math.isfinite(value)
    if not number or not (lo < value if m["lo_open"] else lo <= value) or not value <= hi:
        raise ValueError(bad + f"expected a number in {_allowed(f)[len('number in '):]}")
    return float(value)


def resolve_config(name: str, **overrides) -> EnvConfig:
    """Validate ``overrides`` for world ``name`` into an ``EnvConfig`` (ValueError names the
    bad key)."""
    if name not in WORLDS:
        raise ValueError(f"unknown env {name!r}; choose one of {WORLDS}")
    known = list(_FIELDS)
    values = {}
    for key, value in overrides.items():
        if key not in known:
            raise ValueError(f"unknown env override {key!r} for {name!r}; valid: {known}")
        only = _FIELDS[key].metadata["worlds"]
        if only is not None and name not in only:
            raise ValueError(f"env override {key!r} does not apply to {name!r} (only to "
                             f"{only!r})")
        values[key] = _check_value(key, value)
    cfg = EnvConfig(world=name, **values)
    if cfg.clearance <= max(cfg.collision_distance, robot.CHASSIS_RADIUS):
        raise ValueError(f"bad value for env override 'clearance': {cfg.clearance}; it must "
                         f"exceed collision_distance ({cfg.collision_distance}) and the chassis "
                         f"radius ({robot.CHASSIS_RADIUS})")
    if cfg.rewards in rewards.NEEDS_MAPPING and not cfg.mapping:
        raise ValueError(f"bad value for env override 'rewards': {cfg.rewards!r} reads the map; "
                         f"it needs mapping=True")
    if cfg.map_range > cfg.lidar_max_range:
        raise ValueError(f"bad value for env override 'map_range': {cfg.map_range}; it must not "
                         f"exceed lidar_max_range ({cfg.lidar_max_range}); 0 means "
                         f"lidar_max_range")
    if cfg.collision_distance >= cfg.lidar_max_range:
        raise ValueError("bad value for env override 'collision_distance': it must be below "
                         "lidar_max_range")
    if name == "empty" and cfg.size <= 2 * cfg.clearance:
        raise ValueError(f"bad value for env override 'size': {cfg.size}; the room must be wider "
                         f"than 2 * clearance ({2 * cfg.clearance})")
    if name == "maze" and cfg.maze_cell / 2 - worlds.THICKNESS / 2 <= cfg.clearance:
        raise ValueError(f"bad value for env override 'maze_cell': {cfg.maze_cell}; half a cell "
                         f"less half a wall must exceed clearance ({cfg.clearance})")
    return cfg
