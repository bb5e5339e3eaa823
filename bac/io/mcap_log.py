"""MCAP logs for Foxglove: JSON messages with JSON Schemas, written in finished segments.

One function per message (``*_msg``) builds a plain dict; ``TOPICS`` maps each topic to its schema
name and JSON Schema. To add a topic (e.g. ``/map`` as ``foxglove.Grid``), add a schema to
``TOPICS`` and a builder, then call ``logger.write(topic, msg, log_time_ns)``.

The schemas below are written for the fields we emit, under Foxglove's well-known names, so the app
renders them natively (tests validate the messages against Foxglove's published schemas). Bytes are
base64 strings, times ``{sec, nsec}``; NaN/Inf are replaced (Foxglove rejects them).
"""

from __future__ import annotations

import base64
import math

import numpy as np

from bac.io.mcap_writer import (  # noqa: F401 - the writer, re-exported with the messages
    SegmentedMcapWriter,
    is_finished,
    next_segment_index,
)

# --------------------------------------------------------------------------------------------
# schemas


def _num():
    return {"type": "number"}


def _obj(**props):
    return {"type": "object", "properties": props}


_TIME = _obj(sec={"type": "integer", "minimum": 0}, nsec={"type": "integer", "minimum": 0})
_VEC3 = _obj(x=_num(), y=_num(), z=_num())
_QUAT = _obj(x=_num(), y=_num(), z=_num(), w=_num())
_COLOR = _obj(r=_num(), g=_num(), b=_num(), a=_num())
_POSE = _obj(position=_VEC3, orientation=_QUAT)
_CUBE = _obj(pose=_POSE, size=_VEC3, color=_COLOR)
_LINE_TYPES = [{"title": n, "const": i} for i, n in enumerate(["LINE_STRIP", "LINE_LOOP",
                                                                 "LINE_LIST"])]
_LINE = _obj(type={"oneOf": _LINE_TYPES},
             pose=_POSE, thickness=_num(), scale_invariant={"type": "boolean"},
             points={"type": "array", "items": _VEC3}, color=_COLOR,
             colors={"type": "array", "items": _COLOR},
             indices={"type": "array", "items": {"type": "integer"}})
_EMPTY_ARRAY = {"type": "array", "items": _obj()}
_ARROW = _obj(pose=_POSE, shaft_length=_num(), shaft_diameter=_num(), head_length=_num(),
              head_diameter=_num(), color=_COLOR)
_CYLINDER = _obj(pose=_POSE, size=_VEC3, bottom_scale=_num(), top_scale=_num(), color=_COLOR)
_NUMBERS = {"type": "array", "items": _num()}
_ENTITY = _obj(timestamp=_TIME, frame_id={"type": "string"}, id={"type": "string"},
               lifetime=_TIME, frame_locked={"type": "boolean"},
               metadata={"type": "array", "items": _obj(key={"type": "string"},
                                                        value={"type": "string"})},
               arrows={"type": "array", "items": _ARROW},
               cubes={"type": "array", "items": _CUBE},
               spheres=_EMPTY_ARRAY, cylinders={"type": "array", "items": _CYLINDER},
               lines={"type": "array", "items": _LINE}, triangles=_EMPTY_ARRAY,
               texts=_EMPTY_ARRAY, models=_EMPTY_ARRAY)

SCHEMAS: dict[str, dict] = {
    "foxglove.RawImage": _obj(timestamp=_TIME, frame_id={"type": "string"},
                              width={"type": "integer"}, height={"type": "integer"},
                              encoding={"type": "string"}, step={"type": "integer"},
                              data={"type": "string", "contentEncoding": "base64"}),
    "foxglove.FrameTransform": _obj(timestamp=_TIME, parent_frame_id={"type": "string"},
                                    child_frame_id={"type": "string"}, translation=_VEC3,
                                    rotation=_QUAT),
    "foxglove.SceneUpdate": _obj(
        deletions={"type": "array", "items": _obj(timestamp=_TIME, type={"oneOf": [
            {"title": "MATCHING_ID", "const": 0}, {"title": "ALL", "const": 1}]},
            id={"type": "string"})},
        entities={"type": "array", "items": _ENTITY}),
    "foxglove.Log": _obj(timestamp=_TIME, level={"oneOf": [
        {"title": n, "const": i} for i, n in enumerate(
            ["UNKNOWN", "DEBUG", "INFO", "WARNING", "ERROR", "FATAL"])]},
        message={"type": "string"}, name={"type": "string"}, file={"type": "string"},
        line={"type": "integer"}),
    "foxglove.Grid": _obj(timestamp=_TIME, frame_id={"type": "string"}, pose=_POSE,
                          column_count={"type": "integer"},
                          cell_size=_obj(x=_num(), y=_num()), row_stride={"type": "integer"},
                          cell_stride={"type": "integer"},
                          fields={"type": "array", "items": _obj(
                              name={"type": "string"}, offset={"type": "integer"},
                              type={"type": "integer"})},
                          data={"type": "string", "contentEncoding": "base64"}),
    "foxglove.LaserScan": _obj(timestamp=_TIME, frame_id={"type": "string"}, pose=_POSE,
                               start_angle=_num(), end_angle=_num(), ranges=_NUMBERS,
                               intensities=_NUMBERS),
    "foxglove.CameraCalibration": _obj(timestamp=_TIME, frame_id={"type": "string"},
                                       width={"type": "integer"}, height={"type": "integer"},
                                       distortion_model={"type": "string"}, D=_NUMBERS,
                                       K=_NUMBERS, R=_NUMBERS, P=_NUMBERS),
    "bac.PolicyAction": _obj(update={"type": "integer"}, env_steps={"type": "integer"},
                             action={"type": "integer"},
                             probs={"type": "array", "items": _num()},
                             variance={"type": "array", "items": _num()},
                             covariance={"type": "array", "items": _num()},
                             chosen_variance=_num(), prob_forward=_num(), prob_left=_num(),
                             prob_right=_num()),
}


