"""The fit's plain-torch loss against gpytorch's own marginal likelihood (the oracle), and the fit it drives."""

import math

import pytest
import torch
from botorch.fit import fit_gpytorch_mll
from botorch.models import SingleTaskGP
from gpytorch.constraints import GreaterThan
from gpytorch.kernels import MaternKernel, PolynomialKernel, RBFKernel, ScaleKernel
from gpytorch.mlls import ExactMarginalLogLikelihood
from gpytorch.priors import LogNormalPrior

from multipoint.model.fit_objective import map_loss, map_loss_closure

KERNELS = {
    "rbf": lambda **kw: RBFKernel(**kw),
    "matern52": lambda **kw: MaternKernel(nu=2.5, **kw),
    "matern32": lambda **kw: MaternKernel(nu=1.5, **kw),
}


def _gp(kernel: str, fixed_noise: bool, n: int = 40, d: int = 3, seed: int = 0):
    """A SingleTaskGP built like the project's fit (priors, constraints without transforms) on seeded data."""
    g = torch.Generator().manual_seed(seed)
    U = torch.rand(n, d, generator=g, dtype=torch.float64)
    y = (torch.sin(4 * U).sum(-1) + 0.1 * torch.randn(n, generator=g, dtype=torch.float64)).unsqueeze(-1)
    base = KERNELS[kernel](
        ard_num_dims=d,
        lengthscale_prior=LogNormalPrior(1.4, 1.7),
        lengthscale_constraint=GreaterThan(2.5e-2, transform=None, initial_value=0.6),
    )
    covar = ScaleKernel(base, outputscale_prior=LogNormalPrior(0.0, 1.0))
    with torch.no_grad():
        base.lengthscale = torch.tensor([0.3, 0.8, 1.7], dtype=torch.float64)
    return _gp_and_mll(U, y, covar, fixed_noise, g)


def _gp_and_mll(U, y, covar, fixed_noise: bool, g):
    """The SingleTaskGP of ``covar`` on ``(U, y)`` (a seeded noise per point if fixed) and its marginal
    likelihood in training mode, the shared parameters away from their initial values (so that every
    parameter's gradient matters)."""
    n = U.shape[0]
    if fixed_noise:
        yvar = 0.01 + 0.02 * torch.rand(n, 1, generator=g, dtype=torch.float64)  # a noise per point
        gp = SingleTaskGP(U, y, train_Yvar=yvar, covar_module=covar, outcome_transform=None)
    else:
        gp = SingleTaskGP(U, y, covar_module=covar, outcome_transform=None)
    with torch.no_grad():
        covar.outputscale = torch.tensor(1.4, dtype=torch.float64)
        gp.mean_module.constant.fill_(0.2)
        if not fixed_noise:
            gp.likelihood.noise = torch.tensor([0.03], dtype=torch.float64)
    mll = ExactMarginalLogLikelihood(gp.likelihood, gp)
    mll.train()
    return gp, mll


def _quadratic_gp(kernel: str, fixed_noise: bool, n: int = 40, seed: int = 0):
    """A GP with the "quadratic_controls" structure's kernel (stationary over columns 0 and 2, the centred
    quadratic factor over 1 and 3), built as the project's fit builds it, away from its initial values."""
    from multipoint.model.structures import QuadraticControlsStructure

    g = torch.Generator().manual_seed(seed)
    U = torch.rand(n, 4, generator=g, dtype=torch.float64)
    y = (torch.sin(4 * U[:, 0]) + (2 * U[:, 1] - 1) ** 2 * U[:, 2] + 0.1 * torch.randn(n, generator=g)).unsqueeze(-1)
    structure = QuadraticControlsStructure(kernel, [1, 3], [0, 2], [0, 1, 3])
    covar = structure.covar_module(
        dict(
            ard_num_dims=2,
            active_dims=[0, 2],
            lengthscale_prior=LogNormalPrior(1.4, 1.7),
            lengthscale_constraint=GreaterThan(2.5e-2, transform=None, initial_value=0.6),
        )
    )
    stationary, factor = covar.base_kernel.kernels
    with torch.no_grad():
        stationary.lengthscale = torch.tensor([0.3, 1.1], dtype=torch.float64)
        factor.offset = 0.7
    return _gp_and_mll(U, y, covar, fixed_noise, g)


