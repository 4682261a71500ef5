"""Nelder-Mead on the full multipoint objective of the toy problems (oracle: their known optimum)."""

import pytest
import torch
from multipoint_toys.parabola import ToyParabola
from multipoint_toys.resonance import ToyResonance

from multipoint.baselines import NelderMeadConfig, run_nelder_mead
from multipoint.contract.problem import ObjectiveQuery


class FailingParabola(ToyParabola):
    """toy-parabola whose scan fails (NaN objective) where x1 > 0.5: a region the optimiser must avoid."""

    def query_objective(self, controls):
        q = super().query_objective(controls)
        if float(controls[0]) > 0.5:
            return ObjectiveQuery(float("nan"), q.n_measurements, q.points, q.values, "scan failed")
        return q


@pytest.mark.parametrize(
    "make", [lambda: ToyParabola(noise_std=0.02, seed=3), lambda: ToyResonance(noise_std=0.02, seed=3)]
)
def test_improves_over_its_start_towards_the_optimum(make, one_thread):
    problem = make()
    curve = run_nelder_mead(problem, 1200, NelderMeadConfig(seed=5))
    opt = problem.optimum
    start = problem.true_objective(curve.queries[0].controls[None])[0]
    assert curve.best_true[-1] < start
    # within 10% of the true minimum, and never below it (it is the minimum)
    assert 1.0 - 1e-9 <= curve.best_true[-1] / opt.value < 1.10
    assert (curve.best_controls[-1] - opt.controls).norm() < (curve.queries[0].controls - opt.controls).norm()
    # cost accounting: cumulative measurements, the budget spent (the last query may overshoot it)
    per_query = torch.tensor([q.n_measurements for q in curve.queries])
    assert torch.equal(curve.measurements.long(), per_query.cumsum(0))
    assert 1200 <= curve.n_measurements < 1200 + per_query.max()
    assert (curve.best_measured.diff() <= 0).all()
    lo, hi = problem.domain.control_bounds
    C = torch.stack([q.controls for q in curve.queries])
    assert ((C >= lo) & (C <= hi)).all()


def test_seeded_replay_and_different_seeds(one_thread):
    a = run_nelder_mead(ToyParabola(seed=1), 300, NelderMeadConfig(seed=2))
    b = run_nelder_mead(ToyParabola(seed=1), 300, NelderMeadConfig(seed=2))
    c = run_nelder_mead(ToyParabola(seed=1), 300, NelderMeadConfig(seed=3))
    assert torch.equal(a.best_controls, b.best_controls) and torch.equal(a.best_true, b.best_true)
    assert not torch.equal(a.queries[0].controls, c.queries[0].controls)


def test_failed_scans_get_a_large_value_and_are_never_best(one_thread):
    problem = FailingParabola(noise_std=0.02, seed=0)
    # seed 4 starts in the failing region (x1 = 0.89); one vertex of the initial simplex is outside it
    curve = run_nelder_mead(problem, 800, NelderMeadConfig(seed=4, initial_step=0.3))
    assert not curve.queries[0].accepted
    failed = [q for q in curve.queries if not q.accepted]
    good = [q for q in curve.queries if q.accepted]
    assert good and all(float(q.controls[0]) <= 0.5 for q in good)
    assert all(float(q.controls[0]) > 0.5 for q in failed)
    assert float(curve.best_controls[-1][0]) <= 0.5
    # the optimum (x1 = 0.35) is outside the failing region: it is still found
    assert curve.best_true[-1] / problem.optimum.value < 1.10
