"""``toy-peak-cutoff``: ``toy-peak`` whose sweep gives no reading above a cutoff, at the optimum too.

The signal, controls and objective are those of ``toy-peak`` (see :mod:`multipoint_toys.peak`): the largest
reading over a detuning sweep of a Lorentzian line on a background, minimum ``B + A0 = 1.2`` at ``x* = (0.2,
-0.3)``. Above a cutoff that follows the line the detector gives no reading (a measurement fails: NaN, reason
``"no reading: detuning above the cutoff"``)::

    cutoff(x) = z0(x) + MARGIN + TILT * (x1 - x1*)        MARGIN = 1.42, TILT = -0.6

At the optimum the cutoff lies at 1.92, so the upper 18% of its own sweep cannot be measured; over the box
the failing share of the joint domain is about 20% (:meth:`ToyPeakCutoff.failing_share` integrates it).

The objective on the instrument is the largest reading among the settings that gave one. Its closed form is
``toy-peak``'s: the cutoff always lies at least ``MARGIN + TILT * 0.8 = 0.94`` above the line's centre, more
than half a sweep step (0.125 at 25 settings), so the setting nearest the centre, where the monotonically
falling line reads highest, is always measurable. The optimum is ``toy-peak``'s.

What the toy tests: a posterior sample has no data above the cutoff, so there it is the prior's wiggle; the
largest value of a sweep run over every setting picks that wiggle up, and more of it where more of the sweep is
unmeasurable. The virtual objective must see the sweep as the detector would (settings predicted unmeasurable
left out, :class:`multipoint.contract.virtual.MeasurableFunctions`), or its minimiser follows the cutoff, not the line.
"""

from __future__ import annotations

import torch
from torch import Tensor

from multipoint import Measurements, ScanObjective
from multipoint.common.seeding import MeasurementContext
from multipoint.contract.options import problem_factory

from .peak import X_STAR, PeakOptions, ToyPeak

MARGIN, TILT = 1.42, -0.6
REASON = "no reading: detuning above the cutoff"


def measured_maximum(z: Tensor, signal: Tensor, weights: Tensor) -> Tensor:
    """The largest reading of ``signal (..., M, 1)`` among the measured settings (``weights (..., M)`` 1; the
    weighted form of :data:`multipoint.contract.virtual.Reducer`); ``(...)``, NaN where no setting was measured."""
    measured = weights > 0
    best = torch.where(measured, signal[..., 0], torch.full_like(signal[..., 0], float("-inf"))).amax(-1)
    return torch.where(measured.any(-1), best, torch.full_like(best, float("nan")))


class ToyPeakCutoff(ToyPeak):
    """See the module docstring."""

    def __init__(self, noise_std: float = 0.05, seed: int = 0, scan_points: int = 25):
        super().__init__(noise_std, seed, scan_points)
        self.name = "toy-peak-cutoff"
        self.virtual_objective = ScanObjective(self.domain, measured_maximum, grid=self.sweep.unsqueeze(-1))

    def cutoff(self, x: Tensor) -> Tensor:
        """The highest detuning with a reading at controls ``x (..., 2)``: ``(...)``."""
        _, z0 = self.height_and_centre(x)
        return z0 + MARGIN + TILT * (x[..., 0] - X_STAR[0])

    def feasible(self, points: Tensor) -> Tensor:
        """Whether a measurement at joint points ``(n, 3)`` gives a reading: ``(n,)`` bool."""
        x, z = self.domain.split(torch.as_tensor(points, dtype=torch.float64))
        return z[..., 0] <= self.cutoff(x)

    def failing_share(self, n: int = 201) -> float:
        """The share of the joint domain (uniform) where measurements fail, by quadrature over the controls."""
        g = torch.linspace(-1.0, 1.0, n, dtype=torch.float64)
        x = torch.cartesian_prod(g, g)
        lo, hi = self.domain.measurement_bounds[:, 0].tolist()
        return float(((hi - self.cutoff(x)).clamp(0.0, hi - lo) / (hi - lo)).mean())

    def measure(self, points: Tensor, context: MeasurementContext | None = None) -> Measurements:
        """Noisy readings at joint points ``(n, 3)``; NaN with the reason above the cutoff."""
        points = self.domain.check_points(torch.as_tensor(points, dtype=torch.float64))
        res = super().measure(points, context)  # noise drawn for every row: the stream ignores the cutoff
        ok = self.feasible(points)
        values = torch.where(ok[:, None], res.values, torch.full_like(res.values, float("nan")))
        return Measurements(values, [None if bool(o) else REASON for o in ok])


class PeakCutoffOptions(PeakOptions):
    """Options of ``toy-peak-cutoff``: ``toy-peak``'s (the cutoff is fixed, so that the closed form holds)."""


@problem_factory(PeakCutoffOptions)
def make_problem(options: PeakCutoffOptions) -> ToyPeakCutoff:
    """``toy-peak-cutoff``: toy-peak whose sweep gives no reading above a cutoff (18% of it at the optimum)."""
    return ToyPeakCutoff(options.noise_std, options.seed, options.scan_points)
