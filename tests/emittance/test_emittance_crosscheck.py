"""PyEmittance's EmitCalc and this package's fit on the same scans, in the same LCLS geometries.

Scans are built from known beam matrices (``emittance_helpers``: exact thick- or thin-quad sizes, then seeded
relative Gaussian noise). The oracles are the known beams; the two fits are compared with each other only
within their declared errors, and where they differ by construction (weights, bmag, the geometric mean's
error, units) the test states by how much, as docs/emittance.md ("PyEmittance as a cross-check") does.
"""

import dataclasses

import numpy as np
import pytest
import torch
from emittance_helpers import BEAM_X, BEAM_Y, beam_matrix, exact_sizes
from extras_helpers import require_extra
from multipoint_emittance.beamline import load_beamline
from multipoint_emittance.crosscheck import pyemittance_beamline_info, pyemittance_fit
from multipoint_emittance.fit import fit_emittance
from multipoint_emittance.optics import integrated_strength

pyem_optics = require_extra("pyemittance.optics", "crosscheck")

GEOMETRIES = ("lcls-otr2", "lcls-ws02", "lcls-otr3")
Q = np.linspace(-7.0, 1.5, 15)  # kG, both waists inside (emittance_helpers.BEAM_X / BEAM_Y)
BEAMS = {"x": BEAM_X, "y": BEAM_Y}


def _truth(optics) -> dict:
    return {p: b["eps"] * optics.beta_gamma for p, b in BEAMS.items()}


def _exact(optics, q=Q) -> np.ndarray:
    return np.stack([exact_sizes(optics, beam_matrix(**BEAMS[p]), q, p) for p in "xy"], -1)


