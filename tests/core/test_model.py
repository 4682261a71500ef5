"""Observable GPs: recover a known function; the frozen posterior equals botorch's; NaNs are skipped."""

import math

import pytest
import torch

from multipoint import JointDomain, control, measurement
from multipoint.model.observable import ModelConfig, ObservableModel


def smooth(X):
    """A smooth function of two variables on [0, 2] x [-1, 1] (the oracle)."""
    return torch.stack([torch.sin(2 * X[:, 0]) + 0.5 * X[:, 1] ** 2, torch.cos(X[:, 0] + X[:, 1])], -1)


@pytest.fixture
def domain():
    return JointDomain([control("a", 0.0, 2.0), measurement("b", -1.0, 1.0)])


@pytest.mark.parametrize("kernel", ["rbf", "matern52"])
def test_gp_recovers_a_smooth_function(domain, kernel):
    X = domain.sobol(60, seed=0)
    gen = torch.Generator().manual_seed(0)
    Y = smooth(X) + 0.01 * torch.randn(60, 2, generator=gen, dtype=torch.float64)
    model = ObservableModel(domain, 2, ModelConfig(kernel=kernel)).fit(X, Y)
    Xt = domain.sobol(200, seed=9)
    mu, var = model.posterior(Xt)
    err = (mu - smooth(Xt)).abs()
    # stated tolerance, on a function of range ~2 with 60 points and 1% noise:
    # rms error below 0.02 and max error below 0.1 (the worst points are extrapolations at the corners)
    assert err.pow(2).mean().sqrt() < 0.02, err.pow(2).mean().sqrt()
    assert err.max() < 0.1, err.max()
    # honest uncertainty: 99% of errors within 4 predictive standard deviations
    z = err / (var + model.noise_variance()).sqrt()
    assert (z < 4).float().mean() > 0.99
    # the learned noise is close to the true 0.01
    assert 0.003 < model.noise_variance().sqrt().max() < 0.03


def test_frozen_posterior_equals_botorch(domain):
    X = domain.sobol(30, seed=1)
    gen = torch.Generator().manual_seed(1)
    Y = smooth(X) + 0.02 * torch.randn(30, 2, generator=gen, dtype=torch.float64)  # well-conditioned case
    model = ObservableModel(domain, 2).fit(X, Y)
    Xt = domain.sobol(50, seed=4)
    mu, var = model.posterior(Xt)
    for j, (gp, st) in enumerate(zip(model.gpytorch_models, model.states)):
        with torch.no_grad():
            post = gp.posterior(domain.to_unit(Xt))
        ref_mu = st.y_mean + st.y_std * post.mean[:, 0]
        ref_var = post.variance[:, 0] * st.y_std**2
        torch.testing.assert_close(mu[:, j], ref_mu, rtol=1e-6, atol=1e-7)
        torch.testing.assert_close(var[:, j], ref_var, rtol=1e-3, atol=1e-8)


def test_nan_observations_are_skipped_per_observable(domain):
    X = domain.sobol(40, seed=2)
    Y = smooth(X)
    Y_nan = Y.clone()
    Y_nan[::4, 0] = float("nan")
    model = ObservableModel(domain, 2).fit(X, Y_nan)
    assert model.states[0].n == 30 and model.states[1].n == 40
    clean = ObservableModel(domain, 2).fit(X[torch.isfinite(Y_nan[:, 0])], Y[torch.isfinite(Y_nan[:, 0])])
    Xt = domain.sobol(20, seed=3)
    torch.testing.assert_close(model.posterior(Xt)[0][:, 0], clean.posterior(Xt)[0][:, 0])


def test_fixed_noise_is_used_in_physical_units(domain):
    X = domain.sobol(25, seed=5)
    model = ObservableModel(domain, 2, ModelConfig(noise="fixed"), noise_std=[0.05, 0.2]).fit(X, smooth(X))
    torch.testing.assert_close(model.noise_variance(), torch.tensor([0.05**2, 0.2**2], dtype=torch.float64))
    with pytest.raises(ValueError, match="noise='fixed' needs noise_std"):
        ObservableModel(domain, 2, ModelConfig(noise="fixed"))
    with pytest.raises(ValueError, match=r"noise_std\[1\]=-1.0"):
        ModelConfig(noise_std=[0.1, -1.0])


