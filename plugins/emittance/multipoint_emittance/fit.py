"""Quad-scan emittance fit with propagated errors (numpy, float64).

Model, per plane: sigma_i^2 = (M_i Sigma0 M_i^T)_11 = r11^2 s11 + 2 r11 r12 s12 + r12^2 s22, with M_i the
quad-entrance-to-screen matrix at setting q_i and Sigma0 = [[s11, s12], [s12, s22]] at the quad entrance.
The fit is weighted least squares in sigma^2 with weights 1/std(sigma^2) = 1/(2 sigma dsigma), solved by QR
with the columns scaled to unit norm (so metres need no rescaling). The parameter covariance is the inverse
of the weighted normal matrix; every reported quantity gets its error from first-order propagation with the
closed-form gradients of :mod:`multipoint_emittance.twiss`.

Bad data never raises: the plane's numbers are NaN and ``reason`` says why (too few points, degenerate
settings, non-physical beam matrix, all points on one side of the waist, relative error above a limit).
Bad arguments raise ``ValueError`` naming the argument, the value and what was expected.

:func:`fit_plane_arrays` is the vectorised core (leading batch dimensions, used by the calibration test and
the machine-side procedure); :func:`fit_emittance` fits one scan in both planes.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np
import torch

from . import twiss as tw
from .optics import ScanOptics, plane_sign

PLANES = ("x", "y")
_WAIST_GRID = 201
_BMAG_GRID = 201


@dataclass
class PlaneFit:
    """Fit of one plane. Emittances in m rad, beta in m; every ``*_err`` is one standard deviation.

    ``beam_matrix`` is Sigma0 at the quad entrance ``(2, 2)``; ``covariance`` the ``(3, 3)`` covariance of
    (s11, s12, s22). ``bmag`` is the match at the screen against the design Twiss, at ``bmag_quad_kg``.
    ``reason`` is ``None`` for a good fit, else why the numbers are NaN.
    """

    plane: str
    emittance: float
    emittance_err: float
    norm_emittance: float
    norm_emittance_err: float
    beta: float
    beta_err: float
    alpha: float
    alpha_err: float
    bmag: float
    bmag_err: float
    bmag_quad_kg: float
    beam_matrix: np.ndarray
    covariance: np.ndarray
    n_points: int
    chi2: float
    reason: str | None = None
    errors_from_residuals: bool = False

    @property
    def ok(self) -> bool:
        return self.reason is None


@dataclass
class EmittanceFit:
    """Both planes and the objective of the paper: the geometric mean sqrt(eps_nx eps_ny) (m rad)."""

    x: PlaneFit
    y: PlaneFit
    geometric_mean: float
    geometric_mean_err: float
    reason: str | None = None
    notes: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return self.reason is None

    def plane(self, plane: str) -> PlaneFit:
        return {"x": self.x, "y": self.y}[plane]

    def to_dict(self) -> dict:
        """JSON-ready summary (arrays as nested lists)."""
        out = asdict(self)
        for p in PLANES:
            out[p]["beam_matrix"] = self.plane(p).beam_matrix.tolist()
            out[p]["covariance"] = self.plane(p).covariance.tolist()
        return out


# ----------------------------------------------------------------------------------------------------------
# vectorised core


def _matrix_elements(q_kg: np.ndarray, optics: ScanOptics, plane: str) -> tuple[np.ndarray, np.ndarray]:
    m = optics.matrices(torch.as_tensor(q_kg, dtype=torch.float64), plane).numpy()
    return m[..., 0, 0], m[..., 0, 1]


def design_matrix(q_kg: np.ndarray, optics: ScanOptics, plane: str) -> np.ndarray:
    """Rows ``(..., N, 3)`` [r11^2, 2 r11 r12, r12^2] of the linear model sigma^2 = A s."""
    r11, r12 = _matrix_elements(np.asarray(q_kg, dtype=np.float64), optics, plane)
    return np.stack([r11 * r11, 2 * r11 * r12, r12 * r12], -1)


def fit_plane_arrays(
    q_kg: np.ndarray,
    sigma: np.ndarray,
    sigma_err: np.ndarray | None,
    optics: ScanOptics,
    plane: str,
    require_waist: bool = True,
    max_relative_error: float | None = None,
) -> dict[str, np.ndarray]:
    """Fit many scans of one plane at once.

    Args:
        q_kg: ``(..., N)`` scan-quad settings (kG).
        sigma: ``(..., N)`` rms sizes (m); NaN marks a point that is not used.
        sigma_err: ``(..., N)`` one-sigma errors (m), or ``None``: unweighted fit whose covariance is scaled
            by the residual variance (needs more than 3 points).
        require_waist: fail when the fitted sigma^2(q) has its minimum at an end of the data range.
        max_relative_error: fail when the relative error of the normalised emittance exceeds this.

    Returns:
        arrays keyed like :class:`PlaneFit` fields (shape ``(...)``, ``beam_matrix (..., 2, 2)``,
        ``covariance (..., 3, 3)``) and ``reason``: an object array of ``None`` or strings.
    """
    plane_sign(plane)
    q = np.asarray(q_kg, dtype=np.float64)
    sig = np.asarray(sigma, dtype=np.float64)
    err = None if sigma_err is None else np.asarray(sigma_err, dtype=np.float64)
    batch = sig.shape[:-1]
    valid = np.isfinite(sig)
    if err is not None:
        valid &= np.isfinite(err)
    n_valid = valid.sum(-1)
    A = design_matrix(q, optics, plane) * np.ones(sig.shape + (1,))
    y = np.where(valid, sig, 0.0) ** 2
    if err is None:
        w = valid.astype(np.float64)
    else:
        # weights 1/std(sigma^2); invalid points get weight 0 (and no division by their NaN errors)
        w = np.where(valid, 1.0 / (2.0 * np.where(valid, sig * err, 1.0)), 0.0)
    Aw, yw = A * w[..., None], y * w
    if Aw.shape[-2] < 3:  # zero-weight rows keep the reduced QR square; the rank test then fails cleanly
        pad = 3 - Aw.shape[-2]
        Aw = np.concatenate([Aw, np.zeros(Aw.shape[:-2] + (pad, 3))], -2)
        yw = np.concatenate([yw, np.zeros(yw.shape[:-1] + (pad,))], -1)
    scale = np.sqrt((Aw**2).sum(-2))  # (..., 3) column norms
    scale = np.where(scale > 0, scale, 1.0)
    Q, R = np.linalg.qr(Aw / scale[..., None, :])
    diag = np.abs(np.diagonal(R, axis1=-2, axis2=-1))
    full_rank = (diag.min(-1) > 1e-10 * diag.max(-1)) & (n_valid >= 3)
    R_safe = np.where(full_rank[..., None, None], R, np.eye(3))
    z = np.linalg.solve(R_safe, (Q * yw[..., None]).sum(-2)[..., None])[..., 0]
    s = z / scale
    Rinv = np.linalg.inv(R_safe)
    cov = (Rinv @ np.swapaxes(Rinv, -1, -2)) / (scale[..., :, None] * scale[..., None, :])
    resid = (A * s[..., None, :]).sum(-1) - y
    chi2 = ((resid * w) ** 2).sum(-1)
    if err is None:
        dof = n_valid - 3
        cov = cov * np.where(dof > 0, chi2 / np.maximum(dof, 1), np.nan)[..., None, None]

    t = tw.twiss(s)
    J = tw.twiss_jacobian(s)

    def prop(g: np.ndarray) -> np.ndarray:
        return np.sqrt(np.einsum("...i,...ij,...j->...", g, cov, g))

    bg = optics.beta_gamma
    out: dict[str, np.ndarray] = dict(
        emittance=t["emittance"], emittance_err=prop(J["emittance"]),
        beta=t["beta"], beta_err=prop(J["beta"]), alpha=t["alpha"], alpha_err=prop(J["alpha"]),
    )
    out["norm_emittance"] = bg * out["emittance"]
    out["norm_emittance_err"] = bg * out["emittance_err"]
    out.update(_bmag_arrays(s, cov, optics, plane))

    reason = np.full(batch, None, dtype=object)
    physical = np.isfinite(t["emittance"])
    waist_ok = _waist_inside(q, valid, s, optics, plane) if require_waist else np.ones(batch, bool)
    rel = out["norm_emittance_err"] / out["norm_emittance"]
    checks = [
        (n_valid < 3, "too few points"),
        (~full_rank, "degenerate scan: fewer than 3 independent settings"),
        (~physical, "non-physical beam matrix (not positive definite)"),
        (~waist_ok, "all points on one side of the waist"),
    ]
    if max_relative_error is not None:
        checks.append((~(rel <= max_relative_error), f"relative error above {max_relative_error:g}"))
    failed = np.zeros(batch, bool)
    for mask, why in reversed(checks):  # the first applicable reason wins
        mask = np.broadcast_to(mask, batch)
        reason[mask] = why
        failed |= mask
    for key in list(out):
        out[key] = np.where(failed, np.nan, out[key])
    mat = np.stack([np.stack([s[..., 0], s[..., 1]], -1), np.stack([s[..., 1], s[..., 2]], -1)], -2)
    out["beam_matrix"] = np.where(failed[..., None, None], np.nan, mat)
    out["covariance"] = np.where(failed[..., None, None], np.nan, cov)
    out["n_points"] = n_valid
    out["chi2"] = chi2
    out["reason"] = reason
    return out


def _waist_inside(q: np.ndarray, valid: np.ndarray, s: np.ndarray, optics: ScanOptics, plane: str) -> np.ndarray:
    """Whether the fitted sigma^2(q) has its minimum strictly inside the range of the valid settings."""
    lo = np.where(valid, q, np.inf).min(-1)
    hi = np.where(valid, q, -np.inf).max(-1)
    lo, hi = np.where(hi > lo, lo, 0.0), np.where(hi > lo, hi, 1.0)
    u = np.linspace(0.0, 1.0, _WAIST_GRID)
    grid = lo[..., None] + (hi - lo)[..., None] * u
    curve = (design_matrix(grid, optics, plane) * s[..., None, :]).sum(-1)
    i = curve.argmin(-1)
    return (i > 0) & (i < _WAIST_GRID - 1)


def _bmag_arrays(s: np.ndarray, cov: np.ndarray, optics: ScanOptics, plane: str) -> dict[str, np.ndarray]:
    """bmag at the screen and its error; at the design quad setting, else the best over the quad range."""
    nan = np.full(s.shape[:-1], np.nan)
    if optics.design_twiss is None:
        return dict(bmag=nan, bmag_err=nan, bmag_quad_kg=nan)
    beta0, alpha0 = optics.design_twiss[plane]
    if optics.design_quad_kg is not None:
        grid = np.array([optics.design_quad_kg], dtype=np.float64)
    else:
        grid = np.linspace(*optics.quad_bounds_kg, _BMAG_GRID)
    T = tw.propagation_matrix(optics.matrices(torch.as_tensor(grid), plane).numpy())  # (G, 3, 3)
    s_screen = np.einsum("gij,...j->...gi", T, s)
    b = tw.bmag(s_screen, beta0, alpha0)  # (..., G)
    b_filled = np.where(np.isfinite(b), b, np.inf)
    i = b_filled.argmin(-1)
    best = np.take_along_axis(b, i[..., None], -1)[..., 0]
    # the minimum's gradient is the gradient at the minimiser (envelope theorem)
    g_screen = tw.bmag_gradient(np.take_along_axis(s_screen, i[..., None, None], -2)[..., 0, :], beta0, alpha0)
    g = np.einsum("...i,...ij->...j", g_screen, T[i])
    err = np.sqrt(np.einsum("...i,...ij,...j->...", g, cov, g))
    return dict(bmag=best, bmag_err=err, bmag_quad_kg=grid[i])


# ----------------------------------------------------------------------------------------------------------
# one scan


def _check_args(q_kg, sigma, sigma_err, use) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray]:
    q = np.asarray(q_kg, dtype=np.float64)
    sig = np.asarray(sigma, dtype=np.float64)
    if q.ndim != 1:
        raise ValueError(f"q_kg: shape {q.shape}, expected (n,) scan-quad settings in kG")
    if sig.shape != (q.shape[0], 2):
        raise ValueError(f"sigma: shape {sig.shape}, expected ({q.shape[0]}, 2) = (len(q_kg), [sigma_x, sigma_y])")
    if not np.isfinite(q).all():
        i = int(np.flatnonzero(~np.isfinite(q))[0])
        raise ValueError(f"q_kg[{i}]={float(q[i])!r}: expected a finite setting in kG")
    if (sig < 0).any():
        i, j = np.argwhere(sig < 0)[0]
        raise ValueError(f"sigma[{i}, {j}]={float(sig[i, j])!r}: expected a non-negative beam size in metres (or NaN)")
    err = None
    if sigma_err is not None:
        err = np.asarray(sigma_err, dtype=np.float64)
        if err.shape != sig.shape:
            raise ValueError(f"sigma_err: shape {err.shape}, expected {sig.shape} to match sigma")
        if (err <= 0).any():
            i, j = np.argwhere(err <= 0)[0]
            raise ValueError(f"sigma_err[{i}, {j}]={float(err[i, j])!r}: expected a positive error in metres (or NaN)")
    mask = np.ones(sig.shape, bool) if use is None else np.asarray(use, dtype=bool)
    if mask.shape != sig.shape:
        raise ValueError(f"use: shape {mask.shape}, expected {sig.shape} to match sigma")
    return q, sig, err, mask


def fit_emittance(
    q_kg,
    sigma,
    sigma_err,
    optics: ScanOptics,
    use=None,
    require_waist: bool = True,
    max_relative_error: float | None = None,
) -> EmittanceFit:
    """Fit one quad scan in both planes.

    Args:
        q_kg: ``(n,)`` scan-quad settings (kG).
        sigma: ``(n, 2)`` measured rms sizes (sigma_x, sigma_y) in metres; NaN for a failed measurement.
        sigma_err: ``(n, 2)`` one-sigma errors in metres, or ``None`` (unknown: the covariance is then
            estimated from the residuals and the result says so in ``notes``; never a silent default).
        optics: the beamline (:class:`~multipoint_emittance.optics.ScanOptics`).
        use: ``(n, 2)`` booleans, which points enter each plane's fit (default all).
        require_waist, max_relative_error: see :func:`fit_plane_arrays`.

    Returns:
        :class:`EmittanceFit`; never raises for bad data.

    Raises:
        ValueError: mismatched lengths, negative sizes, non-positive errors, non-finite settings.
    """
    q, sig, err, mask = _check_args(q_kg, sigma, sigma_err, use)
    planes = {}
    for j, p in enumerate(PLANES):
        sj = np.where(mask[:, j], sig[:, j], np.nan)
        ej = None if err is None else err[:, j]
        planes[p] = _plane_from_arrays(
            p, fit_plane_arrays(q, sj, ej, optics, p, require_waist, max_relative_error), err is None
        )
    return combine_planes(planes["x"], planes["y"])


def _plane_from_arrays(plane: str, a: dict, from_residuals: bool) -> PlaneFit:
    scalars = {k: float(v) for k, v in a.items() if k not in ("beam_matrix", "covariance", "reason", "n_points")}
    return PlaneFit(plane=plane, beam_matrix=np.asarray(a["beam_matrix"]), covariance=np.asarray(a["covariance"]),
                    n_points=int(a["n_points"]), reason=a["reason"].item(), errors_from_residuals=from_residuals,
                    **scalars)


def combine_planes(x: PlaneFit, y: PlaneFit) -> EmittanceFit:
    """Geometric mean of the normalised emittances; the planes' errors are independent."""
    notes = ["errors estimated from the fit residuals (no beam-size errors given)"] if x.errors_from_residuals else []
    if not (x.ok and y.ok):
        why = "; ".join(f"{p.plane}: {p.reason}" for p in (x, y) if not p.ok)
        return EmittanceFit(x, y, float("nan"), float("nan"), why, notes)
    g = float(np.sqrt(x.norm_emittance * y.norm_emittance))
    rel = 0.5 * np.hypot(x.norm_emittance_err / x.norm_emittance, y.norm_emittance_err / y.norm_emittance)
    return EmittanceFit(x, y, g, float(g * rel), None, notes)


def fitted_sizes(fit: PlaneFit, q_kg: np.ndarray, optics: ScanOptics) -> np.ndarray:
    """Model rms size (m) of a fitted plane at settings ``q_kg (...)``; NaN if the fit failed."""
    s = np.array([fit.beam_matrix[0, 0], fit.beam_matrix[0, 1], fit.beam_matrix[1, 1]])
    s2 = (design_matrix(np.asarray(q_kg, dtype=np.float64), optics, fit.plane) * s).sum(-1)
    return np.sqrt(np.clip(s2, 0.0, None))
