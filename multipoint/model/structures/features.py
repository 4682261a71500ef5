"""The ``"features"`` structure: known features of the one measurement variable, unknown functions of the controls.

Every function is ``sum_i phi_i(z) g_i(c)`` with ``phi`` the problem's measurement features
(``MultipointProblem.measurement_features``) and each ``g_i`` its own GP over the controls: the problem knows
how an observable depends on the measurement variable up to a few unknown functions of the controls (a beam
size squared at a screen is linear in the three beam-matrix elements at the scan quad, whatever the optics).
The kernel is ``sum_i s_i k_c(c, c'; l_i) phi_i(z) phi_i(z')``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import torch
from torch import Tensor

from multipoint.model.kernels import gpytorch_kernel, kernel_matrix, spectral_frequencies
from multipoint.model.structures.base import (
    MAX_BLOCK,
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
class FeatureStructure(MeasurementStructure):
    """``k = sum_i s_i k_c(c, c'; l_i) phi_i(z) phi_i(z')`` for one measurement variable ``z``.

    Attributes:
        kernel: the control kernels' name.
        features: physical settings ``(..., dm)`` -> this observable's features ``(..., F)``.
        lower, upper: ``(dm,)`` measurement bounds (to map the unit cube back to physical settings).
        scale: ``(F,)`` each feature's largest magnitude over the measurement range (features are divided by
            it, so the output scales of the ``g_i`` are comparable).
        control_dims / measurement_dims: joint columns of each group.
        lengthscales: ``(F, dc)`` fitted per-feature control lengthscales (unit cube); outputscales: ``(F,)``.
        The structure's ``lengthscale`` is ``lengthscales``, its ``outputscale`` the sum of ``outputscales``.
    """

    name = "features"

    kernel: str
    features: Callable[[Tensor], Tensor]
    lower: Tensor
    upper: Tensor
    scale: Tensor
    control_dims: list[int]
    measurement_dims: list[int]
    lengthscales: Tensor | None = None
    outputscales: Tensor | None = None

    @classmethod
    def for_observable(cls, domain, config, observable, measurement_features):
        if measurement_features is None:
            raise ValueError(f"model measurement_kernel={cls.name!r} needs the problem's measurement_features")
        control_and_measurement_dims(cls.name, domain)
        return cls.for_domain(config.kernel, domain, _select(measurement_features, observable))

    @classmethod
    def for_domain(cls, kernel: str, domain, features: Callable[[Tensor], Tensor]) -> "FeatureStructure":
        """The structure of one observable's ``features`` over ``domain`` (scales from a 257-point grid)."""
        lo, hi = domain.measurement_bounds
        grid = lo + torch.linspace(0, 1, 257, dtype=torch.float64).unsqueeze(-1) * (hi - lo)
        phi = torch.as_tensor(features(grid), dtype=torch.float64)
        if phi.ndim != 2 or phi.shape[0] != grid.shape[0] or not torch.isfinite(phi).all():
            raise ValueError(
                f"measurement_features: {tuple(phi.shape)} values on {grid.shape[0]} settings, "
                "expected finite (M, F) per observable"
            )
        scale = phi.abs().amax(0)
        if (scale <= 0).any():
            raise ValueError(
                f"measurement_features: feature(s) {(scale <= 0).nonzero().flatten().tolist()} "
                "vanish over the whole measurement range"
            )
        return cls(kernel, features, lo, hi, scale, list(domain.control_index), list(domain.measurement_index))

    @property
    def n_features(self) -> int:
        return self.scale.shape[0]

    @property
    def lengthscale_dims(self) -> list[int]:
        return self.control_dims

    def with_scaled_lengthscales(
        self, control_factor: float, measurement_factor: float, control_dims: Sequence[int]
    ) -> "FeatureStructure":
        """A fitted copy with every feature's control lengthscales ``control_factor`` times this one's (the
        features themselves have no lengthscale: ``measurement_factor`` is ignored)."""
        return self.fitted(lengthscales=require_fitted(self.lengthscales, "lengthscales") * control_factor)

    @property
    def lengthscale(self) -> Tensor | None:
        return self.lengthscales

    @property
    def outputscale(self) -> float:
        return float(self._scales()[1].sum())

    def _scales(self) -> tuple[Tensor, Tensor]:
        """The fitted ``lengthscales (F, dc)`` and ``outputscales (F,)``."""
        return require_fitted(self.lengthscales, "lengthscales"), require_fitted(self.outputscales, "outputscales")

    def phi(self, Uz: Tensor) -> Tensor:
        """Scaled features ``(..., F)`` at unit-cube settings ``Uz (..., dm)``."""
        return self.features(self.lower + Uz * (self.upper - self.lower)) / self.scale

    def covar_module(self, lengthscale_kwargs: dict):
        """A sum over features of (scaled control kernel) x ``phi_i phi_i'``."""
        from gpytorch.kernels import AdditiveKernel, Kernel, ScaleKernel
        from gpytorch.priors import LogNormalPrior

        structure = self

        class FeatureColumn(Kernel):
            """``phi_i(z) phi_i(z')``: a rank-one kernel over the measurement variable (no parameters)."""

            is_stationary = False

            def __init__(self, index: int, **kwargs):
                super().__init__(**kwargs)
                self.index = index

            def forward(self, x1, x2, diag=False, last_dim_is_batch=False, **params):
                a, b = structure.phi(x1)[..., self.index], structure.phi(x2)[..., self.index]
                return a * b if diag else a.unsqueeze(-1) * b.unsqueeze(-2)

        parts = []
        for i in range(self.n_features):
            scaled = ScaleKernel(
                gpytorch_kernel(self.kernel, **lengthscale_kwargs), outputscale_prior=LogNormalPrior(0.0, 1.0)
            )
            scaled.outputscale = 1.0 / self.n_features
            parts.append(scaled * FeatureColumn(i, active_dims=self.measurement_dims))
        return AdditiveKernel(*parts)

    def freeze(self, covar) -> "FeatureStructure":
        scaled = [part.kernels[0] for part in covar.kernels]
        return self.fitted(
            lengthscales=torch.stack([k.base_kernel.lengthscale.detach().reshape(-1) for k in scaled]).to(
                torch.float64
            ),
            outputscales=torch.stack([k.outputscale.detach().reshape(()) for k in scaled]).to(torch.float64),
        )

    def k(self, A: Tensor, B: Tensor) -> Tensor:
        pa, pb = self.phi(A[..., self.measurement_dims]), self.phi(B[..., self.measurement_dims])
        Ac, Bc = A[..., self.control_dims], B[..., self.control_dims]
        lengthscales, outputscales = self._scales()
        out = torch.zeros((), dtype=A.dtype, device=A.device)  # what adding to 0.0 gives, typed as a tensor
        for i in range(self.n_features):  # F is a handful: loop over features, batched over everything else
            kc = kernel_matrix(self.kernel, Ac, Bc, lengthscales[i], outputscales[i])
            out = out + kc * pa[..., :, i : i + 1] * pb[..., i].unsqueeze(-2)
        return out

    def prior_variance(self, A: Tensor) -> Tensor:
        phi = self.phi(A[..., self.measurement_dims])
        return (phi * phi * self._scales()[1]).sum(-1)

    def hyperparameters(self) -> dict:
        return dict(feature_outputscales=self._scales()[1].tolist())

    def pathwise(self, state, n_samples, n_features, generator, grid_dtype=torch.float64) -> "FeaturePaths":
        return FeaturePaths(state, n_samples, n_features, generator)  # small grid sums: always double

    def update_on_grid(self, state, Uc, Uz, ci, mi, v):
        # sum_i phi_i(z) [sum_n s_i k_c(c, c_n; l_i) phi_i(z_n) v[s, n]]
        phi_z, phi_n = self.phi(Uz), self.phi(state.U[:, mi])  # (M, P), (n, P)
        lengthscales, outputscales = self._scales()
        hs = []
        for i in range(self.n_features):
            Kc = kernel_matrix(self.kernel, Uc, state.U[:, ci], lengthscales[i], outputscales[i])  # (S', C, n)
            wv = phi_n[:, i] * v  # (S, n)
            hs.append((Kc @ wv.unsqueeze(-1)).squeeze(-1) if Kc.shape[0] == v.shape[0] else (Kc[0] @ wv.T).T)
        h = torch.stack(hs, -1)  # (S, C, P)
        return h @ phi_z.T


