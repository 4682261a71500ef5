"""Pathwise samples: each sample is one fixed function; their statistics match the exact posterior."""

import pytest
import torch

from multipoint import JointDomain, control, measurement
from multipoint.model.observable import ModelConfig, ObservableModel
from multipoint.model.samples import PathwiseSamples, PosteriorMean


def fitted(kernel="rbf", n=20, measurement_kernel="stationary"):
    dom = JointDomain([control("a", -1.0, 1.0), control("c", 0.0, 1.0), measurement("z", -2.0, 2.0)])
    X = dom.sobol(n, seed=0)
    Y = torch.stack([torch.sin(3 * X[:, 0]) * X[:, 2] + X[:, 1], X[:, 2] ** 2 - X[:, 0]], -1)
    # "quadratic_controls+residual": the quadratic structure with its stationary residual
    measurement_kernel, _, residual = measurement_kernel.partition("+")
    quadratic = measurement_kernel == "quadratic_controls"
    extra = dict(quadratic_controls=["a"], quadratic_residual=bool(residual)) if quadratic else {}
    config = ModelConfig(kernel=kernel, measurement_kernel=measurement_kernel, **extra)
    return dom, ObservableModel(dom, 2, config, measurement_features=_poly_features).fit(X, Y)


def _poly_features(z):
    """``[1, z, z^2]`` for both observables, ``(..., 2, 3)`` (for the ``"features"`` kernel)."""
    z = z[..., 0]
    phi = torch.stack([torch.ones_like(z), z, z * z], -1)
    return torch.stack([phi, phi], -2)


KERNELS = [
    ("rbf", "stationary"),
    ("matern52", "stationary"),
    ("rbf", "quadratic"),
    ("rbf", "polynomial"),
    ("matern52", "features"),
    ("rbf", "quadratic_controls"),
    ("rbf", "quadratic_controls+residual"),
    ("matern52", "quadratic_controls+residual"),
]


def test_same_sample_same_function_in_any_batch():
    dom, model = fitted()
    f = PathwiseSamples(model, n_samples=6, n_features=256, seed=1)
    X = dom.sobol(30, seed=2)
    whole = f(X.expand(6, -1, -1))
    # evaluate again in a different batch: reversed order, split in two calls, with other points mixed in
    other = dom.sobol(7, seed=5)
    part1 = f(torch.cat([other, X[15:].flip(0)]).expand(6, -1, -1))[:, 7:].flip(1)
    part2 = f(X[:15].unsqueeze(0))  # shared-points path
    torch.testing.assert_close(torch.cat([part2, part1], 1), whole, rtol=1e-10, atol=1e-10)
    # and a different sample is a different function
    assert (whole[0] - whole[1]).abs().max() > 1e-3


