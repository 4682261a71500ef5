"""A run that ends early at the console: it says why and how to continue, the record keeps every measurement
and why it stopped, the recording and the report show it, and ``multipoint resume`` finishes the run.

The problem is the real toy parabola; only its ``measure`` is made to raise at a given call, as a detector
that stops answering (or an operator pressing Ctrl-C) would.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

from multipoint.cli.main import main
from multipoint.contract import registry
from multipoint.record.store import read_jsonl

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "monitor"))
from rrd_helpers import FAST_CONFIG, read_recording  # noqa: E402

N = 7


class StopsAt:
    """``inner``, except that its measurement number ``at`` (0-based) raises ``error`` instead."""

    def __init__(self, inner, at: int, error: BaseException):
        self.inner, self.at, self.error, self.calls = inner, at, error, 0

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def measure(self, points):
        if self.calls == self.at:
            raise self.error
        self.calls += 1
        return self.inner.measure(points)


@pytest.fixture
def config(tmp_path) -> str:
    path = tmp_path / "config.json"
    path.write_text(json.dumps(FAST_CONFIG))
    return str(path)


def _stopping(monkeypatch, at: int, error: BaseException) -> None:
    real = registry.make_problem
    monkeypatch.setattr(registry, "make_problem", lambda name, **options: StopsAt(real(name, **options), at, error))


def test_an_error_mid_run_is_reported_recorded_shown_and_resumable(tmp_path, config, monkeypatch, capsys):
    out, rrd = tmp_path / "run", tmp_path / "run.rrd"
    _stopping(monkeypatch, 5, RuntimeError("detector lost"))
    code = main(
        ["run", "toy-parabola", "-n", str(N), "--out", str(out), "--config", config, "--rerun", str(rrd), "--quiet"]
    )
    assert code == 1
    err = capsys.readouterr().err
    assert f"stopped after 5 of {N} measurements: RuntimeError: detector lost" in err
    assert f"continue with: multipoint resume {out}" in err
    before = read_jsonl(out / "measurements.jsonl")
    assert [r["step"] for r in before] == [0, 1, 2, 3, 4]  # every measurement made is kept
    (stop,) = read_jsonl(out / "stops.jsonl")
    assert {k: stop[k] for k in ("n_measured", "n_measurements", "reason", "interrupted")} == dict(
        n_measured=5, n_measurements=N, reason="RuntimeError: detector lost", interrupted=False
    )
    trace = (out / "error.log").read_text()
    assert trace.startswith("Traceback") and "RuntimeError: detector lost" in trace
    # the recording ends with the reason at ERROR level, on the step of the measurement that was not made
    step, row = read_recording(rrd)["/measurements/log"][-1]
    assert step == 5 and row["TextLog:level"] == ["ERROR"]
    assert row["TextLog:text"] == [f"run stopped after 5 of {N} measurements: RuntimeError: detector lost"]
    assert main(["report", str(out)]) == 0
    summary = (out / "report" / "summary.md").read_text()
    assert f"- stopped early after 5 of {N} measurements: RuntimeError: detector lost" in summary

    monkeypatch.undo()  # the detector answers again
    assert main(["resume", str(out), "--quiet"]) == 0
    after = read_jsonl(out / "measurements.jsonl")
    assert after[:5] == before and [r["step"] for r in after] == list(range(N))
    assert len(read_jsonl(out / "stops.jsonl")) == 1  # the finished resume added no stop


def test_ctrl_c_is_an_interruption_not_an_error(tmp_path, config, monkeypatch, capsys):
    out = tmp_path / "run"
    _stopping(monkeypatch, 2, KeyboardInterrupt())
    assert main(["run", "toy-parabola", "-n", str(N), "--out", str(out), "--config", config, "--quiet"]) == 130
    err = capsys.readouterr().err
    assert f"stopped after 2 of {N} measurements: interrupted (Ctrl-C)" in err and "error.log" not in err
    assert [r["step"] for r in read_jsonl(out / "measurements.jsonl")] == [0, 1]
    (stop,) = read_jsonl(out / "stops.jsonl")
    assert stop["interrupted"] is True and stop["reason"] == "interrupted (Ctrl-C)"
    assert not (out / "error.log").exists()


def test_a_problem_that_cannot_be_set_up_is_one_line(tmp_path, monkeypatch, capsys):
    class NoAnswer(Exception):
        pass

    def refuse(name, **options):
        raise NoAnswer("magnet PVs did not connect: ['QUAD:X:1:BCTRL']")

    monkeypatch.setattr(registry, "make_problem", refuse)
    assert main(["run", "toy-parabola", "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err
    assert err == (
        "error: problem 'toy-parabola' could not be set up: NoAnswer: magnet PVs did not connect: ['QUAD:X:1:BCTRL']\n"
    )
    assert not (tmp_path / "run").exists()
