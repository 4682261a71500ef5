"""The paper's package GP for BO (``BOConfig.surrogate="package"``).

Oracles: scipy's multivariate normal log density for the marginal likelihood the lengthscale maximises,
interpolation of the training values (what a diagonal of 1e-6 means), the isotropy in physical units,
and the toy problem's known optimum.
"""

import math

import numpy as np
import pytest
import torch
from multipoint_toys.parabola import ToyParabola
from scipy.stats import multivariate_normal

from multipoint.baselines import BOConfig, run_bo
from multipoint.baselines.bo import PACKAGE_ALPHA, _package_gp, _package_lengthscale


def _noisy_data(n=25, seed=0):
    g = torch.Generator().manual_seed(seed)
    U = torch.rand(n, 3, generator=g, dtype=torch.float64)
    ranges = torch.tensor([0.025, 0.04, 0.04], dtype=torch.float64)  # physical widths, kG-like units
    y = torch.sin(6 * U[:, 0]) + (U[:, 1] - 0.3) ** 2 + 0.1 * torch.randn(n, generator=g, dtype=torch.float64)
    return U, ranges, y


def _lml(Z: np.ndarray, y: np.ndarray, length: float) -> float:
    sq = ((Z[:, None, :] - Z[None, :, :]) ** 2).sum(-1)
    K = np.exp(-0.5 * sq / length**2) + PACKAGE_ALPHA * np.eye(len(y))
    return multivariate_normal(np.zeros(len(y)), K, allow_singular=False).logpdf(y)


def test_the_lengthscale_maximises_the_marginal_likelihood(one_thread):
    U, ranges, y = _noisy_data()
    y = (y - y.mean()) / y.std(correction=0)
    Z = (U * ranges).numpy()
    length = _package_lengthscale(U * ranges, y, torch.Generator().manual_seed(1))
    grid = np.exp(np.linspace(math.log(1e-4), math.log(1.0), 400))  # the data's scale: widths of 0.025-0.04
    best_on_grid = max(_lml(Z, y.numpy(), width) for width in grid)
    assert _lml(Z, y.numpy(), length) >= best_on_grid - 1e-3


def test_the_package_gp_interpolates_noisy_values_and_is_isotropic_in_physical_units(one_thread):
    U, ranges, y = _noisy_data()
    model = _package_gp(U, y, ranges, torch.Generator().manual_seed(1))
    ls = model.covar_module.lengthscale.detach().reshape(-1)
    # one physical lengthscale: the unit-cube lengthscales are it over each control's width
    assert torch.allclose(ls * ranges, (ls * ranges)[0].expand(3), rtol=1e-12)
    with torch.no_grad():
        post = model.posterior(U)
    y_n = (y - y.mean()) / y.std(correction=0)
    # practically noiseless: the posterior mean goes through every noisy value, with (almost) no variance
    assert torch.allclose(post.mean.reshape(-1), y_n, atol=1e-3)
    assert post.variance.max() < 1e-4


def test_bo_with_the_package_gp_improves_over_its_random_start(one_thread):
    problem = ToyParabola(noise_std=0.02, seed=3)
    curve = run_bo(problem, 13 * 14, BOConfig(seed=4, surrogate="package"))
    initial = problem.true_objective(torch.stack([q.controls for q in curve.queries[:3]]))
    assert curve.best_true[-1] < initial.min()
    assert 1.0 - 1e-9 <= curve.best_true[-1] / problem.optimum.value < 1.15


def test_an_unknown_surrogate_is_refused_by_name():
    with pytest.raises(ValueError, match="surrogate"):
        BOConfig(surrogate="sklearn")


def test_the_package_acquisition_search_finds_the_ucb_maximum_of_a_dense_grid(one_thread):
    from botorch.acquisition import UpperConfidenceBound

    from multipoint.baselines.bo import _package_candidates

    g = torch.Generator().manual_seed(2)
    U = torch.rand(12, 2, generator=g, dtype=torch.float64)
    y = torch.cos(5 * U[:, 0]) * torch.sin(4 * U[:, 1])
    model = _package_gp(U, y, torch.tensor([1.0, 1.0], dtype=torch.float64), torch.Generator().manual_seed(0))
    acq = UpperConfidenceBound(model, beta=4.0, maximize=False)
    cand, vals = _package_candidates(acq, 2, torch.Generator().manual_seed(3))
    assert cand.shape == (11, 2) and ((cand >= 0) & (cand <= 1)).all()
    with torch.no_grad():
        assert torch.allclose(acq(cand[:, None, :]), vals, atol=1e-9)  # the values are the candidates' own
        t = torch.linspace(0, 1, 301, dtype=torch.float64)
        grid = torch.cartesian_prod(t, t)[:, None, :]
        best_on_grid = acq(grid).max()
    assert vals.max() >= best_on_grid - 1e-3
