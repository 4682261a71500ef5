"""Shared pieces of the toy problems: Gaussian measurement noise and a batched quadratic fit."""

from __future__ import annotations

import torch
from torch import Tensor

from multipoint import Measurements
from multipoint.common.seeding import MeasurementContext


class NoisyMeasurements:
    """Adds Gaussian noise of ``noise_std`` (physical units) to an exact observable function, drawn from the
    measurement's context (in a run: seeded from the run's measurement seed and the measurement's index)."""

    def __init__(self, noise_std: float):
        if not noise_std >= 0:
            raise ValueError(f"noise_std={noise_std!r}: expected a non-negative number")
        self.noise_std = float(noise_std)

    def __call__(self, exact: Tensor, context: MeasurementContext) -> Measurements:
        noise = self.noise_std * torch.randn(exact.shape, generator=context.generator, dtype=torch.float64)
        return Measurements(exact + noise)


def weighted_quadratic_fit(z: Tensor, rows_weight: Tensor, target: Tensor) -> Tensor:
    """Least-squares coefficients ``(..., 3)`` of ``sum_i (w_i (a z_i^2 + b z_i + c) - t_i)^2``.

    Args:
        z: ``(..., M)`` abscissae; rows_weight: ``(..., M)`` factors ``w_i``; target: ``(..., M)`` ``t_i``.

    Solved through the 3x3 normal equations, batched and differentiable; a singular system gives NaN.
    """
    design = rows_weight.unsqueeze(-1) * torch.stack([z * z, z, torch.ones_like(z)], -1)  # (..., M, 3)
    gram = design.transpose(-1, -2) @ design
    rhs = design.transpose(-1, -2) @ target.unsqueeze(-1)
    # scale-invariant ridge so that a rank-deficient scan gives a finite, flagged answer instead of inf
    ridge = 1e-12 * gram.diagonal(dim1=-2, dim2=-1).sum(-1)[..., None, None] * torch.eye(3, dtype=z.dtype)
    return torch.linalg.solve(gram + ridge, rhs).squeeze(-1)
