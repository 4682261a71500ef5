"""The GP fit's loss in plain torch: the function gpytorch's ``ExactMarginalLogLikelihood`` computes, faster.

botorch fits the hyperparameters by L-BFGS-B on the negative MAP objective (log marginal likelihood plus
log priors, per data point) and evaluates it, with its gradient, about 40 times per fit; a Multipoint-BAX
step fits each observable twice. Through gpytorch's lazy operators and autograd through the Cholesky
factorisation one evaluation at 150 points costs about twice as much CPU as here, where the gradient is
in closed form. The function is the same, of the same parameters (the value agrees to rounding, checked
against gpytorch in ``tests/core/test_fit_objective.py``); botorch still drives the fit: parameters,
bounds, L-BFGS-B, the retries from prior draws.

Covered: a ``ScaleKernel`` over an RBF or Matern kernel on every input, or over such a kernel on some inputs
times the centred quadratic factor ``(a . a' + o)^2`` on the others (the ``"quadratic_controls"`` structure
without its residual); a constant or zero mean, fixed or learned Gaussian noise. A measurement structure says
whether its kernel can be of that kind (``MeasurementStructure.fast_map_loss``); any other model gets ``None``
and keeps gpytorch's own loss.
"""

from __future__ import annotations

import math
from typing import Callable

import torch
from torch import Tensor

from multipoint.model.kernels import kernel_profile, kernel_profile_slope, scaled_distance


def _kernel_name(base) -> str | None:
    """The :mod:`multipoint.model.kernels` name of a gpytorch base kernel, ``None`` if not one of them."""
    from gpytorch.kernels import MaternKernel, RBFKernel

    if type(base) is RBFKernel:
        return "rbf"
    if type(base) is MaternKernel and base.nu in (1.5, 2.5):
        return "matern52" if base.nu == 2.5 else "matern32"
    return None


def map_loss(mll) -> Callable[[], Tensor] | None:
    """A callable returning the negative MAP objective of ``mll``'s model at its current parameters.

    Equal to ``-mll(model(*model.train_inputs), model.train_targets)`` in training mode: a scalar,
    differentiable in the model's raw parameters (so botorch's closures can take its gradient).
    ``None`` when the model is not of the covered kind (see the module docstring).
    """
    from gpytorch.kernels import ScaleKernel
    from gpytorch.likelihoods import FixedNoiseGaussianLikelihood, GaussianLikelihood
    from gpytorch.means import ConstantMean, ZeroMean

    model = mll.model
    covar = model.covar_module
    if not isinstance(covar, ScaleKernel) or covar.active_dims is not None:
        return None
    parts = _stationary_times_quadratic(covar.base_kernel)
    if parts is None:
        return None
    base, quadratic = parts
    kind = _kernel_name(base)
    if kind is None:
        return None
    if type(model.likelihood) not in (GaussianLikelihood, FixedNoiseGaussianLikelihood):
        return None
    if type(model.mean_module) not in (ConstantMean, ZeroMean):
        return None
    if getattr(model, "input_transform", None) is not None or len(model.train_inputs) != 1:
        return None
    if list(model.added_loss_terms()):
        return None
    U, y = model.train_inputs[0], model.train_targets
    if U.ndim != 2 or y.ndim != 1:  # batched models: not covered
        return None
    n = y.shape[0]
    log_2pi = n * math.log(2.0 * math.pi)
    U_smooth = U if base.active_dims is None else U[:, base.active_dims]
    # the quadratic factor's centred inputs (n, q); q = 0 without it (the factor is then 1)
    A = U[:, :0] if quadratic is None else 2.0 * U[:, quadratic.active_dims] - 1.0

    def loss() -> Tensor:
        noise = model.likelihood.noise.reshape(-1).expand(n)  # (n,): fixed per point, or one learned level
        resid = y - model.mean_module(U)
        lengthscale = base.lengthscale.reshape(-1)
        offset = U.new_zeros(()) if quadratic is None else quadratic.offset.reshape(())
        half = _HalfQuadLogdet.apply(kind, U_smooth, lengthscale, covar.outputscale, noise, resid, A, offset)
        log_marginal = -half - 0.5 * log_2pi
        log_prior = sum(prior.log_prob(closure(module)).sum() for _, module, prior, closure, _ in model.named_priors())
        return -(log_marginal + log_prior) / n

    return loss


