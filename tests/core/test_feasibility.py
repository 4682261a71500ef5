"""The feasibility model: a Laplace GP classifier of where measurements fail, and how the optimiser uses it."""

from dataclasses import replace

import pytest
import torch
from multipoint_toys.cutoff import REASON, ToyCutoff
from multipoint_toys.parabola import ToyParabola, parabola_invariant
from small_bax import small_config

from multipoint import Capabilities
from multipoint.contract.registry import make_problem
from multipoint.model.feasibility import FeasibilityConfig, FeasibilityModel, LaplaceGPClassifier
from multipoint.optimiser.bax import BAXConfig, MultipointBAX, _weighted_by_success


def half_space_labels(U):
    """1 below the plane z = 0.8 - 0.4 x1 of the unit cube (the toy-cutoff boundary's shape)."""
    return (U[:, 2] <= 0.8 - 0.4 * U[:, 0]).double()


def test_laplace_mode_is_the_fixed_point_and_the_classifier_separates_a_half_space(one_thread):
    g = torch.Generator().manual_seed(0)
    U = torch.rand(80, 3, generator=g, dtype=torch.float64)
    y = half_space_labels(U)
    c = LaplaceGPClassifier()
    fit = c.fit(U, y)
    assert fit.newton_converged and fit.n == 80 and fit.n_failed == int((y == 0).sum())
    # at the Laplace mode the latent values are K times the likelihood's gradient (R&W eq. 3.17)
    from multipoint.model.feasibility import _kernel

    K = _kernel(U, U, c.lengthscale, c.outputscale, c.trend) + 1e-8 * c.outputscale * torch.eye(80, dtype=U.dtype)
    mean, _ = c.latent(U)
    torch.testing.assert_close(mean - c.prior_mean, K @ c.grad, rtol=1e-5, atol=1e-5)
    # held out: the half space is learned (an oracle: the plane itself)
    Ut = torch.rand(2000, 3, generator=g, dtype=torch.float64)
    p = c.probability(Ut)
    accuracy = float(((p > 0.5).double() == half_space_labels(Ut)).double().mean())
    assert accuracy > 0.9, accuracy
    deep_in, deep_out = Ut[:, 2] < 0.3, Ut[:, 2] > 0.95
    assert float(p[deep_in].median()) > 0.9 and float(p[deep_out].median()) < 0.1


def test_the_fit_depends_on_the_data_alone(one_thread):
    g = torch.Generator().manual_seed(1)
    U = torch.rand(30, 3, generator=g, dtype=torch.float64)
    y = half_space_labels(U)
    a, b = LaplaceGPClassifier(), LaplaceGPClassifier()
    a.fit(U, y), b.fit(U, y)
    Ut = torch.rand(50, 3, generator=g, dtype=torch.float64)
    assert torch.equal(a.probability(Ut), b.probability(Ut))


def test_no_failure_no_constraint_is_exactly_neutral():
    problem = make_problem("toy-parabola")
    feas = FeasibilityModel(problem.domain)
    X = problem.domain.sobol(20, seed=0)
    assert feas.fit(X, problem.measure(X).values) is None and not feas.active
    assert torch.equal(feas.probability(X), torch.ones(20, dtype=torch.float64))
    assert torch.equal(feas.scan_success(X[:, :2]), torch.ones(20, dtype=torch.float64))
    assert feas.describe_fit() is None


def test_a_run_without_failures_is_bit_identical_with_the_feasibility_model_on_or_off(one_thread):
    runs = []
    for enabled in (True, False):
        problem = make_problem("toy-parabola", seed=2)
        bax = MultipointBAX.for_problem(problem, small_config(2, feasibility={"enabled": enabled}))
        runs.append(bax.run(problem, 14))
    assert torch.equal(runs[0].X, runs[1].X)
    assert torch.equal(runs[0].estimate.controls, runs[1].estimate.controls)
    for (_, a), (_, b) in zip(runs[0].estimates, runs[1].estimates):
        torch.testing.assert_close(a.samples, b.samples, rtol=0, atol=0, equal_nan=True)


def test_information_gain_is_weighed_by_the_probability_of_success(one_thread):
    problem = make_problem("toy-cutoff")
    feas = FeasibilityModel(problem.domain)
    X = problem.domain.sobol(40, seed=3)
    feas.fit(X, problem.measure(X).values)
    assert feas.active and feas.last_fit.n_failed > 0
    Q = problem.domain.sobol(64, seed=4)
    p = feas.probability(Q)

    def acq(Z):
        return Z[:, 2] + 5.0  # any positive acquisition

    weighted = _weighted_by_success(acq, feas, threshold=0.7)(Q)
    expected = acq(Q) * p * torch.where(p >= 0.7, 1.0, 1e-3)
    torch.testing.assert_close(weighted, expected, rtol=0, atol=0)


