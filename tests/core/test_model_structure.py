"""Model options that encode what a problem knows: relative noise, polynomial and feature measurement kernels.

Oracles: botorch's own posterior for the same kernel and per-point noise, closed-form feature maps, the exact
span of the features (finite differences / least squares), explicit conditioning for the EIG, and the
calibration of predictive z-scores under heteroscedastic noise.
"""

import pytest
import torch

from multipoint import JointDomain, control, measurement
from multipoint.model.observable import ModelConfig, ObservableModel
from multipoint.model.samples import PathwiseSamples
from multipoint.model.structures import PolynomialStructure, QuadraticControlsStructure
from multipoint.optimiser.acquisition import PathEIG

DOM = JointDomain([control("a", -1.0, 1.0), control("c", 0.0, 1.0), measurement("z", -2.0, 2.0)])


def size_like(X):
    """A positive 'beam size squared'-like function, 0.3 to ~10, quadratic in z with control-dependent waist."""
    return (X[:, 2] - 0.8 * X[:, 0]) ** 2 * (1 + X[:, 1]) + 0.3 + 0.2 * torch.sin(2 * X[:, 0])


def quad_features(z):
    """Known features of two observables: ``[1, z, z^2]`` for both, ``(..., 2, 3)``."""
    z = z[..., 0]
    phi = torch.stack([torch.ones_like(z), z, z * z], -1)
    return torch.stack([phi, phi], -2)


def noisy(X, rel, seed):
    gen = torch.Generator().manual_seed(seed)
    f = size_like(X)
    Y = torch.stack([f, 2 * f], -1)
    return Y * (1 + rel * torch.randn(Y.shape, generator=gen, dtype=torch.float64)), Y


def assert_posterior_is_botorchs(model):
    """The model's posterior mean and variance equal botorch's for the same fitted GP, at 30 Sobol points."""
    Xt = DOM.sobol(30, seed=5)
    mu, var = model.posterior(Xt)
    for j, (gp, st) in enumerate(zip(model.gpytorch_models, model.states)):
        with torch.no_grad():
            post = gp.posterior(DOM.to_unit(Xt))
        # low-rank in z (or in a control), so the two jitters matter: agreement to 1e-4 relative
        torch.testing.assert_close(mu[:, j], st.y_mean + st.y_std * post.mean[:, 0], rtol=1e-4, atol=1e-6)
        torch.testing.assert_close(var[:, j], post.variance[:, 0] * st.y_std**2, rtol=1e-2, atol=1e-6)


