"""``toy-cutoff``: the toy parabola with a region where the measurement gives no signal.

The observable, objective and optimum are those of ``toy-parabola`` with two controls (see
:mod:`multipoint_toys.parabola`): ``size(x, z) = sqrt(a(x) (z - z0(x))^2 + c(x))``, objective ``sqrt(a c)``,
minimum ``sqrt(0.1)`` at ``x* = (0.35, -0.25)``. The upper part of the sweep gives no signal: a measurement at

    z > cutoff(x1) = cutoff_at_0 - cutoff_slope * x1        (default 1.8 - 1.2 x1)

fails (NaN, reason ``"no signal: z above the cutoff"``). The boundary moves with ``x1``; with the defaults
it lies between z = 0.6 (x1 = 1) and z = 3 (x1 = -1), so the failing share of the joint domain is
``mean over x1 of (3 - cutoff)/6`` = 20% (:meth:`ToyCutoff.failing_share` computes it for any options).
At ``x*`` the scan is measurable for z <= 1.38, past the parabola's vertex z0(x*) = 0.63.

The scan reducer fits only the finite rows of a scan, so a full query on the instrument
(:meth:`~multipoint.MultipointProblem.query_objective`) still gives the objective where at least three
settings succeed; on posterior samples every row is finite and the reducer is ``toy-parabola``'s.
``known_constraint=True`` declares the cutoff in closed form (``Capabilities.feasible``) instead of leaving it
to be learned.
"""

from __future__ import annotations

from dataclasses import replace

import torch
from pydantic import Field
from torch import Tensor

from multipoint import Measurements, ScanObjective
from multipoint.common.config import StrictConfig
from multipoint.common.seeding import MeasurementContext
from multipoint.contract.options import problem_factory

from .common import weighted_quadratic_fit
from .parabola import ToyParabola

REASON = "no signal: z above the cutoff"


def finite_rows_invariant(z: Tensor, size: Tensor) -> Tensor:
    """``toy-parabola``'s reducer over the finite rows of each scan only: ``(..., M, 1), (..., M, 1) -> (...)``.

    A row with a non-finite size gets weight 0 in the quadratic fit of ``size^2``; NaN where fewer than three
    rows are left or the fit is not a convex parabola with a positive minimum.
    """
    z, y = z[..., 0], size[..., 0] ** 2
    ok_row = torch.isfinite(y)
    w = ok_row.to(y.dtype)
    A, B, C = weighted_quadratic_fit(z, w, torch.where(ok_row, y, torch.zeros_like(y))).unbind(-1)
    disc = 4 * A * C - B * B
    ok = (A > 0) & (disc > 0) & (ok_row.sum(-1) >= 3)
    return torch.where(
        ok, torch.sqrt(torch.where(ok, disc, torch.ones_like(disc))) / 2, torch.full_like(disc, float("nan"))
    )


class ToyCutoff(ToyParabola):
    """See the module docstring."""

    def __init__(
        self,
        noise_std: float = 0.02,
        seed: int = 0,
        scan_points: int = 13,
        cutoff_at_0: float = 1.8,
        cutoff_slope: float = 1.2,
        known_constraint: bool = False,
    ):
        super().__init__(2, noise_std, seed, scan_points)
        self.name = "toy-cutoff"
        self.cutoff_at_0, self.cutoff_slope = float(cutoff_at_0), float(cutoff_slope)
        self.virtual_objective = ScanObjective(self.domain, finite_rows_invariant, points_per_dim=scan_points)
        if known_constraint:
            self.capabilities = replace(self.capabilities, feasible=self.feasible)

    def cutoff(self, x1: Tensor) -> Tensor:
        """The highest measurable z at ``x1 (...)``: ``(...)``."""
        return self.cutoff_at_0 - self.cutoff_slope * x1

    def feasible(self, points: Tensor) -> Tensor:
        """Whether a measurement at joint points ``(n, 3)`` gives a signal: ``(n,)`` bool."""
        points = torch.as_tensor(points, dtype=torch.float64)
        return points[..., 2] <= self.cutoff(points[..., 0])

    def failing_share(self, n: int = 4001) -> float:
        """The share of the joint domain (uniform) where measurements fail, by quadrature over x1."""
        x1 = torch.linspace(-1.0, 1.0, n, dtype=torch.float64)
        return float(((3.0 - self.cutoff(x1)).clamp(0.0, 6.0) / 6.0).mean())

    def measure(self, points: Tensor, context: MeasurementContext | None = None) -> Measurements:
        """Noisy sizes at joint points ``(n, 3)``; NaN with the reason above the cutoff."""
        points = self.domain.check_points(torch.as_tensor(points, dtype=torch.float64))
        res = super().measure(points, context)  # the noise is drawn for every row: the stream does not depend
        ok = self.feasible(points)  # on where the cutoff lies
        values = torch.where(ok[:, None], res.values, torch.full_like(res.values, float("nan")))
        return Measurements(values, [None if bool(o) else REASON for o in ok])


class CutoffOptions(StrictConfig):
    """Options of ``toy-cutoff``."""

    noise_std: float = Field(0.02, ge=0, description="std of the additive Gaussian noise on each size")
    seed: int = Field(0, description="seed of the simulated measurement noise")
    scan_points: int = Field(13, ge=3, description="settings of z per scan of the virtual objective")
    cutoff_at_0: float = Field(1.8, description="the highest measurable z at x1 = 0")
    cutoff_slope: float = Field(1.2, description="how far the cutoff moves down per unit of x1")
    known_constraint: bool = Field(
        False,
        description="declare the cutoff in closed form (Capabilities.feasible) "
        "instead of learning it from the failures",
    )


@problem_factory(CutoffOptions)
def make_problem(options: CutoffOptions) -> ToyCutoff:
    """``toy-cutoff``: toy-parabola whose upper sweep gives no signal in 20% of the domain (optimum known)."""
    return ToyCutoff(
        options.noise_std,
        options.seed,
        options.scan_points,
        options.cutoff_at_0,
        options.cutoff_slope,
        options.known_constraint,
    )
