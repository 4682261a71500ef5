"""``toy-resonance``: narrow a resonance (an optical cavity or RF resonator) by tuning two controls.

Controls ``x1, x2`` in [-1, 1]; the measurement variable is the drive frequency detuning ``z`` in [-5, 5].
With ``u = x - x*``, ``x* = (-0.3, 0.4)``, the observable is the transmitted power of a Lorentzian line

    power(x, z) = P(x) / (1 + ((z - z0(x)) / g(x))^2),
    g(x)  = 1 + 0.8 u1^2 + 0.6 u2^2 + 0.4 u1 u2        (half width at half maximum, > 1 away from x*),
    z0(x) = 0.6 x1 - 0.4 x2,    P(x) = 1 + 0.2 x2.

The objective is the half width obtained by fitting the sweep: ``p(z) = a z^2 + b z + c`` with
``power * p = 1`` is fitted by least squares weighted by ``power^2`` (rows ``power^2 [z^2, z, 1]``, target
``power``: exact for a Lorentzian, and the weights keep the noisy tails from dominating), and the half width is
``sqrt(4ac - b^2) / (2a)``. Its minimum is at ``x*`` with value 1. The line centre moves with the controls,
so a fixed narrow window would miss it; the sweep covers the whole detuning range.
"""

from __future__ import annotations

import torch
from pydantic import Field
from torch import Tensor

from multipoint import (
    Capabilities,
    JointDomain,
    KnownOptimum,
    Measurements,
    MultipointProblem,
    ScanObjective,
    control,
    measurement,
)
from multipoint.common.config import StrictConfig
from multipoint.common.seeding import MeasurementContext
from multipoint.contract.options import problem_factory

from .common import NoisyMeasurements, weighted_quadratic_fit

X_STAR = (-0.3, 0.4)
G_STAR = 1.0


def lorentzian_half_width(z: Tensor, power: Tensor) -> Tensor:
    """The scan reducer: half width of a Lorentzian fitted to ``power (..., M, 1)`` over ``z (..., M, 1)``.

    NaN where the fitted reciprocal is not a convex parabola (no resonance in the window).
    """
    z, y = z[..., 0], power[..., 0]
    a, b, c = weighted_quadratic_fit(z, y * y, y).unbind(-1)
    disc = 4 * a * c - b * b
    ok = (a > 0) & (disc > 0)
    safe = torch.where(ok, disc, torch.ones_like(disc))
    return torch.where(
        ok, torch.sqrt(safe) / (2 * torch.where(ok, a, torch.ones_like(a))), torch.full_like(disc, float("nan"))
    )


class ToyResonance(MultipointProblem):
    """See the module docstring. ``noise_std`` is additive Gaussian noise on the power."""

    def __init__(self, noise_std: float = 0.02, seed: int = 0, scan_points: int = 33):
        self.name = "toy-resonance"
        self.domain = JointDomain(
            [control("x1", -1.0, 1.0), control("x2", -1.0, 1.0), measurement("detuning", -5.0, 5.0)]
        )
        self.observable_names = ("power",)
        self._noise = NoisyMeasurements(noise_std)
        self.x_star = torch.tensor(X_STAR, dtype=torch.float64)
        self.capabilities = Capabilities(
            optimum=KnownOptimum(self.x_star.clone(), G_STAR),
            true_objective=True,
            noise_std=[noise_std],
            noise_seed=int(seed),
        )
        self.virtual_objective = ScanObjective(self.domain, lorentzian_half_width, points_per_dim=scan_points)

    def half_width(self, x: Tensor) -> Tensor:
        u = x - self.x_star
        return G_STAR + 0.8 * u[..., 0] ** 2 + 0.6 * u[..., 1] ** 2 + 0.4 * u[..., 0] * u[..., 1]

    def exact_power(self, points: Tensor) -> Tensor:
        """Noise-free observable ``(n, 1)`` at joint points ``(n, d)``."""
        x, z = self.domain.split(points)
        g = self.half_width(x)
        z0 = 0.6 * x[..., 0] - 0.4 * x[..., 1]
        P = 1 + 0.2 * x[..., 1]
        return (P / (1 + ((z[..., 0] - z0) / g) ** 2)).unsqueeze(-1)

    def measure(self, points: Tensor, context: MeasurementContext | None = None) -> Measurements:
        """Noisy observables at joint points ``(n, d)``, the noise drawn from ``context`` (default: the
        problem's own stream, seeded with ``seed``)."""
        points = self.domain.check_points(torch.as_tensor(points, dtype=torch.float64))
        context = self.own_context if context is None else context
        return self._noise(self.exact_power(points), context)

    def true_objective(self, controls: Tensor) -> Tensor:
        return self.half_width(torch.as_tensor(controls, dtype=torch.float64))


class ResonanceOptions(StrictConfig):
    """Options of ``toy-resonance``."""

    noise_std: float = Field(0.02, ge=0, description="std of the additive Gaussian noise on each power")
    seed: int = Field(0, description="seed of the simulated measurement noise")
    scan_points: int = Field(33, ge=3, description="detuning settings per sweep of the virtual objective")


@problem_factory(ResonanceOptions)
def make_problem(options: ResonanceOptions) -> ToyResonance:
    """``toy-resonance``: the width of a Lorentzian resonance tuned by two controls (optimum known)."""
    return ToyResonance(options.noise_std, options.seed, options.scan_points)
