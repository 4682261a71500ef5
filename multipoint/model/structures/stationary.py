"""The ``"stationary"`` structure: one stationary ARD kernel over every joint variable (the paper's model).

Assumes only smoothness, in the controls and the measurement variables alike. Its prior functions are random
Fourier features of the kernel's spectral density; on a control x setting grid their phases split as
``a(c) + b(z)``, so ``cos(a + b) = cos a cos b - sin a sin b`` turns the feature sum into two matrix
products, and the RBF kernel of the data update factorises over the two groups of variables.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from multipoint.model.kernels import gpytorch_kernel, kernel_matrix, spectral_frequencies
from multipoint.model.structures.base import (
    MAX_BLOCK,
    MeasurementStructure,
    ObservablePaths,
    random_phases,
    register_structure,
    require_fitted,
    split_phase_features,
    update_weights,
)


@register_structure
@dataclass
class StationaryStructure(MeasurementStructure):
    """``s k(x, x')`` over every joint variable, ``k`` the ``kernel`` with ARD lengthscales ``(d,)``.

    Attributes:
        kernel: ``"rbf"``, ``"matern52"`` or ``"matern32"``.
        lengthscale: ``(d,)`` fitted lengthscales (unit cube); outputscale: the fitted variance ``s``.
    """

    name = "stationary"
    fast_map_loss = True

    kernel: str
    lengthscale: Tensor | None = None
    outputscale: float | None = None

    @classmethod
    def for_observable(cls, domain, config, observable, measurement_features):
        return cls(config.kernel)

    def covar_module(self, lengthscale_kwargs: dict):
        from gpytorch.kernels import ScaleKernel
        from gpytorch.priors import LogNormalPrior

        covar = ScaleKernel(
            gpytorch_kernel(self.kernel, **lengthscale_kwargs), outputscale_prior=LogNormalPrior(0.0, 1.0)
        )
        covar.outputscale = 1.0
        return covar

    def freeze(self, covar) -> "StationaryStructure":
        return self.fitted(
            lengthscale=covar.base_kernel.lengthscale.detach().reshape(-1).to(torch.float64),
            outputscale=float(covar.outputscale.detach()),
        )

    def k(self, A: Tensor, B: Tensor) -> Tensor:
        lengthscale, outputscale = self._scales()
        return kernel_matrix(self.kernel, A, B, lengthscale, outputscale)

    def prior_variance(self, A: Tensor) -> Tensor:
        return torch.full(A.shape[:-1], self._scales()[1], dtype=A.dtype, device=A.device)

    def _scales(self) -> tuple[Tensor, float]:
        """The fitted ``lengthscale (d,)`` and ``outputscale``."""
        return require_fitted(self.lengthscale, "lengthscale"), require_fitted(self.outputscale, "outputscale")

    def pathwise(self, state, n_samples, n_features, generator, grid_dtype=torch.float64) -> "StationaryPaths":
        return StationaryPaths(state, n_samples, n_features, generator, grid_dtype)

    def update_on_grid(self, state, Uc, Uz, ci, mi, v):
        if self.kernel != "rbf":
            return super().update_on_grid(state, Uc, Uz, ci, mi, v)
        # separable: exp(-r_c^2/2) exp(-r_z^2/2)
        lengthscale, outputscale = self._scales()
        Kc = kernel_matrix("rbf", Uc, state.U[:, ci], lengthscale[ci], outputscale)  # (S', C, n)
        Kz = kernel_matrix("rbf", Uz, state.U[:, mi], lengthscale[mi], 1.0)  # (M, n)
        return (Kc * v.unsqueeze(1)) @ Kz.T


class StationaryPaths(ObservablePaths):
    """Pathwise samples of a stationary GP: ``F`` random Fourier features over every variable plus the data update.

    ``grid_dtype``: precision of the feature sums in :meth:`prior_on_grid` (the phases stay double).
    """

    _z_cache: tuple[list[int], Tensor, Tensor, Tensor] | None = None  # the last settings' (mi, Uz, cos, sin)

    def __init__(self, state, S: int, F: int, gen: torch.Generator, grid_dtype: torch.dtype = torch.float64):
        self.state = state
        self.grid_dtype = grid_dtype
        d = state.U.shape[1]
        self.W = spectral_frequencies(state.kernel, F, d, state.lengthscale, gen)  # (F, d)
        self.b = random_phases(F, gen)  # (F,)
        self.w = torch.randn(S, F, generator=gen, dtype=torch.float64, device=gen.device)  # (S, F)
        self.scale = math.sqrt(2.0 * state.outputscale / F)
        self.v = update_weights(state, self._prior_shared(state.U), gen)

    def _features(self, U: Tensor) -> Tensor:
        return self.scale * torch.cos(U @ self.W.T + self.b)

    def _prior_shared(self, U: Tensor) -> Tensor:
        """Prior part at points ``U (n, d)`` shared by all samples: ``(S, n)``."""
        out = []
        chunk = max(1, MAX_BLOCK // self.W.shape[0])
        for i in range(0, U.shape[0], chunk):
            out.append(self._features(U[i : i + chunk]) @ self.w.T)  # (c, S)
        return torch.cat(out, 0).T

    def prior(self, U: Tensor) -> Tensor:
        if U.shape[0] == 1:
            return self._prior_shared(U[0])
        S, F = self.w.shape
        chunk = max(1, MAX_BLOCK // (S * F))
        parts = []
        for i in range(0, U.shape[1], chunk):
            Ui = U[:, i : i + chunk]
            parts.append((self._features(Ui) * self.w.unsqueeze(1)).sum(-1))  # (S, c)
        return torch.cat(parts, 1)

    def __call__(self, U: Tensor) -> Tensor:
        st = self.state
        prior = self.prior(U)
        if U.shape[0] == 1:  # shared points: features once, then one matmul for all samples
            update = self.v @ st.k(st.U, U[0])  # (S, n_data) @ (n_data, n)
        else:
            update = torch.einsum("snk,sk->sn", st.k(U, st.U), self.v)  # (S, n, n_data) . (S, n_data)
        f = st.mean + prior + update
        return st.y_mean + st.y_std * f

    def _setting_features(self, Uz: Tensor, mi: list[int]) -> tuple[Tensor, Tensor]:
        """``cos`` and ``sin`` ``(M, F)`` of the settings' phases, in ``grid_dtype``. A scan evaluates the same
        settings grid at every refinement step of the minimiser: the last grid's are kept and reused."""
        key = self._z_cache
        if (
            key is not None
            and key[0] == mi
            and key[1].shape == Uz.shape
            and key[1].device == Uz.device
            and not Uz.requires_grad
            and torch.equal(key[1], Uz)
        ):
            return key[2], key[3]
        bz = Uz @ self.W[:, mi].T  # (M, F)
        cos_z, sin_z = torch.cos(bz).to(self.grid_dtype), torch.sin(bz).to(self.grid_dtype)
        if not Uz.requires_grad:
            self._z_cache = (list(mi), Uz.detach().clone(), cos_z, sin_z)
        return cos_z, sin_z

    def prior_on_grid(self, Uc: Tensor, Uz: Tensor, ci: list[int], mi: list[int]) -> Tensor:
        # the phases are formed in double, then rounded to grid_dtype before cos/sin: float32 trigonometry is
        # ~4x faster, and on the emittance samples (phases up to 8 rad) the prior's error stays at the float32
        # sums' own: at most 1.5e-6 of its std (1.35e-6 with double cos/sin), median 1.7e-7
        a = (Uc @ self.W[:, ci].T + self.b).to(self.grid_dtype)  # (S', C, F); .to() is a no-op in double
        lo = self.grid_dtype
        w = self.w.to(lo).unsqueeze(1)  # (S, 1, F)
        cos_z, sin_z = self._setting_features(Uz, mi)
        S, C, M, F = self.w.shape[0], a.shape[1], cos_z.shape[0], cos_z.shape[1]
        if a.shape[0] == 1 and M < C:
            # controls shared by all samples, more of them than settings: weigh the settings' features instead
            # of the controls' ((S, M, F) products, not (S, C, F)) and do one (C, F) x (F, S M) product
            cos_w, sin_w = (w * cos_z).reshape(S * M, F), (w * sin_z).reshape(S * M, F)
            prior = (torch.cos(a[0]) @ cos_w.T - torch.sin(a[0]) @ sin_w.T).reshape(C, S, M).transpose(0, 1)
        else:
            prior = split_phase_features(a, w, cos_z, sin_z)  # (S, C, M)
        return self.scale * prior.to(torch.float64)