SCHEMAS["bac.MapStats"] = _obj(env_steps=_num(), map_entropy=_num(), explored_fraction=_num())
SCHEMAS["foxglove.PoseInFrame"] = _obj(timestamp=_TIME, frame_id={"type": "string"}, pose=_POSE)


def metrics_schema(names) -> dict:
    """Custom flat schema for /train/metrics: every field a number."""
    return {"title": "bac.TrainMetrics", **_obj(**{n: _num() for n in names})}


# topic -> schema name; /train/metrics gets its schema from the metric names at open time.
TOPICS: dict[str, str] = {
    "/train/metrics": "bac.TrainMetrics",
    "/robot/depth": "foxglove.RawImage",  # colour-mapped (rgb8): violet 0 m .. yellow max_depth
    "/robot/depth_metres": "foxglove.RawImage",  # the same image in metres (32FC1)
    "/robot/pose": "foxglove.PoseInFrame",  # env 0's pose in the world (also in /tf)
    "/tf": "foxglove.FrameTransform",
    "/world/walls": "foxglove.SceneUpdate",
    "/robot/trajectory": "foxglove.SceneUpdate",
    "/policy/action": "bac.PolicyAction",
    "/log": "foxglove.Log",
    "/map": "foxglove.Grid",  # env 0's occupancy map (bac.io.mcap_grid.grid_msg), once per chunk
    "/map/stats": "bac.MapStats",  # env 0's map entropy and explored fraction per update
    "/robot/lidar": "foxglove.LaserScan",
    "/robot/camera_info": "foxglove.CameraCalibration",
}

# --------------------------------------------------------------------------------------------
# message builders (pure: numpy/py values in, JSON-able dict out)


