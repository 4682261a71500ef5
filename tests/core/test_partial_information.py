"""Partial information: scans that cannot be measured everywhere, and posterior samples that cannot be reduced.

The virtual objective sees what the measurement would see (settings predicted unmeasurable are NaN on every
sample, and a reducer leaves them out as on the instrument); a sample the procedure fails on is counted with
its reason; an estimate exists wherever some of the box yields one.
"""

import numpy as np
import pytest
import torch
from multipoint_toys.cutoff import ToyCutoff
from small_bax import small_config as shared_small_config

from multipoint import JointDomain, MinimiserConfig, ScanObjective, control, measurement
from multipoint.contract.virtual import MeasurableFunctions
from multipoint.model.feasibility import FeasibilityModel
from multipoint.optimiser.bax import MultipointBAX
from multipoint.optimiser.steps import Estimate, StepInfo, StepReport
from multipoint.views.progress import ProgressPrinter


@pytest.fixture
def domain():
    return JointDomain([control("x", -1.0, 1.0), measurement("z", -2.0, 2.0)])


class Parabolas:
    """S exact functions ``y = (z - x)^2 + 1 + s`` over (x, z), member s adds s; with ``scan_grid``."""

    def __init__(self, domain, S=3):
        self.domain, self.n_samples = domain, S

    def __call__(self, X):
        x, z = X[..., 0], X[..., 1]
        s = torch.arange(self.n_samples, dtype=X.dtype).reshape(-1, 1)
        return ((z - x) ** 2 + 1.0 + s).unsqueeze(-1).expand(self.n_samples, -1, -1)

    def scan_grid(self, controls, settings):
        S1, C, _ = controls.shape
        M = settings.shape[0]
        pts = self.domain.join(controls.unsqueeze(2).expand(S1, C, M, 1), settings.expand(S1, C, M, 1))
        return self(pts.reshape(S1, C * M, 2)).reshape(self.n_samples, C, M, 1)


def below_cut(X):
    """Measurable where z <= 0.5 + 0.5 x (a boundary that moves with the control)."""
    return X[..., 1] <= 0.5 + 0.5 * X[..., 0]


def test_measurable_functions_are_nan_exactly_where_the_mask_says(domain):
    f = Parabolas(domain)
    view = MeasurableFunctions(f, below_cut, domain)
    g = torch.Generator().manual_seed(0)
    X = domain.random(40, generator=g).unsqueeze(0)
    raw, seen = f(X), view(X)
    ok = below_cut(X)[0]
    assert ok.any() and (~ok).any()
    assert torch.equal(seen[:, ok], raw[:, ok]) and torch.isnan(seen[:, ~ok]).all()
    controls = torch.linspace(-1, 1, 5, dtype=torch.float64).reshape(1, 5, 1)
    settings = torch.linspace(-2, 2, 9, dtype=torch.float64).unsqueeze(-1)
    grid = view.scan_grid(controls, settings)  # (S, C, M, 1)
    cut = settings[:, 0].reshape(1, 9) <= 0.5 + 0.5 * controls[0]  # (C, M), by hand
    assert torch.equal(torch.isnan(grid[..., 0]), (~cut).expand(3, 5, 9))
    torch.testing.assert_close(grid[:, cut], f.scan_grid(controls, settings)[:, cut])


def weighted_vertex_value(z, y, weights):
    """The minimum of a parabola fitted by weighted least squares to (z, y): ``(..., M, 1)`` -> ``(...)``."""
    z, y = z[..., 0], y[..., 0]
    V = torch.stack([z * z, z, torch.ones_like(z)], -1)
    G = (V * weights.unsqueeze(-1)).mT @ V
    enough = weights.sum(-1) >= 3
    G = torch.where(enough[..., None, None], G, torch.eye(3, dtype=z.dtype))
    a, b, c = torch.linalg.solve(G, ((V * (weights * y).unsqueeze(-1)).sum(-2)).unsqueeze(-1))[..., 0].unbind(-1)
    return torch.where(enough & (a > 0), c - b * b / (4 * a), torch.full_like(a, float("nan")))


