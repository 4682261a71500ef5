"""``toy-peak-cutoff``: its closed-form objective against the procedure on the instrument, and its cutoff."""

import torch
from multipoint_toys.peak_cutoff import REASON

from multipoint.contract.registry import make_problem


def test_the_closed_form_is_the_largest_measured_reading_and_the_optimum_is_toy_peaks():
    problem = make_problem("toy-peak-cutoff", noise_std=0.0)
    peak = make_problem("toy-peak", noise_std=0.0)
    g = torch.Generator().manual_seed(0)
    controls = problem.domain.random(64, generator=g)[:, :2]
    closed = problem.true_objective(controls)
    for c, value in zip(controls, closed.tolist()):
        q = problem.query_objective(c)  # the sweep on the instrument: failed settings dropped
        assert q.reason is None and abs(q.value - value) < 1e-12
        failed = sum(v != v for v in q.values[:, 0].tolist())
        assert failed == int((problem.sweep > problem.cutoff(c)).sum())
    torch.testing.assert_close(closed, peak.true_objective(controls), rtol=0, atol=0)
    assert float(problem.true_objective(problem.x_star[None])[0]) == problem.optimum.value == 1.2


def test_the_optimums_own_sweep_is_partly_unmeasurable_and_a_fifth_of_the_domain_fails():
    problem = make_problem("toy-peak-cutoff")
    cut = float(problem.cutoff(problem.x_star))
    assert abs((3.0 - cut) / 6.0 - 0.18) < 1e-12  # the upper 18% of the sweep's range
    assert int((problem.sweep > cut).sum()) == 5  # 5 of its 25 settings (z >= 2)
    assert abs(problem.failing_share() - 0.2) < 0.005
    # by Monte Carlo, an independent estimate of the failing share, and the reason of each failure
    g = torch.Generator().manual_seed(1)
    X = problem.domain.random(4000, generator=g)
    res = problem.measure(X)
    bad = torch.isnan(res.values[:, 0])
    assert abs(float(bad.double().mean()) - problem.failing_share()) < 0.02
    assert all((r == REASON) == bool(b) for r, b in zip([r or "" for r in res.reasons], bad))
