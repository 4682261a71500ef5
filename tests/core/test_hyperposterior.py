"""The hyperparameters' Laplace posterior and posterior samples that carry it."""

import math

import pytest
import torch

from multipoint import JointDomain, control, measurement
from multipoint.bax import BAXConfig, MultipointBAX
from multipoint.hyperposterior import draw_states, fitted_theta, laplace_covariance, negative_log_posterior
from multipoint.model import ModelConfig, ObservableModel
from multipoint.registry import make_problem
from multipoint.samples import PathwiseSamples


@pytest.fixture(scope="module")
def model():
    """One observable that varies quickly with ``a``, smoothly with ``z`` and not at all with ``c``."""
    dom = JointDomain([control("a", -1.0, 1.0), control("c", 0.0, 1.0), measurement("z", -2.0, 2.0)])
    X = dom.sobol(60, seed=0)
    gen = torch.Generator().manual_seed(0)
    y = torch.sin(4 * X[:, 0]) + 0.3 * X[:, 2] + 0.05 * torch.randn(60, generator=gen, dtype=torch.float64)
    return ObservableModel(dom, 1, ModelConfig()).fit(X, y.unsqueeze(-1))


def _gpytorch_map_objective(gp, lengthscale, outputscale):
    """What gpytorch's fit maximises (marginal likelihood plus log priors), times n, at other hyperparameters."""
    from gpytorch.mlls import ExactMarginalLogLikelihood

    covar = gp.covar_module
    old = covar.base_kernel.lengthscale.detach().clone(), covar.outputscale.detach().clone()
    gp.train()
    try:
        with torch.no_grad():
            covar.base_kernel.lengthscale = lengthscale
            covar.outputscale = outputscale
            mll = ExactMarginalLogLikelihood(gp.likelihood, gp)
            n = gp.train_targets.numel()
            return float(mll(gp(*gp.train_inputs), gp.train_targets)) * n
    finally:
        covar.base_kernel.lengthscale, covar.outputscale = old
        gp.eval()


def test_negative_log_posterior_is_the_fits_objective_in_log_coordinates(model):
    # oracle: gpytorch's own MAP objective. In log coordinates the LogNormal priors become Normals, which
    # differ from the densities in the parameters by the Jacobian, sum(theta)
    state, gp = model.states[0], model.gpytorch_models[0]
    theta0 = fitted_theta(state)
    for shift in ([0.4, -0.3, 1.0, 0.2], [-0.5, 0.8, -1.0, -0.4]):
        theta1 = theta0 + torch.tensor(shift, dtype=torch.float64)
        ours = float(negative_log_posterior(state, theta1) - negative_log_posterior(state, theta0))
        g = [_gpytorch_map_objective(gp, t[:3].exp(), t[3].exp()) for t in (theta0, theta1)]
        theirs = -(g[1] - g[0]) - float(theta1.sum() - theta0.sum())
        assert ours == pytest.approx(theirs, rel=1e-5, abs=1e-5)


def test_laplace_covariance_is_wide_where_the_data_are_silent_and_narrow_where_they_speak(model):
    state = model.states[0]
    cov = laplace_covariance(state)
    assert torch.allclose(cov, cov.T) and bool((torch.linalg.eigvalsh(cov) > 0).all())
    var_a, var_c = float(cov[0, 0]), float(cov[1, 1])
    # a is pinned down by the data; c does nothing, and the data only rule out a short lengthscale for it
    assert var_a < 0.05, var_a
    assert var_c > 10 * var_a, (var_a, var_c)
    assert var_c <= 3.0 + 1e-9  # never wider than the prior (variance 3 of a log-lengthscale)
    # the precision is the Hessian: compare with central finite differences of the objective (where not floored)
    theta, h = fitted_theta(state), 1e-4
    f = lambda t: float(negative_log_posterior(state, t))  # noqa: E731
    e = torch.eye(4, dtype=torch.float64) * h
    H_aa = (f(theta + e[0]) - 2 * f(theta) + f(theta - e[0])) / h**2
    assert float(torch.linalg.inv(cov)[0, 0]) == pytest.approx(H_aa, rel=1e-3)