def stamp(ns: int) -> dict:
    return {"sec": int(ns) // 1_000_000_000, "nsec": int(ns) % 1_000_000_000}


def finite(x: float) -> float:
    """JSON-safe float: NaN -> 0, +-Inf -> +-1e30."""
    x = float(x)
    if math.isnan(x):
        return 0.0
    return max(-1e30, min(1e30, x))


def _yaw_quat(yaw: float) -> dict:
    return {"x": 0.0, "y": 0.0, "z": math.sin(yaw / 2), "w": math.cos(yaw / 2)}


def _pose(x: float, y: float, z: float, yaw: float) -> dict:
    return {"position": {"x": finite(x), "y": finite(y), "z": finite(z)},
            "orientation": _yaw_quat(finite(yaw))}


def metrics_msg(metrics: dict) -> dict:
    return {k: finite(v) for k, v in metrics.items()}


# Colormap anchors (value 0 -> 1), sampled from viridis: dark violet (near) to yellow (far).
_COLORMAP = np.array([[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98],
                      [253, 231, 37]], np.float64)


def colormap(x01: np.ndarray) -> np.ndarray:
    """RGB uint8 [..., 3] of values in [0, 1] (clipped; NaN as 0), linear between anchors."""
    x = np.clip(np.nan_to_num(np.asarray(x01, np.float64), nan=0.0), 0.0, 1.0)
    pos = x * (len(_COLORMAP) - 1)
    i = np.minimum(pos.astype(int), len(_COLORMAP) - 2)
    w = (pos - i)[..., None]
    return np.round(_COLORMAP[i] * (1 - w) + _COLORMAP[i + 1] * w).astype(np.uint8)


def depth_image_msg(ns: int, depth01: np.ndarray, frame_id: str = "camera",
                    color: bool = False) -> dict:
    """Image of a depth map already normalised to [0, 1] ([H, W] or [H, W, 1]).

    color=False: mono8 (0 -> black); color=True: rgb8 through :func:`colormap` (0 = near = dark
    violet, 1 = the env's max_depth = yellow), so the panel shows a fixed, known range.
    """
    img = np.nan_to_num(np.asarray(depth01, np.float32).squeeze(-1) if np.ndim(depth01) == 3
                        else np.asarray(depth01, np.float32), nan=0.0)
    h, w = img.shape
    if color:
        px, encoding, step = colormap(img), "rgb8", 3 * w
    else:
        px, encoding, step = np.clip(np.round(img * 255.0), 0, 255).astype(np.uint8), "mono8", w
    return {"timestamp": stamp(ns), "frame_id": frame_id, "width": int(w), "height": int(h),
            "encoding": encoding, "step": int(step),
            "data": base64.b64encode(np.ascontiguousarray(px).tobytes()).decode("ascii")}


def depth_metres_msg(ns: int, depth_m: np.ndarray, frame_id: str = "camera") -> dict:
    """Image of a depth map in metres ([H, W] or [H, W, 1]) as ``32FC1``: little-endian
    float32, one per pixel (NaN sent as 0). Foxglove draws 32FC1 as value x 255 without a
    colour map, so read it as data; ``/robot/depth`` is the one to look at."""
    img = np.asarray(depth_m, np.float32)
    img = np.nan_to_num(img.squeeze(-1) if img.ndim == 3 else img, nan=0.0, posinf=0.0,
                        neginf=0.0)
    h, w = img.shape
    return {"timestamp": stamp(ns), "frame_id": frame_id, "width": int(w), "height": int(h),
            "encoding": "32FC1", "step": int(4 * w),
            "data": base64.b64encode(np.ascontiguousarray(img, "<f4").tobytes()).decode("ascii")}


def pose_msg(ns: int, pose: np.ndarray, frame_id: str = "world") -> dict:
    """foxglove.PoseInFrame of pose [x, y, yaw] (metres, rad) in ``frame_id``."""
    x, y, yaw = (float(v) for v in pose)
    return {"timestamp": stamp(ns), "frame_id": frame_id, "pose": _pose(x, y, 0.0, yaw)}


# Camera optical frame (Foxglove / ROS: +z forward, +x right, +y down) in the robot frame,
# whose +x is forward and +z up: the quaternion of rpy (-pi/2, 0, -pi/2).
OPTICAL_QUAT = {"x": -0.5, "y": 0.5, "z": -0.5, "w": 0.5}


def camera_transform_msg(ns: int, position, parent: str = "base_link",
                         child: str = "camera") -> dict:
    """base_link -> camera (optical frame) at ``position`` [3] (robot frame, metres)."""
    x, y, z = (float(v) for v in position)
    return {"timestamp": stamp(ns), "parent_frame_id": parent, "child_frame_id": child,
            "translation": {"x": x, "y": y, "z": z}, "rotation": dict(OPTICAL_QUAT)}


def camera_calibration_msg(ns: int, width: int, height: int, fovy_deg: float,
                           frame_id: str = "camera") -> dict:
    """Pinhole calibration of a square-pixel camera with vertical field of view ``fovy_deg``
    (no distortion); Foxglove's 3D panel draws it as a frustum in ``frame_id``."""
    f = (height / 2) / math.tan(math.radians(fovy_deg) / 2)
    cx, cy = width / 2, height / 2
    return {"timestamp": stamp(ns), "frame_id": frame_id, "width": int(width),
            "height": int(height), "distortion_model": "plumb_bob", "D": [0.0] * 5,
            "K": [f, 0.0, cx, 0.0, f, cy, 0.0, 0.0, 1.0],
            "R": [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            "P": [f, 0.0, cx, 0.0, 0.0, f, cy, 0.0, 0.0, 0.0, 1.0, 0.0]}


def laser_scan_msg(ns: int, ranges: np.ndarray, start_angle: float, end_angle: float,
                   max_range: float, frame_id: str = "base_link", z: float = 0.2) -> dict:
    """foxglove.LaserScan of ``ranges`` [n] (metres) evenly from start_angle to end_angle (rad,
    robot frame, counter-clockwise); beams at max_range (no return) are sent as max_range."""
    r = np.clip(np.nan_to_num(np.asarray(ranges, np.float64), nan=max_range), 0.0, max_range)
    return {"timestamp": stamp(ns), "frame_id": frame_id, "pose": _pose(0.0, 0.0, z, 0.0),
            "start_angle": float(start_angle), "end_angle": float(end_angle),
            "ranges": [float(v) for v in r], "intensities": []}


def frame_transform_msg(ns: int, pose: np.ndarray, parent: str = "world",
                        child: str = "base_link") -> dict:
    """world -> base_link from pose [x, y, yaw] (metres, rad)."""
    x, y, yaw = (float(v) for v in pose)
    return {"timestamp": stamp(ns), "parent_frame_id": parent, "child_frame_id": child,
            "translation": {"x": finite(x), "y": finite(y), "z": 0.0},
            "rotation": _yaw_quat(finite(yaw))}


def _entity(ns: int, eid: str, frame: str, cubes=(), lines=(), cylinders=(), arrows=()) -> dict:
    return {"timestamp": stamp(ns), "frame_id": frame, "id": eid, "lifetime": stamp(0),
            "frame_locked": True, "metadata": [], "arrows": list(arrows), "cubes": list(cubes),
            "spheres": [], "cylinders": list(cylinders), "lines": list(lines), "triangles": [],
            "texts": [], "models": []}


ROBOT_RADIUS = 0.18  # m, the Kobuki chassis of envs.robot
ROBOT_HEIGHT = 0.12  # m, drawn height of the body


def robot_entity(ns: int, frame: str = "base_link", radius: float = ROBOT_RADIUS) -> dict:
    """The robot in its own frame: an orange cylinder with a heading arrow along +x."""
    body = {"pose": _pose(0.0, 0.0, ROBOT_HEIGHT / 2, 0.0),
            "size": {"x": 2 * radius, "y": 2 * radius, "z": ROBOT_HEIGHT},
            "bottom_scale": 1.0, "top_scale": 1.0,
            "color": {"r": 0.95, "g": 0.45, "b": 0.1, "a": 1.0}}
    arrow = {"pose": _pose(0.0, 0.0, ROBOT_HEIGHT + 0.02, 0.0), "shaft_length": 1.2 * radius,
             "shaft_diameter": 0.06, "head_length": 0.6 * radius, "head_diameter": 0.16,
             "color": {"r": 0.1, "g": 0.3, "b": 0.95, "a": 1.0}}
    return _entity(ns, "robot", frame, cylinders=[body], arrows=[arrow])


def walls_msg(ns: int, walls: np.ndarray, height: float = 1.0) -> dict:
    """SceneUpdate of wall cubes from rows (x, y, yaw, length, thickness), plus the robot
    (:func:`robot_entity`, drawn in base_link)."""
    grey = {"r": 0.62, "g": 0.64, "b": 0.70, "a": 1.0}
    cubes = [{"pose": _pose(x, y, height / 2, yaw),
              "size": {"x": finite(length), "y": finite(thick), "z": height}, "color": grey}
             for x, y, yaw, length, thick in np.asarray(walls, np.float64)
             if length > 0]  # unused wall slots have zero length
    return {"deletions": [], "entities": [_entity(ns, "walls", "world", cubes=cubes),
                                          robot_entity(ns)]}


def trajectory_msg(ns: int, xy: np.ndarray) -> dict:
    """SceneUpdate with one line strip through the points [P, 2] (world frame, metres)."""
    pts = [{"x": finite(x), "y": finite(y), "z": 0.05} for x, y in np.asarray(xy, np.float64)]
    if len(pts) == 1:
        pts = pts * 2
    line = {"type": 0, "pose": _pose(0.0, 0.0, 0.0, 0.0), "thickness": 0.08,
            "scale_invariant": False, "points": pts,
            "color": {"r": 0.1, "g": 0.8, "b": 0.3, "a": 1.0}, "colors": [], "indices": []}
    return {"deletions": [], "entities": [_entity(ns, "trajectory", "world", lines=[line])]}


def policy_action_msg(update: int, env_steps: int, action: int, probs, cov) -> dict:
    probs = [finite(p) for p in np.asarray(probs).ravel()]
    cov = np.asarray(cov, np.float64)
    var = [finite(v) for v in np.diag(cov)]
    names = ("prob_forward", "prob_left", "prob_right")  # envs' action order: 0 fwd, 1 L, 2 R
    return {"update": int(update), "env_steps": int(env_steps), "action": int(action),
            "probs": probs, "variance": var, "covariance": [finite(c) for c in cov.ravel()],
            "chosen_variance": var[int(action)],
            **{n: p for n, p in zip(names, probs, strict=False)}}


LOG_LEVELS = {"debug": 1, "info": 2, "warning": 3, "error": 4}


def log_msg(ns: int, message: str, level: str = "info", name: str = "bac.train") -> dict:
    return {"timestamp": stamp(ns), "level": LOG_LEVELS[level], "message": message,
            "name": name, "file": "", "line": 0}