def test_bad_shapes(domain):
    model = ObservableModel(domain, 2)
    with pytest.raises(ValueError, match=r"X: shape \(5, 3\), expected \(n, 2\)"):
        model.fit(torch.zeros(5, 3), torch.zeros(5, 2))
    with pytest.raises(ValueError, match="need at least 2"):
        model.fit(domain.sobol(3), torch.full((3, 2), math.nan))


def test_quadratic_measurement_kernel_equals_botorch_and_is_a_parabola_in_z():
    dom = JointDomain([control("a", -1.0, 1.0), control("c", 0.0, 1.0), measurement("z", -2.0, 2.0)])
    X = dom.sobol(40, seed=0)
    gen = torch.Generator().manual_seed(0)
    Y = ((X[:, 2] - X[:, 0]) ** 2 * (1 + X[:, 1]) + 0.3).unsqueeze(-1) + 0.01 * torch.randn(
        40, 1, generator=gen, dtype=torch.float64
    )
    model = ObservableModel(dom, 1, ModelConfig(measurement_kernel="quadratic")).fit(X, Y)
    Xt = dom.sobol(30, seed=5)
    mu, var = model.posterior(Xt)
    gp, st = model.gpytorch_models[0], model.states[0]
    with torch.no_grad():
        post = gp.posterior(dom.to_unit(Xt))
    # the product kernel is low-rank in z (three features), so the two jitters matter more than for a
    # stationary kernel: agreement to 1e-4 relative
    torch.testing.assert_close(mu[:, 0], st.y_mean + st.y_std * post.mean[:, 0], rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(var[:, 0], post.variance[:, 0] * st.y_std**2, rtol=1e-2, atol=1e-6)
    # every posterior mean is exactly quadratic in z: third differences along z vanish
    c = dom.sobol_controls(4, seed=2)
    z = torch.linspace(-2, 2, 9, dtype=torch.float64).unsqueeze(-1)
    m = model.posterior(dom.join(c.unsqueeze(1), z))[0][..., 0]  # (4, 9)
    third = m[:, 3:] - 3 * m[:, 2:-1] + 3 * m[:, 1:-2] - m[:, :-3]
    assert third.abs().max() < 1e-8 * m.abs().max()
    with pytest.raises(ValueError, match="needs exactly one measurement variable"):
        dom2 = JointDomain([control("a", 0, 1), measurement("z1", 0, 1), measurement("z2", 0, 1)])
        ObservableModel(dom2, 1, ModelConfig(measurement_kernel="quadratic")).fit(dom2.sobol(5), torch.ones(5, 1))


def test_default_fit_tolerance_reaches_the_tight_fits_map_value(domain):
    """The default ``fit_ftol`` stops early but at the same MAP objective as scipy's own tolerance (the oracle).

    Each fit is warm-started from the previous one over 40 -> 70 observations, as in a run; a tolerance too
    loose (1e-2) fails this by stopping where the warm start left it.
    """
    from multipoint.model.gp_fit import map_objective

    X = domain.sobol(70, seed=3)
    gen = torch.Generator().manual_seed(3)
    Y = smooth(X) + 0.05 * torch.randn(70, 2, generator=gen, dtype=torch.float64)
    finals = {}
    for ftol in (2.2e-9, ModelConfig().fit_ftol, 1e-2):
        model = ObservableModel(domain, 2, ModelConfig(fit_ftol=ftol, restart_every=0))
        for n in range(40, 71, 3):
            model.fit(X[:n], Y[:n])
        finals[ftol] = [map_objective(gp) for gp in model.gpytorch_models]
    tight, default, loose = finals.values()
    # per point: 0.14 nats over the 70 observations (measured: 1e-3 below the tight fit, or equal)
    assert default == pytest.approx(tight, abs=2e-3)
    assert max(t - v for t, v in zip(tight, loose)) > 2e-3  # the check can fail (measured: 0.05)


def test_fit_tolerance_must_be_in_0_1():
    with pytest.raises(ValueError, match="fit_ftol"):
        ModelConfig(fit_ftol=0.0)
