"""What a wire scanner or screen reports for a true beam size: relative Gaussian noise and a finite range."""

from __future__ import annotations

import torch
from torch import Tensor

from ..source import BeamSizes
from .config import DiagnosticConfig

PLANES = ("x", "y")


def observe(true_sigma: Tensor, diag: DiagnosticConfig, generator: torch.Generator | None) -> BeamSizes:
    """Measured beam sizes from true rms sizes ``(n, 2)`` (m): noisy, NaN outside the diagnostic's range.

    Each size is multiplied by ``1 + relative_noise * N(0, 1)``. A measured size outside
    ``[min_sigma_m, max_sigma_m]`` (or a non-finite true size) fails the whole row, as a wire scan or an
    image fit fails on the machine, and the row's reason says which plane and why. ``sigma_err`` is the
    noise level times the measured size: what the diagnostic's own fit would quote.
    """
    noise = torch.randn(true_sigma.shape, generator=generator, dtype=torch.float64)
    sigma = true_sigma * (1.0 + diag.relative_noise * noise)
    low, high = sigma < diag.min_sigma_m, sigma > diag.max_sigma_m
    failed = low | high | ~torch.isfinite(sigma)  # (n, 2)
    bad = failed.any(-1)
    reasons: list[str | None] = [None] * sigma.shape[0]
    for i in bad.nonzero().flatten().tolist():  # strings only for the failed rows
        p = int(failed[i].nonzero()[0])
        value = sigma[i, p].item()
        reasons[i] = (
            f"sigma_{PLANES[p]} could not be computed (non-finite setting)"
            if value != value
            else f"sigma_{PLANES[p]}={value:.3e} m outside the {diag.kind} {diag.name} range "
            f"[{diag.min_sigma_m:.1e}, {diag.max_sigma_m:.1e}] m"
        )
    sigma = torch.where(bad[:, None], torch.full_like(sigma, float("nan")), sigma)
    return BeamSizes(sigma=sigma, reasons=reasons, sigma_err=diag.relative_noise * sigma)
