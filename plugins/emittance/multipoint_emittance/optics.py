"""Linear transverse optics for quadrupole scans (one plane, 2x2 matrices).

Conventions (docs/emittance.md; the SLAC ones of PyEmittance and slaclab/lcls-tools, whose quads are set by
their integrated gradient BCTRL in kG):

- ``q``: quadrupole machine setting, integrated gradient in kG (SLAC "BCTRL").
- ``kL``: integrated geometric strength in 1/m; ``k = kL / Lq`` in 1/m^2.
- Positive ``q`` focuses in x; the y plane sees ``-k``.

All functions accept torch tensors of any batch shape ``(...)`` and return matrices of shape ``(..., 2, 2)``.
They are differentiable and keep the input dtype (float64 recommended).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import torch
from torch import Tensor

ELECTRON_MASS_EV = 0.51099895000e6  # CODATA 2018, eV/c^2
SPEED_OF_LIGHT = 299_792_458.0  # m/s

Plane = Literal["x", "y"]


def relativistic_beta_gamma(energy_ev: float) -> tuple[float, float]:
    """Return (beta_rel, gamma_rel) for an electron of total energy ``energy_ev`` (eV)."""
    if not (math.isfinite(energy_ev) and energy_ev > ELECTRON_MASS_EV):
        raise ValueError(f"energy_ev={energy_ev!r}: expected a total electron energy above {ELECTRON_MASS_EV} eV")
    gamma = energy_ev / ELECTRON_MASS_EV
    beta = math.sqrt(1.0 - 1.0 / gamma**2)
    return beta, gamma


def integrated_strength(q_kg: Tensor | float, energy_ev: float) -> Tensor:
    """Integrated strength kL (1/m) of a quad set to ``q_kg`` (kG, integrated gradient) at total energy (eV).

    kL = G L / (B rho) with G L = 0.1 q (T), B rho = beta E / c (T m).
    """
    beta, _ = relativistic_beta_gamma(energy_ev)
    q = torch.as_tensor(q_kg, dtype=torch.float64) if not isinstance(q_kg, Tensor) else q_kg
    return q * (0.1 * SPEED_OF_LIGHT / (beta * energy_ev))


def plane_sign(plane: str) -> float:
    """+1 for the x plane (a positive setting focuses), -1 for y."""
    if plane == "x":
        return 1.0
    if plane == "y":
        return -1.0
    raise ValueError(f"plane={plane!r}: expected 'x' or 'y'")


def drift(length: Tensor | float, like: Tensor | None = None) -> Tensor:
    """Drift of ``length`` metres: [[1, L], [0, 1]], shape ``(..., 2, 2)``."""
    L = torch.as_tensor(length, dtype=like.dtype if like is not None else torch.float64)
    one, zero = torch.ones_like(L), torch.zeros_like(L)
    return torch.stack([torch.stack([one, L], -1), torch.stack([zero, one], -1)], -2)


def thick_quad(k: Tensor, length: float) -> Tensor:
    """Thick quadrupole of geometric strength ``k`` (1/m^2, focusing if positive) and ``length`` (m).

    Uses a series-safe form so that k -> 0 gives a drift and gradients stay finite at k = 0.
    Shape ``(...,)`` -> ``(..., 2, 2)``.
    """
    k = torch.as_tensor(k, dtype=torch.float64) if not isinstance(k, Tensor) else k
    x = k * length**2  # phi^2 with sign: >0 focusing, <0 defocusing
    # C = cos(phi) (cosh for x < 0); S/L = sin(phi)/phi; both entire functions of x = phi^2.
    c = _cos_sqrt(x)
    s_over_phi = _sinc_sqrt(x)
    r11 = c
    r12 = length * s_over_phi
    r21 = -k * length * s_over_phi
    r22 = c
    return torch.stack([torch.stack([r11, r12], -1), torch.stack([r21, r22], -1)], -2)


def thin_quad(kl: Tensor) -> Tensor:
    """Thin-lens quadrupole of integrated strength ``kl`` (1/m): [[1, 0], [-kL, 1]]."""
    kl = torch.as_tensor(kl, dtype=torch.float64) if not isinstance(kl, Tensor) else kl
    one, zero = torch.ones_like(kl), torch.zeros_like(kl)
    return torch.stack([torch.stack([one, zero], -1), torch.stack([-kl, one], -1)], -2)


def _cos_sqrt(x: Tensor) -> Tensor:
    """cos(sqrt(x)) for x >= 0, cosh(sqrt(-x)) for x < 0; smooth through 0."""
    pos = torch.cos(torch.sqrt(torch.clamp(x, min=0.0)))
    neg = torch.cosh(torch.sqrt(torch.clamp(-x, min=0.0)))
    return torch.where(x >= 0, pos, neg)


def _sinc_sqrt(x: Tensor) -> Tensor:
    """sin(sqrt(x))/sqrt(x) (sinh for x < 0); series near 0 keeps gradients finite."""
    small = x.abs() < 1e-6
    xs = torch.where(small, torch.ones_like(x), x)
    r = torch.sqrt(xs.abs())
    pos = torch.sin(r) / r
    neg = torch.sinh(r) / r
    exact = torch.where(xs >= 0, pos, neg)
    series = 1.0 - x / 6.0 + x**2 / 120.0
    return torch.where(small, series, exact)


def scan_matrices(
    q_kg: Tensor,
    plane: str,
    energy_ev: float,
    quad_length: float,
    downstream: Tensor,
    thin: bool = False,
) -> Tensor:
    """Transfer matrices from the scan-quad entrance to the screen for settings ``q_kg`` (kG), shape (..., 2, 2).

    ``downstream`` is the 2x2 matrix from the quad exit to the screen (a drift in most configurations).
    """
    kl = plane_sign(plane) * integrated_strength(q_kg, energy_ev)
    quad = thin_quad(kl) if thin else thick_quad(kl / quad_length, quad_length)
    return downstream.to(quad.dtype) @ quad


@dataclass(frozen=True)
class ScanOptics:
    """Everything the fit needs to know about a scan beamline (one scan quad, then fixed optics to a screen).

    Attributes:
        energy_ev: total beam energy (eV).
        quad_length: scan-quad effective length (m).
        downstream: per plane ``{"x": 2x2, "y": 2x2}`` matrix from the quad exit to the screen (nested tuples).
        quad_bounds_kg: ``(lower, upper)`` setting range of the scan quad (kG).
        polarity: +1 or -1; multiplies the machine setting before the optics (the sign of a quad's BCTRL
            differs between machines; keep it here, never in code).
        thin: use the thin-lens quad instead of the thick one.
        design_twiss: per plane ``(beta0 (m), alpha0)`` at the screen, for bmag; ``None``: no bmag.
        design_quad_kg: scan-quad setting at which the design Twiss hold; ``None``: bmag is the best match
            reachable over ``quad_bounds_kg`` (minimum over a dense grid).
    """

    energy_ev: float
    quad_length: float
    downstream: dict = field(default_factory=lambda: {"x": ((1.0, 0.0), (0.0, 1.0)), "y": ((1.0, 0.0), (0.0, 1.0))})
    quad_bounds_kg: tuple[float, float] = (-10.0, 10.0)
    polarity: float = 1.0
    thin: bool = False
    design_twiss: dict | None = None
    design_quad_kg: float | None = None

    def __post_init__(self) -> None:
        relativistic_beta_gamma(self.energy_ev)
        if not (math.isfinite(self.quad_length) and self.quad_length > 0):
            raise ValueError(f"quad_length={self.quad_length!r}: expected a positive length in metres")
        lo, hi = self.quad_bounds_kg
        if not lo < hi:
            raise ValueError(f"quad_bounds_kg={self.quad_bounds_kg!r}: expected (lower, upper) with lower < upper")
        if self.polarity not in (1.0, -1.0):
            raise ValueError(f"polarity={self.polarity!r}: expected +1 or -1")
        for plane in ("x", "y"):
            if plane not in self.downstream:
                raise ValueError(f"downstream: no matrix for plane {plane!r}; expected keys 'x' and 'y'")

    @property
    def beta_gamma(self) -> float:
        """beta_rel * gamma_rel, the factor from geometric to normalised emittance."""
        beta, gamma = relativistic_beta_gamma(self.energy_ev)
        return beta * gamma

    def matrices(self, q_kg: Tensor, plane: str) -> Tensor:
        """Quad-entrance-to-screen matrices ``(..., 2, 2)`` for settings ``q_kg (...)`` in kG."""
        q = torch.as_tensor(q_kg, dtype=torch.float64)
        down = torch.tensor(self.downstream[plane], dtype=torch.float64, device=q.device)
        return scan_matrices(self.polarity * q, plane, self.energy_ev, self.quad_length, down, self.thin)
