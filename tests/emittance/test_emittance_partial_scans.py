"""Quad scans with settings that cannot be measured: why a fit fails, and the virtual scan on the rest."""

import numpy as np
import torch
from emittance_helpers import BEAM_X, BEAM_Y, ExactBatch, beam_matrix, exact_sizes
from multipoint_emittance.analytic import AnalyticBeam
from multipoint_emittance.batched_fit import FIT_FAILURES, fit_batched
from multipoint_emittance.virtual_emittance import VirtualEmittance, VirtualScanConfig

from multipoint.contract.domain import JointDomain, control, measurement
from multipoint.contract.virtual import MeasurableFunctions


def _sig2(optics, q):
    sx = exact_sizes(optics, beam_matrix(**BEAM_X), q.numpy(), "x")
    sy = exact_sizes(optics, beam_matrix(**BEAM_Y), q.numpy(), "y")
    return torch.tensor(np.stack([sx, sy], -1)) ** 2


def test_each_failed_plane_says_why(optics):
    q = torch.linspace(-7, 1.5, 10, dtype=torch.float64)
    good = _sig2(optics, q)
    few = good.clone()
    few[2:, 0] = float("nan")  # x: two points left
    concave = good.clone()
    concave[:, 0] = 1e-8 * (2 - (q + 3) ** 2 / 30)  # x: not positive definite
    one_sided = good.clone()
    # y: only the settings on one side of the y waist (sigma^2 falls monotonically there): the fit cannot turn
    y_min = int(good[:, 1].argmin())
    one_sided[y_min:, 1] = float("nan")
    b = fit_batched(q, torch.stack([good, few, concave, one_sided]), optics)
    codes = [[FIT_FAILURES[int(c)] for c in row] for row in b.failure]
    assert codes[0] == ["", ""] and b.ok[0].all()
    assert codes[1] == ["too few measurable points", ""]
    assert codes[2] == ["non-physical beam matrix", ""]
    assert codes[3][0] == "" and codes[3][1] in ("waist beyond the scan range", "non-physical beam matrix")
    assert torch.equal(b.ok, b.failure == 0)
    # without require_waist a one-sided scan that is physical is fitted
    loose = fit_batched(q, one_sided.unsqueeze(0), optics, require_waist=False)
    assert loose.failure[0, 1] in (0, 3)


def test_the_virtual_scan_drops_unmeasurable_settings_and_keeps_the_true_emittance(optics):
    src = AnalyticBeam(optics)
    dom = JointDomain([control("u1", -2, 2), control("u2", -2, 2), measurement("Q525", *optics.quad_bounds_kg)])
    ve = VirtualEmittance(dom, optics, scan=VirtualScanConfig(path="all"))  # the rough scan in the path too
    c = dom.sobol_controls(16, seed=3)
    exact = ve.evaluate(ExactBatch(src, 2), c)
    # the lowest 1.5 kG of the quad's range cannot be measured (a wire's range): on exact sizes the adaptive
    # scan, fitted on what is left, still finds the exact emittance wherever both waists stay inside
    lo = optics.quad_bounds_kg[0] + 1.5
    masked = MeasurableFunctions(ExactBatch(src, 2), lambda X: X[..., 2] >= lo, dom)
    res = ve.scan(masked, c.unsqueeze(0))
    assert torch.isnan(res.observations[..., 0]).any()  # the rough scan's lowest settings fell below the cut
    ok = torch.isfinite(res.values)
    assert ok.float().mean() > 0.5
    torch.testing.assert_close(res.values[ok], exact[ok], rtol=1e-9, atol=0)
    # where a scan failed it says why
    assert bool((res.failures[~ok] > 0).all()) and bool((res.failures[ok] == 0).all())
    names = {ve.failure_reasons[int(i)] for i in res.failures[~ok]}
    assert names <= set(ve.failure_reasons[1:])


def test_a_fit_error_limit_fails_a_plane_as_the_noise_free_reference_fit_rates_it(optics):
    """``max_relative_error``: the batched fit's residual-scaled error on noise-free sizes is that of
    ``fit_plane_arrays`` without errors (uniform weights, covariance times chi^2 / (n - 3)): a limit just above
    the reference's relative error keeps the plane, one just below fails it with its reason; an exact
    parabola has no residual and passes any limit."""
    from multipoint_emittance.fit import fit_plane_arrays

    q = torch.linspace(-7, 1.5, 12, dtype=torch.float64)
    exact = _sig2(optics, q)
    wavy = exact * (1 + 0.06 * torch.sin(q * 1.7)).unsqueeze(-1)  # sigma^2 6% off a parabola
    rel = []
    for j, plane in enumerate("xy"):
        ref = fit_plane_arrays(q.numpy(), wavy[:, j].sqrt().numpy(), None, optics, plane, require_waist=False)
        rel.append(float(ref["norm_emittance_err"] / ref["norm_emittance"]))
    assert min(rel) > 0.005  # the distortion shows
    for j in range(2):
        above = fit_batched(q, wavy[None], optics, require_waist=False, max_relative_error=rel[j] * 1.01)
        below = fit_batched(q, wavy[None], optics, require_waist=False, max_relative_error=rel[j] * 0.99)
        assert bool(above.ok[0, j]) and not bool(below.ok[0, j])
        assert FIT_FAILURES[int(below.failure[0, j])] == "fit error above the limit"
    plain = fit_batched(q, wavy[None], optics, require_waist=False)
    torch.testing.assert_close(above.beam_matrix, plain.beam_matrix)  # the check changes no fitted value
    clean = fit_batched(q, exact[None], optics, require_waist=False, max_relative_error=1e-6)
    assert bool(clean.ok.all())
    # three points leave no residual to estimate the error from: the plane fails the check
    three = fit_batched(q[[0, 5, 11]], wavy[[0, 5, 11]][None], optics, require_waist=False, max_relative_error=10.0)
    assert [FIT_FAILURES[int(c)] for c in three.failure[0]] == ["fit error above the limit"] * 2
