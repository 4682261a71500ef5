"""Machine-side adaptive scan: one regression test per defect of the public implementation, and counts."""

import numpy as np
import pytest
import torch
from multipoint_emittance.adaptive_scan import AdaptiveScanConfig, adaptive_scan, convex_region, fine_window
from multipoint_emittance.analytic import AnalyticBeam
from multipoint_emittance.source import BeamSizes


def _measure_from(fn_x, fn_y, rel_err=0.03):
    """A measure() with sizes sigma_x = fn_x(q), sigma_y = fn_y(q) (m) and relative errors."""

    def measure(q):
        sig = torch.tensor(np.stack([fn_x(q), fn_y(q)], -1))
        return BeamSizes(sig, [None] * len(q), rel_err * sig if rel_err else None)

    return measure


def _analytic_measure(optics, **kw):
    src = AnalyticBeam(optics, **kw)
    c = torch.zeros(2, dtype=torch.float64)
    return src, lambda q: src.beam_sizes(c.expand(len(q), -1), torch.as_tensor(q))


def _distinct(q, tol):
    d = np.abs(q[:, None] - q[None, :]) + np.eye(len(q)) * 1e9
    return d.min() > tol


def test_negative_parabola_minimum_gives_a_real_window():
    # the rough parabola dips below zero between the points (public code: complex roots, uncaught error)
    q = np.array([-6.0, -4.0, -2.0, 0.0])
    y = (q + 3) ** 2 - 0.5
    lo, hi = fine_window(q, y, (-8.0, 2.0))
    assert np.isfinite([lo, hi]).all() and -8 <= lo < -3 < hi <= 2


def test_single_inflection_point_does_not_crash():
    q = np.linspace(-5, 1, 12)
    y = (q + 3) ** 2 + 0.3 * (q + 3) ** 3 + 5  # sigma^2'' = 2 + 1.8 (q + 3): one root at q = -4.11
    lo, hi = convex_region(q, y)
    assert lo == pytest.approx(-3 - 2 / 1.8, abs=1e-6) and hi == np.inf


def test_noisy_runs_never_crash(optics):
    # 40 runs at 5% noise (the public code crashed in half of them)
    for seed in range(40):
        src = AnalyticBeam(optics, noise=0.05, seed=seed)
        c = torch.tensor([0.3, -0.2], dtype=torch.float64)
        res = adaptive_scan(lambda q: src.beam_sizes(c.expand(len(q), -1), torch.as_tensor(q)), optics)
        assert res.n_measurements == len(set(np.round(res.q, 9)))


def test_waist_just_outside_rough_range_is_found(optics):
    # y waist at -7 kG: outside the rough scan (-6..0), inside the quad's bounds (-8, 2)
    src, measure = _analytic_measure(optics, alpha0=(6.0, -10.0))
    res = adaptive_scan(measure, optics)
    assert res.fit.ok, res.fit.reason
    assert _distinct(res.q, 0.05)
    truth = src.true_beam_matrices(torch.zeros(2))
    eps_y = float(torch.sqrt(truth[1, 0] * truth[1, 2] - truth[1, 1] ** 2))
    assert res.fit.y.emittance == pytest.approx(eps_y, rel=1e-9)
    assert res.windows["y"][0] < -6.0


def test_fewer_than_three_good_points_does_not_crash(optics):
    src, measure = _analytic_measure(optics)

    shots = []

    def mostly_failing(q):  # only the first two shots of the whole scan see beam
        r = measure(q)
        good = np.arange(len(shots), len(shots) + len(q)) < 2
        shots.extend(q)
        sig = torch.where(torch.tensor(good)[:, None], r.sigma, torch.tensor(float("nan")))
        return BeamSizes(sig, [None if g else "no beam" for g in good], r.sigma_err)

    res = adaptive_scan(mostly_failing, optics)
    assert not res.fit.ok and res.fit.x.reason == res.fit.y.reason == "too few points"
    assert res.reasons.count("no beam") == res.n_measurements - 2


