"""Posterior function samples of the observable model.

:class:`PathwiseSamples` draws ``S`` functions from the GP posterior by Matheron's rule (pathwise
conditioning): a prior function built from random Fourier features plus a data-dependent update,

    f_s(x) = mean + phi(x)^T w_s + k(x, U) (K + Sigma)^-1 (y - mean - phi(U)^T w_s - eps_s),

with ``Sigma`` the noise covariance of the data and ``eps_s ~ N(0, Sigma)``, so sample ``s`` is one fixed function: the same at a point whatever batch it is evaluated in, and
whenever. That is what lets an adaptive procedure choose later points from earlier answers.

:class:`PosteriorMean` has the same interface and evaluates the posterior mean.

Both are function batches in the sense of :mod:`multipoint.virtual`: ``f(X)`` with ``X (S, n, d)`` or
``X (1, n, d)`` (the same points for every sample, computed once) returns ``(S, n, m)``, physical units.
"""

from __future__ import annotations

import math
from typing import Literal

import torch
from torch import Tensor

from .kernels import kernel_matrix, spectral_frequencies
from .model import ExactGPState, ObservableModel

# bound on doubles materialised at once by one feature block (S x chunk x F): ~128 MB
_MAX_BLOCK = 1 << 24
_GRID_DTYPES = {"double": torch.float64, "single": torch.float32}