def test_draws_follow_the_laplace_gaussian_and_respect_the_bounds(model):
    state = model.states[0]
    theta, cov = fitted_theta(state), laplace_covariance(state)
    states = draw_states(state, 400, torch.Generator().manual_seed(1))
    drawn = torch.stack([fitted_theta(s) for s in states])  # (400, 4)
    se = (cov.diagonal() / 400).sqrt()
    assert bool(((drawn.mean(0) - theta).abs() < 4 * se).all())
    ratio = drawn.var(0) / cov.diagonal()
    assert bool(((ratio > 0.8) & (ratio < 1.2)).all()), ratio
    # each drawn state is a full posterior on the same data: its factor reproduces its own kernel matrix
    s = states[0]
    K = s.k(s.U, s.U) + torch.diag(s.train_noise)
    torch.testing.assert_close(s.chol @ s.chol.T, K, rtol=1e-6, atol=1e-6)
    capped = draw_states(state, 50, torch.Generator().manual_seed(2), max_lengthscale=1.5)
    assert max(float(c.lengthscale.max()) for c in capped) <= 1.5 + 1e-12
    assert draw_states(state, 0, torch.Generator()) == []


def test_grouped_samples_are_posterior_samples_of_their_own_states(model):
    G, per = 3, 1500
    f = PathwiseSamples(model, n_samples=G * per, n_features=512, seed=3, hyperparameter_groups=G)
    assert f.group_sizes == [per] * G and len(f.group_states[0]) == G
    assert f.group_states[0][0] is model.states[0]  # the first group is the fit itself
    X = model.domain.sobol(6, seed=9)
    U = model.domain.to_unit(X)
    values = f(X.unsqueeze(0))[..., 0].reshape(G, per, -1)  # (G, per, 6)
    for g, st in enumerate(f.group_states[0]):
        mean, var = st.posterior(U)
        exact = st.y_mean + st.y_std * mean
        se = st.y_std * var.sqrt() / math.sqrt(per)
        assert bool(((values[g].mean(0) - exact).abs() < 5 * se + 1e-9).all()), g
    # per-sample points are routed to their own sample's group, and the grid path agrees with the pointwise one
    small = PathwiseSamples(model, n_samples=5, n_features=128, seed=4, hyperparameter_groups=2)
    assert small.group_sizes == [3, 2]
    controls = model.domain.sobol_controls(4, seed=1).expand(5, -1, -1).clone()
    controls[3] += 0.05
    settings = torch.linspace(-2, 2, 6, dtype=torch.float64).unsqueeze(-1)
    grid = small.scan_grid(controls, settings)  # (5, 4, 6, 1)
    pts = model.domain.join(controls.unsqueeze(2), settings).reshape(5, 24, 3)
    torch.testing.assert_close(grid.reshape(5, 24, 1), small(pts), rtol=1e-9, atol=1e-9)
    shared = small.scan_grid(controls[:1], settings).reshape(5, 24, 1)  # the same controls for every sample
    torch.testing.assert_close(shared, small(pts[:1]), rtol=1e-9, atol=1e-9)


def test_group_settings_are_validated():
    with pytest.raises(ValueError, match="hyperparameter_groups=9"):
        BAXConfig(n_samples=8, hyperparameter_groups=9)
    problem = make_problem("toy-parabola", seed=0)
    model = ObservableModel(problem.domain, 1).fit(problem.domain.sobol(12, seed=0),
                                                   torch.rand(12, 1, generator=torch.Generator().manual_seed(0),
                                                              dtype=torch.float64))
    with pytest.raises(ValueError, match="hyperparameter_groups=0"):
        PathwiseSamples(model, 4, hyperparameter_groups=0)
    poly = ObservableModel(problem.domain, 1, ModelConfig(measurement_kernel="quadratic"))
    poly.fit(problem.domain.sobol(12, seed=0), torch.rand(12, 1, generator=torch.Generator().manual_seed(0),
                                                          dtype=torch.float64))
    with pytest.raises(ValueError, match="stationary measurement kernel"):
        PathwiseSamples(poly, 4, hyperparameter_groups=2)


def test_bax_with_hyperparameter_groups_finds_the_toy_optimum(one_thread):
    problem = make_problem("toy-parabola", seed=1)
    bax = MultipointBAX.for_problem(problem, BAXConfig(seed=1, n_samples=16, hyperparameter_groups=4))
    result = bax.run(problem, 60, estimate_every=10**6)
    assert [len(s) for s in bax.samples.group_states] == [4] * len(problem.observable_names)
    assert result.estimate.samples.shape == (16,)
    ratio = float(problem.true_objective(result.estimate.controls.reshape(1, -1))[0] / problem.optimum.value)
    assert ratio <= 1.05, ratio