def test_concave_data_at_the_bound_gives_distinct_points(optics):
    # sizes that shrink towards the lower bound and are concave: no waist to be found
    fn = lambda q: np.sqrt(1e-8 * (3 - ((q - 2) / 10) ** 2))  # noqa: E731
    res = adaptive_scan(_measure_from(fn, fn), optics)
    assert _distinct(res.q, 0.05)
    assert (res.q >= -8).all() and (res.q <= 2).all()
    assert not res.fit.ok and res.fit.reason


def test_monotone_data_does_not_crash(optics):
    fn = lambda q: 1e-4 * (1 + (q + 8) / 10)  # noqa: E731
    res = adaptive_scan(_measure_from(fn, fn), optics)
    assert not res.fit.ok and _distinct(res.q, 0.05)


def test_recorded_points_are_what_was_measured_and_exact_without_noise(optics):
    # public code: a skipped request was recorded at the requested q with a neighbour's size (0.18% bias)
    src, measure = _analytic_measure(optics)
    res = adaptive_scan(measure, optics, AdaptiveScanConfig(reuse_tol_kg=0.3))
    truth = src.true_sizes(torch.zeros(res.n_measurements, 2), torch.as_tensor(res.q)).numpy()
    # the same sizes, not bitwise: the batched recomputation may round differently on another CPU
    np.testing.assert_allclose(res.sigma, truth, rtol=1e-12, atol=0)
    assert res.fit.geometric_mean == pytest.approx(float(src.true_emittance(torch.zeros(2))), rel=1e-9)


def test_both_planes_use_every_point(optics):
    _, measure = _analytic_measure(optics)
    res = adaptive_scan(measure, optics)
    assert res.use.all()
    assert res.fit.x.n_points == res.fit.y.n_points == res.n_measurements


def test_missing_errors_are_not_invented(optics):
    src = AnalyticBeam(optics, noise=0.03, seed=5)
    c = torch.zeros(2, dtype=torch.float64)

    def no_errors(q):
        r = src.beam_sizes(c.expand(len(q), -1), torch.as_tensor(q))
        return BeamSizes(r.sigma, r.reasons, None)

    res = adaptive_scan(no_errors, optics)
    assert np.isnan(res.sigma_err).all()
    assert res.fit.x.errors_from_residuals and any("residuals" in n for n in res.fit.notes)


def test_default_counts_follow_the_paper(optics):
    counts = []
    for seed, c in enumerate(([0.0, 0.0], [1.0, -1.0], [-1.5, 0.5], [0.5, 1.5])):
        src = AnalyticBeam(optics, noise=0.03, seed=seed)
        cc = torch.tensor(c, dtype=torch.float64)
        res = adaptive_scan(lambda q: src.beam_sizes(cc.expand(len(q), -1), torch.as_tensor(q)), optics)
        assert res.fit.ok, res.fit.reason
        assert res.steps[:4] == ["rough"] * 4
        counts.append(res.n_measurements)
    assert 15 <= np.mean(counts) <= 21, counts


def test_the_adaptive_scan_fits_with_the_calibrated_fit(optics):
    # the machine-side scan (and through it the baselines' query_objective) uses fit_emittance's defaults
    from multipoint_emittance.fit import fit_emittance

    src = AnalyticBeam(optics, noise=0.1, seed=3)
    c = torch.zeros(2, dtype=torch.float64)
    res = adaptive_scan(lambda q: src.beam_sizes(c.expand(len(q), -1), torch.as_tensor(q)), optics)
    assert res.fit.ok and res.fit.x.norm_emittance_draws is not None and np.isfinite(res.fit.x.bootstrap_failed)
    ref = fit_emittance(res.q, res.sigma, res.sigma_err, optics, use=res.use)
    assert res.fit.geometric_mean == ref.geometric_mean and res.fit.geometric_mean_err == ref.geometric_mean_err