def _stationary_times_quadratic(base):
    """``(stationary, quadratic)`` kernels of a covered ``ScaleKernel``'s base: ``(base, None)`` for a stationary
    kernel on every input, ``(stationary, factor)`` for a product of a stationary kernel and the centred
    quadratic factor (each on its own active dims); ``None`` for anything else."""
    from gpytorch.kernels import ProductKernel

    from multipoint.model.structures.quadratic_controls import centred_quadratic_kernel_class

    if _kernel_name(base) is not None:
        return (base, None) if base.active_dims is None else None
    if type(base) is not ProductKernel or len(base.kernels) != 2:
        return None
    stationary, factor = base.kernels
    if _kernel_name(stationary) is None or type(factor) is not centred_quadratic_kernel_class():
        return None
    if factor.active_dims is None or factor.batch_shape != torch.Size([]):
        return None
    return stationary, factor


class _HalfQuadLogdet(torch.autograd.Function):
    """``0.5 r^T K^-1 r + 0.5 log det K`` with ``K = s k(U, U) * F + diag(noise)``, its gradient in closed form.

    Inputs: the kernel's name, unit-cube points ``U (n, d)`` of the stationary kernel, ``lengthscale (d,)``,
    ``outputscale ()``, ``noise (n,)``, residuals ``r (n,)``, and the quadratic factor's centred inputs
    ``A (n, q)`` and ``offset ()``: ``F = (A A^T + offset)^2`` elementwise, or 1 for ``q = 0``. With
    ``a = K^-1 r`` and ``G = 0.5 (K^-1 - a a^T)``, the gradient is ``G`` contracted with ``dK``: ``sum(G * k F)``
    for the output scale, ``sum(G * s k 2 (A A^T + offset))`` for the offset, ``diag(G)`` for the noise, and for
    lengthscale ``l_j`` the sum of ``G * s F k'(r^2) * (-2 (u_ij - u_kj)^2 / l_j^3)``, which the expansion of the
    square turns into matrix products. Autograd through the kernel and torch's Cholesky would cost about 4x
    more. The factorisation is linear_operator's, as in gpytorch's own loss (jitter only if the plain one
    fails).
    """

    @staticmethod
    def forward(
        ctx,
        kind: str,
        U: Tensor,
        lengthscale: Tensor,
        outputscale: Tensor,
        noise: Tensor,
        r: Tensor,
        A: Tensor,
        offset: Tensor,
    ) -> Tensor:
        from linear_operator.utils.cholesky import psd_safe_cholesky

        r2 = scaled_distance(U, U, lengthscale)
        k, slope = kernel_profile(kind, r2), kernel_profile_slope(kind, r2)
        # the factor only where there is one (q > 0): the stationary fit stays as it was
        inner = A @ A.T + offset if A.shape[-1] else None  # (n, n)
        kF = k if inner is None else k * inner**2
        L = psd_safe_cholesky(outputscale * kF + torch.diag(noise))
        a = torch.cholesky_solve(r.unsqueeze(-1), L).squeeze(-1)
        ctx.save_for_backward(U, lengthscale, outputscale, L, a, k, slope, inner)
        return 0.5 * (r * a).sum() + L.diagonal().log().sum()

    @staticmethod
    def backward(ctx, g: Tensor):
        U, lengthscale, outputscale, L, a, k, slope, inner = ctx.saved_tensors
        G = 0.5 * g * (torch.cholesky_inverse(L) - torch.outer(a, a))  # dLoss / dK, symmetric
        GF = G if inner is None else G * inner**2
        d_outputscale = (GF * k).sum()
        d_offset = None if inner is None else 2.0 * outputscale * (G * k * inner).sum()
        M = GF * (outputscale * slope)  # dLoss / d(r^2)
        # sum_ik M_ik (u_ij - u_kj)^2 = 2 sum_i u_ij^2 (M 1)_i - 2 (U^T M U)_jj
        sq = 2.0 * (U * U).T @ M.sum(1) - 2.0 * ((M @ U) * U).sum(0)  # (d,)
        d_lengthscale = -2.0 * sq / lengthscale**3
        return None, None, d_lengthscale, d_outputscale, G.diagonal().clone(), g * a, None, d_offset


def map_loss_closure(mll):
    """botorch's forward-backward closure over :func:`map_loss`, for ``fit_gpytorch_mll(mll, closure=...)``;
    ``None`` when the model is not covered (botorch then builds gpytorch's)."""
    from botorch.optim.closures import ForwardBackwardClosure
    from botorch.optim.utils import get_parameters

    loss = map_loss(mll)
    if loss is None:
        return None
    return ForwardBackwardClosure(loss, get_parameters(mll, requires_grad=True))
