"""The machine-side adaptive quad scan: rough scan, waist, fine window, symmetry, convex region, fill, fit.

One emittance measurement at fixed controls, as a black-box optimiser pays for it (about 18 beam sizes with
the defaults, as in the paper). Every beam-size measurement gives both planes and both planes use it. The
procedure is written against the failure modes of the public implementation (see the reference): the
window is always real and inside the scan quad's bounds (never at a clipped duplicate), a requested setting
close to an earlier one is skipped rather than recorded with the neighbour's data, concave, monotone or
too-short data take a defined path, and missing errors are reported, not replaced by a guess.

Shapes: settings ``q`` in kG ``(n,)``, sizes ``sigma (n, 2)`` in metres.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch
from pydantic import Field, model_validator

from multipoint.common.config import StrictConfig

from .fit import PLANES, EmittanceFit, fit_emittance
from .optics import ScanOptics
from .source import BeamSizes

Measure = Callable[[np.ndarray], BeamSizes]
"""``measure(q_kg (k,)) -> BeamSizes`` at the fixed controls of the scan."""


class WindowConfig(StrictConfig):
    """How a fine window is chosen and a fit accepted; shared by the machine-side and the virtual scan.

    level: the window is where the rough parabola is below ``level`` x its minimum; max_half_width_kg,
    min_width_kg: limits of the window; require_waist: a fit whose waist is not inside its data fails.
    """

    level: float = Field(default=2.0, gt=1.0)
    max_half_width_kg: float = Field(default=2.5, gt=0)
    min_width_kg: float = Field(default=1.0, gt=0)
    require_waist: bool = True


class AdaptiveScanConfig(WindowConfig):
    """Counts and tolerances of each step (defaults follow the paper and PyEmittance's description).

    rough_kg: rough-scan settings; ``None``: ``n_rough`` evenly over the quad bounds.
    n_fine: fine points per plane. level: the window is where the parabola is below ``level`` x its minimum.
    max_half_width_kg, min_width_kg: limits of the fine window. reuse_tol_kg: a request this close to a
    measured setting is skipped. symmetry / convex: run those steps. max_symmetry_points: per plane.
    n_target: points each plane's fit should have after the convex cut (the fill step tops up to it).
    require_waist, max_relative_error: passed to the fit.
    """

    rough_kg: tuple[float, ...] | None = None
    n_rough: int = Field(default=4, ge=3)
    n_fine: int = Field(default=7, ge=3)
    reuse_tol_kg: float = Field(default=0.05, ge=0)
    symmetry: bool = True
    max_symmetry_points: int = Field(default=3, ge=0)
    convex: bool = True
    n_target: int = Field(default=7, ge=3)
    max_relative_error: float | None = Field(default=None, gt=0)

    @model_validator(mode="after")
    def _rough(self) -> "AdaptiveScanConfig":
        if self.rough_kg is not None and len(self.rough_kg) < 3:
            raise ValueError(f"rough_kg={self.rough_kg}: expected at least 3 settings")
        return self


@dataclass
class AdaptiveScan:
    """Everything one adaptive scan measured, and its fit.

    q: ``(n,)`` settings (kG) in measurement order; sigma, sigma_err: ``(n, 2)`` (m; errors NaN where the
    source gave none); reasons: per point, ``None`` or why it failed; steps: which step asked for it;
    use: ``(n, 2)`` which points each plane's fit used; windows: per plane the fine window (kG).
    """

    q: np.ndarray
    sigma: np.ndarray
    sigma_err: np.ndarray
    reasons: list[str | None]
    steps: list[str]
    use: np.ndarray
    windows: dict[str, tuple[float, float]]
    fit: EmittanceFit

    @property
    def n_measurements(self) -> int:
        return int(self.q.shape[0])


# ----------------------------------------------------------------------------------------------------------
# the fine window (also used by the CLI plot)


def fit_into_bounds(centre: float, half: float, bounds: tuple[float, float], min_width: float) -> tuple[float, float]:
    """A window of at least ``min_width`` around ``centre``, shifted (not clipped) to lie inside ``bounds``."""
    lo_b, hi_b = bounds
    width = min(max(2 * half, min_width), hi_b - lo_b)
    lo = min(max(centre - width / 2, lo_b), hi_b - width)
    return lo, lo + width


def fine_window(
    q: np.ndarray,
    sig2: np.ndarray,
    bounds: tuple[float, float],
    level: float = 2.0,
    max_half_width: float = 2.5,
    min_width: float = 1.0,
) -> tuple[float, float]:
    """The fine-scan window ``(lo, hi)`` (kG) for one plane from a rough scan ``q (n,)``, ``sig2 (n,)`` (m^2).

    Convex parabola: between the two settings where it reaches ``level`` x its minimum (a real pair by
    construction: a non-positive minimum uses the smallest measured value instead), at most
    ``max_half_width`` from the vertex. Otherwise (concave, flat, fewer than 3 settings): the widest window
    around the smallest measured size. Always inside ``bounds`` and at least ``min_width`` wide.
    """
    ok = np.isfinite(sig2)
    q, y = np.asarray(q, dtype=np.float64)[ok], np.asarray(sig2, dtype=np.float64)[ok]
    if y.size == 0:
        return fit_into_bounds(0.5 * sum(bounds), np.inf, bounds, min_width)
    centre, half = float(q[np.argmin(y)]), max_half_width
    if np.unique(q).size >= 3:
        mid, span = 0.5 * (q.max() + q.min()), 0.5 * (q.max() - q.min())
        a, b, c = np.polyfit((q - mid) / span, y, 2)
        if a > 1e-12 * np.abs(y).max():
            vertex = -b / (2 * a)
            m = c - b * b / (4 * a)
            base = m if m > 0 else y.min()
            hw = np.sqrt((level * base - m) / a)  # level * base > m always, so real
            centre, half = mid + span * vertex, min(span * hw, max_half_width)
    return fit_into_bounds(centre, half, bounds, min_width)


def convex_region(q: np.ndarray, sig2: np.ndarray) -> tuple[float, float]:
    """The interval between the inflection points of sigma^2(q) that contains the smallest measured size.

    A quartic is fitted to the valid points (at least 6 distinct settings needed, else the whole line);
    its second derivative has 0, 1 or 2 real roots; any number is handled. If the curvature at the
    minimum is not positive, the whole line is returned (nothing to cut).
    """
    ok = np.isfinite(sig2)
    q, y = q[ok], sig2[ok]
    if np.unique(q).size < 6:
        return -np.inf, np.inf
    mid, span = 0.5 * (q.max() + q.min()), 0.5 * (q.max() - q.min())
    p = np.polynomial.Polynomial.fit((q - mid) / span, y, 4, domain=[-1, 1], window=[-1, 1])
    d2 = p.deriv(2)
    # a negligible leading coefficient would put a spurious huge root in and spoil the small one
    d2 = d2.trim(tol=1e-9 * np.abs(d2.coef).max())
    u_min = (q[np.argmin(y)] - mid) / span
    if d2(u_min) <= 0:
        return -np.inf, np.inf
    roots = np.sort([r.real for r in d2.roots() if abs(r.imag) < 1e-12])
    lo = max([r for r in roots if r < u_min], default=-np.inf)
    hi = min([r for r in roots if r > u_min], default=np.inf)
    return mid + span * lo, mid + span * hi


# ----------------------------------------------------------------------------------------------------------
# the procedure


class _Recorder:
    """Measures requested settings, skipping near-duplicates, and keeps every measured point."""

    def __init__(self, measure: Measure, bounds: tuple[float, float], tol: float):
        self.measure, self.bounds, self.tol = measure, bounds, tol
        self.q: list[float] = []
        self.sigma: list[np.ndarray] = []
        self.err: list[np.ndarray] = []
        self.reasons: list[str | None] = []
        self.steps: list[str] = []

    def request(self, qs, step: str) -> None:
        todo: list[float] = []
        for q in np.clip(np.asarray(qs, dtype=np.float64), *self.bounds):
            if all(abs(q - p) > self.tol for p in self.q + todo):
                todo.append(float(q))
        if not todo:
            return
        res = self.measure(np.array(todo))
        sig = torch.as_tensor(res.sigma, dtype=torch.float64).numpy().reshape(len(todo), 2)
        err = (
            np.full_like(sig, np.nan)
            if res.sigma_err is None
            else torch.as_tensor(res.sigma_err, dtype=torch.float64).numpy().reshape(len(todo), 2)
        )
        reasons = list(res.reasons) if res.reasons else [None] * len(todo)
        for i, q in enumerate(todo):
            self.q.append(q)
            self.sigma.append(sig[i])
            self.err.append(err[i])
            self.reasons.append(reasons[i])
            self.steps.append(step)

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        sig = np.array(self.sigma).reshape(-1, 2)
        # a failed shot or a zero or negative size from a faulty reader is not data
        sig = np.where(np.isfinite(sig) & (sig > 0), sig, np.nan)
        err = np.array(self.err).reshape(-1, 2)
        err = np.where(np.isfinite(err) & (err > 0), err, np.nan)
        return np.array(self.q), sig, err


def _mirror_points(q: np.ndarray, centre: float, window: tuple[float, float], tol: float, cap: int) -> list[float]:
    """Mirror images about ``centre`` of the long side's points in ``window``, enough to balance the sides."""
    inside = q[(q >= window[0] - tol) & (q <= window[1] + tol)]
    left, right = inside[inside < centre - tol], inside[inside > centre + tol]
    long_side = left if left.size > right.size else right
    short_side = right if left.size > right.size else left
    need = min(abs(left.size - right.size), cap)
    out: list[float] = []
    for p in sorted(long_side, key=lambda v: abs(v - centre)):
        if len(out) == need:
            break
        m = 2 * centre - p
        if not np.any(np.abs(short_side - m) <= tol):
            out.append(float(m))
    return out


def adaptive_scan(measure: Measure, optics: ScanOptics, config: AdaptiveScanConfig | None = None) -> AdaptiveScan:
    """Run the adaptive scan on ``measure`` and fit; never raises for bad data (the fit says why it failed)."""
    cfg = config or AdaptiveScanConfig()
    bounds = tuple(float(b) for b in optics.quad_bounds_kg)
    rec = _Recorder(measure, bounds, cfg.reuse_tol_kg)
    rough = cfg.rough_kg if cfg.rough_kg is not None else np.linspace(*bounds, cfg.n_rough)
    rec.request(rough, "rough")

    windows: dict[str, tuple[float, float]] = {}
    for j, p in enumerate(PLANES):
        q, sig, _ = rec.arrays()
        windows[p] = fine_window(q, sig[:, j] ** 2, bounds, cfg.level, cfg.max_half_width_kg, cfg.min_width_kg)
        rec.request(np.linspace(*windows[p], cfg.n_fine), f"fine-{p}")

    if cfg.symmetry:
        for j, p in enumerate(PLANES):
            q, sig, _ = rec.arrays()
            ok = np.isfinite(sig[:, j])
            if ok.sum() >= 1:
                centre = float(q[ok][np.argmin(sig[ok, j])])
                rec.request(
                    _mirror_points(q[ok], centre, windows[p], cfg.reuse_tol_kg, cfg.max_symmetry_points),
                    f"symmetry-{p}",
                )

    regions = {p: (-np.inf, np.inf) for p in PLANES}
    for j, p in enumerate(PLANES):
        q, sig, _ = rec.arrays()
        if cfg.convex:
            regions[p] = convex_region(q, sig[:, j] ** 2)
        in_region = (q >= regions[p][0]) & (q <= regions[p][1]) & np.isfinite(sig[:, j])
        missing = cfg.n_target - int(in_region.sum())
        if missing > 0:
            lo, hi = max(windows[p][0], regions[p][0]), min(windows[p][1], regions[p][1])
            if hi - lo < cfg.min_width_kg:
                lo, hi = windows[p]
            taken = q[in_region]
            grid = np.linspace(lo, hi, cfg.n_target + missing)
            # the grid points farthest from what is already measured first
            grid = sorted(grid, key=lambda g: -np.min(np.abs(taken - g)) if taken.size else 0.0)
            rec.request(grid[:missing], f"fill-{p}")

    q, sig, err = rec.arrays()
    use = np.stack([(q >= regions[p][0]) & (q <= regions[p][1]) for p in PLANES], -1)
    have_err = np.isfinite(err)
    # points without an error: fit without weights if none has one, else drop them (never invent an error)
    fit_err = None if not have_err.any() else err
    fit = fit_emittance(
        q, sig, fit_err, optics, use=use, require_waist=cfg.require_waist, max_relative_error=cfg.max_relative_error
    )
    if fit_err is not None and not have_err.all():
        fit.notes.append(f"{int((~have_err & np.isfinite(sig)).sum())} beam sizes without an error were not used")
    return AdaptiveScan(q, sig, err, rec.reasons, rec.steps, use, windows, fit)
