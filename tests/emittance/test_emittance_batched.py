"""Batched torch fit against the one-scan numpy fit with the same weights; virtual emittance on exact functions."""

import numpy as np
import pytest
import torch
from emittance_helpers import BEAM_X, BEAM_Y, ExactBatch, beam_matrix, exact_sizes
from multipoint_emittance.analytic import AnalyticBeam
from multipoint_emittance.batched_fit import fit_batched
from multipoint_emittance.fit import fit_emittance
from multipoint_emittance.virtual_emittance import VirtualEmittance, VirtualScanConfig

from multipoint.contract.domain import JointDomain, control, measurement


def test_batched_fit_equals_one_scan_fit(optics):
    rng = np.random.default_rng(7)
    q = np.linspace(-7, 1.5, 12)
    sx, sy = beam_matrix(**BEAM_X), beam_matrix(**BEAM_Y)
    clean = np.stack([exact_sizes(optics, sx, q, "x"), exact_sizes(optics, sy, q, "y")], -1)
    sig = clean * (1 + 0.03 * rng.standard_normal((3, 4) + clean.shape))  # (S, C, N, 2)
    err = 0.03 * clean * np.ones_like(sig)
    b = fit_batched(
        torch.tensor(q),
        torch.tensor(sig**2),
        optics,
        inv_std=torch.tensor(1 / (2 * sig * err)),
        with_bmag=True,
        with_errors=True,
    )
    for i in range(3):
        for k in range(4):
            one = fit_emittance(q, sig[i, k], err[i, k], optics, weights="measured", errors="linear")
            assert one.ok
            for j, p in enumerate("xy"):
                f = one.plane(p)
                assert float(b.norm_emittance[i, k, j]) == pytest.approx(f.norm_emittance, rel=1e-9)
                assert float(b.norm_emittance_err[i, k, j]) == pytest.approx(f.norm_emittance_err, rel=1e-7)
                assert float(b.beta[i, k, j]) == pytest.approx(f.beta, rel=1e-9)
                assert float(b.alpha[i, k, j]) == pytest.approx(f.alpha, rel=1e-9)
                # the one-scan fit refines bmag's minimum between the 201 grid settings the batched fit stops at
                assert f.bmag - 1e-12 <= float(b.bmag[i, k, j]) <= f.bmag * (1 + 1e-3)
            assert float(b.geometric_mean[i, k]) == pytest.approx(one.geometric_mean, rel=1e-9)
            assert float(b.geometric_mean_err[i, k]) == pytest.approx(one.geometric_mean_err, rel=1e-7)


def test_batched_gradients_finite_with_failures(optics):
    q = torch.linspace(-7, 1.5, 10, dtype=torch.float64)
    gx = torch.tensor(exact_sizes(optics, beam_matrix(**BEAM_X), q.numpy(), "x")) ** 2
    gy = torch.tensor(exact_sizes(optics, beam_matrix(**BEAM_Y), q.numpy(), "y")) ** 2
    bad = 1e-8 * (2 - (q + 3) ** 2 / 30)  # concave: not positive definite
    scale = torch.ones(2, dtype=torch.float64, requires_grad=True)
    sig2 = torch.stack([torch.stack([gx, gy], -1) * scale[0], torch.stack([bad, gy], -1) * scale[1]])
    b = fit_batched(q, sig2, optics)
    assert b.ok[0].all() and not b.ok[1, 0]
    v = b.geometric_mean
    torch.where(torch.isfinite(v), v, torch.zeros_like(v)).sum().backward()
    assert torch.isfinite(scale.grad).all()
    # a common factor t on sigma^2 scales Sigma0 and so each emittance by t
    assert float(scale.grad[0]) == pytest.approx(float(v[0].detach()), rel=1e-6)  # Sigma and eps scale with sigma^2


def _problem_parts(optics):
    src = AnalyticBeam(optics)
    dom = JointDomain([control("u1", -2, 2), control("u2", -2, 2), measurement("Q525", *optics.quad_bounds_kg)])
    return src, dom


@pytest.mark.parametrize(
    "mode, observable", [("adaptive", "sigma"), ("dense", "sigma"), ("adaptive", "sigma2"), ("adaptive", "log_sigma")]
)
def test_virtual_emittance_on_exact_function_is_true_emittance(optics, mode, observable):
    src, dom = _problem_parts(optics)
    ve = VirtualEmittance(dom, optics, observable=observable, scan=VirtualScanConfig(mode=mode))
    c = dom.sobol_controls(32, seed=1)
    v = ve.evaluate(ExactBatch(src, 2, observable), c)
    assert v.shape == (2, 32)
    assert torch.allclose(v, src.true_emittance(c).expand(2, -1), rtol=1e-9)


