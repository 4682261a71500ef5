"""The estimate's reported spread (``Estimate.objective_mean``, ``objective_std``) against closed-form oracles.

A linear virtual objective (the mean of the observable over the scan) has, at fixed controls, a Gaussian
posterior with mean ``w^T mu`` and variance ``w^T Sigma w`` from the GP's posterior over the scan points: the
reported mean and std must match it, and on a problem the GP can represent, mean +- 2 std must cover the truth
about as often as a 2-sigma Gaussian interval does. (Where the model cannot represent the observable, it does
not: ``bench/estimate_calibration.py``, docs/concepts.md.)
"""

import math

import pytest
import torch

from multipoint import Capabilities, JointDomain, Measurements, MultipointProblem, ScanObjective, control, measurement
from multipoint.optimiser.bax import BAXConfig, MultipointBAX

SCAN = 9


def scan_mean(z, y):
    """A linear reducer: the observable's mean over the scan."""
    return y[..., 0].mean(-1)


class Smooth(MultipointProblem):
    """f(c, z) = a sin(3 c + b) + 0.5 z^2 + c z with Gaussian noise of a known std."""

    name = "smooth"

    def __init__(self, a: float, b: float, noise: float = 0.05):
        self.domain = JointDomain([control("c", 0.0, 1.0), measurement("z", 0.0, 1.0)])
        self.observable_names = ("y",)
        self.a, self.b, self.noise = a, b, noise
        self.capabilities = Capabilities(noise_std=[noise], true_objective=True)
        self.virtual_objective = ScanObjective(self.domain, scan_mean, points_per_dim=SCAN)

    def exact(self, points):
        c, z = points[..., 0], points[..., 1]
        return self.a * torch.sin(3 * c + self.b) + 0.5 * z * z + c * z

    def measure(self, points, context):
        y = self.exact(points) + self.noise * torch.randn(
            points.shape[0], generator=context.generator, dtype=torch.float64
        )
        return Measurements(y.unsqueeze(-1))

    def true_objective(self, controls):
        z = torch.linspace(0, 1, SCAN, dtype=torch.float64)
        c = controls.reshape(-1, 1)
        return (self.a * torch.sin(3 * c + self.b) + 0.5 * z * z + c * z).mean(-1)


def fitted(problem, n, seed, config=None):
    bax = MultipointBAX.for_problem(
        problem, config or BAXConfig(n_initial=5, n_samples=64, seed=seed, model={"noise": "fixed"})
    )
    X = problem.domain.random(n, generator=torch.Generator().manual_seed(seed))
    context = problem.own_context  # seeded by the problem's own stream
    bax.observe(X, problem.measure(X, context).values)
    return bax


def closed_form(bax, controls):
    """The objective's posterior mean and std at ``controls (1,)`` from the GP's posterior covariance."""
    s = bax.model.states[0]
    z = torch.linspace(0, 1, SCAN, dtype=torch.float64)
    A = bax.domain.to_unit(torch.stack([controls.expand(SCAN), z], -1))
    mu = s.mean + s.k(A, s.U) @ s.alpha
    V = torch.linalg.solve_triangular(s.chol, s.k(s.U, A), upper=False)
    cov = s.k(A, A) - V.T @ V
    w = torch.full((SCAN,), 1.0 / SCAN, dtype=torch.float64)
    return float(s.y_mean + s.y_std * (w @ mu)), float(s.y_std * (w @ cov @ w).clamp_min(0).sqrt())


def test_the_reported_spread_is_the_closed_form_posterior_of_a_linear_objective():
    torch.manual_seed(0)
    problem = Smooth(1.0, 0.3)
    bax = fitted(problem, 40, seed=1, config=BAXConfig(n_initial=5, n_samples=512, seed=1, model={"noise": "fixed"}))
    est = bax.estimate()
    mean, std = closed_form(bax, est.controls)
    # K = 512 samples: the sample mean within ~4 standard errors, the sample std within ~15%
    assert est.objective_mean == pytest.approx(mean, abs=4 * std / math.sqrt(512))
    assert est.objective_std == pytest.approx(std, rel=0.15)
    # a linear objective on the posterior mean function is the posterior mean of the objective
    assert est.objective_at_mean == pytest.approx(mean, abs=1e-6)


@pytest.mark.slow
def test_mean_plus_minus_two_std_covers_the_truth_in_a_seeded_monte_carlo():
    gen = torch.Generator().manual_seed(7)
    hits = []
    for rep in range(40):
        a, b = 0.5 + torch.rand((), generator=gen).item(), 6 * torch.rand((), generator=gen).item()
        problem = Smooth(a, b)
        bax = fitted(
            problem,
            25,
            seed=100 + rep,
            config=BAXConfig(n_initial=5, n_samples=32, seed=100 + rep, model={"noise": "fixed"}),
        )
        est = bax.estimate()
        true = float(problem.true_objective(est.controls)[0])
        hits.append(abs(true - est.objective_mean) <= 2 * est.objective_std)
    # nominal 0.954 for a Gaussian 2-sigma interval; 40 draws: at least 34 (binomial p = 0.95: P(< 34) ~ 1%)
    assert sum(hits) >= 34, sum(hits)
