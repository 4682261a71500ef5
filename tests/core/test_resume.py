"""Durable runs: a run killed with SIGKILL and resumed loses nothing and ends with the uninterrupted record."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from multipoint.store import JsonLines, read_jsonl

CONFIG = {"bax": {"seed": 3, "n_initial": 6, "n_samples": 8, "n_features": 256,
                  "acquisition": {"n_candidates": 128, "n_starts": 2, "steps": 5}}}
N = 16
KEYS = ("step", "point", "values", "reason", "model_state")


def multipoint(*args, **kw):
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.Popen([sys.executable, "-m", "multipoint.cli", *args], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **kw)


def essential(run_dir: Path) -> list[dict]:
    return [{k: r.get(k) for k in KEYS} for r in read_jsonl(run_dir / "measurements.jsonl")]


@pytest.mark.slow
def test_killed_run_resumes_to_the_uninterrupted_record(tmp_path):
    cfg = tmp_path / "config.json"
    cfg.write_text(json.dumps(CONFIG))
    full, killed = tmp_path / "full", tmp_path / "killed"
    p = multipoint("run", "toy-parabola", "-n", str(N), "--out", str(full), "--config", str(cfg), "--quiet")
    assert p.wait(timeout=600) == 0, p.stderr.read()

    p = multipoint("run", "toy-parabola", "-n", str(N), "--out", str(killed), "--config", str(cfg), "--quiet")
    log = killed / "measurements.jsonl"
    deadline = time.monotonic() + 600
    while time.monotonic() < deadline and (not log.exists() or len(log.read_text().splitlines()) < 9):
        time.sleep(0.05)
    os.kill(p.pid, signal.SIGKILL)  # mid-run, after at least 9 model-based... and initial measurements
    p.wait(timeout=60)
    before = essential(killed)
    assert 9 <= len(before) < N, len(before)

    r = multipoint("resume", str(killed), "--quiet")
    out, err = r.communicate(timeout=600)
    assert r.returncode == 0, err
    after = essential(killed)
    assert after[: len(before)] == before  # nothing measured was lost or rewritten
    assert after == essential(full)  # and the resumed run measured exactly what the uninterrupted one did
    assert [r["step"] for r in after] == list(range(N))
    # the recommendations average the minimisers of earlier estimates: the resumed run took over the recorded
    # ones, so it recommends what the uninterrupted run did (the last row per step: a step may be re-estimated)
    recommended = [{r["step"]: (r["controls"], r["n_effective"]) for r in read_jsonl(d / "estimates.jsonl")}
                   for d in (full, killed)]
    assert recommended[0].keys() == recommended[1].keys() and max(v[1] for v in recommended[0].values()) > 1
    for step, (controls, n_effective) in recommended[0].items():
        assert recommended[1][step][1] == pytest.approx(n_effective, rel=1e-12), step
        assert recommended[1][step][0] == pytest.approx(controls, rel=0, abs=1e-12), step


def test_a_torn_last_line_is_dropped_before_appending(tmp_path):
    path = tmp_path / "log.jsonl"
    path.write_text('{"step": 0}\n{"step": 1, "poi')  # a crash mid-write
    assert read_jsonl(path) == [{"step": 0}]
    log = JsonLines(path)
    log.append({"step": 1})
    log.close()
    assert read_jsonl(path) == [{"step": 0}, {"step": 1}]


def test_resume_refuses_a_directory_without_a_run(tmp_path):
    r = multipoint("resume", str(tmp_path))
    _, err = r.communicate(timeout=300)
    assert r.returncode == 2 and "is not a run directory (no run.json)" in err