def test_a_weighted_reducer_fits_only_the_measurable_settings(domain):
    vo = ScanObjective(domain, weighted_vertex_value, points_per_dim=17)
    view = MeasurableFunctions(Parabolas(domain), below_cut, domain)
    controls = torch.tensor([[[-0.8], [0.0], [0.6]]], dtype=torch.float64)
    got = vo.evaluate(view, controls)  # (S, C)
    # oracle: numpy's polyfit on the settings below the cut alone, member by member
    z = vo.grid[:, 0].numpy()
    for c, x in enumerate(controls[0, :, 0].tolist()):
        keep = z <= 0.5 + 0.5 * x
        assert 3 <= keep.sum() < z.size
        for s in range(3):
            a, b, cc = np.polyfit(z[keep], (z[keep] - x) ** 2 + 1.0 + s, 2)
            assert float(got[s, c]) == pytest.approx(cc - b * b / (4 * a), rel=1e-9, abs=1e-9)


def test_a_two_argument_reducer_that_cannot_take_nan_rows_is_named(domain):
    def lstsq_vertex(z, y):
        V = torch.stack([z[..., 0] ** 2, z[..., 0], torch.ones_like(z[..., 0])], -1)
        return torch.linalg.lstsq(V, y).solution[..., 0, 0] * float("nan")  # raises on NaN rows (MKL)

    def raising(z, y):
        if torch.isnan(y).any():
            raise RuntimeError("linalg.lstsq: NaN in input")
        return y[..., 0].min(-1).values

    vo = ScanObjective(domain, raising, points_per_dim=9)
    view = MeasurableFunctions(Parabolas(domain), below_cut, domain)
    with pytest.raises(RuntimeError, match=r"reducer .*raising.* NaN rows.*'weights'.*mask_virtual=false"):
        vo.evaluate(view, torch.zeros(1, 1, 1, dtype=torch.float64))
    assert not ScanObjective(domain, lstsq_vertex)._takes_weights
    assert ScanObjective(domain, weighted_vertex_value)._takes_weights


def test_samples_without_a_measurable_scan_are_counted_with_their_reason(domain):
    class Member2Fails(Parabolas):  # member 2 of 3 answers NaN everywhere: no setting of its scans is measurable
        def __call__(self, X):
            out = super().__call__(X).clone()
            out[2] = float("nan")
            return out

    vo = ScanObjective(
        domain,
        weighted_vertex_value,
        points_per_dim=9,
        minimiser=MinimiserConfig(n_candidates=32, n_starts=2, iterations=2),
    )
    view = MeasurableFunctions(Member2Fails(domain), below_cut, domain)
    ex = vo.execute(view, domain, seed=0)
    assert torch.isfinite(ex.best_values[:2]).all() and torch.isnan(ex.best_values[2])
    assert ex.sample_failures == [None, None, "no measurable setting in the scan"]
    assert ex.failure_counts() == {"no measurable setting in the scan": 1}
    # the two measurable members' minimum: the vertex value 1 + s, reached where the vertex z = x is measurable
    torch.testing.assert_close(ex.best_values[:2], torch.tensor([1.0, 2.0], dtype=torch.float64), atol=1e-6, rtol=0)


def test_the_fast_mask_agrees_with_the_probability(one_thread):
    problem = ToyCutoff(seed=0)
    g = torch.Generator().manual_seed(1)
    X = problem.domain.random(120, generator=g)
    Y = problem.measure(X).values
    feas = FeasibilityModel(problem.domain)
    feas.fit(X, Y)
    assert feas.active
    Q = problem.domain.random(2000, generator=g)
    p = feas.probability(Q)
    assert torch.equal(feas.measurable(Q), p >= 0.5)  # the latent-mean path at 0.5
    assert torch.equal(feas.measurable(Q, 0.8), p >= 0.8)
    # and it learned the toy's cutoff: agreement with the closed-form boundary on most of the box
    assert float((feas.measurable(Q) == problem.feasible(Q)).double().mean()) > 0.9


def small_config(seed, **extra):
    return shared_small_config(seed, **({"n_initial": 8} | extra))