@pytest.mark.parametrize("kernel, measurement_kernel", KERNELS)
def test_scan_grid_equals_pointwise_evaluation(kernel, measurement_kernel):
    dom, model = fitted(kernel, measurement_kernel=measurement_kernel)
    f = PathwiseSamples(model, n_samples=4, n_features=128, seed=3)
    controls = dom.sobol_controls(5, seed=1).expand(4, -1, -1).clone()
    controls[2] += 0.01  # per-sample controls differ
    settings = torch.linspace(-2, 2, 7, dtype=torch.float64).unsqueeze(-1)
    grid = f.scan_grid(controls, settings)  # (4, 5, 7, 2)
    pts = dom.join(controls.unsqueeze(2), settings)  # (4, 5, 7, 3)
    direct = f(pts.reshape(4, 35, 3)).reshape(4, 5, 7, 2)
    torch.testing.assert_close(grid, direct, rtol=1e-9, atol=1e-9)
    shared = f.scan_grid(controls[:1], settings)
    torch.testing.assert_close(shared[0], grid[0], rtol=1e-9, atol=1e-9)
    # shared controls, more of them than settings (the shape of the minimiser's candidate pass): the prior
    # takes the other product order
    many, few = dom.sobol_controls(9, seed=2).unsqueeze(0), settings[::3]  # (1, 9, dc), (3, 1)
    wide = f.scan_grid(many, few)
    direct = f(dom.join(many.expand(4, -1, -1).unsqueeze(2), few).reshape(4, 27, 3)).reshape(4, 9, 3, 2)
    torch.testing.assert_close(wide, direct, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("kernel", ["rbf", "matern52"])
def test_single_precision_scan_grid_is_pointwise_evaluation_to_float32_rounding(kernel):
    dom, model = fitted(kernel)
    exact = PathwiseSamples(model, n_samples=4, n_features=1024, seed=3)
    fast = PathwiseSamples(model, n_samples=4, n_features=1024, seed=3, grid_precision="single")
    settings = torch.linspace(-2, 2, 7, dtype=torch.float64).unsqueeze(-1)
    for controls in (dom.sobol_controls(5, seed=1).expand(4, -1, -1), dom.sobol_controls(9, seed=2)[None]):
        direct = exact(dom.join(controls.expand(4, -1, -1).unsqueeze(2), settings).reshape(4, -1, 3))
        grid = fast.scan_grid(controls, settings).reshape(direct.shape)
        assert grid.dtype == torch.float64
        err = (grid - direct).abs().max() / direct.std()
        assert 0 < err < 1e-5, err  # float32 sums of 1024 terms; exactly 0 would mean double was used
    with pytest.raises(ValueError, match="grid_precision='half'"):
        PathwiseSamples(model, n_samples=2, grid_precision="half")


@pytest.mark.parametrize("kernel, measurement_kernel", KERNELS)
def test_sample_mean_and_covariance_match_the_exact_posterior(kernel, measurement_kernel):
    dom, model = fitted(kernel, n=12, measurement_kernel=measurement_kernel)
    S = 4000
    f = PathwiseSamples(model, n_samples=S, n_features=4096, seed=7)
    X = dom.sobol(5, seed=11)
    vals = f(X.unsqueeze(0))[..., 0]  # (S, 5) first observable
    st = model.states[0]
    U = dom.to_unit(X)
    mu, var = model.posterior(X)
    # exact posterior covariance (physical units) as the oracle
    Kxx = st.k(U, U)  # the kernel's own covariance (any prior variance, stationary or not)
    V = st.whiten(U)
    cov = (Kxx - V.T @ V) * st.y_std**2
    emp_mean = vals.mean(0)
    emp_cov = torch.cov(vals.T)
    sd = cov.diagonal().sqrt()
    # Monte-Carlo error of a mean is sd/sqrt(S); allow 5 of those plus the feature approximation (~2%)
    assert ((emp_mean - mu[:, 0]).abs() <= 5 * sd / S**0.5 + 0.02 * sd).all()
    # covariance errors relative to sd_i sd_j: MC error ~ sqrt(2/S) ~ 2%, plus the random-feature prior error
    # (shared by all samples, ~ 1/sqrt(n_features) of the prior variance, amplified where the posterior is tight)
    err = (emp_cov - cov).abs() / (sd[:, None] * sd[None, :])
    assert err.max() < 0.15, err.max()
    torch.testing.assert_close(emp_cov.diagonal(), cov.diagonal(), rtol=0.12, atol=0)


def test_posterior_mean_function():
    dom, model = fitted()
    X = dom.sobol(9, seed=4)
    m = PosteriorMean(model, n_samples=3)(X.unsqueeze(0))
    assert m.shape == (3, 9, 2)
    torch.testing.assert_close(m[1], model.posterior(X)[0])


def test_bad_inputs():
    dom, model = fitted()
    f = PathwiseSamples(model, n_samples=3, n_features=64)
    with pytest.raises(ValueError, match=r"X: shape \(2, 4, 3\), expected \(3, n, 3\) or \(1, n, 3\)"):
        f(torch.zeros(2, 4, 3, dtype=torch.float64))
    with pytest.raises(ValueError, match="n_samples=0"):
        PathwiseSamples(model, n_samples=0)


def test_scan_evaluator_interpolation_matches_exact_evaluation():
    from multipoint.contract.virtual import ScanEvaluator

    dom, model = fitted()
    f = PathwiseSamples(model, n_samples=5, n_features=512, seed=2)
    controls = dom.sobol_controls(7, seed=3).unsqueeze(0)
    gen = torch.Generator().manual_seed(0)
    q = -2.0 + 4.0 * torch.rand(5, 7, 9, generator=gen, dtype=torch.float64)  # per-scan settings
    exact_pts, exact = ScanEvaluator(f, dom, controls, n_grid=None)(q)
    pts, approx = ScanEvaluator(f, dom, controls, n_grid=128)(q)
    torch.testing.assert_close(pts, exact_pts)
    scale = exact.abs().mean()
    assert ((approx - exact).abs() / scale).max() < 2e-3
    # differentiable in the settings, with the exact derivative (finite differences of the exact values)
    qq = q.clone().requires_grad_(True)
    ScanEvaluator(f, dom, controls, n_grid=128).values(qq)[..., 0].sum().backward()
    eps = 1e-5
    fd = (
        ScanEvaluator(f, dom, controls, None).values(q + eps)[..., 0]
        - ScanEvaluator(f, dom, controls, None).values(q - eps)[..., 0]
    ) / (2 * eps)
    assert ((qq.grad - fd).abs() / fd.abs().mean()).max() < 0.05
