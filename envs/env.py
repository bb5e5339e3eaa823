"""The functional environment: static ``Env`` (config, models, tables) + dynamic ``EnvState``.

``reset(key, pose=None) -> (state, obs)`` and ``step(state, action) -> (state, obs, reward,
done, info)`` are pure functions of their arguments (jit/vmap-able; batch with ``jax.vmap``).
``step`` auto-resets: where ``done``, the returned state/obs are a fresh episode's, and
``info`` describes the step that just ended (``final_obs``, ``pose``, ``depth`` before reset).

Physics: each 0.1 s control step runs ``substeps`` ``mjx.step`` calls; the velocity targets are
recomputed from the current yaw every substep. Collision is any lidar beam < 0.21 m, which
fires before the chassis (radius 0.18 m) touches a wall at the commanded speeds.

Mapping hook: a ``mapper`` with ``init(key, walls, pose) -> map_state`` and
``update(key, map_state, pose, lidar) -> (map_state, entropy, metrics)`` (metrics: dict of
scalars, merged into ``info``; ``map_info_gain`` also feeds the ``explore`` reward). Its entropy
feeds the reward's H. By default (``mapping=True``) it is ``envs.mapper.Mapper`` built from the
world and the ``map_*`` / ``odometry_noise`` overrides; ``make(..., mapper=...)`` swaps in
another. With ``mapping=False`` ``state.map_state`` is ``()`` and ``state.map_entropy`` is
+inf (the H term is 0).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from envs import action_repeat, render, rewards, robot, sensors, worlds
from envs import mapper as map_hook
from envs.action_repeat import ControlStep
from envs.config import ACTION_PRESETS, EnvConfig, resolve_config
from envs.contract import EnvContract, SensorGeometry
from envs.spaces import ACTION_NAMES, Box, Discrete, check_action

_SPAWN_TABLES: dict = {}  # (EnvConfig, walls bytes) -> spawn table, oldest first

RESOLUTION = 32
FOVY_DEG = 60.0
NEAR, FAR = 0.05, 8.0
@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class EnvState:
    """Dynamic state of one env (all leaves jax arrays; batch by vmap).

    qpos, qvel: [3] planar joints (x m, y m, yaw rad wrapped to [-pi, pi)) and their rates.
    walls: [K, 5] the current walls (x, y, yaw, length, thickness).
    key: PRNG key for auto-resets (and the mapper). t: int32 steps taken this episode.
    episode_return: float32 sum of rewards this episode.
    turn_history: bool [history_len], recent actions that were turns, oldest first.
    map_state: the mapper's state (``()`` without one). map_entropy: float32 (+inf without one).
    """

    qpos: jax.Array
    qvel: jax.Array
    walls: jax.Array
    key: jax.Array
    t: jax.Array
    episode_return: jax.Array
    turn_history: jax.Array
    map_state: Any
    map_entropy: jax.Array

    @property
    def pose(self) -> jax.Array:
        """[..., 3] robot pose (x, y, yaw)."""
        return self.qpos


def _make_world(cfg: EnvConfig) -> worlds.World:
    if cfg.world == "circuit2":
        return worlds.fixed_world("circuit2", worlds.circuit2_walls(), (0.0, 0.0, 0.0),
                                  cfg.clearance)
    if cfg.world == "empty":
        return worlds.fixed_world("empty", worlds.room_walls(cfg.size), (0.0, 0.0, 0.0),
                                  cfg.clearance)
    return worlds.maze_world(cfg.maze_cells, cfg.maze_cell, cfg.clearance)


class Env(EnvContract):
    """A differential-drive robot world (static part); see the module docstring.

    Attributes: config, num_actions (3), observation_shape (32, 32, 1), action_space
    (``Discrete(3)``: forward, left, right), observation_space (``Box`` [32, 32, 1] float32 in
    [0, 1]: depth / max_depth), mj_model, mjx_model,
    max_depth (m), lidar_angles ([n_beams] rad, robot frame), lidar_max_range (m),
    world_extent (xmin, xmax, ymin, ymax) m, walls ([K, 5] for fixed worlds, None for maze),
    num_walls (K), control_dt (s per ``step``: 0.1 x action_repeat), action_repeat,
    spawn_table (tabled spawn poses, 0 for none), camera (sensors.Camera), planar_scene
    (sensors.PlanarScene for sensors="planar", else None), reward_preset, mapper.
    """

    num_actions = 3
    observation_shape = (RESOLUTION, RESOLUTION, 1)
    action_space = Discrete(3, ACTION_NAMES)
    observation_space = Box(observation_shape, 0.0, 1.0, np.float32)
    control_period = 0.1  # s of one control step (physics substeps x timestep)

    def __init__(self, config: EnvConfig, mapper=None):
        self.config = config
        self.mapper = mapper
        self.action_repeat = config.action_repeat
        self.control_dt = self.control_period * config.action_repeat  # s per env.step
        self.world = _make_world(config)
        self.mj_model = robot.build_model(self.world.slot_sizes,
                                          self.control_period / config.substeps,
                                          name=f"kobuki_{config.world}")
        self.mjx_model = mjx.put_model(self.mj_model)
        self._data0 = mjx.make_data(self.mjx_model)
        self.camera = sensors.camera_from_model(self.mj_model, "depth", RESOLUTION, NEAR, FAR)
        self.planar_scene = None  # the 2.5-D sensors' static scene (sensors="planar")
        if config.sensors == "planar":
            try:
                self.planar_scene = sensors.planar_scene(self.mj_model, self.camera)
            except ValueError as err:
                raise ValueError(f"bad value for env override 'sensors': 'planar' refuses this "
                                 f"model ({err}); use sensors='mjx'") from None
        self.max_depth = FAR
        self.lidar_angles = sensors.lidar_angles(config.lidar_beams)
        self.lidar_max_range = config.lidar_max_range
        self.world_extent = self.world.extent
        self.walls = self.world.fixed_walls
        self.num_walls = int(self.world.slot_sizes.shape[0])
        self.reward_preset = rewards.PRESETS[config.rewards]
        if self.mapper is None and config.mapping:
            self.mapper = self._make_mapper()
        self._commands = np.asarray(ACTION_PRESETS[config.actions], np.float32)
        self._spawns = self._spawn_table()
        # One traced step per env object: every program that steps this env (training chunk,
        # evaluation sweep, gate rollouts, eval_shape probes) reuses its jaxpr, and vmap reuses
        # its batched form, instead of tracing and batching mjx.step again (seconds each on CPU).
        self._step_jit = jax.jit(self._step)
        self.spawn_table = config.spawn_table if (config.spawn == "random"
                                                  and self.walls is not None) else 0

    @property
    def max_steps(self) -> int:
        """The episode limit in ``step`` calls (the contract's): ``config.max_steps`` control
        steps, ``action_repeat`` of them per call (the last call may hold fewer)."""
        return -(-self.config.max_steps // self.config.action_repeat)

    @property
    def sensor_geometry(self) -> SensorGeometry:
        """The depth camera and the lidar as logs draw them (this env's own beams and range)."""
        return SensorGeometry(
            camera_pixels=(RESOLUTION, RESOLUTION),
            camera_fovy_deg=float(self.mj_model.camera("depth").fovy[0]),
            camera_pos=tuple(float(c) for c in robot.CAMERA_POS),
            lidar_angle_min=float(self.lidar_angles[0]),
            lidar_angle_max=float(self.lidar_angles[-1]),
            lidar_max_range=float(self.lidar_max_range))

    def _make_mapper(self) -> map_hook.Mapper:
        """The occupancy mapper for this world (ground truth rasterised once if walls are
        fixed; the explored fraction then counts the free cells reachable from the start)."""
        fixed, cfg = self.world.fixed_walls, self.config
        try:
            return map_hook.make_mapper(
                self.world_extent, self.lidar_angles, cfg.map_range or self.lidar_max_range,
                fixed_walls=fixed, start=None if fixed is None else tuple(self.world.start[:2]),
                cell_size=cfg.map_cell_size, odometry_noise=cfg.odometry_noise,
                update=cfg.map_update)
        except ValueError as err:
            raise ValueError(f"bad value for env override 'map_cell_size': {err}") from None

    # --- physics -------------------------------------------------------------------------

    def mjx_data(self, qpos, qvel, walls) -> mjx.Data:
        """An ``mjx.Data`` with the given joints and walls, kinematics *not* yet computed."""
        mocap_pos, mocap_quat = robot.walls_to_mocap(walls)
        return self._data0.replace(qpos=qpos, qvel=qvel, mocap_pos=mocap_pos,
                                   mocap_quat=mocap_quat)

    def _physics(self, qpos, qvel, walls, v, omega):
        """Advance one control period holding the twist (v, omega).

        Returns (qpos [3], qvel [3], d): d is the last ``mjx.Data`` with kinematics, or None
        with physics = "kinematic" and the planar sensors (which read no Data).
        """
        if self.config.physics == "kinematic":
            dt = float(self.mj_model.opt.timestep)

            def free_substep(_, q_v):
                vel = robot.joint_velocity_targets(q_v[0][2], v, omega)
                return q_v[0] + dt * vel, vel

            qpos, qvel = jax.lax.fori_loop(0, self.config.substeps, free_substep, (qpos, qvel))
            d = None if self.planar_scene is not None else mjx.kinematics(
                self.mjx_model, self.mjx_data(qpos, qvel, walls))
            return qpos, qvel, d

        def substep(_, d):
            ctrl = robot.joint_velocity_targets(d.qpos[2], v, omega)
            return mjx.step(self.mjx_model, d.replace(ctrl=ctrl))

        # A loop, not unrolled: every program that steps the env holds one mjx.step, whose
        # compile (about 10 s on a CPU core) dominates the env's; the run time is the same.
        d = jax.lax.fori_loop(0, self.config.substeps, substep, self.mjx_data(qpos, qvel, walls))
        return d.qpos, d.qvel, d

    # --- sensors -------------------------------------------------------------------------

    # Both take the Data (walls' geom poses, for mjx.ray) and the wall rows (for the 2.5-D
    # test, which needs no kinematics); the config's choice is bound here, at build time.

    def _depth(self, d: mjx.Data, pose, walls):
        """Planar depth [H, W] (m) of the robot at pose [3] among walls [K, 5]."""
        if self.planar_scene is not None:
            return sensors.depth_planar(self.planar_scene, walls, pose, self.camera)
        return sensors.depth(self.mjx_model, d, pose, self.camera)

    def _lidar(self, d: mjx.Data, pose, walls):
        """Lidar ranges [n_beams] (m) of the robot at pose [3] among walls [K, 5]."""
        if self.planar_scene is not None:
            return sensors.lidar_planar(self.planar_scene, walls, pose, self.lidar_angles,
                                        self.lidar_max_range)
        return sensors.lidar(self.mjx_model, d, pose, self.lidar_angles, self.lidar_max_range)

    def _obs(self, depth):
        return (depth / self.max_depth)[..., None]

    # --- spawns ------------------------------------------------------------------------------

    def _spawn_table(self):
        """(poses [N, 3], obs [N, 32, 32, 1]) drawn (fixed key) and rendered once per config
        and walls in a process, which keeps the last 8 (fixed worlds), or None."""
        if self.walls is None or (self.config.spawn == "random" and self.config.spawn_table == 0):
            return None
        key = (self.config, np.asarray(self.walls).tobytes())
        if key not in _SPAWN_TABLES:
            while len(_SPAWN_TABLES) >= 8:  # the oldest out
                _SPAWN_TABLES.pop(next(iter(_SPAWN_TABLES)))
            _SPAWN_TABLES[key] = self._draw_spawn_table(jnp.asarray(self.walls))
        return _SPAWN_TABLES[key]

    def _draw_spawn_table(self, walls):
        if self.config.spawn == "start":
            poses = jnp.asarray([self.world.start], jnp.float32)
        else:
            keys = jax.random.split(jax.random.key(0), self.config.spawn_table)
            poses = jax.vmap(lambda k: self.world.spawn(k, walls))(keys)
        render = jax.jit(lambda ps: jax.lax.map(lambda p: self._render(p, walls)[1], ps,
                                                batch_size=256))
        return poses, render(poses)

    def _render(self, qpos, walls):
        """(Data with kinematics, obs [32, 32, 1]) of a robot at rest at qpos among walls."""
        d = mjx.kinematics(self.mjx_model, self.mjx_data(qpos, jnp.zeros(3), walls))
        return d, self._obs(self._depth(d, qpos, walls))

    # --- API -----------------------------------------------------------------------------

    def spawn(self, key) -> jax.Array:
        """A random free pose [3] (x, y, yaw) among the fixed walls (fixed worlds only)."""
        return self.world.spawn(key, jnp.asarray(self.walls))

    def reset(self, key, pose=None):
        """Start an episode. key: PRNG key; pose: optional [3] (x, y, yaw) instead of a spawn.

        Returns (state, obs [32, 32, 1] float32 in [0, 1]).
        """
        k_state, k_world, k_spawn, k_map = jax.random.split(key, 4)
        walls = self.world.walls(k_world)
        if pose is None and self._spawns is not None:
            idx = jax.random.randint(k_spawn, (), 0, self._spawns[0].shape[0])
            qpos, obs = self._spawns[0][idx], self._spawns[1][idx]
        else:
            if pose is None:
                pose = self.world.start if self.config.spawn == "start" else \
                    self.world.spawn(k_spawn, walls)
            pose = jnp.asarray(pose, jnp.float32)
            if pose.shape != (3,):
                raise ValueError(f"reset pose must have shape (3,) (x, y, yaw), got {pose.shape}")
            qpos = pose.at[2].set(worlds.wrap_angle(pose[2]))
            _, obs = self._render(qpos, walls)
        map_state, entropy = (), jnp.float32(jnp.inf)
        if self.mapper is not None:
            # The map starts empty; the first scan is folded in by the first step, so the
            # every-step auto-reset branch casts no lidar rays.
            map_state = self.mapper.init(k_map, walls, qpos)
            entropy = jnp.float32(1.0)  # an empty map: every cell unknown
        state = EnvState(
            qpos=qpos, qvel=jnp.zeros(3, jnp.float32), walls=walls, key=k_state, t=jnp.int32(0),
            episode_return=jnp.float32(0.0),
            turn_history=jnp.zeros(self.reward_preset.history_len, bool),
            map_state=map_state, map_entropy=entropy,
        )
        return state, obs

    def step(self, state: EnvState, action):
        """One 0.1 s control step with auto-reset (``action_repeat`` of them holding the same
        action, rewards summed, when the config sets it). action: int scalar in {0, 1, 2}
        (0 forward, 1 left, 2 right; see ``action_space``).

        Returns (state, obs [32, 32, 1], reward float32, done bool, info) — ``envs.contract``
        lists the info keys; ``reward_terms`` holds every named reward term.

        A concrete action (a Python int or a NumPy / JAX array called eagerly) that is not an
        integer in range raises ValueError. Under ``jit`` or ``vmap`` the value is not known
        when the step is traced, so it cannot be checked: there an index >= 3 acts as 2 (right)
        and a negative one counts from the end, as JAX indexing does. Check traced actions
        yourself (e.g. on the host with ``action_space.contains``).
        """
        check_action(action, self.num_actions)
        return self._step_jit(state, action)

    def _control_step(self, qpos, qvel, walls, history, map_state, entropy, action,
                      k_map) -> ControlStep:
        """One 0.1 s control step holding ``action``, without termination or reset."""
        v, omega = robot.command_to_twist(*jnp.asarray(self._commands)[action])
        qpos, qvel, d = self._physics(qpos, qvel, walls, v, omega)
        qpos = qpos.at[2].set(worlds.wrap_angle(qpos[2]))
        lidar = self._lidar(d, qpos, walls)
        collision = jnp.min(lidar) < self.config.collision_distance
        if self.reward_preset.history_len:
            history = jnp.concatenate([history[1:], (action != rewards.FORWARD)[None]])
        map_metrics = {}
        if self.mapper is not None:
            map_state, entropy, map_metrics = self.mapper.update(k_map, map_state, qpos, lidar)
        terms = self.reward_preset.terms(
            rewards.RewardInputs(action, collision, lidar, history, entropy,
                                 map_metrics.get("map_info_gain", jnp.float32(0.0))))
        return ControlStep(qpos, qvel, d, lidar, collision, history, map_state, entropy,
                           map_metrics, terms, rewards.total(terms))

    def _repeated_steps(self, state: EnvState, action, k_map) -> tuple[ControlStep, jax.Array]:
        """``action_repeat`` control steps as one ``ControlStep`` (``action_repeat.repeat``),
        and the episode's control steps after them; the Data rebuilt where the sensors read it."""
        acc, t = action_repeat.repeat(self._control_step, state, action, k_map,
                                      self.config.action_repeat, self.config.max_steps)
        d = None if self.planar_scene is not None else mjx.kinematics(
            self.mjx_model, self.mjx_data(acc.qpos, acc.qvel, state.walls))
        return acc._replace(d=d), t

    def _step(self, state: EnvState, action):
        action = jnp.asarray(action, jnp.int32)
        key, k_reset, k_map = jax.random.split(state.key, 3)
        if self.config.action_repeat == 1:
            moved, t = self._control_step(state.qpos, state.qvel, state.walls,
                                          state.turn_history, state.map_state,
                                          state.map_entropy, action, k_map), state.t + 1
        else:
            moved, t = self._repeated_steps(state, action, k_map)
        depth = self._depth(moved.d, moved.qpos, state.walls)

        terminated = moved.collision
        truncated = (t >= self.config.max_steps) & ~terminated
        done = terminated | truncated
        episode_return = state.episode_return + moved.reward
        stepped = EnvState(qpos=moved.qpos, qvel=moved.qvel, walls=state.walls, key=key, t=t,
                           episode_return=episode_return, turn_history=moved.history,
                           map_state=moved.map_state, map_entropy=moved.entropy)
        obs = self._obs(depth)

        fresh, fresh_obs = self.reset(k_reset)
        new_state = jax.tree.map(lambda a, b: jnp.where(done, a, b), fresh, stepped)
        info = {
            "pose": moved.qpos, "collision": moved.collision, "depth": depth, "final_obs": obs,
            "terminated": terminated, "truncated": truncated, "lidar": moved.lidar,
            "reward_terms": moved.terms, "episode_return": episode_return, "episode_length": t,
            **moved.map_metrics,
        }
        return new_state, jnp.where(done, fresh_obs, obs), moved.reward, done, info

    def to_mujoco(self, state: EnvState) -> mujoco.MjData:
        """A CPU ``mujoco.MjData`` of one (unbatched) state, mocap set, after ``mj_forward``."""
        qpos = np.asarray(state.qpos)
        if qpos.shape != (3,):
            raise ValueError(f"to_mujoco takes one env's state; got qpos shape {qpos.shape}")
        d = mujoco.MjData(self.mj_model)
        d.qpos[:] = qpos
        d.qvel[:] = np.asarray(state.qvel)
        mocap_pos, mocap_quat = robot.walls_to_mocap(jnp.asarray(state.walls))
        d.mocap_pos[:] = np.asarray(mocap_pos)
        d.mocap_quat[:] = np.asarray(mocap_quat)
        mujoco.mj_forward(self.mj_model, d)
        return d

    def render(self, state: EnvState, width: int = 320, height: int = 240,
               camera: str = "topdown", distance: float | None = None) -> np.ndarray:
        """RGB frame [height, width, 3] uint8 of one (unbatched) state from MuJoCo's renderer.

        camera: "topdown" (looking straight down on the robot), "chase" (behind and above it,
        facing its heading) or "depth" (the robot's own depth camera, in colour). distance:
        metres from the robot (default: 12 top-down, 2.5 chase). Headless: MuJoCo's OpenGL
        backend comes from MUJOCO_GL ("egl" is used when unset and there is no display; it
        needs libEGL, "osmesa" needs libOSMesa). Runs on the host, outside jit.
        """
        return render.frame(self, state, width, height, camera, distance)


def make(name: str, mapper=None, **overrides) -> Env:
    """Build env ``name`` ("circuit2", "empty", "maze") with validated ``overrides``
    (fields of ``EnvConfig``); ``mapper`` is the optional mapping hook (module docstring)."""
    return Env(resolve_config(name, **overrides), mapper=mapper)
