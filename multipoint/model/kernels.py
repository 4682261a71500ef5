"""Stationary kernels in closed form, and their spectral densities for random Fourier features.

The GP hyperparameters are fitted by botorch on gpytorch models (see :mod:`multipoint.model.gp_fit`;
:func:`gpytorch_kernel` builds the gpytorch module of a kernel named here), with the loss itself evaluated
from these functions (:mod:`multipoint.model.fit_objective`); the posterior algebra of the hot loop (pathwise
samples, path-conditioned variances) is done with them too, so that a factorisation computed once per step
can be reused and every operation batches freely.

Inputs are in the unit cube; ``lengthscale`` has shape ``(d,)``.
"""

from __future__ import annotations

import math
from typing import Literal

import torch
from torch import Tensor

KernelName = Literal["rbf", "matern52", "matern32"]
KERNELS: tuple[str, ...] = ("rbf", "matern52", "matern32")


def scaled_distance(A: Tensor, B: Tensor, lengthscale: Tensor) -> Tensor:
    """Euclidean distance after dividing by the lengthscales: ``A (..., a, d), B (..., b, d) -> (..., a, b)``."""
    A = A / lengthscale
    B = B / lengthscale
    # |a-b|^2 via expansion is fast but loses precision near 0; clamp keeps it non-negative
    sq = (A * A).sum(-1, keepdim=True) + (B * B).sum(-1).unsqueeze(-2) - 2.0 * A @ B.transpose(-1, -2)
    return sq.clamp_min(0.0)


def kernel_profile(kind: str, r2: Tensor) -> Tensor:
    """The unit-scale kernel as a function of the squared scaled distance ``r2``: ``k(r^2)``, same shape."""
    if kind == "rbf":
        return torch.exp(-0.5 * r2)
    if kind == "matern52":
        r = torch.sqrt(r2 + 1e-30)
        s5 = math.sqrt(5.0) * r
        return (1.0 + s5 + 5.0 / 3.0 * r2) * torch.exp(-s5)
    if kind == "matern32":
        r = torch.sqrt(r2 + 1e-30)
        s3 = math.sqrt(3.0) * r
        return (1.0 + s3) * torch.exp(-s3)
    raise ValueError(f"kernel={kind!r}: expected one of {KERNELS}")


def kernel_profile_slope(kind: str, r2: Tensor) -> Tensor:
    """``dk / d(r^2)`` of :func:`kernel_profile` (for gradients in closed form), same shape as ``r2``."""
    if kind == "rbf":
        return -0.5 * torch.exp(-0.5 * r2)
    r = torch.sqrt(r2 + 1e-30)
    if kind == "matern52":
        return -5.0 / 6.0 * (1.0 + math.sqrt(5.0) * r) * torch.exp(-math.sqrt(5.0) * r)
    if kind == "matern32":
        return -1.5 * torch.exp(-math.sqrt(3.0) * r)
    raise ValueError(f"kernel={kind!r}: expected one of {KERNELS}")


def kernel_matrix(kind: str, A: Tensor, B: Tensor, lengthscale: Tensor, outputscale: float | Tensor) -> Tensor:
    """Covariance ``outputscale * k(A, B)`` for ``A (..., a, d)``, ``B (..., b, d)``: ``(..., a, b)``."""
    return outputscale * kernel_profile(kind, scaled_distance(A, B, lengthscale))


def gpytorch_kernel(kind: str, **kwargs):
    """The unit-scale gpytorch kernel of the same name (``RBFKernel`` or ``MaternKernel``), built with ``kwargs``
    (``ard_num_dims``, priors, constraints, ``active_dims``)."""
    from gpytorch.kernels import MaternKernel, RBFKernel

    if kind == "rbf":
        return RBFKernel(**kwargs)
    if kind in ("matern52", "matern32"):
        return MaternKernel(nu=2.5 if kind == "matern52" else 1.5, **kwargs)
    raise ValueError(f"kernel={kind!r}: expected one of {KERNELS}")


def spectral_frequencies(kind: str, n_features: int, d: int, lengthscale: Tensor, generator: torch.Generator) -> Tensor:
    """Random frequencies ``(n_features, d)`` drawn from the kernel's normalised spectral density.

    RBF: Gaussian. Matern-nu: a multivariate Student-t with 2 nu degrees of freedom (a Gaussian scaled by
    ``sqrt(2 nu / chi2_{2 nu})``).
    """
    z = torch.randn(n_features, d, generator=generator, dtype=torch.float64, device=generator.device)
    if kind == "rbf":
        omega = z
    elif kind in ("matern52", "matern32"):
        nu = 2.5 if kind == "matern52" else 1.5
        # chi-square with 2 nu dof as a Gamma(nu, scale 2) draw, from the same generator
        u = _gamma(torch.full((n_features, 1), nu, dtype=torch.float64, device=generator.device), generator) * 2.0
        omega = z * torch.sqrt(2.0 * nu / u)
    else:
        raise ValueError(f"kernel={kind!r}: expected one of {KERNELS}")
    return omega / lengthscale


def _gamma(shape_param: Tensor, generator: torch.Generator) -> Tensor:
    """Gamma(shape, 1) draws via Marsaglia-Tsang with a given generator (torch's sampler takes none)."""
    a = shape_param
    d = a - 1.0 / 3.0
    c = 1.0 / torch.sqrt(9.0 * d)
    out = torch.empty_like(a)
    todo = torch.ones_like(a, dtype=torch.bool)
    while todo.any():  # acceptance rate > 95%: a couple of rounds
        x = torch.randn(a.shape, generator=generator, dtype=a.dtype, device=a.device)
        v = (1.0 + c * x) ** 3
        u = torch.rand(a.shape, generator=generator, dtype=a.dtype, device=a.device)
        ok = (v > 0) & (torch.log(u.clamp_min(1e-300)) < 0.5 * x**2 + d - d * v + d * torch.log(v.clamp_min(1e-300)))
        take = ok & todo
        out = torch.where(take, d * v, out)
        todo = todo & ~ok
    return out
