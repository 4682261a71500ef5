"""GP-UCB BO on the full multipoint objective of the toy problems (oracle: their known optimum)."""

import torch
from multipoint_toys.parabola import ToyParabola
from multipoint_toys.resonance import ToyResonance

from multipoint.baselines import BOConfig, run_bo
from multipoint.contract.problem import ObjectiveQuery


class FailingResonance(ToyResonance):
    """toy-resonance whose sweep fails (NaN objective) where x2 < -0.3, far from its optimum (x2 = 0.4)."""

    def query_objective(self, controls):
        q = super().query_objective(controls)
        if float(controls[1]) < -0.3:
            return ObjectiveQuery(float("nan"), q.n_measurements, q.points, q.values, "sweep failed")
        return q


def test_improves_over_its_random_start_towards_the_optimum(one_thread):
    problem = ToyParabola(noise_std=0.02, seed=3)
    curve = run_bo(problem, 13 * 14, BOConfig(seed=4))
    opt = problem.optimum
    initial = problem.true_objective(torch.stack([q.controls for q in curve.queries[:3]]))
    # better than the best of the 3 random initial scans, and close to the true minimum (never below it)
    assert curve.best_true[-1] < initial.min()
    assert 1.0 - 1e-9 <= curve.best_true[-1] / opt.value < 1.15
    assert (curve.best_measured.diff() <= 0).all()
    assert torch.equal(curve.measurements.long(), torch.arange(1, len(curve.queries) + 1) * 13)


def test_failed_queries_are_skipped_and_not_repeated(one_thread):
    problem = FailingResonance(noise_std=0.02, seed=1)
    curve = run_bo(problem, 33 * 12, BOConfig(seed=0))
    failed = [q for q in curve.queries if not q.accepted]
    good = [q for q in curve.queries if q.accepted]
    assert all(float(q.controls[1]) < -0.3 for q in failed)
    assert all(float(q.controls[1]) >= -0.3 for q in good)
    # the cost of a failed query counts; the best is an accepted one, and it improved on the first
    assert curve.n_measurements == 33 * len(curve.queries)
    assert float(curve.best_controls[-1][1]) >= -0.3
    first = problem.true_objective(good[0].controls[None])[0]
    assert curve.best_true[-1] < first
    # no failed point is proposed twice
    F = torch.stack([q.controls for q in failed]) if failed else torch.empty(0, 2)
    assert len(torch.unique(F, dim=0)) == len(failed)
