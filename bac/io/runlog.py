"""Host-side logging of one run directory: metrics.csv and the MCAP segments.

``RunLog.record(metrics, trace, walls)`` takes one host chunk of numpy arrays
(metrics {name: [U]}, trace {name: [U, ...]}) of a single seed and writes CSV rows and MCAP
messages. Time in the MCAP is simulated time of env 0 (``dt`` per env step since ``t0_ns``), so
the Foxglove timeline reads as the robot's clock.
"""

from __future__ import annotations

import csv
from collections import deque
from pathlib import Path

import numpy as np

from bac.io import mcap_grid, mcap_log
from envs.contract import SensorGeometry

FIRST_COLUMNS = ["env_steps", "update", "episode_reward_mean", "moving_average_reward",
                 "cumulative_reward", "actor_loss", "critic_loss", "nll", "kl",
                 "action_variance", "steps_per_second"]
MCAP_PREFIX = "train"


def csv_columns(metric_names) -> list[str]:
    rest = sorted(set(metric_names) - set(FIRST_COLUMNS))
    return FIRST_COLUMNS + rest


def truncate_csv(path: Path, max_update: int) -> None:
    """Drop rows with update > max_update (a resumed run rewrites them)."""
    if not path.is_file():
        return
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    if not rows:
        return
    col = rows[0].index("update")

    def kept(r):  # a row cut short by a kill is dropped too
        try:
            return len(r) == len(rows[0]) and float(r[col]) <= max_update
        except ValueError:
            return False

    keep = [rows[0]] + [r for r in rows[1:] if kept(r)]
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", newline="") as f:
        csv.writer(f).writerows(keep)
    tmp.replace(path)


