"""The ``"quadratic_controls"`` structure: every function a quadratic polynomial in some of the controls.

The kernel ``s k(x_r, x_r') (a . a' + o)^2`` is a stationary ARD kernel over the other variables ``x_r`` (the
rest of the controls and the measurement variables) times a polynomial kernel of degree 2 over the chosen
controls, centred on their box (``a = 2 u - 1`` for unit-cube ``u``, so ``a`` is in ``[-1, 1]``). Every function
is then ``sum_k psi_k(a) g_k(x_r)``: a quadratic polynomial in the chosen controls (jointly: products of two
of them included) whose coefficients ``g_k`` vary smoothly with the rest.

Why: a stationary kernel's prior says little about curvature along a control it finds long (its second
derivative has prior variance ``~ s / l^4``), so when noise hides a shallow bowl its model is nearly linear
along the control and its minimum sits at a bound. A quadratic prior has the bowl's curvature as a free
coefficient. Where a control is known to enter the observable quadratically it is the right prior: the
square of a beam size at a screen is a quadratic form in the strength of a thin quadrupole upstream (linear
transport, ``Sigma_screen = M Sigma_0 M^T`` with ``M`` linear in a thin lens's strength; any accelerator text,
e.g. Wiedemann, *Particle Accelerator Physics*, ch. on beam matrices).

The factor's exact feature map has ``1 + q + q (q + 1) / 2`` features for ``q`` chosen controls
(:meth:`QuadraticControlsStructure.features`); a prior function is that many random-Fourier functions of the
other variables, sharing their frequencies, combined by it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import torch
from torch import Tensor

from multipoint.model.kernels import kernel_matrix, spectral_frequencies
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


def centred_quadratic_kernel_class():
    """The gpytorch kernel ``(a . a' + o)^2``, ``a = 2 x - 1`` over its active dims (built on first use: gpytorch
    is imported lazily, as by every structure)."""
    from gpytorch.constraints import Positive
    from gpytorch.kernels import Kernel

    class CentredQuadraticKernel(Kernel):
        """``(a . a' + offset)^2`` with ``a = 2 x - 1`` (unit-cube ``x`` centred on the box, in ``[-1, 1]``)."""

        has_lengthscale = False

        def __init__(self, **kwargs):
            super().__init__(**kwargs)
            self.register_parameter("raw_offset", torch.nn.Parameter(torch.zeros(*self.batch_shape, 1)))
            self.register_constraint("raw_offset", Positive())
            self.initialize(offset=1.0)

        @property
        def offset(self) -> Tensor:
            return self.raw_offset_constraint.transform(self.raw_offset)

        @offset.setter
        def offset(self, value) -> None:
            value = torch.as_tensor(value, dtype=self.raw_offset.dtype, device=self.raw_offset.device)
            self.initialize(raw_offset=self.raw_offset_constraint.inverse_transform(value.expand_as(self.raw_offset)))

        def forward(self, x1, x2, diag=False, last_dim_is_batch=False, **params):
            a1, a2 = 2.0 * x1 - 1.0, 2.0 * x2 - 1.0
            o = self.offset.view(*self.batch_shape, 1, 1)
            if diag:
                return ((a1 * a2).sum(-1) + o[..., 0]) ** 2
            return (a1 @ a2.transpose(-1, -2) + o) ** 2

    return CentredQuadraticKernel


@register_structure
@dataclass
class QuadraticControlsStructure(MeasurementStructure):
    """``s k(x_r, x_r') (a . a' + offset)^2``: quadratic in the controls ``quadratic_dims``, smooth in the rest.

    Attributes:
        kernel: the stationary kernel's name, over ``smooth_dims``.
        quadratic_dims / smooth_dims: joint columns of the quadratic controls and of every other variable.
        control_dims: every control's joint column (the roughness of :meth:`with_scaled_lengthscales`).
        offset: the fitted ``o``; lengthscale: ``(len(smooth_dims),)`` fitted lengthscales; outputscale: ``s``.
    """

    name = "quadratic_controls"

    kernel: str
    quadratic_dims: list[int]
    smooth_dims: list[int]
    control_dims: list[int]
    offset: float | None = None
    lengthscale: Tensor | None = None
    outputscale: float | None = None

    @classmethod
    def for_observable(cls, domain, config, observable, measurement_features):
        names = list(config.quadratic_controls or [])
        if not names:
            raise ValueError(
                "measurement_kernel='quadratic_controls': needs quadratic_controls, the names of the controls "
                f"every function is quadratic in (some of {', '.join(domain.control_names)})"
            )
        unknown = [n for n in names if n not in domain.control_names]
        if unknown:
            raise ValueError(
                f"quadratic_controls={names!r}: {unknown} are not controls; expected some of "
                f"{', '.join(domain.control_names)}"
            )
        quadratic = [domain.names.index(n) for n in names]
        smooth = [i for i in range(domain.d) if i not in quadratic]
        return cls(config.kernel, quadratic, smooth, list(domain.control_index))

    @property
    def lengthscale_dims(self) -> list[int]:
        return self.smooth_dims

    def covar_module(self, lengthscale_kwargs: dict):
        from gpytorch.kernels import ScaleKernel
        from gpytorch.priors import LogNormalPrior

        from multipoint.model.kernels import gpytorch_kernel

        quadratic = centred_quadratic_kernel_class()(active_dims=self.quadratic_dims)
        base = gpytorch_kernel(self.kernel, **lengthscale_kwargs) * quadratic
        covar = ScaleKernel(base, outputscale_prior=LogNormalPrior(0.0, 1.0))
        covar.outputscale = 1.0
        return covar

    def freeze(self, covar) -> "QuadraticControlsStructure":
        stationary, quadratic = covar.base_kernel.kernels
        return self.fitted(
            offset=float(quadratic.offset.detach().reshape(-1)[0]),
            lengthscale=stationary.lengthscale.detach().reshape(-1).to(torch.float64),
            outputscale=float(covar.outputscale.detach()),
        )

    def with_scaled_lengthscales(
        self, control_factor: float, measurement_factor: float, control_dims: Sequence[int]
    ) -> "QuadraticControlsStructure":
        """A fitted copy with the smooth part's lengthscales over controls ``control_factor`` times this one's and
        over the measurement variables ``measurement_factor`` times (the quadratic factor has none)."""
        lengthscale = require_fitted(self.lengthscale, "lengthscale")
        scale = torch.tensor(
            [control_factor if i in control_dims else measurement_factor for i in self.smooth_dims],
            dtype=lengthscale.dtype,
            device=lengthscale.device,
        )
        return self.fitted(lengthscale=lengthscale * scale)

    def centred(self, U: Tensor) -> Tensor:
        """The quadratic controls centred on their box, ``a = 2 u - 1``: ``(..., q)`` for ``U (..., d)``."""
        return 2.0 * U[..., self.quadratic_dims] - 1.0

    def factor(self, A: Tensor, B: Tensor) -> Tensor:
        """``(a . b + offset)^2`` for unit-cube points ``A (..., a, d)``, ``B (..., b, d)``: ``(..., a, b)``."""
        a, b = self.centred(A), self.centred(B)
        return (a @ b.transpose(-1, -2) + require_fitted(self.offset, "offset")) ** 2

    def features(self, U: Tensor) -> Tensor:
        """Exact feature map ``(..., 1 + q + q (q + 1) / 2)`` of the factor at unit-cube points ``U (..., d)``.

        ``(a . b + o)^2 = o^2 + 2 o sum_j a_j b_j + sum_j a_j^2 b_j^2 + 2 sum_{i<j} a_i a_j b_i b_j``, so the
        features are ``o``, ``sqrt(2 o) a_j``, ``a_j^2`` and ``sqrt(2) a_i a_j``.
        """
        a = self.centred(U)
        o = require_fitted(self.offset, "offset")
        q = a.shape[-1]
        parts = [torch.full_like(a[..., :1], o), math.sqrt(2.0 * o) * a, a * a]
        pairs = [(i, j) for i in range(q) for j in range(i + 1, q)]
        if pairs:
            i, j = zip(*pairs)
            parts.append(math.sqrt(2.0) * a[..., list(i)] * a[..., list(j)])
        return torch.cat(parts, -1)

    def k(self, A: Tensor, B: Tensor) -> Tensor:
        lengthscale, outputscale = self._scales()
        r = self.smooth_dims
        return kernel_matrix(self.kernel, A[..., r], B[..., r], lengthscale, outputscale) * self.factor(A, B)

    def prior_variance(self, A: Tensor) -> Tensor:
        a = self.centred(A)
        return self._scales()[1] * ((a * a).sum(-1) + require_fitted(self.offset, "offset")) ** 2

    def _scales(self) -> tuple[Tensor, float]:
        """The fitted smooth ``lengthscale (len(smooth_dims),)`` and ``outputscale``."""
        return require_fitted(self.lengthscale, "lengthscale"), require_fitted(self.outputscale, "outputscale")

    def hyperparameters(self) -> dict:
        return dict(quadratic_offset=self.offset, quadratic_dims=list(self.quadratic_dims))

    def pathwise(self, state, n_samples, n_features, generator, grid_dtype=torch.float64) -> "QuadraticControlsPaths":
        return QuadraticControlsPaths(state, n_samples, n_features, generator, grid_dtype)

    def controls_embedded(self, Uc: Tensor, ci: list[int], d: int) -> tuple[Tensor, list[int], dict[int, int]]:
        """Controls ``Uc (..., C, len(ci))`` placed in joint points ``(..., C, d)`` (other columns 0: the
        quadratic factor reads the controls alone), the smooth controls among ``ci`` in its order, and each
        smooth variable's position in ``smooth_dims`` (its lengthscale and frequency column)."""
        pos = {c: k for k, c in enumerate(self.smooth_dims)}
        full = torch.zeros(*Uc.shape[:-1], d, dtype=Uc.dtype, device=Uc.device)
        full[..., ci] = Uc
        return full, [i for i in ci if i in pos], pos

    def update_on_grid(self, state, Uc, Uz, ci, mi, v):
        if self.kernel != "rbf":
            return super().update_on_grid(state, Uc, Uz, ci, mi, v)
        # separable when the stationary kernel is a product over variables (RBF): controls' part times settings'
        lengthscale, outputscale = self._scales()
        Uc_full, rc, pos = self.controls_embedded(Uc, ci, state.U.shape[1])
        Kc = kernel_matrix(
            "rbf", Uc_full[..., rc], state.U[:, rc], lengthscale[[pos[i] for i in rc]], outputscale
        ) * self.factor(Uc_full, state.U)  # (S', C, n)
        Kz = kernel_matrix("rbf", Uz, state.U[:, mi], lengthscale[[pos[i] for i in mi]], 1.0)  # (M, n)
        return (Kc * v.unsqueeze(1)) @ Kz.T


class QuadraticControlsPaths(ObservablePaths):
    """Pathwise samples of :class:`QuadraticControlsStructure`: ``f = sum_k psi_k(a) g_k(x_r)``, each ``g_k`` ``F``
    random Fourier features of the stationary kernel (frequencies shared, weights independent), ``psi`` the exact
    features of the quadratic factor; the data update is exact.

    ``grid_dtype``: precision of the feature sums in :meth:`prior_on_grid` (the phases stay double).
    """

    def __init__(self, state, S: int, F: int, gen: torch.Generator, grid_dtype: torch.dtype = torch.float64):
        self.state = state
        q = state.structure
        if not isinstance(q, QuadraticControlsStructure):
            raise TypeError(f"QuadraticControlsPaths: a {type(q).__name__} state, expected QuadraticControlsStructure")
        self.structure = q
        self.grid_dtype = grid_dtype
        n_psi = q.features(state.U[:1]).shape[-1]
        self.W = spectral_frequencies(state.kernel, F, len(q.smooth_dims), state.lengthscale, gen)  # (F, r)
        self.b = random_phases(F, gen)  # (F,)
        self.w = torch.randn(S, n_psi, F, generator=gen, dtype=torch.float64, device=gen.device)  # (S, P, F)
        self.scale = math.sqrt(2.0 * state.outputscale / F)
        self.v = update_weights(state, self.prior(state.U.unsqueeze(0)), gen)

    def _weights_at(self, U: Tensor) -> Tensor:
        """Each sample's feature weights at points ``U (S or 1, ..., d)``: ``sum_k psi_k w[s, k]``, ``(S, ..., F)``."""
        psi = self.structure.features(U)  # (S', ..., P)
        if psi.shape[0] == 1:
            return torch.einsum("...p,spf->s...f", psi[0], self.w)
        return torch.einsum("s...p,spf->s...f", psi, self.w)

    def prior(self, U: Tensor) -> Tensor:
        S, _, F = self.w.shape
        chunk = max(1, MAX_BLOCK // (S * F))
        r = self.structure.smooth_dims
        parts = []
        for i in range(0, U.shape[1], chunk):
            Ui = U[:, i : i + chunk]
            phi = self.scale * torch.cos(Ui[..., r] @ self.W.T + self.b)  # (S', c, F)
            parts.append((phi * self._weights_at(Ui)).sum(-1))  # (S, c)
        return torch.cat(parts, 1)

    def prior_on_grid(self, Uc: Tensor, Uz: Tensor, ci: list[int], mi: list[int]) -> Tensor:
        q = self.structure
        if not set(ci).isdisjoint(mi) or not set(q.quadratic_dims) <= set(ci):
            return super().prior_on_grid(Uc, Uz, ci, mi)
        # the phases split as a(c) + b(z) over the smooth variables, and psi depends on the controls alone
        Uc_full, rc, pos = q.controls_embedded(Uc, ci, self.state.U.shape[1])
        a = Uc_full[..., rc] @ self.W[:, [pos[i] for i in rc]].T + self.b  # (S', C, F)
        bz = Uz @ self.W[:, [pos[i] for i in mi]].T  # (M, F)
        lo = self.grid_dtype
        w = self._weights_at(Uc_full).to(lo)  # (S, C, F)
        prior = split_phase_features(a.to(lo), w, torch.cos(bz).to(lo), torch.sin(bz).to(lo))  # (S, C, M)
        return self.scale * prior.to(torch.float64)
