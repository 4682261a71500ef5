"""Physics invariants of the sliced linear-optics injector, each against an independent oracle."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from multipoint_emittance.simulator import FACET2, LCLS, InjectorOptics
from multipoint_emittance.simulator.coupled_optics import solenoid, symplectic_form, thin_quad4

ME_EV = 0.51099895000e6
C_LIGHT = 299_792_458.0


def random_controls(cfg, n: int, seed: int, widen: float = 1.0) -> torch.Tensor:
    """Uniform settings in the control box, optionally widened about its centre."""
    g = torch.Generator().manual_seed(seed)
    lo = torch.tensor([cfg.sol1_bounds.lower, cfg.corrector_bounds.lower, cfg.corrector_bounds.lower])
    hi = torch.tensor([cfg.sol1_bounds.upper, cfg.corrector_bounds.upper, cfg.corrector_bounds.upper])
    mid, half = (lo + hi) / 2, widen * (hi - lo) / 2
    return (mid + half * (2 * torch.rand(n, 3, generator=g) - 1)).double()


def thick_quad_reference(kl: float, length: float) -> np.ndarray:
    """Thick quad from the textbook cos/cosh form (reference file), independent of optics.py."""
    k = kl / length
    if k > 0:
        p = math.sqrt(k) * length
        return np.array([[math.cos(p), math.sin(p) / math.sqrt(k)], [-math.sqrt(k) * math.sin(p), math.cos(p)]])
    if k < 0:
        p = math.sqrt(-k) * length
        return np.array([[math.cosh(p), math.sinh(p) / math.sqrt(-k)], [math.sqrt(-k) * math.sinh(p), math.cosh(p)]])
    return np.array([[1.0, length], [0.0, 1.0]])


def scan_fit_emittance(sizes: np.ndarray, q: np.ndarray, cfg, plane: int) -> float:
    """Least-squares fit of sigma^2 = r11^2 s11 + 2 r11 r12 s12 + r12^2 s22 -> normalised emittance."""
    beta = math.sqrt(1 - (ME_EV / cfg.quad_energy_ev) ** 2)
    bg = beta * cfg.quad_energy_ev / ME_EV
    sign = 1.0 if plane == 0 else -1.0
    rows = []
    for qi in q:
        kl = sign * 0.1 * qi * C_LIGHT / (beta * cfg.quad_energy_ev)
        m = np.array([[1.0, cfg.screen_drift_m], [0.0, 1.0]]) @ thick_quad_reference(kl, cfg.quad_length_m)
        rows.append([m[0, 0] ** 2, 2 * m[0, 0] * m[0, 1], m[0, 1] ** 2])
    s11, s12, s22 = np.linalg.lstsq(np.array(rows), sizes**2, rcond=None)[0]
    return bg * math.sqrt(s11 * s22 - s12**2)


@pytest.fixture(scope="module", params=[LCLS, FACET2], ids=["lcls", "facet2"])
def optics(request):
    return InjectorOptics(request.param)


def test_maps_are_symplectic():
    k = torch.tensor([0.0, 0.7, 5.4, -3.0], dtype=torch.float64)
    J = symplectic_form()
    for m in (solenoid(k, 0.2), thin_quad4(k, 0.3 * k + 0.1)):
        torch.testing.assert_close(m.transpose(-1, -2) @ J @ m, J.expand_as(m), atol=1e-12, rtol=0)


def test_emittance_constant_along_q5_scan(optics):
    """det of the projected 2x2 moments at the wire, times beta*gamma, is the same for every Q5 setting."""
    c = random_controls(optics.config, 4, seed=1)
    q = torch.linspace(-8.0, 2.0, 11, dtype=torch.float64)
    sig = optics.moments(c)  # (C, 4, 4)
    mx, my = optics.scan_maps(q)
    emit = optics.true_emittance(c)
    for p, m in ((0, mx), (1, my)):
        blk = sig[:, None, 2 * p : 2 * p + 2, 2 * p : 2 * p + 2]
        at_wire = m[None] @ blk @ m[None].transpose(-1, -2)  # (C, Q, 2, 2)
        eps = optics.bg_quad * torch.linalg.det(at_wire).sqrt()
        torch.testing.assert_close(eps, emit[:, p : p + 1].expand_as(eps), rtol=1e-9, atol=0)


def test_true_emittance_equals_fit_of_noise_free_scan(optics):
    cfg = optics.config
    c = random_controls(cfg, 3, seed=2)
    q = np.linspace(cfg.scan_bounds.lower, cfg.scan_bounds.upper, 15)
    emit = optics.true_emittance(c).numpy()
    for i in range(c.shape[0]):
        sizes = optics.sizes(c[i].expand(len(q), 3), torch.from_numpy(q)).numpy()
        for p in (0, 1):
            assert scan_fit_emittance(sizes[:, p], q, cfg, p) == pytest.approx(emit[i, p], rel=1e-7)


def test_slice_4d_emittance_conserved(optics):
    """Each slice's 4-D normalised emittance at the quad equals its intrinsic emittance squared."""
    c = random_controls(optics.config, 5, seed=3, widen=3.0)
    sl = optics.slice_moments(c)  # (C, S, 4, 4)
    det4 = torch.linalg.det(sl) * optics.bg_quad**4
    expected = (optics.slice_emittance**4).expand_as(det4)
    torch.testing.assert_close(det4, expected, rtol=1e-7, atol=0)


