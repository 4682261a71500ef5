"""The interval of a measured objective (ObjectiveQuery.interval): the bootstrap of a fixed scan, and the
emittance fit's; each against an oracle (a closed form, and the coverage of a known truth)."""

from __future__ import annotations

import math

import pytest
import torch

from multipoint import Capabilities, JointDomain, Measurements, MultipointProblem, ScanObjective, control, measurement
from multipoint.contract.query_interval import scan_bootstrap_interval
from multipoint.contract.registry import make_problem

SIGMA = 0.05
M = 16


class MeanOfScan(MultipointProblem):
    """The mean reading over a fixed 16-point scan of ``f(x, z) = x + z``, with Gaussian noise ``SIGMA``.

    Its objective's error is known in closed form: ``SIGMA / sqrt(M)``, so the 95% interval is
    ``value +- 1.96 SIGMA / 4``.
    """

    def __init__(self, seed: int = 0):
        self.name = "mean-of-scan"
        self.domain = JointDomain([control("x", -1.0, 1.0), measurement("z", 0.0, 1.0)])
        self.observable_names = ("reading",)
        self.virtual_objective = ScanObjective(self.domain, lambda z, y: y[..., 0].mean(-1), points_per_dim=M)
        self.capabilities = Capabilities(noise_std=[SIGMA], true_objective=True)
        self.gen = torch.Generator().manual_seed(seed)

    def measure(self, points, context=None):
        X = torch.as_tensor(points, dtype=torch.float64)
        y = X[:, :1] + X[:, 1:] + SIGMA * torch.randn(X.shape[0], 1, generator=self.gen, dtype=torch.float64)
        return Measurements(y)

    def true_objective(self, controls):
        return torch.as_tensor(controls, dtype=torch.float64).reshape(-1) + 0.5


def test_a_linear_reducers_bootstrap_interval_is_the_closed_form():
    problem = MeanOfScan()
    q = problem.query_objective(torch.tensor([0.3]))
    assert q.n_measurements == M and q.interval is not None
    half = 1.959964 * SIGMA / math.sqrt(M)
    lo, hi = q.interval
    # centred on the value (the reducer is linear: no bias to correct), half width within the bootstrap's
    # Monte Carlo error at 400 replicas (the quantiles of a normal: ~5%)
    assert (lo + hi) / 2 == pytest.approx(q.value, abs=0.1 * half)
    assert (hi - lo) / 2 == pytest.approx(half, rel=0.12)


def test_no_interval_without_a_declared_noise():
    problem = MeanOfScan()
    problem.capabilities = Capabilities()
    assert problem.query_objective(torch.tensor([0.3])).interval is None
    q = MeanOfScan().query_objective(torch.tensor([0.3]))
    assert scan_bootstrap_interval(problem, q.points, q.values, q.value) is None
    assert scan_bootstrap_interval(MeanOfScan(), q.points, q.values, float("nan")) is None


@pytest.mark.parametrize(
    "name, noise, controls, least",
    [
        # a half width fitted with weights from the noisy readings: biased, which the basic interval corrects
        # (measured 0.97-0.99; the plain percentile interval 0.28-0.44)
        ("toy-resonance", 0.02, [-0.3, 0.4], 0.92),
        # the largest reading over a sweep: the basic interval undercovers somewhat (measured 0.85-0.92)
        ("toy-peak", 0.05, [0.25, -0.2], 0.78),
    ],
)
def test_a_nonlinear_scan_objective_is_covered_near_its_nominal_rate(name, noise, controls, least):
    # 200 queries with fresh noise at one setting near the optimum, the truth in closed form; the bounds leave
    # the binomial 2-sigma band at n=200 (+-0.03) around what was measured
    problem = make_problem(name, noise_std=noise, seed=7)
    controls = torch.tensor(controls, dtype=torch.float64)
    truth = float(problem.true_objective(controls[None])[0])
    hits = 0
    for _ in range(200):
        q = problem.query_objective(controls)
        hits += q.interval[0] <= truth <= q.interval[1]
    assert least <= hits / 200 <= 1.0


def test_the_emittance_queries_interval_covers_the_true_emittance():
    # the machine-side adaptive scan and its fit at 10% noise, at controls near the optimum: the fit's
    # value +- 2 errors holds the simulator's exact emittance in about 95% of scans
    problem = make_problem("emittance-lcls-sim", relative_noise=0.1, seed=3)
    gen = torch.Generator().manual_seed(0)
    lo_b, hi_b = problem.domain.control_bounds
    hits, n = 0, 60
    for _ in range(n):
        u = 2 * torch.rand(problem.domain.dc, generator=gen, dtype=torch.float64) - 1
        c = (problem.optimum.controls + 0.1 * (hi_b - lo_b) * u).clamp(lo_b, hi_b)
        q = problem.query_objective(c)
        assert q.interval is not None, q.reason
        hits += q.interval[0] <= float(problem.true_objective(c[None])[0]) <= q.interval[1]
    assert 0.85 <= hits / n <= 1.0  # measured 0.96-0.97 over 300 scans at 5-30% noise