def _noisy(optics, noise: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Sizes with relative noise ``noise`` around the exact ones, errors quoted as noise x the measured size."""
    sig = _exact(optics) * (1 + noise * np.random.default_rng(seed).standard_normal((len(Q), 2)))
    return sig, noise * sig


def test_kl_conversion_is_the_same():
    q = np.linspace(-8, 2, 11)
    for energy in (135e6, 125e6, 4e9):
        ours = integrated_strength(torch.as_tensor(q), energy).numpy()
        np.testing.assert_allclose(pyem_optics.kL_from_machine_value(q, energy), ours, rtol=1e-9, atol=0)


def test_beamline_info_carries_the_geometry():
    bl = load_beamline("lcls-otr3")
    info = pyemittance_beamline_info(bl.optics())
    assert info["Lquad"] == 0.108 and info["energy"] == 135e6
    assert info["rMatx"] == info["rMaty"] == [1.0, 4.17, 0.0, 1.0]
    assert info["Twiss0"][2:] == [4.68, 4.68, -1.80, -1.80]
    assert pyemittance_beamline_info(bl.optics(thin=True))["Lquad"] == 0.0  # PyEmittance's thin lens


@pytest.mark.parametrize("thin", [False, True], ids=["thick", "thin"])
@pytest.mark.parametrize("name", GEOMETRIES)
def test_exact_scans_give_the_known_beam_in_both(name, thin):
    optics = load_beamline(name).optics(thin=thin)
    sig = _exact(optics)
    ours = fit_emittance(Q, sig, 0.02 * sig, optics, errors="linear")
    theirs = pyemittance_fit(Q, sig, 0.02 * sig, optics)
    for p in "xy":
        b = BEAMS[p]
        for fit in (ours.plane(p), theirs.plane(p)):
            assert fit.norm_emittance == pytest.approx(_truth(optics)[p], rel=1e-8)
            assert fit.beta == pytest.approx(b["beta"], rel=1e-8)
            assert fit.alpha == pytest.approx(b["alpha"], rel=1e-8)
            s11, s12, s22 = beam_matrix(**b)
            np.testing.assert_allclose(fit.beam_matrix, [[s11, s12], [s12, s22]], rtol=1e-7)


def test_thin_and_thick_lens_disagree_by_the_lens_model_not_the_code():
    """Thick-quad sizes fitted with a thin lens: both codes make the same error (x: +5.7 % at OTR2; the same
    weights, as the misfit makes the answer depend on them)."""
    bl = load_beamline("lcls-otr2")
    sig = _exact(bl.optics())
    ours = fit_emittance(Q, sig, 0.02 * sig, bl.optics(thin=True), weights="measured", errors="linear")
    theirs = pyemittance_fit(Q, sig, 0.02 * sig, bl.optics(thin=True))
    truth = _truth(bl.optics())
    for p in "xy":
        assert ours.plane(p).norm_emittance == pytest.approx(theirs.plane(p).norm_emittance, rel=1e-4)
    assert ours.x.norm_emittance / truth["x"] - 1 == pytest.approx(0.0575, abs=0.002)
    assert ours.y.norm_emittance / truth["y"] - 1 == pytest.approx(0.0197, abs=0.002)


@pytest.mark.parametrize("name", GEOMETRIES)
def test_measured_weights_and_linear_errors_are_pyemittances_estimator(name):
    """weights="measured", errors="linear" is EmitCalc's fit but for its 1/sigma weight term (2e-5 in metres)."""
    optics = load_beamline(name).optics()
    for seed in range(10):
        sig, err = _noisy(optics, 0.1, seed)
        ours = fit_emittance(Q, sig, err, optics, weights="measured", errors="linear")
        theirs = pyemittance_fit(Q, sig, err, optics)
        for p in "xy":
            a, b = ours.plane(p), theirs.plane(p)
            assert a.ok and b.ok
            assert a.norm_emittance == pytest.approx(b.norm_emittance, rel=1e-4)
            assert a.norm_emittance_err == pytest.approx(b.norm_emittance_err, rel=1e-3)
            assert a.beta == pytest.approx(b.beta, rel=1e-4) and a.alpha == pytest.approx(b.alpha, rel=1e-4)


@pytest.mark.parametrize("thin", [False, True], ids=["thick", "thin"])
@pytest.mark.parametrize("name", GEOMETRIES)
def test_noisy_scans_agree_within_their_declared_errors(name, thin):
    """5 % noise, 40 seeded scans: the two fits of the same scan differ by less than their errors combined
    (95 % of the planes by less than half of it), and each is as near the known beam as its error says."""
    optics = load_beamline(name).optics(thin=thin)
    truth = _truth(optics)
    ratio, ours_z, theirs_z = [], [], []
    for seed in range(40):
        sig, err = _noisy(optics, 0.05, seed)
        ours, theirs = fit_emittance(Q, sig, err, optics), pyemittance_fit(Q, sig, err, optics)
        for p in "xy":
            a, b = ours.plane(p), theirs.plane(p)
            assert a.ok and b.ok, (seed, p, a.reason)
            combined = np.hypot(a.norm_emittance_err, b.norm_emittance_err)
            ratio.append(abs(a.norm_emittance - b.norm_emittance) / combined)
            ours_z.append(abs(a.norm_emittance - truth[p]) / a.norm_emittance_err)
            theirs_z.append(abs(b.norm_emittance - truth[p]) / b.norm_emittance_err)
    assert max(ratio) < 1.0 and np.quantile(ratio, 0.95) < 0.5
    for z in (ours_z, theirs_z):  # one-sigma coverage of the truth, 80 planes: 0.68 +- 0.05
        assert 0.55 <= np.mean(np.array(z) < 1) <= 0.82 and max(z) < 4


def test_at_10_percent_noise_pyemittance_is_low_by_its_measured_weights():
    """The documented disagreement: 200 scans on OTR2 at 10 % noise. Weights from the measured sizes favour
    the points measured low: EmitCalc's eps_n is 4-5 % low; this fit's (fitted weights, bootstrap) within 1 %
    (Monte Carlo standard error 0.7 %)."""
    optics = load_beamline("lcls-otr2").optics()
    truth = _truth(optics)
    ours, theirs = {"x": [], "y": []}, {"x": [], "y": []}
    for seed in range(200):
        sig, err = _noisy(optics, 0.1, seed)
        a, b = fit_emittance(Q, sig, err, optics), pyemittance_fit(Q, sig, err, optics)
        for p in "xy":
            ours[p].append(a.plane(p).norm_emittance / truth[p] - 1)
            theirs[p].append(b.plane(p).norm_emittance / truth[p] - 1)
    for p in "xy":
        assert abs(np.mean(ours[p])) < 0.02, p
        assert -0.07 < np.mean(theirs[p]) < -0.025, p


def test_geometric_mean_error_is_twice_first_order_in_pyemittance():
    optics = load_beamline("lcls-ws02").optics()
    sig, err = _noisy(optics, 0.05, 3)
    ours = fit_emittance(Q, sig, err, optics, weights="measured", errors="linear")
    theirs = pyemittance_fit(Q, sig, err, optics)
    first_order = 0.5 * np.hypot(
        theirs.x.norm_emittance_err / theirs.x.norm_emittance, theirs.y.norm_emittance_err / theirs.y.norm_emittance
    )
    assert theirs.geometric_mean == pytest.approx(ours.geometric_mean, rel=1e-4)
    assert theirs.geometric_mean_err / theirs.geometric_mean == pytest.approx(2 * first_order, rel=1e-9)
    assert ours.geometric_mean_err / ours.geometric_mean == pytest.approx(first_order, rel=1e-3)


def test_pyemittance_depends_on_the_size_unit_this_fit_does_not():
    """EmitCalc's weight 1/sigma + 1/(2 sigma err) adds terms of different units: in metres the first is
    2e-5 of the second, in micrometres it dominates and moves eps_n by several percent."""
    optics = load_beamline("lcls-otr2").optics()
    shifts = []
    for seed in range(20):
        sig, err = _noisy(optics, 0.1, seed)
        m, um = pyemittance_fit(Q, sig, err, optics), pyemittance_fit(Q, sig * 1e6, err * 1e6, optics)
        ours_m = fit_emittance(Q, sig, err, optics, errors="linear")
        ours_um = fit_emittance(Q, sig * 1e6, err * 1e6, optics, errors="linear")
        for p in "xy":
            shifts.append(abs(um.plane(p).norm_emittance * 1e-12 / m.plane(p).norm_emittance - 1))
            assert ours_um.plane(p).norm_emittance * 1e-12 == pytest.approx(ours_m.plane(p).norm_emittance, rel=1e-9)
    assert np.median(shifts) > 0.02


def test_bmag_is_over_the_scanned_settings_in_pyemittance_over_the_range_here():
    """Exact scan: PyEmittance's bmag is the true beam's best bmag at the 15 scanned settings; this fit's is
    the true best over the quad range (narrowed here to the scan's, refined between grid points)."""
    bl = load_beamline("lcls-otr2")
    optics = dataclasses.replace(bl.optics(), quad_bounds_kg=(float(Q[0]), float(Q[-1])))
    sig = _exact(optics)
    ours = fit_emittance(Q, sig, 0.02 * sig, optics, errors="linear")
    theirs = pyemittance_fit(Q, sig, 0.02 * sig, optics, bmag=True)
    for p in "xy":
        M = optics.matrices(torch.as_tensor(np.linspace(Q[0], Q[-1], 20001)), p).numpy()
        b0, a0 = optics.design_twiss[p]
        s = beam_matrix(**BEAMS[p])
        S = np.array([[s[0], s[1]], [s[1], s[2]]])

        def bmag_at(M):
            T = M @ S @ np.swapaxes(M, -1, -2)
            eps = np.sqrt(np.linalg.det(T))
            beta, alpha, gamma = T[:, 0, 0] / eps, -T[:, 0, 1] / eps, T[:, 1, 1] / eps
            return 0.5 * (beta * (1 + a0**2) / b0 - 2 * alpha * a0 + gamma * b0)

        at_scan = bmag_at(optics.matrices(torch.as_tensor(Q), p).numpy()).min()
        over_range = bmag_at(M).min()
        assert theirs.plane(p).bmag == pytest.approx(at_scan, rel=1e-7)
        assert ours.plane(p).bmag == pytest.approx(over_range, rel=1e-4)
        assert ours.plane(p).bmag <= theirs.plane(p).bmag


def test_failed_points_and_missing_errors():
    optics = load_beamline("lcls-ws02").optics()
    sig, err = _noisy(optics, 0.05, 0)
    sig[[2, 9], 0] = np.nan  # two failed x measurements: dropped by both
    ours = fit_emittance(Q, sig, err, optics, weights="measured", errors="linear")
    theirs = pyemittance_fit(Q, sig, err, optics)
    assert theirs.x.ok and ours.x.norm_emittance == pytest.approx(theirs.x.norm_emittance, rel=1e-4)
    sig[:, 1] = np.nan
    sig[[1, 7, 13], 1] = _exact(optics)[[1, 7, 13], 1]  # three y sizes: still a fit (exact: the known beam)
    three = pyemittance_fit(Q, sig, err, optics)
    assert three.y.ok and three.y.norm_emittance == pytest.approx(_truth(optics)["y"], rel=1e-8)
    sig[7, 1] = np.nan  # two: neither plane (EmitCalc fits both together)
    few = pyemittance_fit(Q, sig, err, optics)
    assert not few.x.ok and not few.y.ok and np.isnan(few.geometric_mean)
    with pytest.raises(ValueError, match="sigma_err=None"):
        pyemittance_fit(Q, sig, None, optics)
    with pytest.raises(ValueError, match=r"sigma: shape \(15, 3\)"):
        pyemittance_fit(Q, np.ones((15, 3)), np.ones((15, 3)), optics)


def test_beta_and_alpha_errors_only_here_follow_the_delta_method():
    """Both fits share the covariance of (s11, s12, s22) (measured weights); propagated by a finite-difference
    Jacobian it gives this fit's beta and alpha errors. EmitCalc's derivatives are not those: its beta error is
    10-20 % low here and its alpha error is off by the factor eps^2 (~1e-17 instead of ~0.3)."""
    optics = load_beamline("lcls-otr2").optics()
    sig, err = _noisy(optics, 0.05, 0)
    ours = fit_emittance(Q, sig, err, optics, weights="measured", errors="linear")
    theirs = pyemittance_fit(Q, sig, err, optics)

    def beta_alpha(s):
        eps = np.sqrt(s[0] * s[2] - s[1] ** 2)
        return np.array([s[0] / eps, -s[1] / eps])

    for p in "xy":
        f = ours.plane(p)
        s = np.array([f.beam_matrix[0, 0], f.beam_matrix[0, 1], f.beam_matrix[1, 1]])
        J = np.zeros((2, 3))
        for i in range(3):
            h = np.zeros(3)
            h[i] = 1e-6 * np.abs(s).max()
            J[:, i] = (beta_alpha(s + h) - beta_alpha(s - h)) / (2 * h[i])
        delta = np.sqrt(np.diag(J @ f.covariance @ J.T))
        assert f.beta_err == pytest.approx(delta[0], rel=1e-5) and f.alpha_err == pytest.approx(delta[1], rel=1e-5)
        beta_err = theirs.raw[f"beta_{p}_rel_err"] * theirs.plane(p).beta
        alpha_err = theirs.raw[f"alpha_{p}_rel_err"] * theirs.plane(p).alpha
        assert 0.8 < beta_err / delta[0] < 0.9 and abs(alpha_err) < 1e-9 * delta[1]
