"""Exit codes tell the truth (multipoint.cli.exits): 0 finished, 1 stopped, 2 refused, 3 finished with warnings,
4 not put back as found (outranking the others), 128 + N a signal; each run ends with a line in exits.jsonl.

The problem is the real toy parabola; only what a detector or an instrument would do differently is wrapped:
measurements that fail, or a close that reports what it could not put back.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch

from multipoint.cli.exits import ExitCode, run_warnings
from multipoint.cli.main import main
from multipoint.contract import registry
from multipoint.contract.problem import Measurements
from multipoint.record.store import read_jsonl

CONFIG = {
    "bax": {
        "n_initial": 4,
        "n_samples": 8,
        "n_features": 128,
        "seed": 1,
        "model": {"fit_maxiter": 40},
        "acquisition": {"n_candidates": 64, "n_starts": 2, "steps": 2},
    },
    "problem": {"scan_points": 7},
}


class Wrapped:
    """The real problem, with every ``fail_every``-th measurement failing (NaN and a reason), a close that returns
    ``left``, and measurement number ``stop_at`` raising ``KeyboardInterrupt`` (Ctrl-C)."""

    def __init__(self, inner, fail_every=0, left=None, stop_at=None):
        self.inner, self.fail_every, self.left, self.stop_at, self.calls = inner, fail_every, left, stop_at, 0

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def measure(self, points):
        self.calls += 1
        if self.calls == self.stop_at:
            raise KeyboardInterrupt
        if self.fail_every and self.calls % self.fail_every == 0:
            return Measurements(
                torch.full((points.shape[0], self.m), math.nan), ["detector timed out"] * points.shape[0]
            )
        return self.inner.measure(points)

    def close(self):
        self.inner.close()
        return self.left


@pytest.fixture
def config(tmp_path) -> str:
    path = tmp_path / "config.json"
    path.write_text(json.dumps(CONFIG))
    return str(path)


def _run(monkeypatch, tmp_path, config, n, **wrap):
    real = registry.make_problem
    monkeypatch.setattr(registry, "make_problem", lambda name, **options: Wrapped(real(name, **options), **wrap))
    out = tmp_path / "run"
    code = main(["run", "toy-parabola", "-n", str(n), "--out", str(out), "--config", config, "--quiet"])
    (end,) = read_jsonl(out / "exits.jsonl")
    assert end["exit_code"] == code
    return code, end


def test_a_run_that_went_through_is_0_and_says_so_in_the_record(monkeypatch, tmp_path, config, capsys):
    code, end = _run(monkeypatch, tmp_path, config, 6)
    assert code == ExitCode.OK == 0, capsys.readouterr().err
    assert end["outcome"] == "finished" and end["warnings"] == [] and end["restored"] is None  # nothing to put back


def test_half_the_measurements_failed_is_3_with_the_warning(monkeypatch, tmp_path, config, capsys):
    code, end = _run(monkeypatch, tmp_path, config, 6, fail_every=2)
    err = capsys.readouterr().err
    assert code == ExitCode.WARNINGS == 3
    assert "warning: 3 of 6 measurements failed" in err and "3 of 6 measurements failed" in end["warnings"]
    assert end["outcome"] == "finished with warnings"


def test_what_the_problem_could_not_put_back_is_4_named_and_recorded(monkeypatch, tmp_path, config, capsys):
    code, end = _run(monkeypatch, tmp_path, config, 6, left={"shutter": "left open: position 3.2 mm, start 0 mm"})
    err = capsys.readouterr().err
    assert code == ExitCode.NOT_RESTORED == 4
    assert "  shutter: left open: position 3.2 mm, start 0 mm" in err.splitlines()
    assert end["restored"] is False and end["not_restored"] == {"shutter": "left open: position 3.2 mm, start 0 mm"}


def test_not_put_back_outranks_a_stop_and_everything_put_back_keeps_the_stop(monkeypatch, tmp_path, config, capsys):
    code, end = _run(monkeypatch, tmp_path, config, 6, stop_at=3, left={"shutter": "left open"})
    assert code == 4 and end["outcome"] == "not put back" and end["reason"] == "interrupted (Ctrl-C)"
    assert "stopped after 2 of 6 measurements: interrupted (Ctrl-C)" in capsys.readouterr().err
    monkeypatch.undo()
    code, end = _run(monkeypatch, tmp_path / "b", config, 6, stop_at=3, left={})
    assert code == 130 and end["outcome"] == "stopped by a signal" and end["restored"] is True


def test_a_stopped_run_is_1_and_a_refused_one_2_with_nothing_run(monkeypatch, tmp_path, config, capsys):
    real = registry.make_problem

    class Dies(Wrapped):
        def measure(self, points):
            raise RuntimeError("detector lost")

    monkeypatch.setattr(registry, "make_problem", lambda name, **options: Dies(real(name, **options)))
    out = tmp_path / "run"
    assert main(["run", "toy-parabola", "-n", "3", "--out", str(out), "--config", config, "--quiet"]) == 1
    (end,) = read_jsonl(out / "exits.jsonl")
    assert end["exit_code"] == 1 and end["outcome"] == "stopped" and end["reason"] == "RuntimeError: detector lost"
    assert main(["run", "toy-parabola", "-n", "3", "--out", str(out), "--quiet"]) == 2  # it already holds a run
    assert len(read_jsonl(out / "exits.jsonl")) == 1  # a refusal writes nothing


def test_the_warning_rules():
    from types import SimpleNamespace

    def estimate(mean, std):  # what run_warnings reads of an Estimate
        return SimpleNamespace(objective_mean=mean, objective_std=std, n_valid=3)

    assert run_warnings([None, None, "x"], estimate(1.0, 0.1)) == []
    assert run_warnings([None, "x", "y"], estimate(1.0, 0.1)) == ["2 of 3 measurements failed"]
    assert run_warnings([None, None], None) == ["no estimate: too few valid measurements to fit the model"]
    (nan,) = run_warnings([None, None], estimate(1.0, math.nan))
    assert "1 ± nan over 3 posterior samples: no usable spread" in nan


@pytest.mark.parametrize("doc", ["README.md", "docs/getting-started.md", "docs/emittance.md"])
def test_the_exit_codes_are_documented_where_users_look(doc):
    from multipoint.cli.exits import OUTCOMES

    text = (Path(__file__).resolve().parents[2] / doc).read_text()
    for code, words in OUTCOMES.items():  # the module is the one definition; the docs use its words
        words = words.removeprefix("finished with ")  # "`3` finished with warnings" and "`3` warnings" both say it
        assert f"`{int(code)}`" in text and words in text, (doc, code, words)
