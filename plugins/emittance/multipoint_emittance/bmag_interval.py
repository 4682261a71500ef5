"""A 68.3% confidence interval for bmag that keeps its coverage at the bound bmag = 1 (numpy, float64).

bmag = cosh(D), D >= 0 the distance in the Twiss plane between the beam's (beta, alpha) at the screen and the
design's (the hyperbolic distance of the upper half-plane). The reported bmag is the best over the quad range,
so D is the distance from the design point to the curve the quad moves the beam along; to first order the
fit's *signed* distance is normal about the truth, and the reported D is its absolute value: a folded normal
|N(D, sigma_D)|, with sigma_D = (linearised error of bmag) / sinh(D) (the chain rule; it stays finite as
D -> 0, where the error of bmag itself vanishes).

A symmetric bmag +- error is not a 68.3% interval near a matched beam: bmag is biased up (the fold) and the
error falls to 0 there, so it covers a matched beam's truth in 91-97% of the scans of bench/fit_calibration.py.
The interval here is Feldman and Cousins' unified construction (G. J. Feldman and R. D. Cousins, Phys. Rev. D
57, 3873 (1998)) for the folded normal: for each true D the 68.3% of outcomes with the highest likelihood ratio
against the best D >= 0, then every D whose set holds the observation. Its coverage is 68.3% for every true
D >= 0, the bound included; near the bound it is [1, upper], shorter the closer the fit is to the match (as
the construction requires to keep its coverage exact), and it leaves 1 out once D exceeds sigma_D.

The construction depends only on x = D / sigma_D; it is tabulated once (a 2-D grid, vectorised, step 0.005,
about a second) and read by linear interpolation (coverage within 0.003 of 68.3%). Beyond
x = :data:`_X_TABLE` it is D +- sigma_D.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

COVERAGE = 0.6827
_X_TABLE = 7.0  # above this x the interval is D +- sigma_D to the table's resolution
_STEP = 0.005  # grid step of the table, in units of sigma_D


@lru_cache(maxsize=1)
def _table() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(x, lo, hi)``: the unified interval [lo, hi] of D / sigma_D for an observed D / sigma_D = x."""
    x = np.arange(0.0, _X_TABLE + 8.0, _STEP)  # observations (to well past the largest accepted one)
    nu = np.arange(0.0, _X_TABLE + 3.0, _STEP)  # true values
    # folded-normal density of an observation x given the truth nu (up to 1/sqrt(2 pi))
    f = np.exp(-0.5 * (x - nu[:, None]) ** 2) + np.exp(-0.5 * (x + nu[:, None]) ** 2)
    # the best nu >= 0 for each x: 0 for x <= 1, else the root of nu = x tanh(x nu) (fixed point, monotone)
    best = np.where(x > 1, x, 0.0)
    for _ in range(300):
        best = np.where(x > 1, x * np.tanh(x * best), 0.0)
    f_best = np.exp(-0.5 * (x - best) ** 2) + np.exp(-0.5 * (x + best) ** 2)
    order = np.argsort(-(f / f_best), axis=1, kind="stable")  # per truth, outcomes by likelihood ratio
    prob = np.take_along_axis(f, order, 1) * _STEP / np.sqrt(2 * np.pi)
    n_acc = (np.cumsum(prob, 1) < COVERAGE).sum(1) + 1  # per truth, how many outcomes make up 68.3%
    accepted = np.zeros(f.shape, bool)
    np.put_along_axis(accepted, order, np.arange(x.size)[None, :] < n_acc[:, None], 1)
    keep = x <= _X_TABLE
    nu_grid = np.broadcast_to(nu[:, None], f.shape)
    lo = np.where(accepted, nu_grid, np.inf).min(0)[keep]
    hi = np.where(accepted, nu_grid, -np.inf).max(0)[keep]
    return x[keep], lo, hi


def distance_interval(d: np.ndarray, sigma_d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The 68.3% unified interval ``(lo, hi)`` of a distance D >= 0 observed as ``d`` with error ``sigma_d``.

    ``d, sigma_d (...)`` broadcast together; NaN in, NaN out; ``sigma_d == 0`` gives [d, d].
    """
    d, sd = np.broadcast_arrays(np.asarray(d, dtype=np.float64), np.asarray(sigma_d, dtype=np.float64))
    xs, lo_t, hi_t = _table()
    with np.errstate(divide="ignore", invalid="ignore"):
        x = np.where(sd > 0, d / sd, np.inf)
    inside = x <= _X_TABLE
    xi = np.where(inside, x, 0.0)
    lo = np.where(inside, np.interp(xi, xs, lo_t) * sd, d - sd)
    hi = np.where(inside, np.interp(xi, xs, hi_t) * sd, d + sd)
    bad = ~(np.isfinite(d) & np.isfinite(sd) & (sd >= 0))
    return np.where(bad, np.nan, lo), np.where(bad, np.nan, hi)


def bmag_interval(bmag: np.ndarray, bmag_err: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The 68.3% interval ``(lo, hi)`` of bmag from the fit's bmag ``(...)`` and its linearised error ``(...)``.

    bmag = cosh(D): the interval of D by :func:`distance_interval` with sigma_D = bmag_err / sinh(D), mapped back.
    """
    b = np.asarray(bmag, dtype=np.float64)
    d = np.arccosh(np.maximum(b, 1.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        sd = np.where(d > 0, np.asarray(bmag_err, dtype=np.float64) / np.sinh(d), 0.0)
    lo, hi = distance_interval(np.where(np.isfinite(b), d, np.nan), sd)
    return np.cosh(lo), np.cosh(hi)
