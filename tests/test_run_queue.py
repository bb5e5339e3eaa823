"""bac.side_by_side.run_queue, the experiment scripts' one queue of child processes: at most
`parallel` at once, skipped when done, markers only on success, `alone` stages, a failure that
stops the queue only when asked. Each job is a tiny Python child that writes when it ran."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from bac.side_by_side import Job, run_queue


def _job(tmp: Path, name: str, *, sleep: float = 0.3, rc: int = 0, alone: bool = False,
         skip: bool = True) -> Job:
    span = tmp / f"{name}.span"
    code = (f"import sys, time; t0 = time.time(); time.sleep({sleep!r}); "
            f"open({str(span)!r}, 'w').write(f'{{t0}} {{time.time()}}'); sys.exit({rc})")
    marker = tmp / f"{name}.done"
    return Job(name, [sys.executable, "-c", code], tmp / "logs" / f"{name}.log",
               skip=marker if skip else None, marker=marker, alone=alone)


def _span(tmp: Path, name: str) -> tuple[float, float]:
    a, b = (tmp / f"{name}.span").read_text().split()
    return float(a), float(b)


def _overlap(s: tuple[float, float], t: tuple[float, float]) -> bool:
    return s[0] < t[1] and t[0] < s[1]


def test_at_most_parallel_at_once_and_markers(tmp_path):
    jobs = [_job(tmp_path, n) for n in "abcd"]
    lines: list[str] = []
    assert run_queue(jobs, 2, say=lines.append) == 0
    spans = {n: _span(tmp_path, n) for n in "abcd"}
    for t in spans.values():  # never three at once: each moment is in at most 2 spans
        assert sum(_overlap((t[0], t[0] + 1e-6), s) for s in spans.values()) <= 2
    assert _overlap(spans["a"], spans["b"])  # two did run together
    for n in "abcd":
        assert json.loads((tmp_path / f"{n}.done").read_text())["wall_s"] >= 0.3
        assert (tmp_path / "logs" / f"{n}.log").read_text().startswith("$ ")
    assert sum("started" in ln for ln in lines) == 4


def test_done_jobs_are_skipped(tmp_path):
    jobs = [_job(tmp_path, "a", sleep=0.0), _job(tmp_path, "b", sleep=0.0)]
    (tmp_path / "a.done").write_text("{}")
    assert run_queue(jobs, 2, say=lambda _: None) == 0
    assert not (tmp_path / "a.span").exists() and (tmp_path / "b.span").exists()
    assert (tmp_path / "a.done").read_text() == "{}"  # left as it was


def test_a_failure_writes_no_marker_and_stops_only_when_asked(tmp_path):
    seen = {}
    jobs = [_job(tmp_path, "bad", sleep=0.0, rc=3), _job(tmp_path, "next", sleep=0.0)]
    assert run_queue(jobs, 1, on_done=lambda j, rc: seen.update({j.name: rc}),
                     say=lambda _: None) == 1
    assert seen == {"bad": 3, "next": 0}
    assert not (tmp_path / "bad.done").exists() and (tmp_path / "next.done").exists()

    stop = tmp_path / "stop"
    stop.mkdir()
    jobs = [_job(stop, "bad", sleep=0.0, rc=1), _job(stop, "later", sleep=0.0)]
    assert run_queue(jobs, 1, stop_on_failure=True, say=lambda _: None) == 1
    assert not (stop / "later.span").exists()


def test_an_alone_job_waits_for_those_before_and_holds_those_after(tmp_path):
    jobs = [_job(tmp_path, "a"), _job(tmp_path, "b"), _job(tmp_path, "mid", alone=True),
            _job(tmp_path, "c"), _job(tmp_path, "d")]
    assert run_queue(jobs, 4, say=lambda _: None) == 0
    a, b, mid, c, d = (_span(tmp_path, n) for n in ("a", "b", "mid", "c", "d"))
    assert _overlap(a, b) and _overlap(c, d)
    assert mid[0] >= max(a[1], b[1]) and min(c[0], d[0]) >= mid[1]
