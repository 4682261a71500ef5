"""Monte Carlo calibration of the one-scan fit: bias and one-sigma coverage against a known beam.

The oracle: the beam matrix is known, its sizes are M Sigma0 M^T multiplied out (thick quad), its bmag the
best over the quad range from the Twiss at the screen on a fine grid. Scans get relative Gaussian noise
(seeded); the test asserts what the fit promises (docs/emittance.md): eps_n within 1% on average and
|estimate - truth| < error in 64-72% of the scans for eps_n, beta, alpha and the geometric mean, and
bmag_lo <= truth <= bmag_hi as often for bmag (a matched beam included).
bench/fit_calibration.py runs the full grid of beams, noise levels and point counts.
"""

import numpy as np
import pytest
from emittance_helpers import beam_matrix, exact_sizes, true_bmag
from multipoint_emittance.fit import combine_arrays, fit_plane_arrays

N_SCANS, N_BOOTSTRAP = 1500, 100


def _beam(optics, eps_n, beta, alpha):
    return beam_matrix(eps_n / optics.beta_gamma, beta, alpha)


def _calibration(optics, beams, n_points, noise, errors_from, seed, **fit_kwargs):
    """Fit N_SCANS noisy scans per plane; per quantity (bias, coverage) and the failed fraction."""
    q = np.linspace(-7, 1.5, n_points)
    rng = np.random.default_rng(seed)
    out, truth = {}, {}
    for j, (p, twiss) in enumerate(beams.items()):
        s = _beam(optics, *twiss)
        mu = exact_sizes(optics, s, q, p)
        sig = mu * (1 + noise * rng.standard_normal((N_SCANS, n_points)))
        err = noise * (sig if errors_from == "measured" else mu * np.ones_like(sig))
        out[p] = fit_plane_arrays(q, sig, err, optics, p, n_bootstrap=N_BOOTSTRAP, seed=seed + j, **fit_kwargs)
        truth[p] = dict(norm_emittance=twiss[0], beta=twiss[1], alpha=twiss[2], bmag=true_bmag(optics, s, p))
    stats = {}
    for p in beams:
        for k, t in truth[p].items():
            est, err = out[p][k], out[p][k + "_err"]
            ok = np.isfinite(est)
            covered = np.abs(est[ok] - t) < err[ok]
            if k == "bmag":  # bmag's calibrated statement is its interval (bmag >= 1: not a symmetric +- error)
                covered = (out[p]["bmag_lo"][ok] <= t) & (t <= out[p]["bmag_hi"][ok])
            stats[p, k] = (est[ok].mean() / t - 1, covered.mean())
        stats[p, "failed"] = np.mean([r is not None for r in out[p]["reason"]])
    g, g_err = combine_arrays(out["x"], out["y"])
    g_true = np.sqrt(truth["x"]["norm_emittance"] * truth["y"]["norm_emittance"])
    ok = np.isfinite(g)
    stats["gm"] = (g[ok].mean() / g_true - 1, (np.abs(g[ok] - g_true) < g_err[ok]).mean())
    return stats


def _assert_calibrated(stats, planes="xy"):
    for p in planes:
        assert stats[p, "failed"] < 0.01, stats[p, "failed"]
        assert abs(stats[p, "norm_emittance"][0]) < 0.01, (p, stats[p, "norm_emittance"])
        for k in ("norm_emittance", "beta", "alpha", "bmag"):
            assert 0.64 <= stats[p, k][1] <= 0.72, (p, k, stats[p, k])
    assert abs(stats["gm"][0]) < 0.01 and 0.64 <= stats["gm"][1] <= 0.72, stats["gm"]


# the beams of the Monte Carlo, eps_n (m rad), beta (m), alpha at the quad entrance
BEAM_A = {"x": (0.54e-6, 12.0, 6.0), "y": (0.40e-6, 9.0, -3.0)}  # waists at -0.2 and -3.6 kG
BEAM_C = {"x": (0.6e-6, 8.0, 2.0), "y": (0.5e-6, 5.0, -5.0)}  # waists at +0.95 and -6.5 kG: near the scan's ends


def test_waist_inside_15_points_10_percent_errors_quoted_from_measured_sizes(optics):
    # the fit before 2026-12-18 (weights from the measured sizes): eps_n 4% low, coverage 0.61-0.63
    stats = _calibration(optics, BEAM_A, 15, 0.10, "measured", seed=11)
    _assert_calibrated(stats)


def test_waist_near_the_edge_10_points_10_percent_errors_quoted_from_true_sizes(optics):
    # C's y beam is matched at -6.05 kG (bmag 1.0001): bmag's interval keeps its coverage at the bound
    stats = _calibration(optics, BEAM_C, 10, 0.10, "true", seed=12)
    _assert_calibrated(stats)


def test_waist_inside_15_points_20_percent_coverage(optics):
    stats = _calibration(optics, BEAM_A, 15, 0.20, "measured", seed=13)
    for p in "xy":
        assert abs(stats[p, "norm_emittance"][0]) < 0.02, stats[p, "norm_emittance"]  # 2 standard errors at 20%
        for k in ("norm_emittance", "beta", "alpha", "bmag"):
            assert 0.64 <= stats[p, k][1] <= 0.72, (p, k, stats[p, k])
    assert 0.64 <= stats["gm"][1] <= 0.72, stats["gm"]


def test_the_fit_before_was_biased_on_the_same_scans(optics):
    stats = _calibration(optics, BEAM_A, 15, 0.10, "measured", seed=11, weights="measured", errors="linear")
    assert stats["x", "norm_emittance"][0] < -0.03 and stats["y", "norm_emittance"][0] < -0.03


@pytest.mark.parametrize("noise, n_points", [(0.05, 15), (0.10, 10), (0.20, 10), (0.20, 15)])
def test_bmag_interval_covers_at_and_near_the_bound(optics, noise, n_points):
    # C y: best bmag 1.0001 (matched); B x: 1.013 (nearly). The symmetric bmag +- bmag_err covered these
    # 0.91-0.97 (C y) and up to 0.79 (B x); the interval needs no bootstrap (it uses the linearised error)
    q = np.linspace(-7, 1.5, n_points)
    rng = np.random.default_rng(int(noise * 100) + n_points)
    for p, twiss in (("y", BEAM_C["y"]), ("x", (1.0e-6, 5.0, 2.0))):
        s = _beam(optics, *twiss)
        mu = exact_sizes(optics, s, q, p)
        t = true_bmag(optics, s, p)
        sig = mu * (1 + noise * rng.standard_normal((4000, n_points)))
        out = fit_plane_arrays(q, np.where(sig > 0, sig, np.nan), noise * sig, optics, p, errors="linear")
        ok = np.isfinite(out["bmag"])
        lo, hi = out["bmag_lo"][ok], out["bmag_hi"][ok]
        assert (lo >= 1.0).all() and (lo <= out["bmag"][ok]).all() and (out["bmag"][ok] <= hi).all()
        assert 0.64 <= ((lo <= t) & (t <= hi)).mean() <= 0.72, (p, t, ((lo <= t) & (t <= hi)).mean())
