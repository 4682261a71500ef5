"""``toy-peak``: suppress a parasitic resonance, judged by the largest reading over a frequency sweep.

Controls ``x1, x2`` in [-1, 1]; the measurement variable is the sweep's detuning ``z`` in [-3, 3]. With
``u = x - x*``, ``x* = (0.2, -0.3)``, the observable is a Lorentzian line on a flat background

    signal(x, z) = B + A(x) / (1 + ((z - z0(x)) / W)^2),
    A(x)  = A0 (1 + u^T Q u),   Q = [[1.5, -0.5], [-0.5, 1.0]],     (height of the line, A0 at x*)
    z0(x) = Z_STAR + v . u,     v = (0.6, -0.4),                     (the line moves with the controls)

``B = 0.2``, ``A0 = 1``, ``W = 0.6``, ``Z_STAR = 0.5``. The objective is the **maximum of the signal over
the sweep** (``scan_points`` evenly spaced settings over [-3, 3], 25 by default, ``Z_STAR`` among them):
no fit, the plain largest reading, as a worst-case response is judged. On the exact signal that is, in
closed form,

    objective(x) = B + A(x) / (1 + (d(x) / W)^2),    d(x) = distance from z0(x) to the nearest sweep setting,

because the Lorentzian falls off monotonically from its centre. Its minimum is at ``x*`` with value
``B + A0 = 1.2``: there the centre sits on a setting (``d = 0``) and the height is least, and elsewhere
``d(x) <= |v . u|`` (``Z_STAR`` is a setting) gives ``objective >= B + A0 (1 + u^T Q u) / (1 + u^T (v v^T /
W^2) u) > B + A0`` since ``Q - v v^T / W^2`` is positive definite. Over the whole control box the centre
stays inside the sweep (``z0`` in [-0.74, 1.26]).

The maximum over samples is the point of the toy: a sample's largest value over the sweep picks its
highest wiggle, and the line moves with the controls, so a model that has not seen the line at some
controls can miss it there altogether.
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

from .common import NoisyMeasurements

X_STAR = (0.2, -0.3)
Q = ((1.5, -0.5), (-0.5, 1.0))
V = (0.6, -0.4)
BACKGROUND, A0, WIDTH, Z_STAR = 0.2, 1.0, 0.6, 0.5
Z_RANGE = (-3.0, 3.0)


def sweep_maximum(z: Tensor, signal: Tensor) -> Tensor:
    """The scan reducer: the largest value of ``signal (..., M, 1)`` over the sweep (``z`` unused). Returns
    ``(...)``; NaN if any value of the sweep is NaN."""
    return signal[..., 0].amax(-1)


class ToyPeak(MultipointProblem):
    """See the module docstring. ``noise_std`` is additive Gaussian noise on each reading."""

    def __init__(self, noise_std: float = 0.05, seed: int = 0, scan_points: int = 25):
        if (scan_points - 1) % 12:
            raise ValueError(
                f"scan_points={scan_points!r}: expected 12 k + 1 (13, 25, 37, ...), so that the "
                f"optimum's line centre z = {Z_STAR} is a sweep setting"
            )
        self.name = "toy-peak"
        self.domain = JointDomain(
            [control("x1", -1.0, 1.0), control("x2", -1.0, 1.0), measurement("detuning", *Z_RANGE)]
        )
        self.observable_names = ("signal",)
        self._noise = NoisyMeasurements(noise_std)
        self.x_star = torch.tensor(X_STAR, dtype=torch.float64)
        self.sweep = torch.linspace(*Z_RANGE, scan_points, dtype=torch.float64)
        self.capabilities = Capabilities(
            optimum=KnownOptimum(self.x_star.clone(), BACKGROUND + A0),
            true_objective=True,
            noise_std=[noise_std],
            noise_seed=int(seed),
        )
        self.virtual_objective = ScanObjective(self.domain, sweep_maximum, grid=self.sweep.unsqueeze(-1))

    def height_and_centre(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """The line's height ``A(x)`` and centre ``z0(x)``, each ``(...)``, at controls ``x (..., 2)``."""
        u = x - self.x_star
        q = torch.einsum("...i,ij,...j->...", u, torch.tensor(Q, dtype=x.dtype), u)
        return A0 * (1 + q), Z_STAR + u @ torch.tensor(V, dtype=x.dtype)

    def exact_signal(self, points: Tensor) -> Tensor:
        """Noise-free observable ``(n, 1)`` at joint points ``(n, d)``."""
        x, z = self.domain.split(points)
        a, z0 = self.height_and_centre(x)
        return (BACKGROUND + a / (1 + ((z[..., 0] - z0) / WIDTH) ** 2)).unsqueeze(-1)

    def measure(self, points: Tensor, context: MeasurementContext | None = None) -> Measurements:
        """Noisy observables at joint points ``(n, d)``, the noise drawn from ``context`` (default: the
        problem's own stream, seeded with ``seed``)."""
        points = self.domain.check_points(torch.as_tensor(points, dtype=torch.float64))
        context = self.own_context if context is None else context
        return self._noise(self.exact_signal(points), context)

    def true_objective(self, controls: Tensor) -> Tensor:
        """The closed form of the module docstring, ``(C,)`` at controls ``(C, 2)``."""
        a, z0 = self.height_and_centre(torch.as_tensor(controls, dtype=torch.float64))
        lo, h = self.sweep[0], self.sweep[1] - self.sweep[0]
        nearest = lo + h * torch.round((z0 - lo) / h).clamp(0, self.sweep.numel() - 1)
        return BACKGROUND + a / (1 + ((z0 - nearest) / WIDTH) ** 2)


class PeakOptions(StrictConfig):
    """Options of ``toy-peak``."""

    noise_std: float = Field(0.05, ge=0, description="std of the additive Gaussian noise on each reading")
    seed: int = Field(0, description="seed of the simulated measurement noise")
    scan_points: int = Field(
        25, ge=13, description="detuning settings per sweep, 12 k + 1 (the optimum's line centre is one of them)"
    )


@problem_factory(PeakOptions)
def make_problem(options: PeakOptions) -> ToyPeak:
    """``toy-peak``: the largest reading over a sweep of a resonance line moved by two controls (optimum known)."""
    return ToyPeak(options.noise_std, options.seed, options.scan_points)
