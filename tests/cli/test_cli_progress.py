"""The progress display: a redrawn bar on a terminal, one line per measurement in a file or pipe."""

from __future__ import annotations

import io

import torch

from multipoint.optimiser.steps import Estimate, StepInfo, StepReport
from multipoint.views.progress import ProgressPrinter

INFO = dict(problem=dict(name="toy-parabola", domain=[], observables=["size"]), n_measurements=3, resumed_from=0)


def _reports():
    est = Estimate(torch.tensor([0.25, -0.5]), 0.4, 0.05, 0.39, torch.tensor([0.35, 0.45]), 2)
    out = []
    for step, (kind, reason, e) in enumerate([("initial", None, None), ("eig", "beam lost", est), ("eig", None, est)]):
        info = StepInfo(step, torch.zeros(1, 3), kind)
        v = torch.tensor([float("nan") if reason else 1.0])
        out.append(StepReport(step, torch.zeros(3), v, reason, info, e, 0.01))
    return out


def _run(live: bool) -> str:
    buf = io.StringIO()
    p = ProgressPrinter(3, ("x1", "x2"), stream=buf, live=live)
    p.on_start(INFO)
    for r in _reports():
        p.on_step(r)
    p.on_end(None)
    return buf.getvalue()


def test_not_a_terminal_gives_one_line_per_measurement():
    text = _run(live=False)
    lines = text.splitlines()
    assert lines[0] == "multipoint: toy-parabola: 3 measurements"
    assert [ln[:5] for ln in lines[1:]] == ["[1/3]", "[2/3]", "[3/3]"]
    assert "FAILED: beam lost" in lines[2]
    assert "objective 0.4 ± 0.05  at x1=0.25 x2=-0.5" in lines[3]
    assert "\r" not in text and "\033" not in text


def test_an_estimate_from_some_of_the_samples_says_how_many():
    p = ProgressPrinter(3, ("x1", "x2"), stream=io.StringIO(), live=False)
    samples = torch.tensor([0.35, float("nan"), 0.45, float("nan")])
    report = _reports()[2]
    report.estimate = Estimate(torch.tensor([0.25, -0.5]), 0.4, 0.05, 0.39, samples, 2)
    assert "objective 0.4 ± 0.05 (on 2 of 4 samples)  at x1=0.25" in p.describe(report, 0.01)


def test_the_problems_display_names_and_scales_the_objective():
    p = ProgressPrinter(3, ("x1", "x2"), stream=io.StringIO(), live=False)
    problem = {**INFO["problem"], "objective_display": dict(name="emittance", unit="µm", scale=1e6)}
    p.on_start({**INFO, "problem": problem})
    report = _reports()[2]
    report.estimate = Estimate(torch.tensor([0.25, -0.5]), 4e-7, 5e-8, 3.9e-7, torch.tensor([3.5e-7, 4.5e-7]), 2)
    assert "emittance 0.4 ± 0.05 µm  at x1=0.25" in p.describe(report, 0.01)


def test_a_stringio_is_not_a_terminal():
    assert ProgressPrinter(3, ("x1",), stream=io.StringIO()).live is False


def test_terminal_redraws_one_bar_and_keeps_failures():
    text = _run(live=True)
    assert text.count("\r\033[K") >= 3  # the bar is redrawn in place
    frames = text.split("\r\033[K")
    assert frames[-1].startswith("#" * 10) and "[3/3]" in frames[-1] and frames[-1].endswith("\n")
    # a failure is printed as its own line so it stays in the scrollback
    assert any(f.startswith("[2/3]") and "FAILED: beam lost" in f and f.endswith("\n") for f in frames)
    assert "left" in frames[-2]  # time left, from the model-based steps so far


def test_a_dry_runs_measurements_are_not_shown_as_failures():
    buf = io.StringIO()
    p = ProgressPrinter(3, ("x1", "x2"), stream=buf, live=False, dry_run=True)
    p.on_start(INFO)
    p.on_step(_reports()[1])
    assert "dry: beam lost" in buf.getvalue() and "FAILED" not in buf.getvalue()
