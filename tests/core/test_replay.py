"""Replay by default: the core hands each measurement its randomness (a MeasurementContext seeded from the
run's measurement seed and the measurement's index), so a plugin that draws from it resumes exactly."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from multipoint.common.seeding import MeasurementContext, measurement_noise_seed, step_seed
from multipoint.contract.registry import make_problem
from multipoint.optimiser.bax import BAXConfig, MultipointBAX
from multipoint.record.store import RunRecord, read_jsonl

DOCS = Path(__file__).resolve().parents[2] / "docs" / "plugins.md"
FENCE = re.compile(r"^```(\w+)[^\n]*\n(.*?)^```", re.S | re.M)
KEYS = ("step", "point", "values", "reason", "model_state", "measurement_seed")


def _initial_design_run(problem, tmp_path, seed: int, n: int = 4):
    """A run that stays in the initial design (no model): cheap, and every step measures."""
    bax = MultipointBAX.for_problem(problem, BAXConfig(seed=seed, n_initial=10))
    bax.run(problem, n, sinks=[RunRecord(tmp_path)])
    return bax, read_jsonl(tmp_path / "measurements.jsonl"), json.loads((tmp_path / "run.json").read_text())


def test_the_toys_draw_the_noise_they_always_drew(tmp_path):
    """Oracle: before the context existed, toy-parabola reseeded its own generator with
    measurement_noise_seed(seed, step) before measurement ``step`` and added noise_std * randn((1, 1))."""
    problem = make_problem("toy-parabola", seed=5, noise_std=0.05)
    bax, rows, meta = _initial_design_run(problem, tmp_path, seed=3)
    for step, row in enumerate(rows):
        gen = torch.Generator().manual_seed(measurement_noise_seed(5, step))
        expected = problem.exact_size(bax.X[step : step + 1]) + 0.05 * torch.randn(
            1, 1, generator=gen, dtype=torch.float64
        )
        assert row["values"]["size"] == pytest.approx(float(expected), rel=0, abs=1e-15)
        assert row["measurement_seed"] == measurement_noise_seed(5, step)
    assert meta["seeds"] == {"optimiser": 3, "measurement": 5, "measurement_from": "the problem's noise_seed"}


def test_the_simulated_injector_draws_the_noise_it_always_drew(tmp_path):
    """Oracle: the simulator multiplied each true size by 1 + relative_noise * randn((n, 2)) drawn from its
    generator reseeded with measurement_noise_seed(seed, step) (the squared sizes are the observables)."""
    problem = make_problem("emittance-lcls-sim", seed=7, relative_noise=0.1)
    bax, rows, _ = _initial_design_run(problem, tmp_path, seed=4)
    for step, row in enumerate(rows):
        gen = torch.Generator().manual_seed(measurement_noise_seed(7, step))
        controls, q = problem.domain.split(bax.X[step : step + 1])
        true = problem.source.true_sizes(controls, q[:, 0])
        expected = (true * (1 + 0.1 * torch.randn(true.shape, generator=gen, dtype=torch.float64))) ** 2
        got = torch.tensor([row["values"]["sigma_x^2"], row["values"]["sigma_y^2"]], dtype=torch.float64)
        torch.testing.assert_close(got, expected[0], rtol=1e-13, atol=0)


def test_a_problem_without_a_noise_seed_takes_the_optimisers_and_a_machine_draws_nothing(tmp_path):
    from multipoint import JointDomain, Measurements, MultipointProblem, ScanObjective, control, measurement

    class Quiet(MultipointProblem):
        """Draws noise from the context; declares no noise seed."""

        def __init__(self, draw: bool):
            self.draw = draw
            self.domain = JointDomain([control("x", -1, 1), measurement("z", -1, 1)])
            self.observable_names = ("y",)
            self.virtual_objective = ScanObjective(self.domain, lambda z, y: y[..., 0].mean(-1), points_per_dim=3)

        def measure(self, points, context):
            extra = (
                torch.rand(points.shape[0], 1, generator=context.generator, dtype=torch.float64)
                if self.draw
                else torch.zeros(points.shape[0], 1, dtype=torch.float64)
            )
            return Measurements(points[:, :1] + extra)

    _, rows, meta = _initial_design_run(Quiet(True), tmp_path / "a", seed=11, n=3)
    assert meta["seeds"] == {"optimiser": 11, "measurement": 11, "measurement_from": "the optimiser's seed"}
    assert [r["measurement_seed"] for r in rows] == [step_seed(11, k, 17) for k in range(3)]
    _, rows, _ = _initial_design_run(Quiet(False), tmp_path / "b", seed=11, n=3)
    assert [r["measurement_seed"] for r in rows] == [None, None, None]  # never drew: nothing to replay


def test_a_context_is_seeded_lazily_and_replays_its_draws():
    a, b = MeasurementContext(2, 99), MeasurementContext.for_measurement(99, 2)
    assert not a.drawn and b.seed == measurement_noise_seed(99, 2)
    x = torch.randn(3, generator=a.generator)
    assert a.drawn and a.generator is a.generator
    assert torch.equal(x, torch.randn(3, generator=MeasurementContext(None, 99).generator))
    assert MeasurementContext(0, 5).numpy.normal() == MeasurementContext(1, 5).numpy.normal()
    with pytest.raises(TypeError, match="seed='x': expected an integer"):
        MeasurementContext(0, "x")
    with pytest.raises(ValueError, match="step=-1: expected a measurement index"):
        MeasurementContext(-1, 0)


def test_the_resume_warning_says_what_a_problem_that_does_not_use_the_context_means():
    from multipoint.cli.main import _replay_warning

    class Old:
        name = "old-style"

        def measure(self, points):  # written before the context existed
            return points

    class New:
        name = "new-style"

        def measure(self, points, context):
            return points

    assert "measure() takes no measurement context" in _replay_warning(Old(), None)
    assert "none of the 2 recorded measurements drew randomness" in _replay_warning(New(), [None, None])
    assert _replay_warning(New(), [5, None]) is None and _replay_warning(New(), None) is None


# -- an outside plugin, written from the plugin guide, killed mid-run and resumed --------------------------

CONFIG = {
    "bax": {
        "seed": 2,
        "n_initial": 4,
        "n_samples": 8,
        "n_features": 128,
        "model": {"fit_maxiter": 30},
        "acquisition": {"n_candidates": 64, "n_starts": 2, "steps": 2},
    }
}
N, KILL_AFTER = 14, 7


def _guide_module() -> str:
    (module,) = [
        body for tag, body in FENCE.findall(DOCS.read_text()) if tag == "python" and "def make_problem" in body
    ]
    return module


def _old_style(module: str) -> str:
    """The guide's module as the guide used to show it: a generator seeded in __init__, measure(points)."""
    edits = [
        (
            "        self.noise_std_mm = noise_std\n",
            "        self.noise_std_mm = noise_std\n        self.generator = torch.Generator().manual_seed(seed)\n",
        ),
        ("    def measure(self, points, context):", "    def measure(self, points):"),
        ("generator=context.generator", "generator=self.generator"),
    ]
    for old, new in edits:
        assert module.count(old) == 1, old
        module = module.replace(old, new)
    return module