def test_polynomial_features_reproduce_the_factor():
    q = PolynomialStructure("rbf", [0, 1], [2], power=4, offset=0.7)
    gen = torch.Generator().manual_seed(0)
    a, b = torch.rand(6, 1, generator=gen, dtype=torch.float64), torch.rand(5, 1, generator=gen, dtype=torch.float64)
    torch.testing.assert_close(q.features(a) @ q.features(b).T, (a @ b.T + 0.7) ** 4, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("kernel, extra", [("polynomial", {}), ("features", {})])
def test_structured_posterior_equals_botorch_and_lies_in_the_span(kernel, extra):
    X = DOM.sobol(40, seed=0)
    Y, _ = noisy(X, 0.02, 1)
    model = ObservableModel(
        DOM, 2, ModelConfig(measurement_kernel=kernel, **extra), measurement_features=quad_features
    ).fit(X, Y)
    assert_posterior_is_botorchs(model)
    # the posterior mean and every sample are polynomials in z: of degree 4 (polynomial) or 2 (features)
    degree = 4 if kernel == "polynomial" else 2
    c = DOM.sobol_controls(3, seed=2)
    z = torch.linspace(-2, 2, 11, dtype=torch.float64).unsqueeze(-1)
    f = PathwiseSamples(model, n_samples=4, n_features=256, seed=1)
    vals = f.scan_grid(c.unsqueeze(0), z)[..., 0]  # (4, 3, 11)
    mean = model.posterior(DOM.join(c.unsqueeze(1), z))[0][..., 0]
    for curve in (vals.reshape(-1, 11), mean):
        d = curve
        for _ in range(degree + 1):
            d = d[:, 1:] - d[:, :-1]
        assert d.abs().max() < 1e-7 * curve.abs().max(), d.abs().max()


def test_relative_noise_per_point_matches_botorch_and_the_noise_model():
    X = DOM.sobol(60, seed=3)
    Y, _ = noisy(X, 0.1, 4)
    model = ObservableModel(DOM, 2, ModelConfig(noise="relative"), relative_noise=[0.1, 0.1]).fit(X, Y)
    for j, (gp, st) in enumerate(zip(model.gpytorch_models, model.states)):
        # the training noise is 10% of the *fitted* value at each point (second pass), in standardised units
        with torch.no_grad():
            fitted = st.y_mean + st.y_std * gp.posterior(st.U).mean.reshape(-1)
        assert st.relative_noise == 0.1
        # the second pass refits on these noises, so the final fit moves a little from where they were taken
        expected = (0.1 * fitted / st.y_std) ** 2
        assert ((st.train_noise / expected - 1).abs() < 0.1).all()
        torch.testing.assert_close(st.train_noise, gp.likelihood.noise.reshape(-1), rtol=1e-10, atol=0)
        Xt = DOM.sobol(20, seed=8)
        mu, var = model.posterior(Xt)
        with torch.no_grad():
            post = gp.posterior(DOM.to_unit(Xt))
        # the smallest noises are ~1e-4 of the output scale, so our 1e-8 jitter shows at 1e-5
        torch.testing.assert_close(mu[:, j], st.y_mean + st.y_std * post.mean[:, 0], rtol=1e-4, atol=1e-6)
        # a new measurement's noise is 10% of the predicted value
        torch.testing.assert_close(model.noise_variance(Xt)[:, j], (0.1 * mu[:, j]) ** 2, rtol=1e-10, atol=1e-30)
    # the default ('auto') uses a known relative noise, and learns the noise when none is known
    assert ObservableModel(DOM, 2, relative_noise=[0.1, 0.1]).noise_mode == "relative"
    assert ObservableModel(DOM, 2).noise_mode == "learned"
    with pytest.raises(ValueError, match="noise='relative' needs relative_noise"):
        ObservableModel(DOM, 2, ModelConfig(noise="relative"))
    with pytest.raises(ValueError, match=r"relative_noise\[0\]=0.0: expected a positive finite std as a fraction"):
        ModelConfig(relative_noise=[0.0, 0.1])


def test_relative_noise_gives_calibrated_predictions_where_homoscedastic_noise_does_not():
    # measurements at the same points as the test, so predictive z-scores test the noise model itself
    X = DOM.sobol(120, seed=6)
    Y, _ = noisy(X, 0.1, 7)
    Xt = DOM.sobol(400, seed=11)
    Yt, _ = noisy(Xt, 0.1, 12)
    spreads = {}
    for noise in ("relative", "learned"):
        model = ObservableModel(DOM, 2, ModelConfig(noise=noise), relative_noise=[0.1, 0.1]).fit(X, Y)
        mu, var = model.posterior(Xt)
        z = (Yt - mu) / (var + model.noise_variance(Xt)).sqrt()
        small = size_like(Xt) < 1.0  # the low values, where homoscedastic noise is far too large
        spreads[noise] = float(z[small].std())
    # the relative model's z-scores at small values have unit spread; the homoscedastic one's are far too small
    assert 0.75 < spreads["relative"] < 1.3, spreads
    assert spreads["learned"] < 0.6, spreads


def test_eig_with_relative_noise_equals_explicit_conditioning():
    dom = JointDomain([control("c", 0.0, 1.0), measurement("z", 0.0, 1.0)])
    X = dom.sobol(25, seed=1)
    Y = (1.0 + 2 * X[:, :1]) * (1 + (X[:, 1:] - 0.5) ** 2 * 4)
    model = ObservableModel(dom, 1, ModelConfig(noise="relative"), relative_noise=[0.1]).fit(X, Y)
    gen = torch.Generator().manual_seed(0)
    paths = torch.rand(3, 4, 2, generator=gen, dtype=torch.float64)
    Xq = torch.rand(6, 2, generator=gen, dtype=torch.float64)
    eig = PathEIG(model, paths, jitter=1e-6)(Xq)
    st = model.states[0]
    U, P, Uq = st.U, dom.to_unit(paths), dom.to_unit(Xq)
    s2 = st.noise_at(st.predictive_mean(Uq))  # the noise of each candidate measurement
    D = torch.diag(st.train_noise + 1e-8 * st.outputscale)

    def cond_var(A, noise):
        KA = st.k(A, A) + noise
        kx = st.k(A, Uq)
        return st.prior_variance(Uq) - (kx * torch.linalg.solve(KA, kx)).sum(0)

    v = cond_var(U, D)
    ref = 0.5 * torch.log(v + s2)
    for Pk in P:
        A = torch.cat([U, Pk])
        noise = torch.block_diag(D, 1e-6 * st.outputscale * torch.eye(4, dtype=torch.float64))
        ref = ref - 0.5 * torch.log(cond_var(A, noise) + s2) / 3
    torch.testing.assert_close(eig, ref, rtol=1e-6, atol=1e-9)


def test_features_kernel_needs_the_features_and_one_measurement_variable():
    with pytest.raises(ValueError, match="needs the problem's measurement_features"):
        ObservableModel(DOM, 2, ModelConfig(measurement_kernel="features"))
    dom2 = JointDomain([control("a", 0, 1), measurement("z1", 0, 1), measurement("z2", 0, 1)])
    with pytest.raises(ValueError, match="needs exactly one measurement variable"):
        ObservableModel(dom2, 1, ModelConfig(measurement_kernel="features"), measurement_features=quad_features)
    with pytest.raises(ValueError, match=r"feature\(s\) \[0\] vanish"):
        ObservableModel(
            DOM,
            2,
            ModelConfig(measurement_kernel="features"),
            measurement_features=lambda z: quad_features(z) * torch.tensor([0.0, 1.0, 1.0]),
        )


def test_max_lengthscale_bounds_every_lengthscale_and_keeps_the_fit():
    # 'c' does nothing here, so an unbounded fit sends its lengthscale far beyond the range
    X = DOM.sobol(40, seed=0)
    Y = X[:, :1] + X[:, 2:] ** 2
    free = ObservableModel(DOM, 1).fit(X, Y)
    bounded = ObservableModel(DOM, 1, ModelConfig(max_lengthscale=1.0)).fit(X, Y)
    # beyond the bound below (2.1 at the default fit_ftol; beyond 3 at scipy's 2.2e-9: the MAP is flat there)
    assert free.states[0].lengthscale[1] > 1.5
    assert (bounded.states[0].lengthscale <= 1.0 + 1e-9).all()
    Xt = DOM.sobol(50, seed=3)
    truth = Xt[:, :1] + Xt[:, 2:] ** 2
    # a bounded lengthscale lets the model wiggle along 'c', at a small cost in accuracy (40 noise-free points)
    err = (bounded.posterior(Xt)[0] - truth).abs()
    assert err.pow(2).mean().sqrt() < 0.015 * truth.abs().max() and err.max() < 0.05 * truth.abs().max()


def test_quadratic_controls_features_reproduce_the_factor():
    q = QuadraticControlsStructure("rbf", [0, 1], [2], [0, 1], offset=0.6)
    gen = torch.Generator().manual_seed(0)
    A, B = torch.rand(6, 3, generator=gen, dtype=torch.float64), torch.rand(5, 3, generator=gen, dtype=torch.float64)
    a, b = 2 * A[:, :2] - 1, 2 * B[:, :2] - 1  # centred on the box
    torch.testing.assert_close(q.features(A) @ q.features(B).T, (a @ b.T + 0.6) ** 2, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(q.factor(A, B), (a @ b.T + 0.6) ** 2, rtol=1e-12, atol=1e-12)


def test_quadratic_controls_posterior_equals_botorch_and_is_quadratic_in_the_control():
    config = ModelConfig(measurement_kernel="quadratic_controls", quadratic_controls=["a"])
    X = DOM.sobol(40, seed=0)
    Y, _ = noisy(X, 0.02, 1)
    model = ObservableModel(DOM, 2, config).fit(X, Y)
    assert_posterior_is_botorchs(model)
    assert all(st.lengthscale.shape == (2,) for st in model.states)  # over 'c' and 'z' only
    # along 'a' the posterior mean and every sample are quadratics: third differences vanish
    a = torch.linspace(-1, 1, 9, dtype=torch.float64)
    rest = DOM.sobol(4, seed=3)[:, 1:]  # (4, 2): 'c' and 'z'
    pts = torch.cat([a.view(1, 9, 1).expand(4, 9, 1), rest.unsqueeze(1).expand(4, 9, 2)], -1)  # (4, 9, 3)
    f = PathwiseSamples(model, n_samples=3, n_features=256, seed=1)
    curves = [f(pts.reshape(1, 36, 3)).reshape(3 * 4, 9, 2)[..., 0], model.posterior(pts)[0][..., 0]]
    for curve in curves:
        d = curve
        for _ in range(3):
            d = d[:, 1:] - d[:, :-1]
        assert d.abs().max() < 1e-8 * curve.abs().max(), d.abs().max()
    # and along 'c' they are not (the stationary part): the structure is not a global polynomial
    c = torch.linspace(0, 1, 9, dtype=torch.float64)
    pts_c = torch.stack([torch.full_like(c, 0.3), c, torch.full_like(c, 0.5)], -1).unsqueeze(0)
    d = model.posterior(pts_c)[0][0, :, 0]
    for _ in range(3):
        d = d[1:] - d[:-1]
    assert d.abs().max() > 1e-6


def test_quadratic_residual_posterior_equals_botorch_and_fits_what_is_not_quadratic():
    # sin(3a) along 'a': the quadratic alone cannot follow it, the residual can (noise-free data, truth as oracle)
    X = DOM.sobol(60, seed=0)

    def truth(X):
        return torch.sin(3 * X[:, :1]) * (1 + X[:, 1:2]) + X[:, 2:] ** 2

    Xt = DOM.sobol(200, seed=7)
    errors = {}
    for residual in (False, True):
        config = ModelConfig(
            measurement_kernel="quadratic_controls", quadratic_controls=["a"], quadratic_residual=residual
        )
        model = ObservableModel(DOM, 1, config).fit(X, truth(X))
        errors[residual] = float((model.posterior(Xt)[0] - truth(Xt)).pow(2).mean().sqrt())
        structure = model.states[0].structure
        assert structure.residual is residual
        if residual:
            assert structure.residual_lengthscale.shape == (1,) and structure.residual_scale > 0
            assert set(structure.hyperparameters()) >= {"residual_scale", "residual_lengthscale"}
            # a rougher copy scales the residual's lengthscale over its control too
            rough = structure.with_scaled_lengthscales(0.5, 1.0, [0, 1])
            torch.testing.assert_close(rough.residual_lengthscale, 0.5 * structure.residual_lengthscale)
    assert errors[True] < 0.2 * errors[False], errors
    Y, _ = noisy(X, 0.02, 1)
    config = ModelConfig(measurement_kernel="quadratic_controls", quadratic_controls=["a"], quadratic_residual=True)
    assert_posterior_is_botorchs(ObservableModel(DOM, 2, config).fit(X[:40], Y[:40]))


def test_quadratic_controls_are_checked():
    with pytest.raises(ValueError, match="needs quadratic_controls"):
        ObservableModel(DOM, 2, ModelConfig(measurement_kernel="quadratic_controls"))
    with pytest.raises(ValueError, match=r"\['z'\] are not controls"):
        ObservableModel(DOM, 2, ModelConfig(measurement_kernel="quadratic_controls", quadratic_controls=["z"]))
