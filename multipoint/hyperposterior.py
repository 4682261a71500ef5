"""Uncertainty in a fitted GP's hyperparameters: a Laplace approximation, and GP states drawn from it.

The fit (:mod:`multipoint.model`) keeps the most probable hyperparameters. Where the data say little about
a variable (a corrector whose effect shows only near the beam waist) its lengthscale posterior is about as
wide as the prior, yet every posterior function sample drawn with the fitted value shares the fit's one
long-lengthscale trend, and their minima pile up at the same bound. Samples drawn from several plausible
hyperparameter settings (:class:`multipoint.samples.PathwiseSamples` with ``hyperparameter_groups > 1``)
also include functions that take that variable's effect seriously.

The approximation is Gaussian in ``theta = (log lengthscale_1..d, log outputscale)``: centred at the fit,
with the Hessian of the negative log posterior there (the marginal likelihood in closed form plus the
fit's priors, by autograd) as its precision. The constant mean and the noise stay at their fitted values.
Only the stationary measurement kernel is supported.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from .kernels import kernel_matrix
from .model import JITTER, MIN_LENGTHSCALE, OUTPUTSCALE_PRIOR, ExactGPState, lengthscale_prior


def negative_log_posterior(state: ExactGPState, theta: Tensor) -> Tensor:
    """``-log p(y | theta) - log p(theta)`` up to a constant, for ``theta (d + 1,)`` (log-lengthscales, log
    outputscale) with the state's data, mean and noise; a scalar, differentiable in ``theta``.

    The priors are the fit's LogNormals, as densities of the logarithms (Normals).
    """
    _require_stationary(state)
    d = state.U.shape[1]
    lengthscale, outputscale = theta[:d].exp(), theta[d].exp()
    K = kernel_matrix(state.kernel, state.U, state.U, lengthscale, outputscale)
    K = K + torch.diag(state.train_noise + JITTER * outputscale)
    chol = torch.linalg.cholesky(K)
    resid = (state.y - state.mean).unsqueeze(-1)
    alpha = torch.cholesky_solve(resid, chol)
    nll = 0.5 * (resid * alpha).sum() + chol.diagonal().log().sum() + 0.5 * state.n * math.log(2 * math.pi)
    loc, scale = lengthscale_prior(d)
    s_loc, s_scale = OUTPUTSCALE_PRIOR
    prior = 0.5 * (((theta[:d] - loc) / scale) ** 2).sum() + 0.5 * ((theta[d] - s_loc) / s_scale) ** 2
    return nll + prior


def fitted_theta(state: ExactGPState) -> Tensor:
    """The state's own hyperparameters as ``theta (d + 1,)``: log-lengthscales, log outputscale."""
    _require_stationary(state)
    return torch.cat([state.lengthscale.log(), torch.tensor([math.log(state.outputscale)], dtype=torch.float64)])


def laplace_covariance(state: ExactGPState) -> Tensor:
    """Covariance ``(d + 1, d + 1)`` of ``theta``: the inverse Hessian of :func:`negative_log_posterior` at the fit.

    The fit sits at a mode in the lengthscales themselves, not their logarithms, and may be one in a flat
    region; the Hessian's eigenvalues are therefore floored at the smallest prior precision, so no direction
    is wider than the prior.
    """
    theta = fitted_theta(state)
    H = torch.autograd.functional.hessian(lambda t: negative_log_posterior(state, t), theta)
    H = 0.5 * (H + H.T)
    d = state.U.shape[1]
    floor = min(1.0 / lengthscale_prior(d)[1] ** 2, 1.0 / OUTPUTSCALE_PRIOR[1] ** 2)
    eigenvalues, vectors = torch.linalg.eigh(H)
    return vectors @ torch.diag(1.0 / eigenvalues.clamp_min(floor)) @ vectors.T


def draw_states(state: ExactGPState, n: int, generator: torch.Generator,
                max_lengthscale: float | None = None) -> list[ExactGPState]:
    """``n`` states with hyperparameters drawn from the Laplace approximation, each refactorised on the same data.

    Lengthscales are clipped to the fit's bounds (``MIN_LENGTHSCALE``, ``max_lengthscale``).
    """
    if n < 0:
        raise ValueError(f"n={n}: expected a non-negative number of draws")
    if n == 0:
        return []
    theta = fitted_theta(state)
    cov = laplace_covariance(state)
    eigenvalues, vectors = torch.linalg.eigh(cov)
    z = torch.randn(n, theta.numel(), generator=generator, dtype=torch.float64)
    draws = theta + (z * eigenvalues.clamp_min(0.0).sqrt()) @ vectors.T  # (n, d + 1)
    d = state.U.shape[1]
    hi = math.inf if max_lengthscale is None else math.log(max_lengthscale)
    out = []
    for t in draws:
        lengthscale = t[:d].clamp(math.log(MIN_LENGTHSCALE), hi).exp()
        out.append(ExactGPState.build(state.kernel, lengthscale, float(t[d].exp()), state.train_noise, state.mean,
                                      state.U, state.y, state.y_mean, state.y_std, None, state.relative_noise,
                                      state.noise_floor))
    return out


def _require_stationary(state: ExactGPState) -> None:
    if state.polynomial is not None or state.features is not None:
        raise ValueError("hyperparameter draws: only the stationary measurement kernel is supported, this state has a "
                         f"{'polynomial' if state.polynomial is not None else 'features'} measurement kernel")