def test_virtual_scan_shapes_and_gradient(optics):
    src, dom = _problem_parts(optics)
    ve = VirtualEmittance(dom, optics, scan=VirtualScanConfig(n_initial=6, n_final=5))
    c = dom.sobol_controls(8, seed=2).expand(3, -1, -1).clone().requires_grad_(True)
    res = ve.scan(ExactBatch(src, 3), c)
    # the execution path is cropped to the 2 x 5 window points the fit uses
    assert res.points.shape == (3, 8, 10, 3) and res.observations.shape == (3, 8, 10, 2)
    full = VirtualEmittance(dom, optics, scan=VirtualScanConfig(n_initial=6, n_final=5, path="all"))
    res_all = full.scan(ExactBatch(src, 3), c.detach())
    assert res_all.points.shape == (3, 8, 16, 3)  # 6 rough + 2 x 5 window points
    torch.testing.assert_close(res_all.points[:, :, 6:], res.points.detach())
    torch.testing.assert_close(res_all.values, res.values.detach())
    # the fine points lie inside the quad bounds and differ from each other
    qs = res.points[..., 2]
    assert (qs >= -8 - 1e-12).all() and (qs <= 2 + 1e-12).all()
    res.values.sum().backward()
    g = c.grad
    # gradient of the true emittance, by finite differences
    h = 1e-5
    e1 = torch.tensor([h, 0.0], dtype=torch.float64)
    fd = (src.true_emittance(c.detach() + e1) - src.true_emittance(c.detach() - e1)) / (2 * h)
    assert torch.allclose(g[..., 0], fd, rtol=1e-4, atol=1e-6 * float(fd.abs().max()))


def test_failure_penalty_and_exclusion(optics):
    src, dom = _problem_parts(optics)
    # a scan range that never reaches the waists: every fit fails
    narrow = type(optics)(**{**optics.__dict__, "quad_bounds_kg": (-8.0, -7.0)})
    ve = VirtualEmittance(dom, narrow)
    assert torch.isnan(ve.evaluate(ExactBatch(src, 1), dom.sobol_controls(4))).all()
    ve = VirtualEmittance(dom, narrow, failure_penalty=1.0)
    assert (ve.evaluate(ExactBatch(src, 1), dom.sobol_controls(4)) == 1.0).all()


def test_geometric_mean_err_gradient_finite_where_a_plane_fails(optics):
    # issue: a failed plane made the gradient of geometric_mean_err NaN for the whole batch
    q = torch.linspace(-7, 1.5, 10, dtype=torch.float64)
    gx = torch.tensor(exact_sizes(optics, beam_matrix(**BEAM_X), q.numpy(), "x")) ** 2
    gy = torch.tensor(exact_sizes(optics, beam_matrix(**BEAM_Y), q.numpy(), "y")) ** 2
    bad = 1e-8 * (2 - (q + 3) ** 2 / 30)  # concave: not positive definite
    inv_std = (1 / (0.06 * torch.stack([torch.stack([gx, gy], -1), torch.stack([gx, gy], -1)]))).detach()

    def gm_err(t):  # element 0: x sizes^2 scaled by t[0]; element 1 (scaled by t[1]): its x plane fails
        sig2 = torch.stack([torch.stack([gx * t[0], gy], -1), torch.stack([bad, gy], -1) * t[1]])
        return fit_batched(q, sig2, optics, inv_std=inv_std, with_errors=True).geometric_mean_err

    t = torch.ones(2, dtype=torch.float64, requires_grad=True)
    v = gm_err(t)
    assert torch.isfinite(v[0]) and torch.isnan(v[1])
    torch.where(torch.isfinite(v), v, torch.zeros_like(v)).sum().backward()
    assert torch.isfinite(t.grad).all() and t.grad[1] == 0
    h = 1e-6
    with torch.no_grad():
        e0 = torch.tensor([h, 0.0], dtype=torch.float64)
        fd = (gm_err(t + e0)[0] - gm_err(t - e0)[0]) / (2 * h)
    assert float(t.grad[0]) == pytest.approx(float(fd), rel=1e-5)
