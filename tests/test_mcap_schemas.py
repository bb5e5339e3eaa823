"""MCAP messages against schemas that require their fields (issue 42). Foxglove's published
schemas (tests/schemas) mark no field required, so a message that lost a field would still
validate: here every object of them requires all its properties. The bac.* messages are
checked against the schema the file itself carries, the same way, with no undeclared field;
an /eval/metrics message may leave out exactly the columns results.csv leaves empty."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader

from bac.eval.levels import LevelResult
from bac.io import mcap_grid, mcap_log
from bac.report.results import write_csv, write_mcap
from bac.report.verdict import summarise

SCHEMA_DIR = Path(__file__).parent / "schemas"
PUBLISHED = {f"foxglove.{p.stem}": json.loads(p.read_text()) for p in SCHEMA_DIR.glob("*.json")}


def strict(schema, top_closed: bool = False):
    """A copy of a JSON schema in which every object requires all its properties (and, with
    top_closed, the top-level object allows no other)."""
    if isinstance(schema, list):
        return [strict(s) for s in schema]
    if not isinstance(schema, dict):
        return schema
    out = {k: strict(v) for k, v in schema.items()}
    if out.get("type") == "object" and out.get("properties"):
        out["required"] = sorted(out["properties"])
        if top_closed:
            out["additionalProperties"] = False
    return out


def test_strict_schemas_catch_a_missing_field():
    """The strict copy rejects what the published schema lets through."""
    msg = mcap_log.frame_transform_msg(5, np.array([1.0, 2.0, 0.3]))
    schema = PUBLISHED["foxglove.FrameTransform"]
    jsonschema.validate(msg, strict(schema))
    for drop in ("child_frame_id", "rotation"):
        partial = {k: v for k, v in msg.items() if k != drop}
        jsonschema.validate(partial, schema)  # the published one does not notice
        with pytest.raises(jsonschema.ValidationError, match=drop):
            jsonschema.validate(partial, strict(schema))
    nested = {**msg, "rotation": {"x": 0.0, "y": 0.0, "z": 0.0}}  # no w
    with pytest.raises(jsonschema.ValidationError, match="'w'"):
        jsonschema.validate(nested, strict(schema))


def read_all(path: Path):
    """[(topic, schema name, schema as written in the file, message)]."""
    with open(path, "rb") as f:
        return [(ch.topic, sc.name, json.loads(sc.data), json.loads(m.data))
                for sc, ch, m in make_reader(f).iter_messages(log_time_order=False)]


def validate_file(path: Path, metrics_cells: dict | None = None) -> set[str]:
    """Validate every message of an MCAP file (module docstring); the schema names seen.
    metrics_cells: (model, perturbation, level) -> the results.csv row, for /eval/metrics."""
    seen = set()
    for topic, name, embedded, msg in read_all(path):
        if name.startswith("foxglove."):
            schema = strict(PUBLISHED[name])
        else:
            schema = strict(embedded, top_closed=True)
            if name == "bac.EvalMetrics":
                row = metrics_cells[(msg["model"], msg["perturbation"], float(msg["level"]))]
                schema["required"] = sorted(k for k, v in row.items() if v != "")
        errors = sorted(jsonschema.Draft7Validator(schema).iter_errors(msg), key=str)
        assert not errors, (path.name, topic, errors[0].message)
        seen.add(name)
    return seen


@pytest.mark.slow
def test_training_mcap_messages_carry_every_field(short_run):
    seen = set()
    for path in sorted(short_run.glob("train-*.mcap")):
        seen |= validate_file(path)
    assert {"foxglove.RawImage", "foxglove.FrameTransform", "foxglove.SceneUpdate",
            "foxglove.Log", "foxglove.LaserScan", "foxglove.CameraCalibration",
            "bac.TrainMetrics", "bac.PolicyAction", "bac.MapStats"} <= seen


def _csv_rows(path: Path) -> dict:
    with open(path) as f:
        return {(r["model"], r["perturbation"], float(r["level"])): r for r in csv.DictReader(f)}


@pytest.mark.slow
def test_eval_mcap_messages_carry_every_field(tiny_eval):
    out, _, proc = tiny_eval
    assert proc.returncode == 0, proc.stderr[-2000:]
    seen = validate_file(out / "eval-000.mcap", _csv_rows(out / "results.csv"))
    assert {"bac.EvalLabel", "bac.EvalMetrics", "bac.EvalStep", "foxglove.RawImage",
            "foxglove.SceneUpdate", "foxglove.Log"} <= seen


def _recorded(model: str, level: float, returns) -> LevelResult:
    n = len(returns)
    t = 5
    rec = {"pose": np.stack([np.linspace(0, 1, t), np.zeros(t), np.zeros(t)], -1),
           "frame": np.full((t, 4, 4), 128, np.uint8), "action": np.arange(t) % 3,
           "reward": np.ones(t), "walls": np.array([[0.0, 1.0, 0.0, 2.0, 0.1]])}
    z = np.zeros(n)
    return LevelResult(model, "gaussian", level, np.zeros(n, int), np.asarray(returns, float),
                       np.full(n, t), np.zeros(n, bool), np.ones(n, bool), z, z.astype(int),
                       np.ones(n), z, np.zeros((4, 4)), recording=rec, level_space="metres")


def test_eval_mcap_of_constructed_results(tmp_path):
    """write_mcap's file (no sweep): every message strict; the metrics messages leave out just
    the columns results.csv leaves empty (here the map's and the variances DET lacks)."""
    results = [_recorded(m, lv, [5.0, 4.0, 6.0]) for m in ("bayes", "det") for lv in (0.0, 0.5)]
    rows = summarise(results)
    write_csv(rows, tmp_path / "results.csv")
    path = write_mcap(rows, results, "a verdict", tmp_path, start_ns=10**9)
    cells = _csv_rows(tmp_path / "results.csv")
    assert any(v == "" for v in cells[("det", "gaussian", 0.5)].values())  # something to leave out
    seen = validate_file(path, cells)
    assert {"bac.EvalLabel", "bac.EvalMetrics", "bac.EvalStep", "foxglove.RawImage",
            "foxglove.FrameTransform", "foxglove.SceneUpdate", "foxglove.Log"} <= seen


def test_builders_fill_every_published_field():
    """Each message builder against its strict published schema, the map's Grid included."""
    grid = mcap_grid.grid_msg(7, np.full((3, 4), 0.5), np.ones((3, 4), bool), (0.0, -1.0), 0.1)
    cases = {
        "foxglove.RawImage": mcap_log.depth_image_msg(1, np.zeros((4, 4)), color=True),
        "foxglove.FrameTransform": mcap_log.camera_transform_msg(2, (0.1, 0.0, 0.2)),
        "foxglove.CameraCalibration": mcap_log.camera_calibration_msg(3, 32, 32, 60.0),
        "foxglove.LaserScan": mcap_log.laser_scan_msg(4, np.ones(5), -1.0, 1.0, 8.0),
        "foxglove.SceneUpdate": mcap_log.walls_msg(5, np.array([[0.0, 1.0, 0.0, 2.0, 0.1]])),
        "foxglove.Log": mcap_log.log_msg(6, "hello"),
        "foxglove.Grid": grid,
    }
    for name, msg in cases.items():
        jsonschema.validate(msg, strict(PUBLISHED[name]))
        jsonschema.validate(msg, strict(mcap_log.SCHEMAS[name]))  # ours names the same fields
    jsonschema.validate(mcap_log.trajectory_msg(8, np.zeros((1, 2))),
                        strict(PUBLISHED["foxglove.SceneUpdate"]))
    action = mcap_log.policy_action_msg(3, 48, 1, [0.2, 0.5, 0.3], np.eye(3) * 0.01)
    jsonschema.validate(action, strict(mcap_log.SCHEMAS["bac.PolicyAction"], top_closed=True))