def test_objective_above_slice_emittance_bound(optics):
    c = random_controls(optics.config, 2000, seed=4, widen=3.0)
    obj = optics.true_objective(c)
    assert bool((obj >= optics.lower_bound * (1 - 1e-12)).all())
    # closed form of the bound: the weighted mean of e0 (1 + e2 zeta^2)
    b = optics.config.bunch
    z = np.linspace(-1, 1, b.n_slices)
    w = np.exp(-0.5 * (z / b.weight_width) ** 2)
    bound = float((w * b.slice_emittance_m * (1 + b.emittance_curvature * z**2)).sum() / w.sum())
    assert optics.lower_bound == pytest.approx(bound, rel=1e-12)


def _single_slice(cfg, quad_error=(0.0, 0.0)):
    bunch = cfg.bunch.model_copy(update={"n_slices": 1})
    return InjectorOptics(cfg.model_copy(update={"bunch": bunch, "quad_error_kg": quad_error}))


def test_bound_reached_without_coupling_and_exceeded_with_it():
    """One slice, coupling cancelled: both projected emittances equal the slice emittance at any SOL1."""
    optics = _single_slice(LCLS, quad_error=(-0.006, 0.008))
    sol1 = torch.linspace(0.40, 0.55, 7, dtype=torch.float64)
    cancel = torch.stack([sol1, torch.full_like(sol1, 0.006), torch.full_like(sol1, -0.008)], -1)
    e0 = LCLS.bunch.slice_emittance_m
    torch.testing.assert_close(
        optics.true_emittance(cancel), torch.full((7, 2), e0, dtype=torch.float64), rtol=1e-9, atol=0
    )
    # A residual skew error couples the planes: Fischer's inequality becomes strict.
    skewed = cancel.clone()
    skewed[:, 2] += 0.01
    assert bool((optics.true_objective(skewed) > e0 * 1.005).all())


def test_stored_optimum_cancels_the_error_and_lies_inside():
    from multipoint_emittance.simulator import stored_optimum

    for name, cfg in (("lcls", LCLS), ("facet2", FACET2)):
        opt = stored_optimum(name)
        # the correctors cancel the built-in error exactly at -quad_error_kg
        assert opt.controls[1] == pytest.approx(-cfg.quad_error_kg[0], abs=1e-7)
        assert opt.controls[2] == pytest.approx(-cfg.quad_error_kg[1], abs=1e-7)
        lo, hi = cfg.sol1_bounds.lower, cfg.sol1_bounds.upper
        assert lo + 0.1 * (hi - lo) < opt.controls[0] < hi - 0.1 * (hi - lo)
        assert opt.value > opt.lower_bound


def test_design_targets(optics):
    """Emittances in the machines' ranges and both waists inside the scan range over the control box."""
    cfg = optics.config
    lo = [cfg.sol1_bounds.lower, cfg.corrector_bounds.lower, cfg.corrector_bounds.lower]
    hi = [cfg.sol1_bounds.upper, cfg.corrector_bounds.upper, cfg.corrector_bounds.upper]
    corners = torch.cartesian_prod(*[torch.tensor([a, b], dtype=torch.float64) for a, b in zip(lo, hi)])
    c = torch.cat([corners, random_controls(cfg, 20, seed=5)])
    obj = optics.true_objective(c)
    lo_emit, hi_emit = (0.4e-6, 1.0e-6) if cfg.name == "lcls" else (3e-6, 8e-6)
    assert bool(((obj > lo_emit) & (obj < hi_emit)).all())
    q = torch.linspace(cfg.scan_bounds.lower, cfg.scan_bounds.upper, 121, dtype=torch.float64)
    n = c.shape[0]
    sizes = optics.sizes(c.repeat_interleave(len(q), 0), q.repeat(n)).reshape(n, len(q), 2)
    imin = sizes.argmin(1)
    assert bool(((imin > 0) & (imin < len(q) - 1)).all()), "a waist left the scan range"
    assert 10e-6 < sizes.min().item() and sizes.max().item() < cfg.diagnostic.max_sigma_m
