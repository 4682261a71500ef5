"""Measurement factors: what a problem knows about how an observable depends on the measurement variable.

A GP over the joint domain with a stationary kernel only assumes smoothness. These factors give the kernel
a known form in the (single) measurement variable ``z`` instead, with unknown smooth functions of the
controls:

- :class:`PolynomialFactor`: ``k_c(c, c') (z z' + o)^p``, every function a polynomial of degree ``p`` in
  ``z`` (sigma^2 of a thin-lens quad scan is quadratic);
- :class:`FeatureFactor`: ``sum_i s_i k_c(c, c'; l_i) phi_i(z) phi_i(z')``, every function
  ``sum_i phi_i(z) g_i(c)`` for features ``phi`` supplied by the problem (sigma^2 at a screen is linear in
  the beam matrix at the quad, whatever the optics).

Both work in the unit cube of the joint domain and are used by :class:`multipoint.model.ExactGPState`
(covariances) and :mod:`multipoint.samples` (exact feature maps for the pathwise prior).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import torch
from torch import Tensor

from .domain import JointDomain
from .kernels import kernel_matrix


@dataclass
class PolynomialFactor:
    """The measurement-variable factor ``(z z' + offset)^power`` of a polynomial measurement kernel.

    control_dims / measurement_dims: joint columns of each group (one measurement variable); the kernel's
    lengthscales then cover the control columns only.
    """

    offset: float
    control_dims: list[int]
    measurement_dims: list[int]
    power: int = 2

    def factor(self, A: Tensor, B: Tensor) -> Tensor:
        """``(a b + offset)^power`` for ``A (..., a, 1)``, ``B (..., b, 1)``: ``(..., a, b)``."""
        return (A @ B.transpose(-1, -2) + self.offset) ** self.power

    def features(self, z: Tensor) -> Tensor:
        """Exact feature map ``(..., power + 1)`` of the factor, for ``z (..., 1)``.

        By the binomial theorem ``(z z' + o)^p = sum_i C(p, i) o^(p - i) (z z')^i``, so feature ``i`` is
        ``sqrt(C(p, i) o^(p - i)) z^i``.
        """
        z = z[..., 0]
        p, o = self.power, self.offset
        return torch.stack([math.sqrt(math.comb(p, i) * o ** (p - i)) * z**i for i in range(p + 1)], -1)


@dataclass
class FeatureFactor:
    """A ``"features"`` measurement kernel: ``k = sum_i s_i k_c(c, c'; l_i) phi_i(z) phi_i(z')``.

    That is the prior of ``f(c, z) = sum_i phi_i(z) g_i(c)`` with independent GPs ``g_i`` over the controls:
    the problem knows how an observable depends on the measurement variable up to a few unknown functions of
    the controls (a beam size squared is linear in the three beam-matrix elements at the scan quad).

    Attributes:
        features: physical settings ``(..., dm)`` -> this observable's features ``(..., F)``.
        lower, upper: ``(dm,)`` measurement bounds (to map the unit cube back to physical settings).
        scale: ``(F,)`` each feature's largest magnitude over the measurement range (features are divided by
            it, so the output scales of the ``g_i`` are comparable).
        control_dims / measurement_dims: joint columns of each group.
        lengthscales: ``(F, dc)`` per-feature control lengthscales (unit cube); outputscales: ``(F,)``.
    """

    features: Callable[[Tensor], Tensor]
    lower: Tensor
    upper: Tensor
    scale: Tensor
    control_dims: list[int]
    measurement_dims: list[int]
    lengthscales: Tensor | None = None
    outputscales: Tensor | None = None

    @property
    def n_features(self) -> int:
        return self.scale.shape[0]

    def phi(self, Uz: Tensor) -> Tensor:
        """Scaled features ``(..., F)`` at unit-cube settings ``Uz (..., dm)``."""
        return self.features(self.lower + Uz * (self.upper - self.lower)) / self.scale

    def k(self, kind: str, A: Tensor, B: Tensor) -> Tensor:
        """Prior covariance ``(..., a, b)`` between unit-cube joint points ``A (..., a, d)``, ``B (..., b, d)``."""
        pa, pb = self.phi(A[..., self.measurement_dims]), self.phi(B[..., self.measurement_dims])
        Ac, Bc = A[..., self.control_dims], B[..., self.control_dims]
        out = 0.0
        for i in range(self.n_features):  # F is a handful: loop over features, batched over everything else
            kc = kernel_matrix(kind, Ac, Bc, self.lengthscales[i], self.outputscales[i])
            out = out + kc * pa[..., :, i:i + 1] * pb[..., i].unsqueeze(-2)
        return out

    @classmethod
    def for_domain(cls, domain: JointDomain, features: Callable[[Tensor], Tensor]) -> "FeatureFactor":
        """The factor of one observable's ``features`` over ``domain`` (scales from a 257-point grid)."""
        lo, hi = domain.measurement_bounds
        grid = lo + torch.linspace(0, 1, 257, dtype=torch.float64).unsqueeze(-1) * (hi - lo)
        phi = torch.as_tensor(features(grid), dtype=torch.float64)
        if phi.ndim != 2 or phi.shape[0] != grid.shape[0] or not torch.isfinite(phi).all():
            raise ValueError(f"measurement_features: {tuple(phi.shape)} values on {grid.shape[0]} settings, "
                             "expected finite (M, F) per observable")
        scale = phi.abs().amax(0)
        if (scale <= 0).any():
            raise ValueError(f"measurement_features: feature(s) {(scale <= 0).nonzero().flatten().tolist()} "
                             "vanish over the whole measurement range")
        return cls(features, lo, hi, scale, list(domain.control_index), list(domain.measurement_index))


def feature_kernel_gpytorch(kind: str, ff: FeatureFactor, dims: tuple[list[int], list[int]], ls_kwargs: dict):
    """The gpytorch form of a ``"features"`` kernel: a sum over features of (scaled control kernel) x phi phi'."""
    from gpytorch.kernels import AdditiveKernel, Kernel, MaternKernel, RBFKernel, ScaleKernel
    from gpytorch.priors import LogNormalPrior

    class FeatureColumn(Kernel):
        """``phi_i(z) phi_i(z')``: a rank-one kernel over the measurement variable (no parameters)."""

        is_stationary = False

        def __init__(self, index: int, **kwargs):
            super().__init__(**kwargs)
            self.index = index

        def forward(self, x1, x2, diag=False, last_dim_is_batch=False, **params):
            a, b = ff.phi(x1)[..., self.index], ff.phi(x2)[..., self.index]
            return a * b if diag else a.unsqueeze(-1) * b.unsqueeze(-2)

    parts = []
    for i in range(ff.n_features):
        base = (RBFKernel(**ls_kwargs) if kind == "rbf" else
                MaternKernel(nu=2.5 if kind == "matern52" else 1.5, **ls_kwargs))
        scaled = ScaleKernel(base, outputscale_prior=LogNormalPrior(0.0, 1.0))
        scaled.outputscale = 1.0 / ff.n_features
        parts.append(scaled * FeatureColumn(i, active_dims=dims[1]))
    return AdditiveKernel(*parts)
