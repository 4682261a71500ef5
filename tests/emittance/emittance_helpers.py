"""Helpers of the emittance tests: known beam matrices, exact function batches.

A module of its own (not the conftest) so that tests import it by a unique name whichever test
directories pytest collects together.
"""

from __future__ import annotations

import numpy as np
import torch
from multipoint_emittance.optics import ScanOptics


def beam_matrix(eps: float, beta: float, alpha: float) -> np.ndarray:
    """(s11, s12, s22) of a beam with geometric emittance eps and Twiss beta, alpha."""
    return np.array([beta * eps, -alpha * eps, (1 + alpha**2) / beta * eps])


def exact_sizes(optics: ScanOptics, s: np.ndarray, q: np.ndarray, plane: str) -> np.ndarray:
    """sigma (m) by multiplying the 2x2 matrices out explicitly: M Sigma M^T, element (0, 0)."""
    M = optics.matrices(torch.as_tensor(q, dtype=torch.float64), plane).numpy()
    S = np.array([[s[0], s[1]], [s[1], s[2]]])
    return np.sqrt((M @ S @ np.swapaxes(M, -1, -2))[..., 0, 0])


class ExactBatch:
    """``S`` copies of an exact function (no GP): f(X (S or 1, n, d)) -> (S, n, 2) true beam sizes."""

    def __init__(self, source, n_samples: int, observable: str = "sigma"):
        self.source, self.n_samples, self.observable = source, n_samples, observable

    def __call__(self, X):
        dc = X.shape[-1] - 1
        sig = self.source.true_sizes(X[..., :dc], X[..., dc])
        out = {"sigma": sig, "sigma2": sig**2, "log_sigma": torch.log(sig)}[self.observable]
        return out.expand(self.n_samples, -1, -1)


# Twiss at the quad entrance that put both waists well inside the WS02 scan range (-8, 2) kG
BEAM_X = dict(eps=4e-9, beta=12.0, alpha=6.0)
BEAM_Y = dict(eps=3e-9, beta=9.0, alpha=-3.0)


def true_bmag(optics: ScanOptics, s: np.ndarray, plane: str, n_grid: int = 2001) -> float:
    """The best bmag over the quad range of beam matrix ``s``: Twiss at the screen from M Sigma M^T."""
    grid = torch.linspace(*optics.quad_bounds_kg, n_grid, dtype=torch.float64)
    M = optics.matrices(grid, plane).numpy()
    S = np.array([[s[0], s[1]], [s[1], s[2]]])
    T = M @ S @ np.swapaxes(M, -1, -2)
    eps = np.sqrt(np.linalg.det(T))
    beta, alpha, gamma = T[:, 0, 0] / eps, -T[:, 0, 1] / eps, T[:, 1, 1] / eps
    b0, a0 = optics.design_twiss[plane]
    return float((0.5 * (beta * (1 + a0**2) / b0 - 2 * alpha * a0 + gamma * b0)).min())
