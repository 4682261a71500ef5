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

With ``residual`` (``ModelConfig.quadratic_residual``) the factor is ``(a . a' + o)^2 + c k_q(a, a')``, ``k_q``
the same stationary kernel over the chosen controls with lengthscales of its own: every function is then the
quadratic plus a smooth function of every variable, whose share ``c`` the fit decides. Where the observable is
quadratic in those controls only in part (a thick lens, a surrogate that learned it approximately) the data
can say so.
"""

from __future__ import annotations

import copy
import functools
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


@functools.cache
def centred_quadratic_kernel_class():
    """The gpytorch kernel ``(a . a' + o)^2``, ``a = 2 x - 1`` over its active dims (built on first use: gpytorch
    is imported lazily, as by every structure; one class, so that the fit's plain loss recognises it)."""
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
        residual: whether the factor has the stationary residual ``c k_q``; residual_scale: the fitted ``c``;
        residual_lengthscale: ``(len(quadratic_dims),)`` fitted lengthscales of ``k_q``.
    """

    name = "quadratic_controls"
    fast_map_loss = True  # without the residual; with it the kernel is not the covered kind and gpytorch's loss stays

    kernel: str
    quadratic_dims: list[int]
    smooth_dims: list[int]
    control_dims: list[int]
    offset: float | None = None
    lengthscale: Tensor | None = None
    outputscale: float | None = None
    residual: bool = False
    residual_scale: float | None = None
    residual_lengthscale: Tensor | None = None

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
        return cls(config.kernel, quadratic, smooth, list(domain.control_index), residual=config.quadratic_residual)

    @property
    def lengthscale_dims(self) -> list[int]:
        return self.smooth_dims

    def covar_module(self, lengthscale_kwargs: dict):
        from gpytorch.kernels import ScaleKernel
        from gpytorch.priors import LogNormalPrior

        from multipoint.model.kernels import gpytorch_kernel

        factor = centred_quadratic_kernel_class()(active_dims=self.quadratic_dims)
        if self.residual:
            # the same lengthscale prior and bounds over the chosen controls (copies: a module has one parent);
            # ScaleKernel calls its base kernel's forward, so the active dims are the ScaleKernel's
            kwargs = {
                k: copy.deepcopy(v) for k, v in lengthscale_kwargs.items() if k not in ("ard_num_dims", "active_dims")
            }
            stationary_q = gpytorch_kernel(self.kernel, ard_num_dims=len(self.quadratic_dims), **kwargs)
            residual = ScaleKernel(
                stationary_q, active_dims=self.quadratic_dims, outputscale_prior=LogNormalPrior(math.log(0.1), 1.0)
            )
            residual.outputscale = 0.1
            factor = factor + residual
        base = gpytorch_kernel(self.kernel, **lengthscale_kwargs) * factor
        covar = ScaleKernel(base, outputscale_prior=LogNormalPrior(0.0, 1.0))
        covar.outputscale = 1.0
        return covar

    def freeze(self, covar) -> "QuadraticControlsStructure":
        stationary, factor = covar.base_kernel.kernels
        fitted: dict = {}
        if self.residual:
            factor, residual = factor.kernels
            fitted.update(
                residual_scale=float(residual.outputscale.detach()),
                residual_lengthscale=residual.base_kernel.lengthscale.detach().reshape(-1).to(torch.float64),
            )
        return self.fitted(
            offset=float(factor.offset.detach().reshape(-1)[0]),
            lengthscale=stationary.lengthscale.detach().reshape(-1).to(torch.float64),
            outputscale=float(covar.outputscale.detach()),
            **fitted,
        )

    def with_scaled_lengthscales(
        self, control_factor: float, measurement_factor: float, control_dims: Sequence[int]
    ) -> "QuadraticControlsStructure":
        """A fitted copy with the smooth part's lengthscales over controls ``control_factor`` times this one's and
        over the measurement variables ``measurement_factor`` times (the quadratic factor has none; the
        residual's, over controls, ``control_factor`` times)."""
        lengthscale = require_fitted(self.lengthscale, "lengthscale")
        scale = torch.tensor(
            [control_factor if i in control_dims else measurement_factor for i in self.smooth_dims],
            dtype=lengthscale.dtype,
            device=lengthscale.device,
        )
        if not self.residual:
            return self.fitted(lengthscale=lengthscale * scale)
        residual_lengthscale = require_fitted(self.residual_lengthscale, "residual_lengthscale")
        return self.fitted(lengthscale=lengthscale * scale, residual_lengthscale=residual_lengthscale * control_factor)

    def centred(self, U: Tensor) -> Tensor:
        """The quadratic controls centred on their box, ``a = 2 u - 1``: ``(..., q)`` for ``U (..., d)``."""
        return 2.0 * U[..., self.quadratic_dims] - 1.0

    def factor(self, A: Tensor, B: Tensor) -> Tensor:
        """``(a . b + offset)^2`` (``+ c k_q(a, b)`` with the residual) for unit-cube points ``A (..., a, d)``,
        ``B (..., b, d)``: ``(..., a, b)``."""
        a, b = self.centred(A), self.centred(B)
        out = (a @ b.transpose(-1, -2) + require_fitted(self.offset, "offset")) ** 2
        if self.residual:
            q = self.quadratic_dims
            c = require_fitted(self.residual_scale, "residual_scale")
            ls = require_fitted(self.residual_lengthscale, "residual_lengthscale")
            out = out + kernel_matrix(self.kernel, A[..., q], B[..., q], ls, c)
        return out

    def features(self, U: Tensor) -> Tensor:
        """Exact feature map ``(..., 1 + q + q (q + 1) / 2)`` of the factor's quadratic part (the whole factor
        without the residual) at unit-cube points ``U (..., d)``.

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
        c = require_fitted(self.residual_scale, "residual_scale") if self.residual else 0.0
        return self._scales()[1] * (((a * a).sum(-1) + require_fitted(self.offset, "offset")) ** 2 + c)

    def _scales(self) -> tuple[Tensor, float]:
        """The fitted smooth ``lengthscale (len(smooth_dims),)`` and ``outputscale``."""
        return require_fitted(self.lengthscale, "lengthscale"), require_fitted(self.outputscale, "outputscale")

    def hyperparameters(self) -> dict:
        out = dict(quadratic_offset=self.offset, quadratic_dims=list(self.quadratic_dims))
        if self.residual:
            ls = require_fitted(self.residual_lengthscale, "residual_lengthscale")
            out.update(residual_scale=self.residual_scale, residual_lengthscale=ls.tolist())
        return out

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
    features of the quadratic factor; the data update is exact. With the residual, ``+ h(x)``: ``F`` random
    Fourier features of the stationary kernel over every variable (lengthscales ``lengthscale`` over the smooth
    ones, ``residual_lengthscale`` over the chosen controls; their own frequencies, phases and weights).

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
        self._w_lo: Tensor | None = None  # w in the grid's dtype (_w_in)
        self.scale = math.sqrt(2.0 * state.outputscale / F)
        self.residual: tuple[Tensor, Tensor, Tensor, float] | None = None  # (W (F, d), b (F,), w (S, F), scale)
        if q.residual:
            # a product of stationary kernels over disjoint variables: its frequencies are independent draws
            W = torch.zeros(F, state.U.shape[1], dtype=torch.float64, device=gen.device)
            W[:, q.smooth_dims] = spectral_frequencies(state.kernel, F, len(q.smooth_dims), state.lengthscale, gen)
            ls_q = require_fitted(q.residual_lengthscale, "residual_lengthscale")
            W[:, q.quadratic_dims] = spectral_frequencies(state.kernel, F, len(q.quadratic_dims), ls_q, gen)
            b = random_phases(F, gen)
            w = torch.randn(S, F, generator=gen, dtype=torch.float64, device=gen.device)
            c = require_fitted(q.residual_scale, "residual_scale")
            self.residual = (W, b, w, math.sqrt(2.0 * state.outputscale * c / F))
        self.v = update_weights(state, self.prior(state.U.unsqueeze(0)), gen)

    def _weights_at(self, U: Tensor, dtype: torch.dtype = torch.float64) -> Tensor:
        """Each sample's feature weights at points ``U (S or 1, ..., d)``: ``sum_k psi_k w[s, k]``, ``(S, ..., F)``,
        in ``dtype`` (the sum too: on a grid the weights are ``S C F`` numbers, and the grid's feature sums are
        in ``grid_dtype`` anyway)."""
        psi = self.structure.features(U).to(dtype)  # (S', ..., P)
        w = self.w if dtype == self.w.dtype else self._w_in(dtype)
        if psi.shape[0] == 1:
            return torch.einsum("...p,spf->s...f", psi[0], w)
        return torch.einsum("s...p,spf->s...f", psi, w)

    def _w_in(self, dtype: torch.dtype) -> Tensor:
        """The weights ``w (S, P, F)`` in ``dtype``, converted once."""
        if self._w_lo is None or self._w_lo.dtype != dtype:
            self._w_lo = self.w.to(dtype)
        return self._w_lo

    def prior(self, U: Tensor) -> Tensor:
        S, _, F = self.w.shape
        chunk = max(1, MAX_BLOCK // (S * F))
        r = self.structure.smooth_dims
        parts = []
        for i in range(0, U.shape[1], chunk):
            Ui = U[:, i : i + chunk]
            phi = self.scale * torch.cos(Ui[..., r] @ self.W.T + self.b)  # (S', c, F)
            part = (phi * self._weights_at(Ui)).sum(-1)  # (S, c)
            if self.residual is not None:
                W, b, w, scale = self.residual
                part = part + scale * (torch.cos(Ui @ W.T + b) * w.unsqueeze(1)).sum(-1)
            parts.append(part)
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
        w = self._weights_at(Uc_full, lo)  # (S, C, F)
        prior = split_phase_features(a.to(lo), w, torch.cos(bz).to(lo), torch.sin(bz).to(lo))  # (S, C, M)
        prior = self.scale * prior.to(torch.float64)
        if self.residual is not None:  # a stationary function of every variable: its phases split as well
            W, b, wr, scale = self.residual
            ar, bzr = (Uc @ W[:, ci].T + b).to(lo), Uz @ W[:, mi].T
            residual = split_phase_features(ar, wr.to(lo).unsqueeze(1), torch.cos(bzr).to(lo), torch.sin(bzr).to(lo))
            prior = prior + scale * residual.to(torch.float64)
        return prior
