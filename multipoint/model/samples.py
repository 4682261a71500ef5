"""Posterior function samples of the observable model.

:class:`PathwiseSamples` draws ``S`` functions from the GP posterior by Matheron's rule (pathwise
conditioning): a prior function built from random Fourier features (and, for a structured GP, the exact
features of its measurement structure, :mod:`multipoint.model.structures`) plus a data-dependent update,

    f_s(x) = mean + phi(x)^T w_s + k(x, U) (K + Sigma)^-1 (y - mean - phi(U)^T w_s - eps_s),

with ``Sigma`` the noise covariance of the data and ``eps_s ~ N(0, Sigma)``, so sample ``s`` is one fixed function:
the same at a point whatever batch it is evaluated in, and
whenever. That is what lets an adaptive procedure choose later points from earlier answers.

:class:`PosteriorMean` has the same interface and evaluates the posterior mean.

Both are function batches in the sense of :mod:`multipoint.contract.virtual`: ``f(X)`` with ``X (S, n, d)`` or
``X (1, n, d)`` (the same points for every sample, computed once) returns ``(S, n, m)``, physical units.
"""

from __future__ import annotations

from typing import Literal

import torch
from torch import Tensor

from multipoint.model.observable import ObservableModel

_GRID_DTYPES = {"double": torch.float64, "single": torch.float32}


class PathwiseSamples:
    """``n_samples`` pathwise posterior samples of every observable of a fitted :class:`ObservableModel`.

    Args:
        model: fitted observable model.
        n_samples: ``S``.
        n_features: random Fourier features of the prior part (its approximation error falls as
            ``1/sqrt(n_features)``; the data update is exact).
        seed: fixes the frequencies, the weights and the noise draws.
        grid_precision: ``"double"``, or ``"single"`` for the feature sums of :meth:`scan_grid` (the
            ``"stationary"`` structure; the others' grid sums are small and stay double): the features are
            computed in double and their products with the weights summed in float32, about twice as fast. A
            sample's values then differ from pointwise evaluation by ~1e-7 of its prior scale (float32
            rounding over ``n_features`` terms), far below any model noise.

    Each observable's prior functions and data update are its measurement structure's
    (:meth:`multipoint.model.structures.MeasurementStructure.pathwise`).
    """

    def __init__(
        self,
        model: ObservableModel,
        n_samples: int,
        n_features: int = 1024,
        seed: int = 0,
        grid_precision: Literal["double", "single"] = "double",
    ):
        if n_samples < 1:
            raise ValueError(f"n_samples={n_samples}: expected at least 1")
        if n_features < 1:
            raise ValueError(f"n_features={n_features}: expected at least 1")
        if grid_precision not in _GRID_DTYPES:
            raise ValueError(f"grid_precision={grid_precision!r}: expected 'double' or 'single'")
        if not model.fitted:
            raise RuntimeError("PathwiseSamples: the model is not fitted")
        self.model = model
        self.domain = model.domain
        self.n_samples = n_samples
        self.n_features = n_features
        self.device = model.device
        gen = torch.Generator(device=model.device).manual_seed(int(seed))
        self._parts = [
            s.structure.pathwise(s, n_samples, n_features, gen, _GRID_DTYPES[grid_precision]) for s in model.states
        ]

    def __call__(self, X: Tensor) -> Tensor:
        """Values ``(S, n, m)`` at joint points ``X (S, n, d)`` or ``(1, n, d)``, physical units."""
        if X.ndim != 3 or X.shape[0] not in (1, self.n_samples) or X.shape[-1] != self.domain.d:
            raise ValueError(
                f"X: shape {tuple(X.shape)}, expected ({self.n_samples}, n, {self.domain.d}) or (1, n, {self.domain.d})"
            )
        U = self.domain.to_unit(X)
        return torch.stack([p(U) for p in self._parts], -1)

    def scan_grid(self, controls: Tensor, settings: Tensor) -> Tensor:
        """Values ``(S, C, M, m)`` on the product of controls ``(S or 1, C, dc)`` and settings ``(M, dm)``.

        Equal to calling the samples on every joint point (control, setting), but exploits the product
        structure where the measurement structure has one: for a stationary kernel, with phases
        ``a(c) + b(z)``, ``cos(a + b) = cos a cos b - sin a sin b`` turns the feature sum into two batched
        matmuls (the trigonometric work drops from ``S C M F`` to ``(S C + M) F``), and the RBF kernel of the
        data update factorises over the two groups of variables.
        """
        dom = self.domain
        if controls.ndim != 3 or controls.shape[0] not in (1, self.n_samples) or controls.shape[-1] != dom.dc:
            raise ValueError(f"controls: shape {tuple(controls.shape)}, expected ({self.n_samples} or 1, C, {dom.dc})")
        if settings.ndim != 2 or settings.shape[-1] != dom.dm:
            raise ValueError(f"settings: shape {tuple(settings.shape)}, expected (M, {dom.dm})")
        Uc = dom.controls_to_unit(controls)
        lo, hi = dom.measurement_bounds.to(settings)
        Uz = (settings - lo) / (hi - lo)
        ci, mi = list(dom.control_index), list(dom.measurement_index)
        return torch.stack([p.scan_grid(Uc, Uz, ci, mi) for p in self._parts], -1)


class PosteriorMean:
    """The posterior mean of a fitted :class:`ObservableModel` as a function batch of any size."""

    def __init__(self, model: ObservableModel, n_samples: int = 1):
        if not model.fitted:
            raise RuntimeError("PosteriorMean: the model is not fitted")
        self.model = model
        self.n_samples = n_samples
        self.device = model.device

    def __call__(self, X: Tensor) -> Tensor:
        if X.ndim != 3 or X.shape[-1] != self.model.domain.d:
            raise ValueError(f"X: shape {tuple(X.shape)}, expected (S, n, {self.model.domain.d})")
        U = self.model.domain.to_unit(X)
        outs = []
        for st in self.model.states:
            mu = st.mean + st.k(U, st.U) @ st.alpha
            outs.append(st.y_mean + st.y_std * mu)
        out = torch.stack(outs, -1)
        if out.shape[0] == 1 and self.n_samples > 1:
            out = out.expand(self.n_samples, -1, -1)
        return out
