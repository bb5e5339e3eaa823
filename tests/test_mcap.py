"""MCAP logs read back with mcap's reader and validated against Foxglove's published schemas."""

from __future__ import annotations

import json
import math
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader

from bac.io import mcap_log

SCHEMA_DIR = Path(__file__).parent / "schemas"
PUBLISHED = {f"foxglove.{n}": json.loads((SCHEMA_DIR / f"{n}.json").read_text())
             for n in ("RawImage", "FrameTransform", "SceneUpdate", "Grid", "Log", "LaserScan",
                       "CameraCalibration", "PoseInFrame")}
REQUIRED_TOPICS = {"/train/metrics", "/robot/depth", "/tf", "/world/walls",
                   "/robot/trajectory", "/policy/action", "/log", "/robot/lidar",
                   "/robot/camera_info", "/map/stats", "/robot/depth_metres", "/robot/pose"}


def _no_nan(obj, where=""):
    if isinstance(obj, float):
        assert math.isfinite(obj), where
    elif isinstance(obj, dict):
        for k, v in obj.items():
            _no_nan(v, f"{where}.{k}")
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            _no_nan(v, f"{where}[{i}]")


def _reject_constant(c):
    raise AssertionError(f"{c} in JSON")


def read_segment(path: Path):
    """(summary, [(topic, schema_name, schema_encoding, log_time, msg dict)])."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        out = []
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            msg = json.loads(message.data.decode(), parse_constant=_reject_constant)
            out.append((channel.topic, schema.name, schema.encoding, message.log_time, msg,
                        channel.message_encoding))
    return summary, out


@pytest.fixture(scope="module")
def segments(short_run):
    run = short_run
    paths = sorted(run.glob("train-*.mcap"))
    return [(p, *read_segment(p)) for p in paths]


def test_split_into_finished_indexed_segments(segments):
    assert len(segments) >= 2  # 20 updates, 10 per segment
    for path, summary, _ in segments:
        assert summary is not None, path
        assert summary.statistics is not None and summary.statistics.message_count > 0
        assert summary.chunk_indexes, f"{path}: not chunked/indexed"
        assert all(ci.compression == "zstd" for ci in summary.chunk_indexes)
        assert mcap_log.is_finished(path)


def test_every_segment_stands_alone(segments):
    for path, _, msgs in segments:
        topics = {m[0] for m in msgs}
        assert REQUIRED_TOPICS - {"/log"} <= topics, (path, REQUIRED_TOPICS - topics)
        first_walls = min(m[3] for m in msgs if m[0] == "/world/walls")
        first_tf = min(m[3] for m in msgs if m[0] == "/tf")
        first_traj = min(m[3] for m in msgs if m[0] == "/robot/trajectory")
        assert first_walls <= first_traj and first_tf <= first_traj


def test_channels_have_json_schemas_and_messages_validate(segments):
    validators = {n: jsonschema.Draft7Validator(s) for n, s in PUBLISHED.items()}
    seen = set()
    for _, _, msgs in segments:
        for topic, sname, senc, _, msg, menc in msgs:
            assert senc == "jsonschema" and menc == "json", topic
            _no_nan(msg, topic)
            if sname.startswith("foxglove."):
                errors = list(validators[sname].iter_errors(msg))
                assert not errors, (topic, errors[0].message)
                seen.add(sname)
    assert {"foxglove.RawImage", "foxglove.FrameTransform", "foxglove.SceneUpdate",
            "foxglove.Log", "foxglove.LaserScan", "foxglove.CameraCalibration",
            "foxglove.PoseInFrame"} <= seen


def test_schemas_in_file_are_json_schemas(segments):
    path = segments[0][0]
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    for schema in summary.schemas.values():
        doc = json.loads(schema.data)
        jsonschema.Draft7Validator.check_schema(doc)
        assert doc["type"] == "object" and doc["properties"]


def test_log_times_monotonic_per_channel(segments):
    last = {}
    for _, _, msgs in segments:  # across segments too: one continuous timeline
        for topic, _, _, t, _, _ in msgs:
            assert t >= last.get(topic, 0), topic
            last[topic] = t


def test_depth_image_is_colour_mapped_rgb8(segments):
    import base64

    _, _, msgs = segments[0]
    img = next(m[4] for m in msgs if m[0] == "/robot/depth")
    assert img["encoding"] == "rgb8" and img["width"] == 32 and img["step"] == 3 * 32
    px = np.frombuffer(base64.b64decode(img["data"]), np.uint8)
    assert px.size == img["height"] * img["step"]
    assert len(np.unique(px.reshape(-1, 3), axis=0)) > 1  # not a blank frame


def test_raw_depth_in_metres_and_the_pose_topic(segments):
    """/robot/depth_metres is the coloured frame's image in metres (32FC1), /robot/pose the
    /tf pose of the same instant as a foxglove.PoseInFrame."""
    import base64

    _, _, msgs = segments[0]
    at = {(m[0], m[3]): m[4] for m in msgs}
    raw = [(t, m) for (topic, t), m in at.items() if topic == "/robot/depth_metres"]
    assert raw and all(("/robot/depth", t) in at for t, _ in raw)
    img = raw[0][1]
    assert img["encoding"] == "32FC1" and img["step"] == 4 * img["width"]
    metres = np.frombuffer(base64.b64decode(img["data"]), "<f4")
    assert metres.size == img["height"] * img["width"] and 0.0 < metres.max() <= 8.0 + 1e-4
    for (topic, t), m in at.items():
        if topic == "/robot/pose":
            tf = next(msg for (tp, tt), msg in at.items() if tp == "/tf" and tt == t
                      and msg["child_frame_id"] == "base_link")
            assert m["frame_id"] == "world"
            assert np.isclose(m["pose"]["position"]["x"], tf["translation"]["x"])
            assert m["pose"]["orientation"] == tf["rotation"]


def test_depth_metres_and_pose_builders():
    import base64

    depth = np.array([[0.5, 8.0], [np.nan, 3.25]], np.float32)[..., None]
    img = mcap_log.depth_metres_msg(7, depth)
    jsonschema.validate(img, PUBLISHED["foxglove.RawImage"])
    back = np.frombuffer(base64.b64decode(img["data"]), "<f4").reshape(2, 2)
    assert back.tolist() == [[0.5, 8.0], [0.0, 3.25]] and img["encoding"] == "32FC1"
    pose = mcap_log.pose_msg(7, np.array([1.0, -2.0, np.pi / 2]))
    jsonschema.validate(pose, PUBLISHED["foxglove.PoseInFrame"])
    assert pose["pose"]["position"] == {"x": 1.0, "y": -2.0, "z": 0.0}
    q = pose["pose"]["orientation"]
    assert np.isclose(q["z"], np.sin(np.pi / 4)) and np.isclose(q["w"], np.cos(np.pi / 4))
    # the writer re-exported beside the builders (runlog and the eval report use it there)
    from bac.io import mcap_writer
    assert mcap_log.SegmentedMcapWriter is mcap_writer.SegmentedMcapWriter


def test_colormap_has_a_fixed_range():
    """0 (near) and 1 (max_depth) map to viridis' end colours whatever the image holds, values
    beyond are clipped, and the mono8 option is value x 255."""
    ramp = np.linspace(-0.5, 1.5, 9, dtype=np.float32).reshape(3, 3)
    rgb = mcap_log.colormap(ramp)
    assert rgb.shape == (3, 3, 3) and rgb.dtype == np.uint8
    assert rgb.reshape(-1, 3)[:3].tolist() == [[68, 1, 84]] * 3  # -0.5, -0.25, 0.0
    assert rgb.reshape(-1, 3)[-3:].tolist() == [[253, 231, 37]] * 3  # 1.0, 1.25, 1.5
    mono = mcap_log.depth_image_msg(0, np.array([[0.0, 0.5, 1.0]]))
    import base64
    assert list(base64.b64decode(mono["data"])) == [0, 128, 255]


def test_lidar_scan_and_camera(segments):
    """LaserScan: the env's beams over 270 degrees within range; the camera: its mount maps the
    optical axis (+z) onto the robot's heading (+x), image down (+y) onto -z, and its
    intrinsics give the 60 degree vertical field of view of 32 px."""
    from envs import robot, sensors

    _, _, msgs = segments[0]
    scan = next(m[4] for m in msgs if m[0] == "/robot/lidar")
    n = len(scan["ranges"])
    assert n == 100 and all(0.0 <= r <= 8.0 for r in scan["ranges"])
    assert np.isclose(scan["end_angle"] - scan["start_angle"], np.radians(270.0), atol=1e-5)
    assert np.allclose(sensors.lidar_angles(n)[[0, -1]], [scan["start_angle"],
                                                          scan["end_angle"]])
    mount = next(m[4] for m in msgs if m[0] == "/tf" and m[4]["child_frame_id"] == "camera")
    assert mount["parent_frame_id"] == "base_link"
    assert np.allclose([mount["translation"][k] for k in "xyz"], robot.CAMERA_POS)
    q = mount["rotation"]
    w, v = q["w"], np.array([q["x"], q["y"], q["z"]])

    def rotate(p):  # quaternion rotation, written out
        return p + 2 * w * np.cross(v, p) + 2 * np.cross(v, np.cross(v, p))

    assert np.allclose(rotate(np.array([0, 0, 1.0])), [1, 0, 0])
    assert np.allclose(rotate(np.array([0, 1.0, 0])), [0, 0, -1])
    cal = next(m[4] for m in msgs if m[0] == "/robot/camera_info")
    fy, cy = cal["K"][4], cal["K"][5]
    assert cal["height"] == 32 and np.isclose(np.degrees(2 * np.arctan(cy / fy)), 60.0)


def test_robot_is_a_cylinder_with_heading_arrow(segments):
    _, _, msgs = segments[0]
    walls = next(m[4] for m in msgs if m[0] == "/world/walls")
    (robot_entity,) = [e for e in walls["entities"] if e["id"] == "robot"]
    assert robot_entity["frame_id"] == "base_link"
    (body,) = robot_entity["cylinders"]
    (arrow,) = robot_entity["arrows"]
    assert np.isclose(body["size"]["x"], 2 * 0.18) and body["size"]["x"] == body["size"]["y"]
    # the arrow points along +x of base_link (identity orientation): the robot's heading
    assert arrow["pose"]["orientation"] == {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}


def test_plot_topics_carry_env_steps(segments):
    _, _, msgs = segments[0]
    for topic in ("/train/metrics", "/policy/action", "/map/stats"):
        ms = [m[4] for m in msgs if m[0] == topic]
        steps = [m["env_steps"] for m in ms]
        assert steps == sorted(steps) and steps[0] > 0, topic
    probs = [m[4] for m in msgs if m[0] == "/policy/action"]
    assert all(np.isclose(p["prob_forward"] + p["prob_left"] + p["prob_right"], 1.0, atol=1e-4)
               for p in probs)
    stats = [m[4] for m in msgs if m[0] == "/map/stats"]
    assert all(0.0 <= s["explored_fraction"] <= 1.0 and 0.0 <= s["map_entropy"] <= 1.0
               for s in stats)


def test_builders_sanitise_nan_and_inf():
    msg = mcap_log.metrics_msg({"a": float("nan"), "b": float("inf"), "c": 1.5})
    json.dumps(msg, allow_nan=False)
    assert msg == {"a": 0.0, "b": 1e30, "c": 1.5}
    img = mcap_log.depth_image_msg(5, np.full((4, 4), np.nan))
    jsonschema.validate(img, PUBLISHED["foxglove.RawImage"])


def test_grid_schema_matches_published_shape():
    """The /map helper will log foxglove.Grid: our schema names the published fields."""
    ours = set(mcap_log.SCHEMAS["foxglove.Grid"]["properties"])
    assert ours <= set(PUBLISHED["foxglove.Grid"]["properties"])


def test_killed_writer_loses_only_its_segment(tmp_path):
    w = mcap_log.SegmentedMcapWriter(tmp_path, "t", mcap_log.SCHEMAS,
                                     {"/log": "foxglove.Log"})
    w.write("/log", mcap_log.log_msg(1, "a"), 1)
    w.rotate()
    w.write("/log", mcap_log.log_msg(2, "b"), 2)
    w._file.flush()  # simulate SIGKILL: the second segment is never finished
    assert mcap_log.is_finished(tmp_path / "t-000.mcap")
    assert not mcap_log.is_finished(tmp_path / "t-001.mcap")
    assert mcap_log.next_segment_index(tmp_path, "t") == 2
    assert (tmp_path / "t-001.mcap.incomplete").exists()
    w._file.close()
