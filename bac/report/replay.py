"""eval-000.mcap: the evaluation replayed in Foxglove, one recorded episode per model x
perturbation x level in real time (``write_mcap``), and its topics (``EVAL_TOPICS``)."""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from bac.eval.levels import LevelResult
from bac.eval.settings import LEVEL_UNITS, PERTURBATIONS
from bac.report.columns import CSV_COLUMNS, TEXT_COLUMNS
from bac.report.verdict import fmt_level

_EVAL_METRICS_SCHEMA = {
    "title": "bac.EvalMetrics",
    "type": "object",
    "properties": {
        **{c: {"type": "string"} for c in TEXT_COLUMNS},
        **{c: {"type": "number"} for c in CSV_COLUMNS if c not in TEXT_COLUMNS},
    },
}
_EVAL_LABEL_SCHEMA = {
    "title": "bac.EvalLabel", "type": "object",
    "properties": {"model": {"type": "string"}, "perturbation": {"type": "string"},
                   "level": {"type": "number"}, "level_space": {"type": "string"},
                   "train_seed": {"type": "integer"}, "episode_return": {"type": "number"},
                   "length": {"type": "integer"}, "text": {"type": "string"}},
}
_EVAL_STEP_SCHEMA = {
    "title": "bac.EvalStep", "type": "object",
    "properties": {"step": {"type": "integer"}, "reward": {"type": "number"},
                   "episode_return": {"type": "number"}, "action": {"type": "integer"},
                   "level": {"type": "number"}},
}
EVAL_TOPICS = {
    "/eval/label": "bac.EvalLabel",  # at each episode's start: which model/perturbation/level
    "/eval/metrics": "bac.EvalMetrics",  # the results.csv row of that episode's level
    "/eval/step": "bac.EvalStep",  # every step: reward, return so far, action
    "/eval/depth": "foxglove.RawImage",  # every step: the perturbed depth the policy saw
    "/tf": "foxglove.FrameTransform",  # every step: world -> base_link
    "/world/walls": "foxglove.SceneUpdate",  # at each episode's start: walls and robot
    "/eval/trajectory": "foxglove.SceneUpdate",  # the episode's path so far
    "/log": "foxglove.Log",  # the labels as log lines, and the verdict at the end
}
_EPISODE_GAP_S = 1.0  # pause between replayed episodes


def _unit(level_space: str) -> str:
    return "normalised" if level_space == "normalised" else LEVEL_UNITS.get(level_space,
                                                                              level_space)


_MODEL_NAMES = {"bayes": "Bayes", "det": "DET"}


def _label(r: LevelResult) -> dict:
    """The /eval/label message of r's recorded episode (its text names everything in it)."""
    rewards = np.zeros(0) if r.recording is None else np.asarray(r.recording["reward"])
    ret = float(np.sum(rewards, dtype=np.float64))
    sym = ("σ" if r.perturbation == "gaussian" else "ε" if r.perturbation in ("fgsm", "pgd")
           else "level")
    text = (f"{_MODEL_NAMES.get(r.model, r.model)} · {r.perturbation} {sym} = "
            f"{fmt_level(r.level)} {_unit(r.level_space)} · training seed {r.train_seed}, "
            f"eval seed 0, episode 0: {rewards.size} steps, return {ret:.2f}")
    from bac.io.mcap_log import finite

    return {"model": r.model, "perturbation": r.perturbation, "level": finite(r.level),
            "level_space": r.level_space, "train_seed": int(r.train_seed),
            "episode_return": finite(ret), "length": int(rewards.size), "text": text}


def write_mcap(
    rows: Sequence[dict], results: Sequence[LevelResult], sentence: str, out_dir: Path,
    dt_s: float = 0.1, start_ns: int | None = None, trajectory_every: int = 5,
) -> Path:
    """eval-000.mcap: a real-time replay of one episode per (model, perturbation, level).

    The episodes (env 0 of eval seed 0, first training seed; LevelResult.recording) follow one
    another, each taking its length x dt_s seconds of log time from start_ns (default: now),
    with a _EPISODE_GAP_S pause between them. At each episode's start: /eval/label (and the
    same text on /log), its level's /eval/metrics row and the walls with the robot; every step:
    /tf, /eval/depth (the perturbed image, colour-mapped with the fixed range 0 .. max_depth),
    /eval/step (reward, episode return so far, action); every trajectory_every steps the path.
    A level without a recording (env without poses) gets its label, metrics and first frame.
    Rows of models without episodes here (the constant baseline) and the verdict (/log) close
    the file.
    """
    from bac.io import mcap_log

    schemas = {**mcap_log.SCHEMAS, "bac.EvalMetrics": _EVAL_METRICS_SCHEMA,
               "bac.EvalLabel": _EVAL_LABEL_SCHEMA, "bac.EvalStep": _EVAL_STEP_SCHEMA}
    writer = mcap_log.SegmentedMcapWriter(out_dir, "eval", schemas, EVAL_TOPICS)
    order = {p: i for i, p in enumerate(PERTURBATIONS)}
    episodes = sorted((r for r in results if r.train_seed == 0),
                      key=lambda r: (r.model, order.get(r.perturbation, 99), r.level))
    row_of = {(r["model"], r["perturbation"], r["level"]): r for r in rows}
    dt_ns = int(round(dt_s * 1e9))
    t = int(time.time_ns() if start_ns is None else start_ns)

    def metrics_msg(row):  # metrics the env lacks (no map) are left out: no null type
        return {k: (v if isinstance(v, str) else mcap_log.finite(v))
                for k, v in row.items() if v is not None}

    written = set()
    try:
        for r in episodes:
            key = (r.model, r.perturbation, r.level)
            rec = r.recording
            label = _label(r)
            writer.write("/eval/label", label, t)
            writer.write("/log", mcap_log.log_msg(t, label["text"], name="bac.eval"), t)
            if key in row_of:
                writer.write("/eval/metrics", metrics_msg(row_of[key]), t)
                written.add(key)
            if rec is None or len(rec["reward"]) == 0:
                writer.write("/eval/depth", mcap_log.depth_image_msg(t, r.frame, color=True), t)
                t += dt_ns + int(_EPISODE_GAP_S * 1e9)
                continue
            writer.write("/world/walls", mcap_log.walls_msg(t, rec["walls"]), t)
            ret = 0.0
            for k in range(len(rec["reward"])):
                writer.write("/tf", mcap_log.frame_transform_msg(t, rec["pose"][k]), t)
                writer.write("/eval/depth", mcap_log.depth_image_msg(
                    t, rec["frame"][k].astype(np.float32) / 255.0, color=True), t)
                ret += float(rec["reward"][k])
                writer.write("/eval/step", {
                    "step": k, "reward": mcap_log.finite(rec["reward"][k]),
                    "episode_return": mcap_log.finite(ret), "action": int(rec["action"][k]),
                    "level": mcap_log.finite(r.level)}, t)
                if k % trajectory_every == 0 or k == len(rec["reward"]) - 1:
                    writer.write("/eval/trajectory",
                                 mcap_log.trajectory_msg(t, rec["pose"][: k + 1, :2]), t)
                t += dt_ns
            t += int(_EPISODE_GAP_S * 1e9)
        for row in rows:
            key = (row["model"], row["perturbation"], row["level"])
            if key not in written:
                writer.write("/eval/metrics", metrics_msg(row), t)
        writer.write("/log", mcap_log.log_msg(t, sentence, name="bac.eval"), t)
    finally:
        writer.close()
    return writer.paths[0]