class PathwiseSamples:
    """``n_samples`` pathwise posterior samples of every observable of a fitted :class:`ObservableModel`.

    Args:
        model: fitted observable model.
        n_samples: ``S``.
        n_features: random Fourier features of the prior part (its approximation error falls as
            ``1/sqrt(n_features)``; the data update is exact).
        seed: fixes the frequencies, the weights and the noise draws.
        grid_precision: ``"double"``, or ``"single"`` for the feature sums of :meth:`scan_grid` (stationary
            kernels): the features are computed in double and their products with the weights summed in
            float32, about twice as fast. A sample's values then differ from pointwise evaluation by ~1e-7 of
            its prior scale (float32 rounding over ``n_features`` terms), far below any model noise.
    """

    def __init__(self, model: ObservableModel, n_samples: int, n_features: int = 1024, seed: int = 0,
                 grid_precision: Literal["double", "single"] = "double"):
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
        gen = torch.Generator().manual_seed(int(seed))
        self._parts = [_pathwise_class(s)(s, n_samples, n_features, gen) for s in model.states]
        for part in self._parts:
            if isinstance(part, _PathwiseObservable):  # the other kinds' grid sums are small: always double
                part.grid_dtype = _GRID_DTYPES[grid_precision]

    def __call__(self, X: Tensor) -> Tensor:
        """Values ``(S, n, m)`` at joint points ``X (S, n, d)`` or ``(1, n, d)``, physical units."""
        if X.ndim != 3 or X.shape[0] not in (1, self.n_samples) or X.shape[-1] != self.domain.d:
            raise ValueError(
                f"X: shape {tuple(X.shape)}, expected ({self.n_samples}, n, {self.domain.d}) or (1, n, {self.domain.d})")
        U = self.domain.to_unit(X)
        return torch.stack([p(U) for p in self._parts], -1)

    def scan_grid(self, controls: Tensor, settings: Tensor) -> Tensor:
        """Values ``(S, C, M, m)`` on the product of controls ``(S or 1, C, dc)`` and settings ``(M, dm)``.

        Equal to calling the samples on every joint point (control, setting), but exploits the product
        structure: with phases ``a(c) + b(z)``, ``cos(a + b) = cos a cos b - sin a sin b`` turns the feature
        sum into two batched matmuls, and the RBF kernel of the data update factorises over the two groups of
        variables. The trigonometric work drops from ``S C M F`` to ``(S C + M) F``.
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


class _PathwiseObservable:
    """Pathwise samples of one observable, in physical units."""

    grid_dtype = torch.float64  # of the feature sums in scan_grid (PathwiseSamples' grid_precision)

    def __init__(self, state: ExactGPState, S: int, F: int, gen: torch.Generator):
        self.state = state
        d = state.U.shape[1]
        self.W = spectral_frequencies(state.kernel, F, d, state.lengthscale, gen)  # (F, d)
        self.b = 2 * math.pi * torch.rand(F, generator=gen, dtype=torch.float64)  # (F,)
        self.w = torch.randn(S, F, generator=gen, dtype=torch.float64)  # (S, F)
        self.scale = math.sqrt(2.0 * state.outputscale / F)
        self.v = _update_weights(state, self._prior_shared(state.U), gen)

    def _features(self, U: Tensor) -> Tensor:
        return self.scale * torch.cos(U @ self.W.T + self.b)

    def _prior_shared(self, U: Tensor) -> Tensor:
        """Prior part at points ``U (n, d)`` shared by all samples: ``(S, n)``."""
        out = []
        chunk = max(1, _MAX_BLOCK // self.W.shape[0])
        for i in range(0, U.shape[0], chunk):
            out.append(self._features(U[i:i + chunk]) @ self.w.T)  # (c, S)
        return torch.cat(out, 0).T

    def __call__(self, U: Tensor) -> Tensor:
        """Physical values ``(S, n)`` at unit-cube points ``U (S or 1, n, d)``."""
        st = self.state
        S, F = self.w.shape
        if U.shape[0] == 1:  # shared points: features once, then one matmul for all samples
            prior = self._prior_shared(U[0])  # (S, n)
            update = self.v @ st.k(st.U, U[0])  # (S, n_data) @ (n_data, n)
        else:
            chunk = max(1, _MAX_BLOCK // (S * F))
            parts = []
            for i in range(0, U.shape[1], chunk):
                Ui = U[:, i:i + chunk]
                parts.append((self._features(Ui) * self.w.unsqueeze(1)).sum(-1))  # (S, c)
            prior = torch.cat(parts, 1)
            update = torch.einsum("snk,sk->sn", st.k(U, st.U), self.v)  # (S, n, n_data) . (S, n_data)
        f = st.mean + prior + update
        return st.y_mean + st.y_std * f


    def scan_grid(self, Uc: Tensor, Uz: Tensor, ci: list[int], mi: list[int]) -> Tensor:
        """Physical values ``(S, C, M)`` on unit-cube controls ``Uc (S or 1, C, dc)`` x settings ``Uz (M, dm)``."""
        st = self.state
        a = Uc @ self.W[:, ci].T + self.b  # (S', C, F)
        bz = Uz @ self.W[:, mi].T  # (M, F)
        lo = self.grid_dtype  # the phases stay double; .to() is a no-op in double precision
        w = self.w.to(lo).unsqueeze(1)  # (S, 1, F)
        cos_a, sin_a, cos_z, sin_z = (t.to(lo) for t in (torch.cos(a), torch.sin(a), torch.cos(bz), torch.sin(bz)))
        S, C, M, F = self.w.shape[0], a.shape[1], bz.shape[0], bz.shape[1]
        if a.shape[0] == 1 and M < C:
            # controls shared by all samples, more of them than settings: weigh the settings' features instead
            # of the controls' ((S, M, F) products, not (S, C, F)) and do one (C, F) x (F, S M) product
            cos_w, sin_w = (w * cos_z).reshape(S * M, F), (w * sin_z).reshape(S * M, F)
            prior = (cos_a[0] @ cos_w.T - sin_a[0] @ sin_w.T).reshape(C, S, M).transpose(0, 1)
        else:
            prior = (cos_a * w) @ cos_z.T - (sin_a * w) @ sin_z.T  # (S, C, M)
        prior = self.scale * prior.to(torch.float64)
        update = _data_update_on_grid(st, Uc, Uz, ci, mi, self.v)
        return st.y_mean + st.y_std * (st.mean + prior + update)


class _PathwisePolynomialObservable:
    """Pathwise samples of a GP with kernel ``k_c(c, c') (z z' + o)^p``: ``f(c, z) = sum_k phi_k(z) g_k(c)``.

    The factor in ``z`` has an exact ``p + 1``-feature map ``phi(z)`` (:meth:`PolynomialFactor.features`), so a
    prior sample is ``p + 1`` independent random-Fourier functions ``g_k`` of the controls combined by ``phi``;
    the data update is exact as for :class:`_PathwiseObservable`.
    """

    def __init__(self, state: ExactGPState, S: int, F: int, gen: torch.Generator):
        self.state = state
        q = state.polynomial
        self.ci, self.mi = q.control_dims, q.measurement_dims
        self.W = spectral_frequencies(state.kernel, F, len(self.ci), state.lengthscale, gen)  # (F, dc)
        self.b = 2 * math.pi * torch.rand(F, generator=gen, dtype=torch.float64)
        self.w = torch.randn(S, q.power + 1, F, generator=gen, dtype=torch.float64)  # an RFF function per feature
        self.scale = math.sqrt(2.0 * state.outputscale / F)
        self.v = _update_weights(state, self._prior(state.U.unsqueeze(0)), gen)

    def _g(self, Uc: Tensor) -> Tensor:
        """The ``p + 1`` control functions ``(S, ..., p + 1)`` at unit-cube controls ``Uc (S or 1, ..., dc)``."""
        phi_c = self.scale * torch.cos(Uc @ self.W.T + self.b)  # (S', ..., F)
        if phi_c.shape[0] == 1:
            return torch.einsum("...f,skf->s...k", phi_c[0], self.w)
        return torch.einsum("s...f,skf->s...k", phi_c, self.w)

    def _prior(self, U: Tensor) -> Tensor:
        """Prior part ``(S, n)`` at unit-cube points ``U (S or 1, n, d)``."""
        g = self._g(U[..., self.ci])  # (S, n, p + 1)
        return (g * self.state.polynomial.features(U[..., self.mi])).sum(-1)

    def __call__(self, U: Tensor) -> Tensor:
        st = self.state
        K = st.k(U, st.U)  # (S or 1, n, n_data)
        update = (K[0] @ self.v.T).T if U.shape[0] == 1 else torch.einsum("snk,sk->sn", K, self.v)
        return st.y_mean + st.y_std * (st.mean + self._prior(U) + update)

    def scan_grid(self, Uc: Tensor, Uz: Tensor, ci: list[int], mi: list[int]) -> Tensor:
        st = self.state
        prior = self._g(Uc) @ st.polynomial.features(Uz).T  # (S, C, p + 1) @ (p + 1, M)
        update = _data_update_on_grid(st, Uc, Uz, ci, mi, self.v)
        return st.y_mean + st.y_std * (st.mean + prior + update)


class _PathwiseFeatureObservable(_PathwisePolynomialObservable):
    """Pathwise samples of a ``"features"`` GP: ``f(c, z) = sum_i phi_i(z) g_i(c)``, ``g_i`` independent.

    Each ``g_i`` is a random-Fourier prior function with its own lengthscales and output scale; the data
    update is exact as for :class:`_PathwiseObservable`.
    """

    def __init__(self, state: ExactGPState, S: int, F: int, gen: torch.Generator):
        self.state = state
        ff = state.features
        self.ci, self.mi = ff.control_dims, ff.measurement_dims
        P = ff.n_features
        self.W = torch.stack([spectral_frequencies(state.kernel, F, len(self.ci), ff.lengthscales[i], gen)
                              for i in range(P)])  # (P, F, dc)
        self.b = 2 * math.pi * torch.rand(P, F, generator=gen, dtype=torch.float64)
        self.w = torch.randn(S, P, F, generator=gen, dtype=torch.float64)
        self.amp = (2.0 * ff.outputscales / F).sqrt()  # (P,)
        self.v = _update_weights(state, self._prior(state.U.unsqueeze(0)), gen)

    def _g(self, Uc: Tensor) -> Tensor:
        """The ``P`` control functions ``(S, ..., P)`` at unit-cube controls ``Uc (S or 1, ..., dc)``."""
        P, F = self.b.shape
        flat = Uc.reshape(Uc.shape[0], -1, Uc.shape[-1])  # (S', N, dc)
        chunk = max(1, _MAX_BLOCK // (self.w.shape[0] * P * F))
        out = []
        for i in range(0, flat.shape[1], chunk):  # bounded memory: S x chunk x P x F at once
            phase = torch.einsum("snd,pfd->snpf", flat[:, i:i + chunk], self.W) + self.b
            cos = torch.cos(phase)
            g = (torch.einsum("snpf,spf->snp", cos.expand(self.w.shape[0], *cos.shape[1:]), self.w)
                 if cos.shape[0] == 1 else torch.einsum("snpf,spf->snp", cos, self.w))
            out.append(g * self.amp)
        return torch.cat(out, 1).reshape(self.w.shape[0], *Uc.shape[1:-1], P)

    def _prior(self, U: Tensor) -> Tensor:
        g = self._g(U[..., self.ci])  # (S, n, P)
        return (g * self.state.features.phi(U[..., self.mi])).sum(-1)

    def scan_grid(self, Uc: Tensor, Uz: Tensor, ci: list[int], mi: list[int]) -> Tensor:
        st = self.state
        prior = self._g(Uc) @ st.features.phi(Uz).T  # (S, C, P) @ (P, M)
        update = _data_update_on_grid(st, Uc, Uz, ci, mi, self.v)
        return st.y_mean + st.y_std * (st.mean + prior + update)


def _update_weights(state: ExactGPState, prior_at_data: Tensor, gen: torch.Generator) -> Tensor:
    """Matheron's data-update weights ``(S, n) = (K + Sigma)^-1 (y - mean - prior(U) - eps)``, one solve for all S.

    ``prior_at_data (S, n)`` is each prior sample at the training inputs; ``eps ~ N(0, Sigma)`` is drawn here.
    """
    S = prior_at_data.shape[0]
    eps = state.train_noise.sqrt() * torch.randn(S, state.n, generator=gen, dtype=torch.float64)
    resid = (state.y - state.mean).unsqueeze(0) - prior_at_data - eps
    return torch.cholesky_solve(resid.T, state.chol).T


def _pathwise_class(state: ExactGPState) -> type:
    if state.features is not None:
        return _PathwiseFeatureObservable
    return _PathwiseObservable if state.polynomial is None else _PathwisePolynomialObservable


def _data_update_on_grid(st: ExactGPState, Uc: Tensor, Uz: Tensor, ci: list[int], mi: list[int],
                         v: Tensor) -> Tensor:
    """``sum_n k((c, z), U_n) v[s, n]`` on a control x setting grid: ``(S, C, M)``; ``v`` is ``(S, n)``."""
    ff = st.features
    if ff is not None:  # sum_i phi_i(z) [sum_n s_i k_c(c, c_n; l_i) phi_i(z_n) v[s, n]]
        phi_z, phi_n = ff.phi(Uz), ff.phi(st.U[:, mi])  # (M, P), (n, P)
        hs = []
        for i in range(ff.n_features):
            Kc = kernel_matrix(st.kernel, Uc, st.U[:, ci], ff.lengthscales[i], ff.outputscales[i])  # (S', C, n)
            wv = phi_n[:, i] * v  # (S, n)
            hs.append((Kc @ wv.unsqueeze(-1)).squeeze(-1) if Kc.shape[0] == v.shape[0] else (Kc[0] @ wv.T).T)
        h = torch.stack(hs, -1)  # (S, C, P)
        return h @ phi_z.T
    if st.polynomial is not None:  # separable: k_c(c, c_n) (z z_n + o)^p
        Kc = kernel_matrix(st.kernel, Uc, st.U[:, ci], st.lengthscale, st.outputscale)  # (S', C, n)
        Kz = st.polynomial.factor(Uz, st.U[:, mi])  # (M, n)
        return (Kc * v.unsqueeze(1)) @ Kz.T
    if st.kernel == "rbf":  # separable: exp(-r_c^2/2) exp(-r_z^2/2)
        Kc = kernel_matrix("rbf", Uc, st.U[:, ci], st.lengthscale[ci], st.outputscale)  # (S', C, n)
        Kz = kernel_matrix("rbf", Uz, st.U[:, mi], st.lengthscale[mi], 1.0)  # (M, n)
        return (Kc * v.unsqueeze(1)) @ Kz.T
    S1, C, _ = Uc.shape
    M = Uz.shape[0]
    U = torch.empty(S1, C, M, st.U.shape[1], dtype=Uc.dtype)
    U[..., ci] = Uc.unsqueeze(2).expand(S1, C, M, len(ci))
    U[..., mi] = Uz.expand(S1, C, M, len(mi))
    K = st.k(U.reshape(S1, C * M, -1), st.U)  # (S', C M, n)
    if S1 == v.shape[0]:
        out = (K @ v.unsqueeze(-1)).squeeze(-1)  # (S, C M)
    else:
        out = (K[0] @ v.T).T  # shared points: (S, C M)
    return out.reshape(-1, C, M)


class PosteriorMean:
    """The posterior mean of a fitted :class:`ObservableModel` as a function batch of any size."""

    def __init__(self, model: ObservableModel, n_samples: int = 1):
        if not model.fitted:
            raise RuntimeError("PosteriorMean: the model is not fitted")
        self.model = model
        self.n_samples = n_samples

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
