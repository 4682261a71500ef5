"""The ``"polynomial"`` and ``"quadratic"`` structures: a polynomial in the one measurement variable.

The kernel ``s k_c(c, c') (z z' + o)^p`` is a stationary kernel over the controls times a polynomial kernel
over the measurement variable ``z`` (unit cube), so every function is a polynomial of degree ``p`` in ``z``
whose coefficients vary smoothly with the controls: sigma^2 of a quad scan is one of degree 2 for a thin
quad, 4 for a thick one. The factor in ``z`` has an exact ``p + 1``-feature map (:meth:`features`), so a
prior function is ``p + 1`` independent random-Fourier functions of the controls combined by it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from multipoint.model.kernels import gpytorch_kernel, kernel_matrix, spectral_frequencies
from multipoint.model.structures.base import (
    MeasurementStructure,
    ObservablePaths,
    control_and_measurement_dims,
    random_phases,
    register_structure,
    require_fitted,
    update_weights,
)


@register_structure
@dataclass
class PolynomialStructure(MeasurementStructure):
    """``s k_c(c, c') (z z' + offset)^power`` for one measurement variable ``z``.

    Attributes:
        kernel: the control kernel ``k_c``'s name. control_dims / measurement_dims: joint columns of each group.
        power: the degree ``p`` (``ModelConfig.measurement_degree``).
        offset: the fitted ``o``; lengthscale: ``(dc,)`` fitted control lengthscales; outputscale: ``s``.
    """

    name = "polynomial"

    kernel: str
    control_dims: list[int]
    measurement_dims: list[int]
    power: int = 2
    offset: float | None = None
    lengthscale: Tensor | None = None
    outputscale: float | None = None

    @classmethod
    def degree(cls, config) -> int:
        """The degree in the measurement variable that ``config`` asks for."""
        return config.measurement_degree

    @classmethod
    def for_observable(cls, domain, config, observable, measurement_features):
        ci, mi = control_and_measurement_dims(cls.name, domain)
        return cls(config.kernel, ci, mi, cls.degree(config))

    @property
    def lengthscale_dims(self) -> list[int]:
        return self.control_dims

    def covar_module(self, lengthscale_kwargs: dict):
        from gpytorch.kernels import PolynomialKernel, ScaleKernel
        from gpytorch.priors import LogNormalPrior

        base = gpytorch_kernel(self.kernel, **lengthscale_kwargs)  # smooth in the controls...
        base = base * PolynomialKernel(power=self.power, active_dims=self.measurement_dims)  # ...a polynomial in z
        covar = ScaleKernel(base, outputscale_prior=LogNormalPrior(0.0, 1.0))
        covar.outputscale = 1.0
        return covar

    def freeze(self, covar) -> "PolynomialStructure":
        stationary, poly = covar.base_kernel.kernels
        return self.fitted(
            offset=float(poly.offset.detach().reshape(-1)[0]),
            power=int(poly.power),
            lengthscale=stationary.lengthscale.detach().reshape(-1).to(torch.float64),
            outputscale=float(covar.outputscale.detach()),
        )

    def factor(self, A: Tensor, B: Tensor) -> Tensor:
        """``(a b + offset)^power`` for ``A (..., a, 1)``, ``B (..., b, 1)``: ``(..., a, b)``."""
        return (A @ B.transpose(-1, -2) + require_fitted(self.offset, "offset")) ** self.power

    def features(self, z: Tensor) -> Tensor:
        """Exact feature map ``(..., power + 1)`` of the factor, for ``z (..., 1)``.

        By the binomial theorem ``(z z' + o)^p = sum_i C(p, i) o^(p - i) (z z')^i``, so feature ``i`` is
        ``sqrt(C(p, i) o^(p - i)) z^i``.
        """
        z = z[..., 0]
        p, o = self.power, require_fitted(self.offset, "offset")
        return torch.stack([math.sqrt(math.comb(p, i) * o ** (p - i)) * z**i for i in range(p + 1)], -1)

    def k(self, A: Tensor, B: Tensor) -> Tensor:
        ci, mi = self.control_dims, self.measurement_dims
        lengthscale, outputscale = self._scales()
        kc = kernel_matrix(self.kernel, A[..., ci], B[..., ci], lengthscale, outputscale)
        return kc * self.factor(A[..., mi], B[..., mi])

    def prior_variance(self, A: Tensor) -> Tensor:
        z = A[..., self.measurement_dims[0]]
        return self._scales()[1] * (z * z + require_fitted(self.offset, "offset")) ** self.power

    def _scales(self) -> tuple[Tensor, float]:
        """The fitted control ``lengthscale (dc,)`` and ``outputscale``."""
        return require_fitted(self.lengthscale, "lengthscale"), require_fitted(self.outputscale, "outputscale")

    def hyperparameters(self) -> dict:
        return dict(polynomial_offset=self.offset, polynomial_degree=self.power)

    def pathwise(self, state, n_samples, n_features, generator, grid_dtype=torch.float64) -> "PolynomialPaths":
        return PolynomialPaths(state, n_samples, n_features, generator)  # small grid sums: always double

    def update_on_grid(self, state, Uc, Uz, ci, mi, v):
        # separable: k_c(c, c_n) (z z_n + o)^p
        Kc = kernel_matrix(self.kernel, Uc, state.U[:, ci], *self._scales())  # (S', C, n)
        Kz = self.factor(Uz, state.U[:, mi])  # (M, n)
        return (Kc * v.unsqueeze(1)) @ Kz.T


@register_structure
@dataclass
class QuadraticStructure(PolynomialStructure):
    """:class:`PolynomialStructure` of degree 2, whatever ``ModelConfig.measurement_degree`` says."""

    name = "quadratic"

    @classmethod
    def degree(cls, config) -> int:
        return 2


class PolynomialPaths(ObservablePaths):
    """Pathwise samples of a polynomial structure: ``f(c, z) = sum_k phi_k(z) g_k(c)``, each ``g_k`` ``F``
    random Fourier features of the control kernel, ``phi`` the exact features of the factor; the data
    update is exact."""

    def __init__(self, state, S: int, F: int, gen: torch.Generator):
        self.state = state
        q = state.structure
        if not isinstance(q, PolynomialStructure):
            raise TypeError(f"PolynomialPaths: a {type(q).__name__} state, expected a PolynomialStructure one")
        self.structure = q
        self.ci, self.mi = q.control_dims, q.measurement_dims
        self.W = spectral_frequencies(state.kernel, F, len(self.ci), state.lengthscale, gen)  # (F, dc)
        self.b = random_phases(F, gen)
        self.w = torch.randn(
            S, q.power + 1, F, generator=gen, dtype=torch.float64, device=gen.device
        )  # an RFF function per feature
        self.scale = math.sqrt(2.0 * state.outputscale / F)
        self.v = update_weights(state, self.prior(state.U.unsqueeze(0)), gen)

    def _g(self, Uc: Tensor) -> Tensor:
        """The ``p + 1`` control functions ``(S, ..., p + 1)`` at unit-cube controls ``Uc (S or 1, ..., dc)``."""
        phi_c = self.scale * torch.cos(Uc @ self.W.T + self.b)  # (S', ..., F)
        if phi_c.shape[0] == 1:
            return torch.einsum("...f,skf->s...k", phi_c[0], self.w)
        return torch.einsum("s...f,skf->s...k", phi_c, self.w)

    def prior(self, U: Tensor) -> Tensor:
        g = self._g(U[..., self.ci])  # (S, n, p + 1)
        return (g * self.structure.features(U[..., self.mi])).sum(-1)

    def prior_on_grid(self, Uc, Uz, ci, mi):
        return self._g(Uc) @ self.structure.features(Uz).T  # (S, C, p + 1) @ (p + 1, M)