def test_the_optimiser_masks_its_samples_where_the_feasibility_model_predicts_failure(one_thread):
    problem = ToyCutoff(seed=3)
    bax = MultipointBAX.for_problem(problem, small_config(3))
    bax.run(problem, 16, estimate_every=10**6)
    assert bax.feasibility.active  # the random design met the cutoff
    x_star = problem.optimum.controls.reshape(1, 1, -1)
    z = problem.virtual_objective.grid.to(torch.float64)
    pts = problem.domain.join(x_star.expand(1, z.shape[0], -1), z.unsqueeze(0))[0]  # (M, 3)
    expected_nan = bax.feasibility.probability(pts) < 0.5  # oracle: the classifier's own P(success)
    seen = bax._functions.scan_grid(x_star, z)  # (S, 1, M, 1)
    assert torch.equal(torch.isnan(seen[:, 0, :, 0]), expected_nan.expand(bax.config.n_samples, -1))
    unmasked = bax.samples.scan_grid(x_star, z)
    assert torch.isfinite(unmasked).all()
    off = MultipointBAX.for_problem(problem, small_config(3, feasibility={"mask_virtual": False}))
    off.observe(bax.X, bax.Y, bax.reasons)
    off.fit()
    assert off._functions is off.samples


class DefinedOnTheRight(ScanObjective):
    """toy-parabola-like scan objective that is undefined (NaN) wherever the first control is below 0."""

    def scan(self, f, controls):
        res = super().scan(f, controls)
        left = controls[..., 0] < 0.0
        res.values = torch.where(left.expand_as(res.values), torch.full_like(res.values, float("nan")), res.values)
        return res


def test_an_estimate_exists_when_the_average_of_the_minimisers_is_undefined(one_thread):
    from multipoint_toys.parabola import ToyParabola, parabola_invariant

    problem = ToyParabola(2, seed=0)
    problem.virtual_objective = DefinedOnTheRight(problem.domain, parabola_invariant, points_per_dim=13)
    bax = MultipointBAX.for_problem(problem, small_config(0, estimate_halflife=1000.0))
    bax.run(problem, 14, estimate_every=10**6)
    # an old minimiser far on the left pulls the average into the undefined half
    bax.restore_argmins([(0, torch.tensor([-1.0, 0.0], dtype=torch.float64))])
    est = bax.estimate()
    assert est.fallback == "minimiser" and est.n_valid >= 1
    assert float(est.controls[0]) >= 0.0 and torch.equal(est.controls, est.argmin)
    assert est.objective_mean == est.objective_mean  # a number, not NaN


def test_the_console_says_how_many_samples_failed_and_why():
    import io

    out = io.StringIO()
    printer = ProgressPrinter(10, ("q",), stream=out, live=False)
    printer.on_start({"problem": {"name": "p", "observables": ["s"]}})
    info = StepInfo(
        3,
        torch.zeros(1, 2),
        "eig",
        sample_failures={"x: waist beyond the scan range": 3, "y: too few measurable points": 1},
        n_samples=32,
    )
    est = Estimate(
        torch.zeros(1),
        float("nan"),
        float("nan"),
        float("nan"),
        torch.full((32,), float("nan")),
        0,
        fallback="none defined",
    )
    printer.on_step(StepReport(3, torch.zeros(2), torch.ones(1), None, info, est, 0.0))
    line = out.getvalue().splitlines()[-1]
    assert "4 of 32 samples failed (x: waist beyond the scan range 3, y: too few measurable points 1)" in line
    assert "none defined" in line


def test_the_factorised_grid_mask_equals_the_mask_on_every_joint_point(one_thread):
    problem = ToyCutoff(seed=2, known_constraint=False)
    g = torch.Generator().manual_seed(4)
    X = problem.domain.random(90, generator=g)
    feas = FeasibilityModel(problem.domain)
    feas.fit(X, problem.measure(X).values)
    controls = problem.domain.random(3 * 40, generator=g)[:, :2].reshape(3, 40, 2)  # per-sample controls
    settings = torch.linspace(-3, 3, 13, dtype=torch.float64).unsqueeze(-1)
    dom = problem.domain
    pts = dom.join(controls.unsqueeze(-2).expand(3, 40, 13, 2), settings.expand(3, 40, 13, 1))
    Uc = dom.controls_to_unit(controls)
    Uz = (settings + 3.0) / 6.0
    grid_mean = feas.classifier.latent_mean_grid(Uc, Uz, list(dom.control_index), list(dom.measurement_index))
    torch.testing.assert_close(grid_mean, feas.classifier.latent_mean(dom.to_unit(pts)), rtol=1e-10, atol=1e-10)
    assert torch.equal(feas.measurable_grid(controls, settings), feas.measurable(pts))
    assert torch.equal(feas.measurable_grid(controls, settings, 0.7), feas.measurable(pts, 0.7))