def _cli(path: Path, *args) -> subprocess.Popen:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(path)}
    return subprocess.Popen(
        [sys.executable, "-m", "multipoint.cli.main", *args],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _essential(run_dir: Path) -> list[dict]:
    return [{k: r.get(k) for k in KEYS} for r in read_jsonl(run_dir / "measurements.jsonl")]


def _full_killed_resumed(path: Path, problem: str, work: Path, cfg: Path) -> tuple[list, list, list, str]:
    full, killed = work / f"{problem}-full", work / f"{problem}-killed"
    p = _cli(path, "run", problem, "-n", str(N), "--out", str(full), "--config", str(cfg), "--quiet")
    assert p.wait(timeout=600) == 0, p.stderr.read()
    p = _cli(path, "run", problem, "-n", str(N), "--out", str(killed), "--config", str(cfg), "--quiet")
    log, deadline = killed / "measurements.jsonl", time.monotonic() + 600
    while time.monotonic() < deadline and (not log.exists() or len(log.read_text().splitlines()) < KILL_AFTER):
        time.sleep(0.02)
    os.kill(p.pid, signal.SIGKILL)  # a real kill: no clean-up runs
    p.wait(timeout=60)
    before = _essential(killed)
    assert KILL_AFTER <= len(before) < N, len(before)
    r = _cli(path, "resume", str(killed), "--quiet")
    _, err = r.communicate(timeout=600)
    assert r.returncode == 0, err
    return before, _essential(killed), _essential(full), err


def _noise(rows: list[dict], exact) -> list[float]:
    """What each recorded measurement drew as noise: its value minus the noise-free spot at its point."""
    pts = torch.tensor([[r["point"]["I"], r["point"]["s"]] for r in rows], dtype=torch.float64)
    return [r["values"]["spot"] - float(e) for r, e in zip(rows, exact(pts)[:, 0])]


@pytest.mark.slow
def test_a_plugin_written_as_the_guide_shows_resumes_exactly_and_an_old_style_one_is_warned(
    distribution, tmp_path, monkeypatch
):
    module = _guide_module()
    path = distribution("multipoint-focus", "multipoint_focus", module, {"focus-spot": "multipoint_focus:make_problem"})
    distribution(
        "multipoint-focus-old",
        "multipoint_focus_old",
        _old_style(module),
        {"focus-spot-old": "multipoint_focus_old:make_problem"},
    )
    monkeypatch.syspath_prepend(str(path))
    from multipoint_focus import FocusSpot

    exact = FocusSpot().exact
    cfg = tmp_path / "config.json"
    cfg.write_text(json.dumps(CONFIG))

    before, after, full, err = _full_killed_resumed(path, "focus-spot", tmp_path, cfg)
    assert after[: len(before)] == before  # nothing measured was lost or rewritten
    assert "warning" not in err and [r["step"] for r in after] == list(range(N))
    # every measurement, before and after the kill, drew the noise of its own step's context: the one the
    # uninterrupted run drew there (the oracle: the guide's 0.01 * randn from a generator seeded with that seed)
    assert (
        [r["measurement_seed"] for r in after]
        == [r["measurement_seed"] for r in full]
        == [measurement_noise_seed(0, k) for k in range(N)]
    )
    drawn = [
        0.01
        * float(
            torch.randn(
                1, 1, generator=torch.Generator().manual_seed(measurement_noise_seed(0, k)), dtype=torch.float64
            )
        )
        for k in range(N)
    ]
    assert _noise(after, exact) == pytest.approx(drawn, rel=0, abs=1e-12)
    assert _noise(full, exact) == pytest.approx(drawn, rel=0, abs=1e-12)
    assert after == full  # so the resumed run measured exactly what the uninterrupted one did

    before, after, full, err = _full_killed_resumed(path, "focus-spot-old", tmp_path, cfg)
    assert after[: len(before)] == before and len(after) == N
    assert "warning: problem 'focus-spot': measure() takes no measurement context" in err, err
    k = len(before)  # what the warning says: from the kill on, the noise is other noise than the run's
    assert _noise(after, exact)[k] != pytest.approx(_noise(full, exact)[k], rel=0, abs=1e-6)