class FeaturePaths(ObservablePaths):
    """Pathwise samples of a features structure: ``f(c, z) = sum_i phi_i(z) g_i(c)``, each ``g_i`` ``F`` random
    Fourier features with its own lengthscales and output scale; the data update is exact."""

    def __init__(self, state, S: int, F: int, gen: torch.Generator):
        self.state = state
        ff = state.structure
        if not isinstance(ff, FeatureStructure):
            raise TypeError(f"FeaturePaths: a {type(ff).__name__} state, expected a FeatureStructure one")
        self.structure = ff
        lengthscales, outputscales = ff._scales()
        self.ci, self.mi = ff.control_dims, ff.measurement_dims
        P = ff.n_features
        self.W = torch.stack(
            [spectral_frequencies(state.kernel, F, len(self.ci), lengthscales[i], gen) for i in range(P)]
        )  # (P, F, dc)
        self.b = random_phases(F, gen, P)
        self.w = torch.randn(S, P, F, generator=gen, dtype=torch.float64, device=gen.device)
        self.amp = (2.0 * outputscales / F).sqrt()  # (P,)
        self.v = update_weights(state, self.prior(state.U.unsqueeze(0)), gen)

    def _g(self, Uc: Tensor) -> Tensor:
        """The ``P`` control functions ``(S, ..., P)`` at unit-cube controls ``Uc (S or 1, ..., dc)``."""
        P, F = self.b.shape
        flat = Uc.reshape(Uc.shape[0], -1, Uc.shape[-1])  # (S', N, dc)
        chunk = max(1, MAX_BLOCK // (self.w.shape[0] * P * F))
        out = []
        for i in range(0, flat.shape[1], chunk):  # bounded memory: S x chunk x P x F at once
            phase = torch.einsum("snd,pfd->snpf", flat[:, i : i + chunk], self.W) + self.b
            cos = torch.cos(phase)
            g = (
                torch.einsum("snpf,spf->snp", cos.expand(self.w.shape[0], *cos.shape[1:]), self.w)
                if cos.shape[0] == 1
                else torch.einsum("snpf,spf->snp", cos, self.w)
            )
            out.append(g * self.amp)
        return torch.cat(out, 1).reshape(self.w.shape[0], *Uc.shape[1:-1], P)

    def prior(self, U: Tensor) -> Tensor:
        g = self._g(U[..., self.ci])  # (S, n, P)
        return (g * self.structure.phi(U[..., self.mi])).sum(-1)

    def prior_on_grid(self, Uc, Uz, ci, mi):
        return self._g(Uc) @ self.structure.phi(Uz).T  # (S, C, P) @ (P, M)


def _select(features: Callable[[Tensor], Tensor], j: int) -> Callable[[Tensor], Tensor]:
    """Observable ``j``'s features ``(..., F)`` from a problem's ``(..., m, F)`` feature function."""
    return lambda z: torch.as_tensor(features(z), dtype=torch.float64)[..., j, :]
