"""One-scan fit: closed forms, exact recovery, gradients by finite differences, calibration, bad input."""

import numpy as np
import pytest
from emittance_helpers import BEAM_X, BEAM_Y, beam_matrix, exact_sizes
from multipoint_emittance import twiss as tw
from multipoint_emittance.fit import fit_emittance, fit_plane_arrays
from multipoint_emittance.optics import integrated_strength


def _scan(optics, q, noise=0.0, seed=0):
    sx, sy = beam_matrix(**BEAM_X), beam_matrix(**BEAM_Y)
    sig = np.stack([exact_sizes(optics, sx, q, "x"), exact_sizes(optics, sy, q, "y")], -1)
    err = np.full_like(sig, np.nan) if noise == 0 else noise * sig
    if noise:
        sig = sig + err * np.random.default_rng(seed).standard_normal(sig.shape)
    return sig, (0.03 * sig if noise == 0 else err)


@pytest.mark.parametrize("weights", ["fitted", "measured"])
def test_thick_quad_known_beam_fitted_back(optics, weights):
    q = np.linspace(-7, 1.5, 13)
    sig, err = _scan(optics, q)
    fit = fit_emittance(q, sig, err, optics, weights=weights, errors="linear")
    assert fit.ok, fit.reason
    for p, beam in (("x", BEAM_X), ("y", BEAM_Y)):
        f = fit.plane(p)
        assert f.emittance == pytest.approx(beam["eps"], rel=1e-9)
        assert f.beta == pytest.approx(beam["beta"], rel=1e-9)
        assert f.alpha == pytest.approx(beam["alpha"], rel=1e-9)
        assert f.norm_emittance == pytest.approx(beam["eps"] * optics.beta_gamma, rel=1e-9)
    g = np.sqrt(fit.x.norm_emittance * fit.y.norm_emittance)
    assert fit.geometric_mean == pytest.approx(g, rel=1e-12)


def test_bootstrap_moves_an_exact_scan_only_by_the_estimated_bias(optics):
    q = np.linspace(-7, 1.5, 13)
    sig, err = _scan(optics, q)  # exact sizes, quoted with 3% errors
    fit = fit_emittance(q, sig, err, optics)
    for p, beam in (("x", BEAM_X), ("y", BEAM_Y)):
        f = fit.plane(p)
        assert f.norm_emittance_fitted == pytest.approx(beam["eps"] * optics.beta_gamma, rel=1e-9)
        assert f.beta == pytest.approx(beam["beta"], rel=1e-9) and f.alpha == pytest.approx(beam["alpha"], rel=1e-9)
        # sqrt(det) is concave: the refits fall low, so the correction raises eps by a fraction of its error
        shift = f.norm_emittance / f.norm_emittance_fitted - 1
        assert 0 < shift < 0.1 * f.norm_emittance_err / f.norm_emittance
        assert f.bootstrap_failed == 0.0 and f.norm_emittance_draws.shape == (200,)
    # the same data and seed give the same answer
    assert fit_emittance(q, sig, err, optics).geometric_mean == fit.geometric_mean


def test_thin_lens_closed_form(ws02):
    optics = ws02.optics(thin=True)
    d = ws02.downstream.drift_m
    q = np.linspace(-7, 1.5, 9)
    sig, err = _scan(optics, q)
    fit = fit_emittance(q, sig, err, optics, errors="linear")  # the closed form has no bias correction
    for j, p in enumerate("xy"):
        K = (1 if p == "x" else -1) * integrated_strength(q, optics.energy_ev).numpy()
        a, b, c = np.polyfit(K, sig[:, j] ** 2, 2)
        eps = np.sqrt(4 * a * c - b * b) / (2 * d * d)
        assert fit.plane(p).emittance == pytest.approx(eps, rel=1e-7)
        # unchanged by b -> -b (quad polarity), as the closed form says
        assert np.sqrt(4 * a * c - (-b) ** 2) / (2 * d * d) == pytest.approx(eps)


@pytest.mark.parametrize("name", ["emittance", "beta", "alpha"])
def test_twiss_gradients_by_finite_differences(name):
    rng = np.random.default_rng(1)
    for _ in range(5):
        s = beam_matrix(rng.uniform(1, 5), rng.uniform(0.5, 20), rng.uniform(-5, 5))
        g = tw.twiss_jacobian(s)[name]
        fd = np.array(
            [
                (tw.twiss(s + h)[name] - tw.twiss(s - h)[name]) / (2 * h[i])
                for i, h in enumerate(np.eye(3) * 1e-6 * np.abs(s).max())
            ]
        )
        assert np.allclose(g, fd, rtol=1e-6, atol=1e-9 * np.abs(g).max())