def test_capabilities_feasible_is_validated():
    with pytest.raises(TypeError, match="Capabilities.feasible: 3"):
        Capabilities(feasible=3)


def test_a_known_constraint_is_never_violated(one_thread):
    problem = make_problem("toy-cutoff", seed=0, known_constraint=True)
    assert problem.capabilities.feasible is not None
    bax = MultipointBAX.for_problem(problem, small_config(0))
    assert bax.feasibility.active  # from the first step, before any failure
    res = bax.run(problem, 16)
    assert bool(problem.feasible(res.X).all()), res.X[~problem.feasible(res.X)]
    assert all(r is None for r in res.reasons)


class ShelvedParabola(ToyParabola):
    """toy-parabola with one control whose scans fail above z = -1 (two thirds of the range) for x1 > 0.1: the
    unconstrained optimum (x1 = 0.35) cannot be scanned; the objective increases with |x1 - 0.35|, so the best
    control whose scan is measurable is 0.1."""

    LIMIT = 0.1

    def __init__(self, known: bool):
        super().__init__(n_controls=1, noise_std=0.01, seed=0, scan_points=9)
        if known:
            self.capabilities = replace(self.capabilities, feasible=self.feasible)

    def feasible(self, X):
        return (X[:, 0] <= self.LIMIT) | (X[:, 1] <= -1.0)

    def measure(self, points, context=None):
        res = super().measure(points, context)
        ok = self.feasible(points)
        res.values[~ok] = float("nan")
        return res


@pytest.mark.parametrize("known", [True, False])
def test_the_estimate_recommends_the_best_measurable_controls(known, one_thread):
    """Oracle: the constrained minimiser x1 = 0.1 (the objective sqrt(a c) grows away from 0.35). Without the
    feasibility model the estimate trusts the model's extrapolation of the scans past the limit."""
    estimates = {}
    for enabled in (True, False):
        problem = ShelvedParabola(known)
        bax = MultipointBAX.for_problem(
            problem, BAXConfig(seed=0, n_samples=16, n_features=512, feasibility={"enabled": enabled})
        )
        X = problem.domain.sobol(96, seed=5)
        bax.observe(X, problem.measure(X, problem.own_context).values)
        estimates[enabled] = float(bax.estimate().argmin[0])
    # a learned boundary is as sharp as the classifier's lengthscale (about 0.3 of the range here) allows
    assert abs(estimates[True] - ShelvedParabola.LIMIT) < (0.05 if known else 0.12), estimates
    assert estimates[False] > ShelvedParabola.LIMIT + 0.15, estimates  # the decision matters here


def test_toy_cutoff_fails_above_the_cutoff_and_its_objective_survives_a_partial_scan():
    problem = ToyCutoff(noise_std=0.0)
    assert problem.failing_share() == pytest.approx(0.2, abs=1e-4)  # closed form: mean of (1.2 + 1.2 x1) / 6
    X = problem.domain.sobol(256, seed=0)
    res = problem.measure(X, problem.own_context)
    above = X[:, 2] > 1.8 - 1.2 * X[:, 0]
    assert torch.equal(torch.isnan(res.values[:, 0]), above)
    assert all((r == REASON) == bool(a) for r, a in zip(res.reasons, above))
    assert 0.12 < float(above.double().mean()) < 0.28
    # the reducer fits the finite rows only: the true objective from a scan cut by the cutoff (noise-free)
    controls = torch.tensor([[0.35, -0.25], [0.8, 0.3], [-0.5, 0.6]], dtype=torch.float64)
    for c in controls:
        q = problem.query_objective(c)
        assert q.value == pytest.approx(float(problem.true_objective(c[None])[0]), rel=1e-9)
    # on a whole scan it is toy-parabola's reducer
    z = torch.linspace(-3, 3, 13, dtype=torch.float64)[:, None]
    pts = problem.domain.join(controls[:1].expand(13, 2), z)
    size = problem.exact_size(pts)
    from multipoint_toys.cutoff import finite_rows_invariant

    torch.testing.assert_close(finite_rows_invariant(z, size), parabola_invariant(z, size))


def test_feasibility_config_refuses_unknown_keys():
    with pytest.raises(ValueError, match="min_scan_succes"):
        FeasibilityConfig(min_scan_succes=0.3)
