"""Optics: kL conversion by hand, per-plane signs, thick -> thin and drift limits."""

import math

import pytest
import torch
from multipoint_emittance.optics import (
    ScanOptics,
    drift,
    integrated_strength,
    plane_sign,
    relativistic_beta_gamma,
    thick_quad,
    thin_quad,
)


def test_kl_conversion_by_hand():
    # B rho = p / e = sqrt(E^2 - (m c^2)^2) / c for E = 135 MeV; G L = 0.1 T per kG
    E, m = 135e6, 0.51099895e6
    brho = math.sqrt(E**2 - m**2) / 299_792_458.0
    assert float(integrated_strength(1.0, E)) == pytest.approx(0.1 / brho, rel=1e-12)
    assert float(integrated_strength(1.0, E)) == pytest.approx(0.2221, abs=5e-4)  # reference: ~0.222 1/m
    beta, gamma = relativistic_beta_gamma(E)
    assert beta * gamma == pytest.approx(math.sqrt(E**2 - m**2) / m, rel=1e-12)


def test_plane_signs():
    so = ScanOptics(135e6, 0.108, {"x": ((1, 2.0), (0, 1)), "y": ((1, 2.0), (0, 1))})
    q = torch.tensor([2.0])
    # positive setting focuses x (r21 < 0 of the quad itself) and defocuses y
    mx = so.matrices(q, "x")[0]
    my = so.matrices(q, "y")[0]
    assert mx[1, 0] < 0 < my[1, 0]
    flipped = ScanOptics(135e6, 0.108, so.downstream, polarity=-1)
    assert torch.allclose(flipped.matrices(q, "x"), my.unsqueeze(0))
    with pytest.raises(ValueError, match="plane='z'"):
        plane_sign("z")


def test_thick_quad_closed_forms():
    L = 0.3
    for k in (2.5, -2.5):
        phi = math.sqrt(abs(k)) * L
        m = thick_quad(torch.tensor(k, dtype=torch.float64), L)
        if k > 0:
            ref = [[math.cos(phi), math.sin(phi) / math.sqrt(k)], [-math.sqrt(k) * math.sin(phi), math.cos(phi)]]
        else:
            ref = [[math.cosh(phi), math.sinh(phi) / math.sqrt(-k)], [math.sqrt(-k) * math.sinh(phi), math.cosh(phi)]]
        assert torch.allclose(m, torch.tensor(ref, dtype=torch.float64), rtol=1e-12)
        assert float(torch.linalg.det(m)) == pytest.approx(1.0, abs=1e-12)
    assert torch.allclose(thick_quad(torch.tensor(0.0, dtype=torch.float64), L), drift(L))
    # thin limit: a short quad of the same kL is a thin lens plus half-length drifts
    kl = 0.4
    short = thick_quad(torch.tensor(kl / 1e-4, dtype=torch.float64), 1e-4)
    assert torch.allclose(short, thin_quad(torch.tensor(kl, dtype=torch.float64)), atol=1e-4)
