"""Batched, differentiable quad-scan fit in torch: many scans of both planes in one call.

Used inside the virtual objective, where the leading dimensions are ``(S, C)`` (posterior samples x
candidate controls) and ``N`` is the number of scan points. The model and weighting are those of
:mod:`multipoint_emittance.fit` (which the tests use as the oracle), solved here by Jacobi-scaled normal
equations so that everything is one batched 3x3 solve.

Failed fits (too few points, degenerate settings, not positive definite, waist outside the data) are NaN in
the values and never NaN in the gradients: every square root and solve sees a safe substitute where the fit
failed, so an optimiser can back-propagate through a batch that contains failures.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from . import twiss as tw
from .fit import _BMAG_GRID, PLANES
from .optics import ScanOptics

FIT_FAILURES = (
    "",
    "too few measurable points",
    "degenerate settings",
    "non-physical beam matrix",
    "waist beyond the scan range",
    "fit error above the limit",
)
"""Why a plane's fit failed, by the code in :attr:`BatchedFit.failure` (0: it did not): fewer than three valid
points; settings that do not determine the three beam-matrix elements; a fitted beam matrix that is not
positive definite; (``require_waist``) a fitted sigma^2(q) that does not turn inside the data's range;
(``max_relative_error``) a relative error of the emittance, estimated from the fit's own residuals, above the
limit (or no residual left to estimate it: three points)."""


@dataclass
class BatchedFit:
    """Fits of scans with leading shape ``B``; the last dimension of size 2 is the plane (x, y).

    Attributes:
        beam_matrix: ``(*B, 2, 3)`` (s11, s12, s22) at the quad entrance (m^2, m rad, rad^2).
        emittance, norm_emittance: ``(*B, 2)`` geometric and normalised emittance (m rad), NaN if failed.
        beta, alpha: ``(*B, 2)`` Twiss at the quad entrance.
        ok: ``(*B, 2)`` which plane fits succeeded.
        geometric_mean: ``(*B,)`` sqrt(eps_nx eps_ny) (m rad), NaN unless both planes succeeded.
        bmag: ``(*B, 2)`` match at the screen (NaN if not computed or no design Twiss).
        covariance: ``(*B, 2, 3, 3)`` covariance of the beam-matrix elements (only ``with_errors``).
        norm_emittance_err, geometric_mean_err: one-sigma errors (only ``with_errors``).
        failure: ``(*B, 2)`` int64, why each plane failed, an index into :data:`FIT_FAILURES` (0: it did not).
    """

    beam_matrix: Tensor
    emittance: Tensor
    norm_emittance: Tensor
    beta: Tensor
    alpha: Tensor
    ok: Tensor
    geometric_mean: Tensor
    bmag: Tensor
    covariance: Tensor | None = None
    norm_emittance_err: Tensor | None = None
    geometric_mean_err: Tensor | None = None
    failure: Tensor | None = None


def _plane_q(q_kg: Tensor, sig2: Tensor) -> Tensor:
    """Settings per plane ``(*B, 2, N)`` from ``(*B, N, 2)`` (per plane) or anything broadcastable to ``(*B, N)``."""
    if q_kg.shape == sig2.shape:
        return q_kg.transpose(-1, -2)
    try:
        q = q_kg.expand(sig2.shape[:-1])
    except RuntimeError:
        raise ValueError(
            f"q_kg: shape {tuple(q_kg.shape)}, expected {tuple(sig2.shape)} (per plane) or a shape broadcastable "
            f"to {tuple(sig2.shape[:-1])} (shared by both planes) to match sigma^2 {tuple(sig2.shape)}"
        ) from None
    return q.unsqueeze(-2).expand(*q.shape[:-1], 2, q.shape[-1])


def _rows(q: Tensor, optics: ScanOptics) -> Tensor:
    """Model rows ``(*B, 2, N, 3)`` for per-plane settings ``q (*B, 2, N)``."""
    per_plane = []
    for j, p in enumerate(PLANES):
        m = optics.matrices(q[..., j, :], p)
        r11, r12 = m[..., 0, 0], m[..., 0, 1]
        per_plane.append(torch.stack([r11 * r11, 2 * r11 * r12, r12 * r12], -1))
    return torch.stack(per_plane, -3)


def fit_batched(
    q_kg: Tensor,
    sig2: Tensor,
    optics: ScanOptics,
    inv_std: Tensor | None = None,
    mask: Tensor | None = None,
    require_waist: bool = True,
    with_bmag: bool = False,
    with_errors: bool = False,
    max_relative_error: float | None = None,
) -> BatchedFit:
    """Fit scans of both planes at once.

    Args:
        q_kg: ``(*B, N)`` settings shared by both planes, or ``(*B, N, 2)`` per plane (kG).
        sig2: ``(*B, N, 2)`` squared rms sizes (m^2).
        inv_std: ``(*B, N, 2)`` weights 1/std(sigma^2) (1/m^2); ``None``: uniform weights.
        mask: ``(*B, N, 2)`` booleans, which points each plane uses (default all finite ones).
        require_waist: fail where the fitted sigma^2(q) does not turn inside the data range.
        with_bmag: compute bmag (minimum over the quad range, or at the design setting).
        with_errors: propagate the parameter covariance (weights must then be 1/std).
        max_relative_error: fail a plane whose emittance's relative error exceeds this, the error being the
            covariance scaled by the residual variance ``chi^2 / (n - 3)`` (the weights' scale cancels): on
            noise-free sizes, as on a posterior sample, it measures how far sigma^2(q) is from the fit's model
            in the window, which is how :mod:`multipoint_emittance.fit` rates a noise-free scan. ``None``: no
            such check.

    Returns:
        :class:`BatchedFit`.
    """
    sig2 = torch.as_tensor(sig2, dtype=torch.float64)
    if sig2.ndim < 2 or sig2.shape[-1] != 2:
        raise ValueError(f"sig2: shape {tuple(sig2.shape)}, expected (..., N, 2)")
    q = _plane_q(torch.as_tensor(q_kg, dtype=torch.float64), sig2)  # (*B, 2, N)
    y = sig2.transpose(-1, -2)  # (*B, 2, N)
    valid = torch.isfinite(y) & torch.isfinite(q)
    if mask is not None:
        valid = valid & mask.transpose(-1, -2)
    w = torch.ones_like(y) if inv_std is None else torch.as_tensor(inv_std, dtype=torch.float64).transpose(-1, -2)
    w = torch.where(valid, w, torch.zeros_like(w))
    y = torch.where(valid, y, torch.zeros_like(y))
    q_safe = torch.where(valid, q, torch.zeros_like(q))
    A = _rows(q_safe, optics)  # (*B, 2, N, 3)
    Aw = A * w.unsqueeze(-1)
    G = Aw.transpose(-1, -2) @ Aw  # (*B, 2, 3, 3)
    rhs = (Aw * (y * w).unsqueeze(-1)).sum(-2)  # (*B, 2, 3)
    d = torch.sqrt(torch.diagonal(G, dim1=-2, dim2=-1).clamp_min(1e-300))
    Gs = G / (d.unsqueeze(-1) * d.unsqueeze(-2))
    n_valid = valid.sum(-1)
    # unit-diagonal Gs: its determinant is ~0 exactly when the settings do not determine three parameters
    rank_ok = (torch.linalg.det(Gs) > 1e-13) & (n_valid >= 3)
    eye = torch.eye(3, dtype=G.dtype, device=G.device).expand_as(Gs)
    Gs_safe = torch.where(rank_ok[..., None, None], Gs, eye)
    s = torch.linalg.solve(Gs_safe, (rhs / d).unsqueeze(-1)).squeeze(-1) / d  # (*B, 2, 3)

    det = s[..., 0] * s[..., 2] - s[..., 1] ** 2
    physical = (det > 0) & (s[..., 0] > 0)
    ok = rank_ok & physical
    turns = _turns_inside(q, valid, s, optics) if require_waist else torch.ones_like(ok)
    ok = ok & turns
    precise = torch.ones_like(ok)
    if max_relative_error is not None:
        precise = _residual_relative_error(A, y, w, s, Gs_safe, d, n_valid, ok).detach() <= max_relative_error
        ok = ok & precise
    code = torch.where(
        n_valid < 3,
        1,
        torch.where(~rank_ok, 2, torch.where(~physical, 3, torch.where(~turns, 4, torch.where(~precise, 5, 0)))),
    )
    s_safe = torch.where(ok.unsqueeze(-1), s, torch.tensor([1.0, 0.0, 1.0], dtype=s.dtype, device=s.device))
    eps_safe = torch.sqrt(s_safe[..., 0] * s_safe[..., 2] - s_safe[..., 1] ** 2)
    nan = torch.full_like(eps_safe, float("nan"))
    eps = torch.where(ok, eps_safe, nan)
    bg = optics.beta_gamma
    gm_safe = torch.sqrt(bg * eps_safe[..., 0] * bg * eps_safe[..., 1])
    both = ok.all(-1)
    out = BatchedFit(
        beam_matrix=s,
        emittance=eps,
        norm_emittance=bg * eps,
        beta=torch.where(ok, s_safe[..., 0] / eps_safe, nan),
        alpha=torch.where(ok, -s_safe[..., 1] / eps_safe, nan),
        ok=ok,
        geometric_mean=torch.where(both, gm_safe, torch.full_like(gm_safe, float("nan"))),
        bmag=torch.where(ok, _bmag(s_safe, optics), nan) if with_bmag else nan,
        failure=code,
    )
    if with_errors:
        Ginv = torch.linalg.inv(Gs_safe) / (d.unsqueeze(-1) * d.unsqueeze(-2))
        cov = torch.where(ok[..., None, None], Ginv, torch.full_like(Ginv, float("nan")))
        g = tw.twiss_jacobian(s_safe)["emittance"]
        # the errors from the safe substitutes (Ginv of a positive definite Gs_safe, s_safe), NaN-masked only at
        # the end: a NaN inside the product would make the gradients of the good planes NaN as well
        err_safe = bg * torch.sqrt(torch.einsum("...i,...ij,...j->...", g, Ginv, g))
        out.covariance, out.norm_emittance_err = cov, torch.where(ok, err_safe, nan)
        rel_safe = err_safe / (bg * eps_safe)
        gm_err_safe = gm_safe * 0.5 * torch.sqrt((rel_safe**2).sum(-1))
        out.geometric_mean_err = torch.where(both, gm_err_safe, torch.full_like(gm_err_safe, float("nan")))
    return out


def _residual_relative_error(
    A: Tensor, y: Tensor, w: Tensor, s: Tensor, Gs: Tensor, d: Tensor, n_valid: Tensor, ok: Tensor
) -> Tensor:
    """Relative error of the geometric emittance per plane ``(*B, 2)`` from the fit's residuals: the weighted
    normal equations' inverse scaled by ``chi^2 / (n - 3)`` and propagated through the emittance's Jacobian;
    ``inf`` where the fit failed or no residual is left (``n <= 3``). Shapes as in :func:`fit_batched`:
    ``A (*B, 2, N, 3)``, ``y, w (*B, 2, N)`` (zeros off the valid points), ``s (*B, 2, 3)``,
    ``Gs (*B, 2, 3, 3)`` (Jacobi-scaled, safe), ``d (*B, 2, 3)`` its scale, ``n_valid, ok (*B, 2)``."""
    with torch.no_grad():
        resid = ((A * s.unsqueeze(-2)).sum(-1) - y) * w  # (*B, 2, N), zero off the valid points
        dof = (n_valid - 3).to(s.dtype)
        scale = (resid**2).sum(-1) / dof.clamp_min(1.0)
        Ginv = torch.linalg.inv(Gs) / (d.unsqueeze(-1) * d.unsqueeze(-2))
        good = ok & (dof > 0)
        s_safe = torch.where(good.unsqueeze(-1), s, torch.tensor([1.0, 0.0, 1.0], dtype=s.dtype, device=s.device))
        g = tw.twiss_jacobian(s_safe)["emittance"]
        var = torch.einsum("...i,...ij,...j->...", g, Ginv, g) * scale
        eps = torch.sqrt(s_safe[..., 0] * s_safe[..., 2] - s_safe[..., 1] ** 2)
        rel = torch.sqrt(var.clamp_min(0.0)) / eps
        return torch.where(good, rel, torch.full_like(rel, float("inf")))


def _turns_inside(q: Tensor, valid: Tensor, s: Tensor, optics: ScanOptics) -> Tensor:
    """Whether the fitted sigma^2(q) falls at the lowest valid setting and rises at the highest, ``(*B, 2)``."""
    inf = torch.full_like(q, float("inf"))
    lo = torch.where(valid, q, inf).amin(-1).detach()
    hi = torch.where(valid, q, -inf).amax(-1).detach()
    span = torch.where(hi > lo, hi - lo, torch.ones_like(hi))
    lo = torch.where(hi > lo, lo, torch.zeros_like(lo))
    h = 1e-3 * span
    ends = torch.stack([lo, lo + h, lo + span - h, lo + span], -1)  # (*B, 2, 4)
    curve = (_rows(ends, optics) * s.detach().unsqueeze(-2)).sum(-1)
    return (curve[..., 1] < curve[..., 0]) & (curve[..., 3] > curve[..., 2])


def _bmag(s: Tensor, optics: ScanOptics) -> Tensor:
    """bmag ``(*B, 2)`` of beam matrices ``s (*B, 2, 3)``: at the design setting, else the best over the range."""
    if optics.design_twiss is None:
        return torch.full(s.shape[:-1], float("nan"), dtype=s.dtype, device=s.device)
    if optics.design_quad_kg is not None:
        grid = torch.tensor([optics.design_quad_kg], dtype=torch.float64, device=s.device)
    else:
        grid = torch.linspace(*optics.quad_bounds_kg, _BMAG_GRID, dtype=torch.float64, device=s.device)
    per_plane = []
    for j, p in enumerate(PLANES):
        T = tw.propagation_matrix(optics.matrices(grid, p))  # (G, 3, 3)
        s_screen = torch.einsum("gik,...k->...gi", T, s[..., j, :])
        per_plane.append(tw.bmag(s_screen, *optics.design_twiss[p]).amin(-1))
    return torch.stack(per_plane, -1)