@pytest.mark.parametrize("kernel", list(KERNELS))
@pytest.mark.parametrize("fixed_noise", [True, False])
@pytest.mark.parametrize("structure", ["stationary", "quadratic_controls"])
def test_loss_and_gradient_equal_gpytorchs(kernel, fixed_noise, structure, one_thread):
    gp, mll = (_gp if structure == "stationary" else _quadratic_gp)(kernel, fixed_noise)
    params = [p for p in gp.parameters() if p.requires_grad]
    ref = -mll(gp(*gp.train_inputs), gp.train_targets)
    ref_grad = torch.autograd.grad(ref, params)
    value = map_loss(mll)()
    grad = torch.autograd.grad(value, params)
    assert value.item() == pytest.approx(ref.item(), rel=1e-12, abs=1e-12)
    for a, b in zip(grad, ref_grad):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("structure", ["stationary", "quadratic_controls"])
def test_gradient_matches_finite_differences(structure, one_thread):
    # an oracle independent of autograd: central differences in each raw parameter
    gp, mll = (_gp if structure == "stationary" else _quadratic_gp)("matern52", fixed_noise=False)
    loss = map_loss(mll)
    params = [p for p in gp.parameters() if p.requires_grad]
    grad = torch.autograd.grad(loss(), params)
    h = 1e-6
    for p, gp_ in zip(params, grad):
        for i in range(p.numel()):
            with torch.no_grad():
                p.view(-1)[i] += h
                up = float(loss())
                p.view(-1)[i] -= 2 * h
                down = float(loss())
                p.view(-1)[i] += h
            assert gp_.view(-1)[i].item() == pytest.approx((up - down) / (2 * h), rel=1e-5, abs=1e-7)


def test_uncovered_models_keep_gpytorchs_loss():
    g = torch.Generator().manual_seed(1)
    U = torch.rand(20, 2, generator=g, dtype=torch.float64)
    y = U.sum(-1, keepdim=True)
    covar = ScaleKernel(RBFKernel(active_dims=[0]) * PolynomialKernel(power=2, active_dims=[1]))
    gp = SingleTaskGP(U, y, covar_module=covar, outcome_transform=None)
    mll = ExactMarginalLogLikelihood(gp.likelihood, gp)
    assert map_loss(mll) is None and map_loss_closure(mll) is None
    # the quadratic structure with its residual: the factor is a sum, not the covered kind
    from multipoint.model.structures import QuadraticControlsStructure

    structure = QuadraticControlsStructure("rbf", [1], [0], [0, 1], residual=True)
    covar = structure.covar_module(dict(ard_num_dims=1, active_dims=[0]))
    gp = SingleTaskGP(U, y, covar_module=covar, outcome_transform=None)
    assert map_loss(ExactMarginalLogLikelihood(gp.likelihood, gp)) is None


@pytest.mark.parametrize("fixed_noise", [True, False])
@pytest.mark.parametrize("structure", ["stationary", "quadratic_controls"])
def test_fit_with_the_plain_loss_finds_gpytorchs_optimum(fixed_noise, structure, one_thread):
    fitted = []
    for plain in (False, True):
        gp, mll = (_gp if structure == "stationary" else _quadratic_gp)("rbf", fixed_noise, n=60, seed=3)
        assert map_loss(mll) is not None
        fit_gpytorch_mll(mll, closure=map_loss_closure(mll) if plain else None)
        base = gp.covar_module.base_kernel
        stationary = base if structure == "stationary" else base.kernels[0]
        fitted.append(
            (
                stationary.lengthscale.detach().reshape(-1),
                gp.covar_module.outputscale.item(),
                gp.likelihood.noise.reshape(-1)[0].item(),
                1.0 if structure == "stationary" else base.kernels[1].offset.item(),
            )
        )
    (ls0, os0, nz0, o0), (ls1, os1, nz1, o1) = fitted
    torch.testing.assert_close(ls1, ls0, rtol=1e-3, atol=0.0)
    assert os1 == pytest.approx(os0, rel=1e-3) and nz1 == pytest.approx(nz0, rel=1e-3)
    assert o1 == pytest.approx(o0, rel=1e-3)
    assert not math.isclose(float(ls0[0]), 0.3, rel_tol=1e-2)  # the fit moved away from the start
