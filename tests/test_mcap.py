"""MCAP logs read back with mcap's reader and validated against Foxglove's published schemas."""

from __future__ import annotations

import json
import math
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from _trainer_run import short_run
from mcap.reader import make_reader

from bac import mcap_log

SCHEMA_DIR = Path(__file__).parent / "schemas"
PUBLISHED = {f"foxglove.{n}": json.loads((SCHEMA_DIR / f"{n}.json").read_text())
             for n in ("RawImage", "FrameTransform", "SceneUpdate", "Grid", "Log")}
REQUIRED_TOPICS = {"/train/metrics", "/robot/depth", "/tf", "/world/walls",
                   "/robot/trajectory", "/policy/action", "/log"}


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
def segments():
    run = short_run()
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
            "foxglove.Log"} <= seen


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


def test_depth_image_is_normalised_mono8(segments):
    import base64

    _, _, msgs = segments[0]
    img = next(m[4] for m in msgs if m[0] == "/robot/depth")
    assert img["encoding"] == "mono8" and img["step"] == img["width"] == 32
    px = np.frombuffer(base64.b64decode(img["data"]), np.uint8)
    assert px.size == img["height"] * img["step"]
    assert px.max() > px.min()  # not a blank frame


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
