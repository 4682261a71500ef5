"""A fitted GP of one observable frozen into plain tensors: the posterior algebra of every step (:class:`ExactGPState`).

After fitting, each observable's GP keeps its training data, its measurement structure with the fitted
hyperparameters (:mod:`multipoint.model.structures`), and the Cholesky factor of the noisy kernel matrix. Every
later computation of the step (posterior, pathwise samples, path-conditioned variances for the information
gain) reuses that one factorisation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from multipoint.model.structures import MeasurementStructure, StationaryStructure
from multipoint.model.structures.base import require_fitted

JITTER = 1e-8  # relative to the output scale, added to the noisy kernel matrix before Cholesky


@dataclass
class ExactGPState:
    """A fitted GP of one observable, frozen for fast posterior algebra (all in standardised units).

    Attributes:
        structure: the fitted measurement structure: the prior covariance :meth:`k` and its diagonal. Its
            ``kernel`` name, ``lengthscale`` (unit cube; ``(d,)`` for a stationary kernel, ``(F, dc)`` for
            ``"features"``) and ``outputscale`` (variance; the sum over features) are the state's too.
        noise: the noise variance (homoscedastic), or the median of ``train_noise`` (relative noise).
        mean: constant prior mean. U: ``(n, d)`` training inputs in the unit cube; y: ``(n,)`` targets.
        chol: ``(n, n)`` lower Cholesky factor of ``K + diag(train_noise)``; alpha: ``(n,)``
            ``(K + diag(train_noise))^-1 (y - mean)``.
        y_mean, y_std: the standardisation, physical = y_mean + y_std * standardised.
        train_noise: ``(n,)`` noise variance of each training point (all equal to ``noise`` unless relative).
        relative_noise: noise std as a fraction of the physical value (``None``: homoscedastic); the noise of
            a new measurement is then taken at the posterior mean, see :meth:`noise_at`.
        noise_floor: smallest noise variance :meth:`noise_at` returns (relative noise near a zero value).
    """

    structure: MeasurementStructure
    noise: float
    mean: float
    U: Tensor
    y: Tensor
    chol: Tensor
    alpha: Tensor
    y_mean: float
    y_std: float
    train_noise: Tensor
    relative_noise: float | None = None
    noise_floor: float = 0.0

    @classmethod
    def from_structure(
        cls,
        structure: MeasurementStructure,
        noise: float | Tensor,
        mean: float,
        U: Tensor,
        y: Tensor,
        y_mean: float,
        y_std: float,
        relative_noise: float | None = None,
        noise_floor: float = 0.0,
    ) -> "ExactGPState":
        """Factorise ``K + noise`` for a fitted ``structure``; ``noise`` is a variance, or ``(n,)`` variances
        for relative noise."""
        train_noise = torch.as_tensor(noise, dtype=torch.float64, device=U.device).expand(U.shape[0]).clone()
        outputscale = require_fitted(structure.outputscale, "outputscale")
        K = structure.k(U, U) + torch.diag(train_noise + JITTER * outputscale)  # the state's k is its structure's
        chol = torch.linalg.cholesky(K)
        alpha = torch.cholesky_solve((y - mean).unsqueeze(-1), chol).squeeze(-1)
        return cls(
            structure,
            float(train_noise.median()),
            float(mean),
            U,
            y,
            chol,
            alpha,
            float(y_mean),
            float(y_std),
            train_noise,
            None if relative_noise is None else float(relative_noise),
            float(noise_floor),
        )

    @classmethod
    def build(
        cls,
        kernel: str,
        lengthscale: Tensor,
        outputscale: float,
        noise: float | Tensor,
        mean: float,
        U: Tensor,
        y: Tensor,
        y_mean: float,
        y_std: float,
        relative_noise: float | None = None,
        noise_floor: float = 0.0,
    ) -> "ExactGPState":
        """The state of a stationary ``kernel`` with ``lengthscale (d,)`` and ``outputscale`` (see
        :meth:`from_structure`)."""
        structure = StationaryStructure(kernel, lengthscale, float(outputscale))
        return cls.from_structure(structure, noise, mean, U, y, y_mean, y_std, relative_noise, noise_floor)

    @property
    def kernel(self) -> str:
        """The name of the stationary kernel (over every variable, or the controls of a structured one)."""
        return self.structure.kernel

    @property
    def lengthscale(self) -> Tensor:
        """The fitted lengthscales in the unit cube (shape: see the class)."""
        return require_fitted(self.structure.lengthscale, "lengthscale")

    @property
    def outputscale(self) -> float:
        """The fitted prior variance scale."""
        return require_fitted(self.structure.outputscale, "outputscale")

    @property
    def n(self) -> int:
        return self.U.shape[0]

    def noise_at(self, mean: Tensor) -> Tensor:
        """Noise variance of a new measurement whose latent posterior mean is ``mean (...)`` (standardised)."""
        if self.relative_noise is None:
            return torch.full_like(mean, self.noise)
        physical = self.y_mean + self.y_std * mean
        return ((self.relative_noise * physical / self.y_std) ** 2).clamp_min(self.noise_floor)

    def noise_at_points(self, A: Tensor) -> Tensor:
        """Noise variance ``(..., a)`` of new measurements at unit-cube points ``A (..., a, d)``.

        Homoscedastic noise is a constant, so the posterior mean is only computed for relative noise.
        """
        if self.relative_noise is None:
            return torch.full(A.shape[:-1], self.noise, dtype=A.dtype, device=A.device)
        return self.noise_at(self.predictive_mean(A))

    def predictive_mean(self, A: Tensor) -> Tensor:
        """Latent posterior mean ``(..., a)`` at unit-cube points ``A (..., a, d)`` (no variance)."""
        return self.mean + self.k(A, self.U) @ self.alpha

    def k(self, A: Tensor, B: Tensor) -> Tensor:
        """Prior covariance ``(..., a, b)`` between unit-cube points ``A (..., a, d)`` and ``B (..., b, d)``."""
        return self.structure.k(A, B)

    def prior_variance(self, A: Tensor) -> Tensor:
        """Prior variance ``(..., a)`` at unit-cube points ``A (..., a, d)`` (the kernel's diagonal)."""
        return self.structure.prior_variance(A)

    def whiten(self, A: Tensor) -> Tensor:
        """``L^-1 K(U, A)``: ``(..., n, a)`` for ``A (..., a, d)``; the building block of every posterior."""
        KDa = self.k(self.U, A)  # (..., n, a)
        chol = self.chol.expand(*KDa.shape[:-2], self.n, self.n)
        return torch.linalg.solve_triangular(chol, KDa, upper=False)

    def posterior(self, A: Tensor) -> tuple[Tensor, Tensor]:
        """Latent posterior mean and variance ``(..., a)`` at unit-cube points ``A (..., a, d)``."""
        mean = self.predictive_mean(A)
        V = self.whiten(A)
        var = (self.prior_variance(A) - (V * V).sum(-2)).clamp_min(1e-12 * self.outputscale)
        return mean, var

    def log_marginal_likelihood(self) -> float:
        """The log density of the training targets under the GP (standardised units): ``-1/2 (y - m)^T alpha
        - sum log diag(chol) - n/2 log(2 pi)`` from the stored factor (the evidence of these hyperparameters;
        gpytorch's ``ExactMarginalLogLikelihood`` is this divided by ``n``, without the priors)."""
        fit = 0.5 * float((self.y - self.mean) @ self.alpha)
        return -fit - float(torch.log(self.chol.diagonal()).sum()) - 0.5 * self.n * math.log(2 * math.pi)

    def loo_log_density(self) -> Tensor:
        """The leave-one-out predictive log density ``(n,)`` of each training target, in standardised units.

        The closed form of the exact GP (Rasmussen & Williams 2006, eq. 5.10-5.12): with ``Q = (K + Sigma)^-1``,
        the prediction of ``y_i`` from the other points has mean ``y_i - alpha_i / Q_ii`` and variance
        ``1 / Q_ii`` (of the noisy target): one inverse from the stored Cholesky factor, no refits.
        """
        q = torch.cholesky_inverse(self.chol).diagonal()
        var = 1.0 / q
        resid = self.alpha / q
        return -0.5 * (torch.log(2 * torch.pi * var) + resid * resid / var)
