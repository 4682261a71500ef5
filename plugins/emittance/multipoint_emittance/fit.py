"""Quad-scan emittance fit with calibrated errors (numpy, float64).

Model, per plane: sigma_i^2 = (M_i Sigma0 M_i^T)_11 = r11^2 s11 + 2 r11 r12 s12 + r12^2 s22, with M_i the
quad-entrance-to-screen matrix at setting q_i and Sigma0 = [[s11, s12], [s12, s22]] at the quad entrance.
Every linear solve is a QR with the columns scaled to unit norm (so metres need no rescaling).

Noise model: a measured size is sigma_i = mu_i (1 + rho_i z_i), z_i standard normal, mu_i the true size and
rho_i its relative error. The reported error e_i is read as the relative error rho_i = e_i / sigma_i; per
plane the median of these is used unless a point's own figure differs from it by more than a factor 2 (a
point that is genuinely worse or better). A diagnostic that quotes r x its measured size and a simulator that
quotes r x the true size then give the same fit.

The fit (``weights="fitted"``, the default), chosen by the Monte Carlo of ``bench/fit_calibration.py``
(2000 scans per cell, beams with the waist inside and near an end of a 10- or 15-point scan, 5-20% size
noise; the table is in docs/emittance.md and ``bench/results/fit_calibration_summary.md``):

1. **Weights from the fitted sizes, iterated** (a quasi-likelihood fit of the sizes): each step solves the
   linear least squares of the working response 2 mu sigma_i - mu^2 (the first-order expansion of sigma^2
   about the current fitted size mu) with weights 1/std = 1/(2 rho mu^2), so the estimating equation
   sum_i (sigma_i - mu_i) dmu_i/ds / (rho mu_i)^2 = 0 has expectation zero at the truth (fitting sigma^2
   itself would not: E[sigma^2] = mu^2 (1 + rho^2)). Weights built from the *measured* sizes
   (``weights="measured"``, the fit before 2026-12-18) favour the points that happened to be measured low:
   eps_n -2.0 to -5.4% at 10% noise and -9 to -21% at 20% (15 points), one-sigma coverage down to 0.29.
2. **A parametric bootstrap** (``errors="bootstrap"``, ``n_bootstrap`` scans simulated from the fitted sizes
   with the same relative errors, refitted the same way, seeded): the emittance is corrected for the bias of
   sqrt(det Sigma0) (multiplicatively: eps^2 / mean of the refits, which stays positive), and every error is
   the half-width that holds 68.3% of the refits around the reported value. After step 1 alone eps_n is
   still -2.0 to -5.1% low at 20% noise and the linearised errors of beta and alpha cover 0.66-0.82 (skewed,
   heavy-tailed estimates); with the bootstrap: -1.7 to +0.6% and 0.67-0.73 (15 points). ``bmag_err`` is
   the refits' half-width too, but the linearised error within one error of bmag's bound of 1, where the
   bootstrap fails (a minimum at a boundary); neither is a 68.3% interval near the bound (next point).
3. **bmag's interval** ``[bmag_lo, bmag_hi]`` (:mod:`~multipoint_emittance.bmag_interval`): bmag >= 1 is a
   minimum at a bound; near a matched beam bmag is biased up and its error vanishes, so bmag +- bmag_err
   covered the benchmark's matched beam (C y, best bmag 1.0001) in 91-97% of the scans. The interval is
   Feldman and Cousins' unified interval for the distance D = arccosh(bmag) to the match, a folded normal to
   first order, from the linearised error; its coverage is 68.3% for any true bmag, 1 included, so
   "coverage" means the same for this one-sided figure as for the others: P(bmag_lo <= truth <= bmag_hi).
   Chosen over the bootstrap's percentile interval (it never holds a matched beam's 1.0001: every refit is
   above it) and its reflection (0.83-0.87 there, 0.42-0.79 elsewhere; a one-off comparison on 1000 scans a
   cell at 10 and 20% noise, 2026-12-22, not in the recorded benchmark). The best bmag over the quad range
   is refined between the 201 grid settings: on the grid alone a nearly matched bmag is biased up by the
   step (the matched beam's interval covered 0.724 at 5% noise and 15 points, 4000 scans; refined, 0.70).

Where the target (eps_n within 1%, coverage 0.64-0.72) is not met, and why, is in docs/emittance.md: mainly a
scan whose waist falls between two settings (beam B y, 10 settings, 20% noise: 22% of the scans have no
positive-definite beam matrix at their best fit, the rest measured the waist large, eps_n +11.6%). A
physical parametrisation does not cure it: a likelihood fit of the sizes with Sigma0 = L L^T (eps >= 0) puts
those scans at eps_n ~ 0 (median 6e-6 of the truth, 400 scans) and the mean over all scans at -18%; the cure
is in the scan (the adaptive scan's fine points around the waist).

Scans with more than :data:`BOOTSTRAP_MAX_POINTS` points in a plane use the linearised errors (the bootstrap's
corrections fall as 1/N; its cost grows as N). With no errors given, the fit is unweighted and its covariance
scaled by the residual variance (``errors_from_residuals``).

Bad data never raises: the plane's numbers are NaN and ``reason`` says why (too few points, degenerate
settings, non-physical beam matrix, all points on one side of the waist, relative error above a limit).
Bad arguments raise ``ValueError`` naming the argument, the value and what was expected.

:func:`fit_plane_arrays` is the vectorised core (leading batch dimensions, used by the calibration tests and
the benchmark); :func:`fit_emittance` fits one scan in both planes (the adaptive scan, the baselines through
it, and ``multipoint emittance fit`` use it).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Literal

import numpy as np
import torch

from . import twiss as tw
from .bmag_interval import bmag_interval
from .optics import ScanOptics, plane_sign

PLANES = ("x", "y")
_WAIST_GRID = 201
_BMAG_GRID = 201
_BMAG_FINE = 41  # settings between a best grid setting's neighbours (bmag's minimum to 1/20 of a grid step)
N_BOOTSTRAP = 200
"""Default number of simulated scans of the bootstrap."""
BOOTSTRAP_MAX_POINTS = 200
"""Planes with more valid points than this get linearised errors and no bias correction."""
COVERAGE = 0.6827
"""The probability a one-sigma error holds (a normal's P(|z| < 1))."""
_IRLS_MAX_STEPS = 100
_IRLS_TOL = 1e-12  # the fit iterates until no element of Sigma0 moves by more than this of its largest
_BOOTSTRAP_STEPS = 8  # a refit's steps (the median refit is then converged to 1e-8, the 99th percentile to 0.3%)
_MU2_FLOOR = 0.05  # a weight never uses a fitted sigma^2 below this fraction of the measured one
_RHO_OUTLIER = 2.0  # a point's relative error is its own when it differs from the plane's median by this factor
_BMAG_NEAR_BOUND = 1.0  # bmag within this many linearised errors of 1 keeps the linearised error
_MAX_FAILED_FOR_CORRECTION = 0.1  # the bias correction needs at least 90% of the refits to succeed
_CHUNK = 20_000  # bootstrap refits solved at once (bounds the memory: chunk x N x 3 doubles)

Weights = Literal["fitted", "measured"]
Errors = Literal["bootstrap", "linear"]


@dataclass
class PlaneFit:
    """Fit of one plane. Emittances in m rad, beta in m; every ``*_err`` is one standard deviation.

    ``beam_matrix`` is Sigma0 at the quad entrance ``(2, 2)``; ``covariance`` the ``(3, 3)`` covariance of
    (s11, s12, s22). ``bmag`` is the match at the screen against the design Twiss, at ``bmag_quad_kg``.
    ``reason`` is ``None`` for a good fit, else why the numbers are NaN. ``norm_emittance_fitted`` is the
    fit's own value before the bootstrap's bias correction (equal to ``norm_emittance`` without one);
    ``norm_emittance_draws`` ``(n_bootstrap,)`` the refits of the bootstrap (NaN where a refit failed) and
    ``bootstrap_failed`` their failed fraction (NaN without a bootstrap). ``[bmag_lo, bmag_hi]`` is bmag's 68.3%
    confidence interval (:mod:`~multipoint_emittance.bmag_interval`: calibrated at the bound bmag = 1 too, where
    the symmetric ``bmag +- bmag_err`` is not).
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
    norm_emittance_fitted: float = float("nan")
    bootstrap_failed: float = float("nan")
    bmag_lo: float = float("nan")
    bmag_hi: float = float("nan")
    norm_emittance_draws: np.ndarray | None = None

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
        """JSON-ready summary (arrays as nested lists; the bootstrap's refits left out)."""
        out = asdict(self)
        for p in PLANES:
            out[p]["beam_matrix"] = self.plane(p).beam_matrix.tolist()
            out[p]["covariance"] = self.plane(p).covariance.tolist()
            out[p].pop("norm_emittance_draws")
        return out


# ----------------------------------------------------------------------------------------------------------
# linear algebra and statistics, batched


def _matrix_elements(q_kg: np.ndarray, optics: ScanOptics, plane: str) -> tuple[np.ndarray, np.ndarray]:
    m = optics.matrices(torch.as_tensor(q_kg, dtype=torch.float64), plane).numpy()
    return m[..., 0, 0], m[..., 0, 1]


def design_matrix(q_kg: np.ndarray, optics: ScanOptics, plane: str) -> np.ndarray:
    """Rows ``(..., N, 3)`` [r11^2, 2 r11 r12, r12^2] of the linear model sigma^2 = A s."""
    r11, r12 = _matrix_elements(np.asarray(q_kg, dtype=np.float64), optics, plane)
    return np.stack([r11 * r11, 2 * r11 * r12, r12 * r12], -1)


def _solve(A: np.ndarray, y: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Weighted least squares ``y ~ A s`` with weights ``w`` (1/std; 0 drops a point), batched.

    ``A (..., N, 3)``, ``y, w (..., N)`` -> ``s (..., 3)``, ``cov (..., 3, 3)`` = (A^T W^2 A)^-1, and
    ``full_rank (...)``. Where the rank is short, ``s`` and ``cov`` are finite placeholders.
    """
    Aw, yw = A * w[..., None], y * w
    if Aw.shape[-2] < 3:  # zero-weight rows keep the reduced QR square; the rank test then fails cleanly
        pad = 3 - Aw.shape[-2]
        Aw = np.concatenate([Aw, np.zeros(Aw.shape[:-2] + (pad, 3))], -2)
        yw = np.concatenate([yw, np.zeros(yw.shape[:-1] + (pad,))], -1)
    scale = np.sqrt((Aw**2).sum(-2))  # (..., 3) column norms
    scale = np.where(scale > 0, scale, 1.0)
    Q, R = np.linalg.qr(Aw / scale[..., None, :])
    diag = np.abs(np.diagonal(R, axis1=-2, axis2=-1))
    full_rank = diag.min(-1) > 1e-10 * diag.max(-1)
    R_safe = np.where(full_rank[..., None, None], R, np.eye(3))
    z = np.linalg.solve(R_safe, (Q * yw[..., None]).sum(-2)[..., None])[..., 0]
    Rinv = np.linalg.inv(R_safe)
    cov = (Rinv @ np.swapaxes(Rinv, -1, -2)) / (scale[..., :, None] * scale[..., None, :])
    return z / scale, cov, full_rank


def _solve_normal(A: np.ndarray, y: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_solve` by Jacobi-scaled normal equations and a closed-form 3x3 inverse (the bootstrap's refits).

    ``A (M, N, 3)`` shared by the ``n`` scans of each of ``M`` groups, ``y, w (M, n, N)``; the sums are
    matrix products, about ten times faster than the batched QR, and equal to it to ~1e-10 relative here.
    Returns ``s (M, n, 3)`` and ``full_rank (M, n)``.
    """
    w2 = w * w
    pairs = [(0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2)]
    outer = np.stack([A[..., i] * A[..., j] for i, j in pairs], -1)  # (M, N, 6)
    g = np.matmul(w2, outer)  # (M, n, 6): sums of w^2 A_i A_j
    r = np.matmul(w2 * y, A)  # (M, n, 3)
    d = np.sqrt(np.maximum(g[..., :3], 1e-300))
    b = g[..., 3] / (d[..., 0] * d[..., 1])
    c = g[..., 4] / (d[..., 0] * d[..., 2])
    e = g[..., 5] / (d[..., 1] * d[..., 2])
    # the unit-diagonal matrix [[1, b, c], [b, 1, e], [c, e, 1]]: its cofactors and determinant
    c00, c01, c02 = 1.0 - e * e, c * e - b, b * e - c
    c11, c12, c22 = 1.0 - c * c, b * c - e, 1.0 - b * b
    det = c00 + b * c01 + c * c02
    full_rank = det > 1e-13
    rs = r / d / np.where(full_rank, det, 1.0)[..., None]
    s = (
        np.stack(
            [
                c00 * rs[..., 0] + c01 * rs[..., 1] + c02 * rs[..., 2],
                c01 * rs[..., 0] + c11 * rs[..., 1] + c12 * rs[..., 2],
                c02 * rs[..., 0] + c12 * rs[..., 1] + c22 * rs[..., 2],
            ],
            -1,
        )
        / d
    )
    return s, full_rank


def _masked_median(x: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Median over the last axis of the ``valid`` entries ``(...)``; 1 where there are none."""
    n = valid.sum(-1)
    srt = np.sort(np.where(valid, x, np.inf), -1)
    lo = np.take_along_axis(srt, np.maximum((n - 1) // 2, 0)[..., None], -1)[..., 0]
    hi = np.take_along_axis(srt, np.minimum(n // 2, x.shape[-1] - 1)[..., None], -1)[..., 0]
    return np.where(n > 0, 0.5 * (lo + hi), 1.0)


def _masked_quantile(x: np.ndarray, p: float) -> np.ndarray:
    """The ``p`` quantile (an order statistic) over the last axis of the finite entries; NaN if none."""
    ok = np.isfinite(x)
    n = ok.sum(-1)
    srt = np.sort(np.where(ok, x, np.inf), -1)
    k = np.clip(np.ceil(p * n).astype(int) - 1, 0, x.shape[-1] - 1)
    v = np.take_along_axis(srt, k[..., None], -1)[..., 0]
    return np.where(n > 0, v, np.nan)


def _masked_mean(x: np.ndarray) -> np.ndarray:
    ok = np.isfinite(x)
    n = ok.sum(-1)
    return np.where(n > 0, np.where(ok, x, 0.0).sum(-1) / np.maximum(n, 1), np.nan)


def relative_errors(sigma: np.ndarray, sigma_err: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """The relative error rho ``(..., N)`` each point's weight uses (see the module docstring).

    ``sigma, sigma_err (..., N)`` in metres; ``valid`` which points count. The plane's median of
    sigma_err / sigma, except where a point's own figure is more than a factor 2 away from it.
    """
    rho = np.where(valid, sigma_err / np.where(valid, sigma, 1.0), 1.0)
    med = _masked_median(rho, valid)[..., None]
    own = np.abs(np.log(rho / med)) > np.log(_RHO_OUTLIER)
    return np.where(own, rho, med)


def _fitted_weights_fit(sig, rho, valid, predict, solve, max_steps: int, tol: float | None):
    """Step 1 of the module docstring: the fit with weights from the fitted sizes, iterated.

    ``sig, rho, valid (..., N)``; ``predict(s) -> sigma^2 (..., N)`` and ``solve(y, w) -> (s, ...)`` are the
    linear model and its weighted solver. Starts from the weights of the measured sizes and stops after
    ``max_steps`` or when no element of ``s`` moves by more than ``tol`` of its largest. Returns what
    ``solve`` returns for the last step (its weights are those of the fitted sizes).
    """
    y = np.where(valid, sig, 0.0)
    y2 = y * y
    res = solve(y2, np.where(valid, 1.0 / (2 * rho * np.where(valid, y2, 1.0)), 0.0))
    for _ in range(max_steps):
        mu2 = np.where(valid, np.maximum(predict(res[0]), _MU2_FLOOR * y2), 1.0)
        mu = np.sqrt(mu2)
        new = solve(2 * mu * y - mu2, np.where(valid, 1.0 / (2 * rho * mu2), 0.0))
        moved = np.abs(new[0] - res[0]).max(-1) / np.maximum(np.abs(res[0]).max(-1), 1e-300)
        res = new
        if tol is not None and not (moved > tol).any():
            break
    return res


# ----------------------------------------------------------------------------------------------------------
# derived quantities


def _waist_rows(q: np.ndarray, valid: np.ndarray, optics: ScanOptics, plane: str) -> np.ndarray:
    """Model rows ``(..., G, 3)`` on a grid spanning the valid settings (for :func:`_waist_inside`)."""
    lo = np.where(valid, q, np.inf).min(-1)
    hi = np.where(valid, q, -np.inf).max(-1)
    lo, hi = np.where(hi > lo, lo, 0.0), np.where(hi > lo, hi, 1.0)
    u = np.linspace(0.0, 1.0, _WAIST_GRID)
    return design_matrix(lo[..., None] + (hi - lo)[..., None] * u, optics, plane)


def _waist_inside(rows: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Whether the fitted sigma^2(q) has its minimum strictly inside the range of the valid settings."""
    i = (rows * s[..., None, :]).sum(-1).argmin(-1)
    return (i > 0) & (i < rows.shape[-2] - 1)


def _bmag_grid(optics: ScanOptics) -> np.ndarray | None:
    if optics.design_twiss is None:
        return None
    if optics.design_quad_kg is not None:
        return np.array([optics.design_quad_kg], dtype=np.float64)
    return np.linspace(*optics.quad_bounds_kg, _BMAG_GRID)


def _bmag_arrays(s: np.ndarray, cov: np.ndarray | None, optics: ScanOptics, plane: str) -> dict[str, np.ndarray]:
    """bmag at the screen and its error; at the design quad setting, else the best over the quad range.

    ``s (..., 3)``, ``cov (..., 3, 3)`` or ``None`` (no error computed).
    """
    nan = np.full(s.shape[:-1], np.nan)
    grid = _bmag_grid(optics)
    if grid is None:
        return dict(bmag=nan, bmag_err=nan, bmag_quad_kg=nan)
    beta0, alpha0 = optics.design_twiss[plane]

    def best_on(q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The best bmag over settings ``q (G,)`` or ``(..., G)``: its index, value and screen matrix."""
        T = tw.propagation_matrix(optics.matrices(torch.as_tensor(q), plane).numpy())  # (..., G, 3, 3)
        s_screen = np.einsum("...gij,...j->...gi", T, s)
        b = tw.bmag(s_screen, beta0, alpha0)  # (..., G)
        i = np.where(np.isfinite(b), b, np.inf).argmin(-1)
        return i, np.take_along_axis(b, i[..., None], -1)[..., 0], T

    i, best, T = best_on(grid)
    q_best = grid[i]
    if grid.size > 1:  # refine between the neighbouring grid settings: the grid's step would bias bmag up
        h = np.diff(grid).max()
        fine = np.clip(q_best[..., None] + np.linspace(-h, h, _BMAG_FINE), grid[0], grid[-1])
        j, best, T = best_on(fine)
        q_best = np.take_along_axis(fine, j[..., None], -1)[..., 0]
        T = np.take_along_axis(T, j[..., None, None, None], -3)[..., 0, :, :]
    else:
        T = T[i]
    if cov is None:
        return dict(bmag=best, bmag_err=nan, bmag_quad_kg=q_best)
    # the minimum's gradient is the gradient at the minimiser (envelope theorem)
    g_screen = tw.bmag_gradient(np.einsum("...ij,...j->...i", T, s), beta0, alpha0)
    g = np.einsum("...i,...ij->...j", g_screen, T)
    err = np.sqrt(np.einsum("...i,...ij,...j->...", g, cov, g))
    return dict(bmag=best, bmag_err=err, bmag_quad_kg=q_best)


def _bmag_values(s: np.ndarray, optics: ScanOptics, plane: str, stride: int = 4) -> np.ndarray:
    """The bmag of :func:`_bmag_arrays` for many beam matrices ``s (..., 3)`` (the bootstrap's refits), faster:
    the best of every ``stride``-th grid setting, then of the grid settings around it (bmag(q) is smooth)."""
    grid = _bmag_grid(optics)
    if grid is None:
        return np.full(s.shape[:-1], np.nan)
    beta0, alpha0 = optics.design_twiss[plane]
    T = tw.propagation_matrix(optics.matrices(torch.as_tensor(grid), plane).numpy())  # (G, 3, 3)

    def best(b: np.ndarray) -> np.ndarray:
        return np.where(np.isfinite(b), b, np.inf).argmin(-1)

    coarse = np.arange(0, grid.size, stride)
    i = coarse[best(tw.bmag(np.einsum("gij,...j->...gi", T[coarse], s), beta0, alpha0))]
    fine = np.clip(i[..., None] + np.arange(-stride + 1, stride), 0, grid.size - 1)  # (..., 2 stride - 1)
    b = tw.bmag(np.einsum("...gij,...j->...gi", T[fine], s), beta0, alpha0)
    out = np.take_along_axis(b, best(b)[..., None], -1)[..., 0]
    return np.where(np.isfinite(out), out, np.nan)


def _quantities(s: np.ndarray, cov: np.ndarray | None, optics: ScanOptics, plane: str) -> dict[str, np.ndarray]:
    """Emittances, Twiss and bmag of beam matrices ``s (..., 3)``, with linearised errors if ``cov`` is given."""
    t = tw.twiss(s)
    bg = optics.beta_gamma
    out = dict(emittance=t["emittance"], beta=t["beta"], alpha=t["alpha"])
    if cov is not None:
        J = tw.twiss_jacobian(s)
        for k in ("emittance", "beta", "alpha"):
            out[k + "_err"] = np.sqrt(np.einsum("...i,...ij,...j->...", J[k], cov, J[k]))
        out["norm_emittance_err"] = bg * out["emittance_err"]
    out["norm_emittance"] = bg * out["emittance"]
    out.update(_bmag_arrays(s, cov, optics, plane))
    out["bmag_lo"], out["bmag_hi"] = bmag_interval(out["bmag"], out["bmag_err"])  # from the linearised error
    return out


def _failures(valid, s, full_rank, waist_rows) -> list[tuple[np.ndarray, str]]:
    """The data-quality checks, first applicable first: ``[(mask (...), reason)]``.

    ``waist_rows``: from :func:`_waist_rows`, or ``None`` (no waist check).
    """
    n_valid = valid.sum(-1)
    physical = np.isfinite(tw.twiss(s)["emittance"])
    checks = [
        (n_valid < 3, "too few points"),
        (~full_rank, "degenerate scan: fewer than 3 independent settings"),
        (~physical, "non-physical beam matrix (not positive definite)"),
    ]
    if waist_rows is not None:
        checks.append((~_waist_inside(waist_rows, s), "all points on one side of the waist"))
    return checks


# ----------------------------------------------------------------------------------------------------------
# the bootstrap


def _bootstrap_draws(A, s, rho, valid, waist_rows, optics, plane, n, seed) -> dict[str, np.ndarray]:
    """Refits ``(..., n)`` of eps_n, beta, alpha and bmag on ``n`` scans simulated from the fitted sizes.

    Each simulated size is mu_i (1 + rho_i z), mu_i the size fitted at the point, on the valid points of the
    scan, in antithetic pairs (z, -z): the bias is even in z, the noise of a mean over refits mostly odd, so
    the correction moves a fit by its bias and hardly by the draws' chance. ``n`` is even. A refit that fails
    any check of the real fit is NaN.
    """
    batch, N = valid.shape[:-1], valid.shape[-1]
    M = int(np.prod(batch, dtype=int))
    A_f = np.broadcast_to(A, batch + (N, 3)).reshape(M, N, 3)
    # the waist check of the refits on every 5th point of the fit's grid (it keeps both ends)
    rows_f = None if waist_rows is None else waist_rows.reshape(M, _WAIST_GRID, 3)[:, ::5]
    mu_f = np.sqrt(np.maximum((A * s[..., None, :]).sum(-1), 0.0)).reshape(M, N)
    rho_f, valid_f = rho.reshape(M, N), valid.reshape(M, N)
    keys = ("norm_emittance", "beta", "alpha", "bmag")
    out = {k: np.empty((M, n)) for k in keys}
    rng = np.random.default_rng(seed)
    step = max(1, _CHUNK // n)
    for a in range(0, M, step):
        b = min(a + step, M)
        z = rng.standard_normal((b - a, n // 2, N))
        z = np.concatenate([z, -z], 1)  # antithetic pairs: the mean of the refits keeps no first-order noise
        sig = mu_f[a:b, None] * (1.0 + rho_f[a:b, None] * z)
        ok_pts = valid_f[a:b, None] & (sig > 0)
        Ab, At = A_f[a:b], np.swapaxes(A_f[a:b], -1, -2)
        sb, rank = _fitted_weights_fit(
            sig,
            rho_f[a:b, None],
            ok_pts,
            lambda s_: np.matmul(s_, At),
            lambda y_, w_: _solve_normal(Ab, y_, w_),
            _BOOTSTRAP_STEPS,
            None,
        )
        t = tw.twiss(sb)
        qty = dict(
            norm_emittance=optics.beta_gamma * t["emittance"],
            beta=t["beta"],
            alpha=t["alpha"],
            bmag=_bmag_values(sb, optics, plane),
        )
        failed = np.zeros(sb.shape[:-1], bool)
        for mask, _ in _failures(ok_pts, sb, rank, None if rows_f is None else rows_f[a:b, None]):
            failed |= mask
        for k in keys:
            out[k][a:b] = np.where(failed, np.nan, qty[k])
    return {k: v.reshape(batch + (n,)) for k, v in out.items()}


def _bias_corrected(value: np.ndarray, draws: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A positive figure ``(...)`` corrected by its refits ``(..., n)``, and its 68.3% half-width.

    value^2 / mean(refits), and the half-width of the refits about their mean, scaled alike. Where more than
    :data:`_MAX_FAILED_FOR_CORRECTION` of the refits failed, their mean is conditioned on success and
    over-corrects (beam B y of bench/fit_calibration.py at 10 points, 10% noise, 1000 scans: -3.8% with the
    correction, -2.9% without): the value is kept and the half-width taken about it.
    """
    mean = _masked_mean(draws)
    correct = 1.0 - np.isfinite(draws).mean(-1) <= _MAX_FAILED_FOR_CORRECTION
    ratio = np.where(correct, value / mean, 1.0)
    centre = np.where(correct, mean, value)
    return value * ratio, _masked_quantile(np.abs(draws - centre[..., None]), COVERAGE) * ratio


def _apply_bootstrap(out: dict, draws: dict, use: np.ndarray, beta_gamma: float) -> None:
    """Bias-correct eps_n and replace the errors by the bootstrap's 68.3% half-widths where ``use``."""
    eps, d = out["norm_emittance"], draws["norm_emittance"]
    failed = 1.0 - np.isfinite(d).mean(-1)
    eps_c, eps_err = _bias_corrected(eps, d)
    out["norm_emittance"] = np.where(use, eps_c, eps)
    out["norm_emittance_err"] = np.where(use, eps_err, out["norm_emittance_err"])
    out["emittance"] = out["norm_emittance"] / beta_gamma
    out["emittance_err"] = out["norm_emittance_err"] / beta_gamma
    for k in ("beta", "alpha", "bmag"):
        half = _masked_quantile(np.abs(draws[k] - out[k][..., None]), COVERAGE)
        if k == "bmag":  # near its bound of 1 the bootstrap fails; keep the linearised error there
            near = out["bmag"] - 1.0 < _BMAG_NEAR_BOUND * out["bmag_err"]
            half = np.where(near, out["bmag_err"], half)
        out[k + "_err"] = np.where(use, half, out[k + "_err"])
    out["bootstrap_failed"] = np.where(use, failed, np.nan)
    out["norm_emittance_draws"] = np.where(use[..., None], d, np.nan)


# ----------------------------------------------------------------------------------------------------------
# vectorised core


def fit_plane_arrays(
    q_kg: np.ndarray,
    sigma: np.ndarray,
    sigma_err: np.ndarray | None,
    optics: ScanOptics,
    plane: str,
    require_waist: bool = True,
    max_relative_error: float | None = None,
    weights: Weights = "fitted",
    errors: Errors = "bootstrap",
    n_bootstrap: int = N_BOOTSTRAP,
    seed: int = 0,
) -> dict[str, np.ndarray]:
    """Fit many scans of one plane at once.

    Args:
        q_kg: ``(..., N)`` scan-quad settings (kG).
        sigma: ``(..., N)`` rms sizes (m); NaN (or a size <= 0) marks a point that is not used.
        sigma_err: ``(..., N)`` one-sigma errors (m), or ``None``: unweighted fit whose covariance is scaled
            by the residual variance (needs more than 3 points; no bootstrap).
        require_waist: fail when the fitted sigma^2(q) has its minimum at an end of the data range.
        max_relative_error: fail when the relative error of the normalised emittance exceeds this.
        weights: ``"fitted"`` (weights from the fitted sizes, iterated) or ``"measured"`` (1/(2 sigma_i e_i)
            from the measured sizes: the fit before 2026-12-18, kept for comparison and as the oracle of the
            batched torch fit).
        errors: ``"bootstrap"`` (bias correction and 68.3% half-widths, with ``weights="fitted"`` on planes
            with at most :data:`BOOTSTRAP_MAX_POINTS` points; linearised otherwise) or ``"linear"``
            (first-order propagation only).
        n_bootstrap: simulated scans per fit; seed: of the bootstrap's generator (the same data and seed give
            the same answer).

    Returns:
        arrays keyed like :class:`PlaneFit` fields (shape ``(...)``, ``beam_matrix (..., 2, 2)``,
        ``covariance (..., 3, 3)``, ``norm_emittance_draws (..., n_bootstrap)`` or ``None``) and ``reason``: an
        object array of ``None`` or strings.
    """
    plane_sign(plane)
    if weights not in ("fitted", "measured"):
        raise ValueError(f"weights={weights!r}: expected 'fitted' or 'measured'")
    if errors not in ("bootstrap", "linear"):
        raise ValueError(f"errors={errors!r}: expected 'bootstrap' or 'linear'")
    if int(n_bootstrap) < 10 or int(n_bootstrap) % 2:
        raise ValueError(f"n_bootstrap={n_bootstrap!r}: expected an even number of simulated scans, at least 10")
    q = np.asarray(q_kg, dtype=np.float64)
    sig = np.asarray(sigma, dtype=np.float64)
    err = None if sigma_err is None else np.asarray(sigma_err, dtype=np.float64)
    batch = sig.shape[:-1]
    valid = np.isfinite(sig) & (np.where(np.isfinite(sig), sig, 0.0) > 0)
    if err is not None:
        valid &= np.isfinite(err) & (np.where(np.isfinite(err), err, 0.0) > 0)
    n_valid = valid.sum(-1)
    A = design_matrix(q, optics, plane) * np.ones(sig.shape + (1,))
    y2 = np.where(valid, sig, 0.0) ** 2
    rho = None
    if err is None:
        s, cov, full_rank = _solve(A, y2, valid.astype(np.float64))
    elif weights == "measured":
        # weights 1/std(sigma^2) from the measured sizes; invalid points get weight 0
        w = np.where(valid, 1.0 / (2.0 * np.where(valid, sig * err, 1.0)), 0.0)
        s, cov, full_rank = _solve(A, y2, w)
    else:
        rho = relative_errors(sig, err, valid)
        s, cov, full_rank = _fitted_weights_fit(
            sig,
            rho,
            valid,
            lambda s_: (A * s_[..., None, :]).sum(-1),
            lambda y_, w_: _solve(A, y_, w_),
            _IRLS_MAX_STEPS,
            _IRLS_TOL,
        )
    full_rank &= n_valid >= 3
    fitted2 = (A * s[..., None, :]).sum(-1)
    if rho is None:  # residuals of sigma^2 in the fit's own weights
        chi2 = (((fitted2 - y2) * (valid if err is None else w)) ** 2).sum(-1)
    else:  # residuals of the sizes in units of their modelled error rho mu
        mu = np.sqrt(np.maximum(fitted2, 0.0))
        z = np.where(valid, (np.where(valid, sig, 0.0) - mu) / (rho * np.where(mu > 0, mu, np.inf)), 0.0)
        chi2 = (z**2).sum(-1)
    if err is None:
        dof = n_valid - 3
        cov = cov * np.where(dof > 0, chi2 / np.maximum(dof, 1), np.nan)[..., None, None]

    out = _quantities(s, cov, optics, plane)
    out["norm_emittance_fitted"] = out["norm_emittance"].copy()
    out["bootstrap_failed"] = np.full(batch, np.nan)
    waist_rows = _waist_rows(q * np.ones(batch + (1,)), valid, optics, plane) if require_waist else None
    checks = _failures(valid, s, full_rank, waist_rows)
    failed = np.zeros(batch, bool)
    for mask, _ in checks:
        failed |= np.broadcast_to(mask, batch)
    use_bootstrap = (~failed) & (n_valid <= BOOTSTRAP_MAX_POINTS)
    draws = None
    if rho is not None and errors == "bootstrap" and use_bootstrap.any():
        draws = _bootstrap_draws(A, s, rho, valid, waist_rows, optics, plane, int(n_bootstrap), seed)
        _apply_bootstrap(out, draws, use_bootstrap, optics.beta_gamma)
    if max_relative_error is not None:
        rel = out["norm_emittance_err"] / out["norm_emittance"]
        checks.append((~(rel <= max_relative_error), f"relative error above {max_relative_error:g}"))

    reason = np.full(batch, None, dtype=object)
    failed = np.zeros(batch, bool)
    for mask, why in reversed(checks):  # the first applicable reason wins
        mask = np.broadcast_to(mask, batch)
        reason[mask] = why
        failed |= mask
    for key in list(out):
        if key != "norm_emittance_draws":
            out[key] = np.where(failed, np.nan, out[key])
    if "norm_emittance_draws" in out:
        out["norm_emittance_draws"] = np.where(failed[..., None], np.nan, out["norm_emittance_draws"])
    else:
        out["norm_emittance_draws"] = None
    mat = np.stack([np.stack([s[..., 0], s[..., 1]], -1), np.stack([s[..., 1], s[..., 2]], -1)], -2)
    out["beam_matrix"] = np.where(failed[..., None, None], np.nan, mat)
    out["covariance"] = np.where(failed[..., None, None], np.nan, cov)
    out["n_points"] = n_valid
    out["chi2"] = chi2
    out["reason"] = reason
    return out


def combine_arrays(x: dict, y: dict) -> tuple[np.ndarray, np.ndarray]:
    """The geometric mean sqrt(eps_nx eps_ny) ``(...)`` (m rad) and its error from two planes' arrays.

    With both planes' bootstrap refits (independent noise, paired by index): the planes' corrected values,
    times the square root's own correction sqrt(mean x* mean y*) / mean sqrt(x* y*) over the pairs where
    both refits succeeded (>= 1: the root of a noisy product falls low), and the pairs' 68.3% half-width
    scaled alike. Otherwise first-order propagation with independent planes. NaN where either plane failed.
    """
    ex, ey = x["norm_emittance"], y["norm_emittance"]
    g = np.sqrt(ex * ey)
    g_err = g * 0.5 * np.hypot(x["norm_emittance_err"] / ex, y["norm_emittance_err"] / ey)
    dx, dy = x.get("norm_emittance_draws"), y.get("norm_emittance_draws")
    if dx is not None and dy is not None:
        n = min(dx.shape[-1], dy.shape[-1])
        d = np.sqrt(dx[..., :n] * dy[..., :n])
        both = np.isfinite(d)
        mean = _masked_mean(d)
        root = np.sqrt(
            _masked_mean(np.where(both, dx[..., :n], np.nan)) * _masked_mean(np.where(both, dy[..., :n], np.nan))
        )
        have = both.any(-1)
        g_c = g * root / mean
        g_c_err = _masked_quantile(np.abs(d - mean[..., None]), COVERAGE) * g_c / mean
        g, g_err = np.where(have, g_c, g), np.where(have, g_c_err, g_err)
    return g, g_err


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
    if (sig <= 0).any():
        i, j = np.argwhere(sig <= 0)[0]
        raise ValueError(
            f"sigma[{i}, {j}]={float(sig[i, j])!r}: expected a positive beam size in metres (or NaN "
            "for a failed measurement)"
        )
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
    weights: Weights = "fitted",
    errors: Errors = "bootstrap",
    n_bootstrap: int = N_BOOTSTRAP,
    seed: int = 0,
) -> EmittanceFit:
    """Fit one quad scan in both planes.

    Args:
        q_kg: ``(n,)`` scan-quad settings (kG).
        sigma: ``(n, 2)`` measured rms sizes (sigma_x, sigma_y) in metres; NaN for a failed measurement.
        sigma_err: ``(n, 2)`` one-sigma errors in metres, or ``None`` (unknown: the covariance is then
            estimated from the residuals and the result says so in ``notes``; never a silent default).
        optics: the beamline (:class:`~multipoint_emittance.optics.ScanOptics`).
        use: ``(n, 2)`` booleans, which points enter each plane's fit (default all).
        require_waist, max_relative_error, weights, errors, n_bootstrap, seed: see :func:`fit_plane_arrays`
            (the y plane's bootstrap uses ``seed + 1``: the planes' noise is independent).

    Returns:
        :class:`EmittanceFit`; never raises for bad data.

    Raises:
        ValueError: mismatched lengths, sizes <= 0, non-positive errors, non-finite settings.
    """
    q, sig, err, mask = _check_args(q_kg, sigma, sigma_err, use)
    arrays = {}
    for j, p in enumerate(PLANES):
        sj = np.where(mask[:, j], sig[:, j], np.nan)
        ej = None if err is None else err[:, j]
        arrays[p] = fit_plane_arrays(
            q, sj, ej, optics, p, require_waist, max_relative_error, weights, errors, n_bootstrap, seed + j
        )
    planes = {p: _plane_from_arrays(p, a, err is None) for p, a in arrays.items()}
    g, g_err = combine_arrays(arrays["x"], arrays["y"])
    return _combine(planes["x"], planes["y"], float(g), float(g_err))


def _plane_from_arrays(plane: str, a: dict, from_residuals: bool) -> PlaneFit:
    arrays = ("beam_matrix", "covariance", "reason", "n_points", "norm_emittance_draws")
    scalars = {k: float(v) for k, v in a.items() if k not in arrays}
    draws = a["norm_emittance_draws"]
    return PlaneFit(
        plane=plane,
        beam_matrix=np.asarray(a["beam_matrix"]),
        covariance=np.asarray(a["covariance"]),
        n_points=int(a["n_points"]),
        reason=a["reason"].item(),
        errors_from_residuals=from_residuals,
        norm_emittance_draws=None if draws is None else np.asarray(draws),
        **scalars,
    )


def _combine(x: PlaneFit, y: PlaneFit, g: float, g_err: float) -> EmittanceFit:
    notes = ["errors estimated from the fit residuals (no beam-size errors given)"] if x.errors_from_residuals else []
    for p in (x, y):
        if p.ok and p.bootstrap_failed > 0.1:
            notes.append(
                f"{p.plane}: {p.bootstrap_failed:.0%} of the bootstrap's refits failed: the scan barely "
                "determines the beam; the errors are rough"
            )
    if not (x.ok and y.ok):
        why = "; ".join(f"{p.plane}: {p.reason}" for p in (x, y) if not p.ok)
        return EmittanceFit(x, y, float("nan"), float("nan"), why, notes)
    return EmittanceFit(x, y, g, g_err, None, notes)


def combine_planes(x: PlaneFit, y: PlaneFit) -> EmittanceFit:
    """Both planes' fits as one :class:`EmittanceFit` (geometric mean as in :func:`combine_arrays`)."""

    def arrays(p: PlaneFit) -> dict:
        keys = ("norm_emittance", "norm_emittance_err", "norm_emittance_fitted")
        return {k: np.asarray(getattr(p, k)) for k in keys} | {"norm_emittance_draws": p.norm_emittance_draws}

    g, g_err = combine_arrays(arrays(x), arrays(y))
    return _combine(x, y, float(g), float(g_err))


def fitted_sizes(fit: PlaneFit, q_kg: np.ndarray, optics: ScanOptics) -> np.ndarray:
    """Model rms size (m) of a fitted plane at settings ``q_kg (...)``; NaN if the fit failed."""
    s = np.array([fit.beam_matrix[0, 0], fit.beam_matrix[0, 1], fit.beam_matrix[1, 1]])
    s2 = (design_matrix(np.asarray(q_kg, dtype=np.float64), optics, fit.plane) * s).sum(-1)
    return np.sqrt(np.clip(s2, 0.0, None))
