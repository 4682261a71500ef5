"""``bench/paper.py --problems emittance-lcls-nn-files``: runs on the user's LUME files, or says in one line what
is missing; its ground truth comes from the cached procedure (a closed-form network: the value is known)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "bench"))
sys.path.insert(0, str(ROOT / "tests" / "simulator"))
import paper  # noqa: E402


def test_missing_files_are_one_line_before_any_worker(monkeypatch, capsys):
    monkeypatch.delenv("MULTIPOINT_LCLS_NN_DIR", raising=False)
    with pytest.raises(SystemExit) as stop:
        paper.main(["--problems", "emittance-lcls-nn-files", "--seeds", "1", "--noise", "0.1", "--out", "/nonexistent"])
    message = str(stop.value)
    assert "\n" not in message and "emittance-lcls-nn-files" in message and "MULTIPOINT_LCLS_NN_DIR" in message


def test_the_problem_is_built_with_its_cached_ground_truth(tmp_path, monkeypatch):
    pytest.importorskip("lume_torch")
    import lume_files as lf
    from multipoint_emittance.beamline import load_beamline
    from multipoint_emittance.simulator import nn_truth

    beam = lf.ParabolicBeam(load_beamline("lcls-otr2").optics())
    lf.write_published_format(tmp_path / "m", network=beam)
    monkeypatch.setenv("MULTIPOINT_LCLS_NN_DIR", str(tmp_path / "m"))
    monkeypatch.setenv(nn_truth.CACHE_ENV, str(tmp_path / "cache"))
    monkeypatch.setattr(nn_truth, "ADAPTIVE_GRID", 3)
    spec = paper.RunSpec("bax", "emittance-lcls-nn-files", 0.1, 0, 10)
    with pytest.raises(ValueError, match="trust_pickles"):  # the closed-form network is not a safe class
        paper.check_problems([spec])
    monkeypatch.setattr(paper, "make_benchmark_problem", _trusting)
    paper.check_problems([spec])  # computes and caches the truth
    problem = _trusting(spec)  # reads it
    assert problem.optimum.value == pytest.approx(beam.true_emittance(0.4725), rel=1e-6)


def _trusting(spec):
    """The benchmark's problem with the closed-form network's class trusted (it is this test suite's own)."""
    from multipoint.contract.registry import make_problem

    return make_problem(spec.problem, relative_noise=spec.noise, seed=spec.seed, ground_truth=True, trust_pickles=True)