def test_bmag_gradient_and_bound():
    rng = np.random.default_rng(2)
    for _ in range(5):
        s = beam_matrix(rng.uniform(1, 5), rng.uniform(0.5, 20), rng.uniform(-5, 5))
        b0, a0 = 1.113, 0.068
        assert tw.bmag(s, b0, a0) >= 1.0
        h = np.eye(3) * 1e-6 * np.abs(s).max()
        fd = np.array([(tw.bmag(s + hi, b0, a0) - tw.bmag(s - hi, b0, a0)) / (2 * hi[i]) for i, hi in enumerate(h)])
        g = tw.bmag_gradient(s, b0, a0)
        assert np.allclose(g, fd, rtol=1e-6, atol=1e-9 * np.abs(g).max())
    assert tw.bmag(beam_matrix(2.0, 1.113, 0.068), 1.113, 0.068) == pytest.approx(1.0)


def test_error_calibration_over_2000_noisy_scans(optics):
    n_scans = 2000
    q = np.linspace(-7, 1.5, 15)
    sx = beam_matrix(**BEAM_X)
    truth = exact_sizes(optics, sx, q, "x")
    rng = np.random.default_rng(12345)
    err = 0.03 * truth
    sig = truth + err * rng.standard_normal((n_scans, q.size))
    out = fit_plane_arrays(q, sig, np.broadcast_to(err, sig.shape), optics, "x", n_bootstrap=50)
    ok = np.array([r is None for r in out["reason"]])
    assert ok.mean() > 0.99
    z = np.abs(out["norm_emittance"][ok] - BEAM_X["eps"] * optics.beta_gamma) / out["norm_emittance_err"][ok]
    coverage = (z < 1).mean()
    assert 0.64 <= coverage <= 0.72, coverage


def test_bad_data_gives_nan_and_reason(optics):
    q = np.linspace(-7, 1.5, 9)
    sig, err = _scan(optics, q)
    few = sig.copy()
    few[2:, 0] = np.nan
    fit = fit_emittance(q, few, err, optics)
    assert fit.x.reason == "too few points" and np.isnan(fit.x.emittance) and fit.y.ok
    assert not fit.ok and np.isnan(fit.geometric_mean)
    # a beam-size curve no positive-definite matrix can give: sigma^2 concave in q
    concave = np.stack([np.sqrt(1e-8 * (1 + 4 - (q + 3) ** 2 / 10)), sig[:, 1]], -1)
    assert "non-physical" in fit_emittance(q, concave, 0.03 * concave, optics).x.reason
    q = np.linspace(-7, 1.5, 12)
    sig, err = _scan(optics, q)
    one_side = q < -4.5  # the y waist is near -3.3 kG
    fit = fit_emittance(q[one_side], sig[one_side], err[one_side], optics)
    assert fit.y.reason == "all points on one side of the waist"
    same = np.full(12, -2.0)
    assert "degenerate" in fit_emittance(same, sig, err, optics).x.reason


def test_missing_errors_are_reported_not_invented(optics):
    q = np.linspace(-7, 1.5, 11)
    sig, _ = _scan(optics, q, noise=0.03, seed=4)
    fit = fit_emittance(q, sig, None, optics)
    assert fit.ok and fit.x.errors_from_residuals
    assert any("residuals" in n for n in fit.notes)
    assert np.isfinite(fit.x.norm_emittance_err)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(q_kg=np.zeros(3)), r"sigma: shape \(9, 2\), expected \(3, 2\)"),
        (dict(sigma=-np.ones((9, 2))), r"sigma\[0, 0\]=-1.0: expected a positive beam size"),
        (dict(sigma=np.zeros((9, 2))), r"sigma\[0, 0\]=0.0: expected a positive beam size"),
        (dict(sigma_err=np.zeros((9, 2))), r"sigma_err\[0, 0\]=0.0: expected a positive"),
        (dict(sigma_err=np.ones((9, 1))), r"sigma_err: shape \(9, 1\)"),
    ],
)
def test_bad_arguments_raise(optics, kwargs, match):
    q = np.linspace(-7, 1.5, 9)
    sig, err = _scan(optics, q)
    args = dict(q_kg=q, sigma=sig, sigma_err=err) | kwargs
    with pytest.raises(ValueError, match=match):
        fit_emittance(optics=optics, **args)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(weights="true"), "weights='true': expected 'fitted' or 'measured'"),
        (dict(errors="mc"), "errors='mc': expected 'bootstrap' or 'linear'"),
        (dict(n_bootstrap=11), "n_bootstrap=11: expected an even number"),
    ],
)
def test_bad_fit_options_raise(optics, kwargs, match):
    with pytest.raises(ValueError, match=match):
        fit_plane_arrays(np.zeros(3), np.ones(3), np.ones(3), optics, "x", **kwargs)


def test_unknown_plane_raises(optics):
    with pytest.raises(ValueError, match="plane='z'"):
        fit_plane_arrays(np.zeros(3), np.ones(3), None, optics, "z")