class RunLog:
    def __init__(self, run_dir: Path, metric_names, *, steps_per_update: int, rollout_steps: int,
                 t0_ns: int, mcap: bool, trajectory_points: int, segment_updates: int,
                 dt_s: float = 0.1, map_geometry: dict | None = None, image_every: int = 1,
                 sensor_geometry: SensorGeometry | None = None, max_depth: float | None = None):
        self.dir = Path(run_dir)
        self.columns = csv_columns(metric_names)
        self.rollout_steps = rollout_steps
        self.steps_per_update = steps_per_update
        self.t0_ns = t0_ns
        self.dt_ns = int(dt_s * 1e9)
        self.segment_updates = segment_updates
        self.image_every = image_every
        self.map_geometry = map_geometry  # origin, cell_size, log_odds_step of trace["map_grid"]
        self.sensors = sensor_geometry  # the env's camera and lidar (None: neither is drawn)
        self.max_depth = max_depth  # metres an observation of 1.0 stands for (/robot/depth_metres)
        self.traj = deque(maxlen=trajectory_points)
        self._walls = None
        self._last_tf = None
        csv_path = self.dir / "metrics.csv"
        new = not csv_path.is_file() or csv_path.stat().st_size == 0
        self._csv_file = open(csv_path, "a", newline="")
        self._csv = csv.writer(self._csv_file)
        if new:
            self._csv.writerow(self.columns)
        self.mcap = None
        if mcap:
            schemas = dict(mcap_log.SCHEMAS)
            schemas["bac.TrainMetrics"] = mcap_log.metrics_schema(self.columns)
            first = mcap_log.next_segment_index(self.dir, MCAP_PREFIX)
            self.mcap = mcap_log.SegmentedMcapWriter(
                self.dir, MCAP_PREFIX, schemas, mcap_log.TOPICS, first_index=first,
                on_new_segment=self._resend_static)
        self._segment_of = None

    @classmethod
    def open_all(cls, cfg, dirs, metric_names, env, *, t0_ns: int, resume: bool,
                 done: int) -> list[RunLog]:
        """One RunLog per seed directory, each starting with a "started"/"resumed" line.
        ``env`` (the contract) gives the clock (control_dt), the map and sensor geometry."""
        mapper = getattr(env, "mapper", None)
        logs = []
        for d in dirs:
            lg = cls(d, list(metric_names), steps_per_update=cfg.steps_per_update,
                     rollout_steps=cfg.agent.rollout_steps, t0_ns=t0_ns, mcap=cfg.log.mcap,
                     trajectory_points=cfg.log.trajectory_points,
                     segment_updates=cfg.log.segment_updates,
                     dt_s=getattr(env, "control_dt", 0.1),
                     map_geometry=None if mapper is None else mapper.geometry,
                     image_every=cfg.log.image_every_updates,
                     sensor_geometry=getattr(env, "sensor_geometry", None),
                     max_depth=getattr(env, "max_depth", None))
            lg.log(done, ("resumed" if resume else "started") + f" at update {done}: "
                   f"{cfg.agent.kind} on {cfg.env.name}, {cfg.train.num_envs} envs")
            logs.append(lg)
        return logs

    # -- time
    def time_ns(self, update: int, step: int = 0) -> int:
        """Sim time of env 0 after ``update`` updates and ``step`` more env steps."""
        return self.t0_ns + (update * self.rollout_steps + step) * self.dt_ns

    # -- writing
    def _resend_static(self, writer) -> None:
        """A new segment must stand alone in Foxglove: walls and the last pose first."""
        if self._walls is not None:
            writer.write("/world/walls", mcap_log.walls_msg(self._walls[0], self._walls[1]),
                         self._walls[0])
        if self._last_tf is not None:
            writer.write("/tf", self._last_tf[1], self._last_tf[0])
        if self._walls is not None:
            self._write_camera(writer, self._walls[0])

    def _write_camera(self, writer, ns: int) -> None:
        """The camera's mount (base_link -> camera) and its calibration (drawn as a frustum)."""
        g = self.sensors
        if g is None:
            return
        writer.write("/tf", mcap_log.camera_transform_msg(ns, g.camera_pos), ns)
        height, width = g.camera_pixels
        writer.write("/robot/camera_info", mcap_log.camera_calibration_msg(
            ns, width, height, g.camera_fovy_deg), ns)

    def log(self, update: int, message: str, level: str = "info") -> None:
        if self.mcap is not None:
            ns = self.time_ns(update)
            self.mcap.write("/log", mcap_log.log_msg(ns, message, level), ns)

    def record(self, metrics: dict, trace: dict, walls: np.ndarray, steps_per_second: float):
        """Write one chunk (U updates) of one seed. metrics {k: [U]}, trace {k: [U, ...]}."""
        n = len(metrics["update"])
        for i in range(n):
            row = {k: float(v[i]) for k, v in metrics.items()}
            row["steps_per_second"] = steps_per_second
            self._csv.writerow([_fmt(row.get(c, 0.0)) for c in self.columns])
        self._csv_file.flush()
        if self.mcap is None:
            return
        last_update = int(metrics["update"][-1])
        seg = (last_update - 1) // self.segment_updates
        if self._segment_of is not None and seg != self._segment_of:
            self.mcap.rotate()
        self._segment_of = seg
        # Messages go in time order (Foxglove's preloader wants ordered chunks): walls at the
        # chunk start, then each update's messages (depth frame and trajectory every
        # ``image_every`` updates), then the chunk's map.
        start_ns = self.time_ns(int(metrics["update"][0]) - 1)
        end_ns = self.time_ns(last_update)
        self._walls = (start_ns, np.asarray(walls))
        if self._walls_changed(walls):
            self.mcap.write("/world/walls", mcap_log.walls_msg(start_ns, walls), start_ns)
        self._write_camera(self.mcap, start_ns)
        for i in range(n):
            self._record_update(i, metrics, trace, steps_per_second)
        if "map_grid" in trace and self.map_geometry is not None:
            self.mcap.write("/map", self._map_msg(end_ns, trace["map_grid"][-1]), end_ns)

    def _map_msg(self, ns: int, grid: np.ndarray) -> dict:
        """foxglove.Grid of an int8 log-odds grid (0 = unknown)."""
        g = self.map_geometry
        log_odds = np.asarray(grid, np.float64) * g["log_odds_step"]
        return mcap_grid.grid_msg(ns, 1.0 / (1.0 + np.exp(-log_odds)), np.asarray(grid) != 0,
                                  g["origin"], g["cell_size"])

    def _walls_changed(self, walls) -> bool:
        prev = getattr(self, "_walls_sent", None)
        changed = prev is None or prev.shape != np.shape(walls) or not np.array_equal(prev, walls)
        self._walls_sent = np.array(walls)
        return changed

    def _record_update(self, i: int, metrics: dict, trace: dict, sps: float) -> None:
        update = int(metrics["update"][i])
        env_steps = update * self.steps_per_update
        start = update - 1
        poses, dones = trace["pose"][i], trace["done"][i]
        for t in range(self.rollout_steps):
            self.traj.append(poses[t, :2].tolist())
            if dones[t]:
                self.traj.clear()
        ns = self.time_ns(start, self.rollout_steps)
        row = {k: float(v[i]) for k, v in metrics.items()}
        row["steps_per_second"] = sps
        self.mcap.write("/train/metrics", mcap_log.metrics_msg(row), ns)
        tf = mcap_log.frame_transform_msg(ns, poses[-1])
        self._last_tf = (ns, tf)
        self.mcap.write("/tf", tf, ns)
        self.mcap.write("/robot/pose", mcap_log.pose_msg(ns, poses[-1]), ns)
        self.mcap.write("/policy/action", mcap_log.policy_action_msg(
            update, env_steps, int(trace["action"][i]), trace["probs"][i],
            trace["cov"][i]), ns)
        if "lidar" in trace and self.sensors is not None:
            g = self.sensors
            self.mcap.write("/robot/lidar", mcap_log.laser_scan_msg(
                ns, np.asarray(trace["lidar"][i]), g.lidar_angle_min, g.lidar_angle_max,
                g.lidar_max_range), ns)
        if "map_entropy" in trace and "explored_fraction" in trace:
            self.mcap.write("/map/stats", {
                "env_steps": float(env_steps),
                "map_entropy": mcap_log.finite(trace["map_entropy"][i]),
                "explored_fraction": mcap_log.finite(trace["explored_fraction"][i])}, ns)
        if update % self.image_every == 0:
            self.mcap.write("/robot/depth",
                            mcap_log.depth_image_msg(ns, trace["depth"][i], color=True), ns)
            if self.max_depth is not None:  # the observation is depth / max_depth
                self.mcap.write("/robot/depth_metres", mcap_log.depth_metres_msg(
                    ns, np.asarray(trace["depth"][i], np.float32) * self.max_depth), ns)
            if self.traj:
                self.mcap.write("/robot/trajectory",
                                mcap_log.trajectory_msg(ns, np.asarray(self.traj)), ns)

    def close(self) -> None:
        try:
            if self.mcap is not None:
                self.mcap.close()
        finally:
            self._csv_file.close()


def _fmt(x: float) -> str:
    return repr(float(x)) if np.isfinite(x) else "nan"
