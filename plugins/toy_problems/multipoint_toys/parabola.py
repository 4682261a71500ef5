"""``toy-parabola``: an emittance-like invariant of a parabola whose shape depends on the controls.

Controls ``x_1..x_k`` in [-1, 1] (default k = 2, at most 10), one measurement variable ``z`` in [-3, 3]. With
``u = x - x*`` and ``x* = X_STAR[:k]`` (``(0.35, -0.25, 0.1, -0.4, ...)``), the observable is a "beam size"

    size(x, z) = sqrt( a(x) (z - z0(x))^2 + c(x) ),
    a(x)  = 1 + 0.8 (sum_i u_i)^2,      c(x) = 0.1 + sum_i w_i u_i^2,  w = C_WEIGHTS[:k] = (0.6, 0.4, 0.5, 0.3, ...),
    z0(x) = 0.2 + sum_i v_i x_i,        v = VERTEX_SLOPES[:k] = (0.8, -0.6, 0.5, -0.4, ...).

A quadratic ``A z^2 + B z + C`` fitted to size^2 over a scan gives the invariant ``sqrt(4 A C - B^2) / 2``,
which equals ``sqrt(a(x) c(x))`` exactly (it is independent of the vertex ``z0``, as the emittance is of
the waist position). The objective is that invariant; its minimum is at ``x*`` with value ``sqrt(0.1)``.
The observable's own minimum over z (``sqrt(c)``) is a different function, so minimising the observable is
not the same problem.
"""

from __future__ import annotations

import math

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

# up to 10 controls (the step-time benchmark's scaling with the control count); the first four are the original
X_STAR = (0.35, -0.25, 0.1, -0.4, 0.2, -0.15, 0.3, -0.3, 0.05, 0.25)
C_WEIGHTS = (0.6, 0.4, 0.5, 0.3, 0.45, 0.35, 0.55, 0.4, 0.3, 0.5)
VERTEX_SLOPES = (0.8, -0.6, 0.5, -0.4, 0.3, -0.3, 0.2, -0.2, 0.15, -0.1)
C0 = 0.1


def parabola_invariant(z: Tensor, size: Tensor) -> Tensor:
    """The scan reducer: ``sqrt(4AC - B^2)/2`` of a quadratic fitted to ``size^2`` over ``z``.

    Args: z ``(..., M, 1)`` measurement settings; size ``(..., M, 1)`` observables. Returns ``(...)``;
    NaN where the fit is not a convex parabola with a positive minimum (non-physical).
    """
    z, y = z[..., 0], size[..., 0] ** 2
    A, B, C = weighted_quadratic_fit(z, torch.ones_like(z), y).unbind(-1)
    disc = 4 * A * C - B * B
    ok = (A > 0) & (disc > 0)
    return torch.where(
        ok, torch.sqrt(torch.where(ok, disc, torch.ones_like(disc))) / 2, torch.full_like(disc, float("nan"))
    )


class ToyParabola(MultipointProblem):
    """See the module docstring. ``noise_std`` is additive Gaussian noise on the size."""

    def __init__(self, n_controls: int = 2, noise_std: float = 0.02, seed: int = 0, scan_points: int = 13):
        if not 1 <= n_controls <= len(X_STAR):
            raise ValueError(f"n_controls={n_controls!r}: expected 1 to {len(X_STAR)}")
        self.name = "toy-parabola"
        k = n_controls
        self.k = k
        self.domain = JointDomain([control(f"x{i + 1}", -1.0, 1.0) for i in range(k)] + [measurement("z", -3.0, 3.0)])
        self.observable_names = ("size",)
        self._noise = NoisyMeasurements(noise_std)
        self.x_star = torch.tensor(X_STAR[:k], dtype=torch.float64)
        self.capabilities = Capabilities(
            optimum=KnownOptimum(self.x_star.clone(), math.sqrt(C0)),
            true_objective=True,
            noise_std=[noise_std],
            noise_seed=int(seed),
        )
        self.virtual_objective = ScanObjective(self.domain, parabola_invariant, points_per_dim=scan_points)

    def _a_c_z0(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        u = x - self.x_star
        a = 1 + 0.8 * u.sum(-1) ** 2
        c = C0 + (torch.tensor(C_WEIGHTS[: self.k], dtype=x.dtype) * u * u).sum(-1)
        z0 = 0.2 + (torch.tensor(VERTEX_SLOPES[: self.k], dtype=x.dtype) * x).sum(-1)
        return a, c, z0

    def exact_size(self, points: Tensor) -> Tensor:
        """Noise-free observable ``(n, 1)`` at joint points ``(n, d)``."""
        x, z = self.domain.split(points)
        a, c, z0 = self._a_c_z0(x)
        return torch.sqrt(a * (z[..., 0] - z0) ** 2 + c).unsqueeze(-1)

    def measure(self, points: Tensor, context: MeasurementContext | None = None) -> Measurements:
        """Noisy observables at joint points ``(n, d)``, the noise drawn from ``context`` (default: the
        problem's own stream, seeded with ``seed``)."""
        points = self.domain.check_points(torch.as_tensor(points, dtype=torch.float64))
        context = self.own_context if context is None else context
        return self._noise(self.exact_size(points), context)

    def true_objective(self, controls: Tensor) -> Tensor:
        a, c, _ = self._a_c_z0(torch.as_tensor(controls, dtype=torch.float64))
        return torch.sqrt(a * c)


class ParabolaOptions(StrictConfig):
    """Options of ``toy-parabola``."""

    n_controls: int = Field(2, ge=1, le=len(X_STAR), description="number of controls x1..xk")
    noise_std: float = Field(0.02, ge=0, description="std of the additive Gaussian noise on each size")
    seed: int = Field(0, description="seed of the simulated measurement noise")
    scan_points: int = Field(13, ge=3, description="settings of z per scan of the virtual objective")


@problem_factory(ParabolaOptions)
def make_problem(options: ParabolaOptions) -> ToyParabola:
    """``toy-parabola``: the emittance-like invariant of a parabola shaped by the controls (optimum known)."""
    return ToyParabola(options.n_controls, options.noise_std, options.seed, options.scan_points)
