"""An analytic beam: a :class:`~multipoint_emittance.source.BeamSizeSource` with a closed-form answer.

The beam matrix at the scan-quad entrance is a known function of the controls ``u (dc,)``:

    eps_p(u)   = eps0_p * sqrt(1 + sum_i ((u_i - u*_i) / w_i)^2 * c_pi)     (minimum eps0_p at u*)
    beta_p(u)  = beta0_p * exp(sum_i b_pi (u_i - u*_i) / w_i)
    alpha_p(u) = alpha0_p + sum_i a_pi (u_i - u*_i) / w_i

so the waist moves with the controls (the adaptive scan has to follow it) and the optimum of the paper's
objective sqrt(eps_nx eps_ny) is ``u*`` with value beta_rel gamma_rel sqrt(eps0_x eps0_y), exactly. Beam sizes
are propagated through the beamline's optics, with optional seeded relative Gaussian noise (reported as
the error). For tests, examples and benchmarks that need a ground truth; not a model of an injector.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor

from multipoint.contract.problem import KnownOptimum

from .fit import PLANES
from .optics import ScanOptics
from .source import BeamSizes


class AnalyticBeam:
    """Closed-form beam matrices over ``dc`` controls.

    Args:
        optics: the scan beamline.
        control_names: names of the controls (machine units, any).
        centre, width: ``u*`` and the scales ``w`` per control.
        eps0: minimum geometric emittance per plane (m rad).
        beta0, alpha0: Twiss at the quad entrance at ``u*`` per plane.
        growth, beta_slope, alpha_slope: ``(2, dc)`` coefficients c, b, a above (plane x control).
        noise: relative rms noise of each beam size (0: exact); seed: of the noise generator (a
            :class:`~multipoint_emittance.source.SimulatedSource`: in a run, the noise comes from the run's
            measurement context instead, derived from this seed).
    """

    def __init__(
        self,
        optics: ScanOptics,
        control_names: Sequence[str] = ("u1", "u2"),
        centre: Sequence[float] = (0.0, 0.0),
        width: Sequence[float] = (1.0, 1.0),
        eps0: Sequence[float] = (4e-9, 3e-9),
        beta0: Sequence[float] = (12.0, 9.0),
        alpha0: Sequence[float] = (6.0, -3.0),
        growth: Sequence[Sequence[float]] = ((1.0, 0.5), (0.5, 1.0)),
        beta_slope: Sequence[Sequence[float]] = ((0.1, 0.0), (0.0, 0.1)),
        alpha_slope: Sequence[Sequence[float]] = ((0.5, 0.0), (0.0, 0.5)),
        noise: float = 0.0,
        seed: int = 0,
    ):
        self.optics = optics
        self.control_names = tuple(control_names)
        dc = len(self.control_names)
        t = lambda v: torch.as_tensor(v, dtype=torch.float64)  # noqa: E731
        self.centre, self.width = t(centre), t(width)
        self.eps0, self.beta0, self.alpha0 = t(eps0), t(beta0), t(alpha0)
        self.growth, self.beta_slope, self.alpha_slope = t(growth), t(beta_slope), t(alpha_slope)
        for name, v, shape in (
            ("centre", self.centre, (dc,)),
            ("width", self.width, (dc,)),
            ("growth", self.growth, (2, dc)),
            ("beta_slope", self.beta_slope, (2, dc)),
            ("alpha_slope", self.alpha_slope, (2, dc)),
        ):
            if tuple(v.shape) != shape:
                raise ValueError(f"{name}: shape {tuple(v.shape)}, expected {shape} for {dc} controls")
        self.noise = float(noise)
        self.relative_noise = self.noise  # what the problem's noise model assumes (0: none known)
        self.seed = int(seed)
        self.generator = torch.Generator().manual_seed(self.seed)

    def true_beam_matrices(self, controls: Tensor) -> Tensor:
        """(s11, s12, s22) per plane at the quad entrance, ``(..., 2, 3)``, for controls ``(..., dc)``."""
        z = (torch.as_tensor(controls, dtype=torch.float64) - self.centre) / self.width  # (..., dc)
        eps = self.eps0 * torch.sqrt(1 + (z.unsqueeze(-2) ** 2 * self.growth).sum(-1))  # (..., 2)
        beta = self.beta0 * torch.exp((z.unsqueeze(-2) * self.beta_slope).sum(-1))
        alpha = self.alpha0 + (z.unsqueeze(-2) * self.alpha_slope).sum(-1)
        return torch.stack([beta * eps, -alpha * eps, (1 + alpha**2) / beta * eps], -1)

    def true_sizes(self, controls: Tensor, quad_kg: Tensor) -> Tensor:
        """Noise-free rms sizes ``(..., 2)`` (m) at controls ``(..., dc)`` and settings ``(...)`` (kG)."""
        s = self.true_beam_matrices(controls)
        out = []
        for j, p in enumerate(PLANES):
            m = self.optics.matrices(torch.as_tensor(quad_kg, dtype=torch.float64), p)
            r11, r12 = m[..., 0, 0], m[..., 0, 1]
            out.append(r11**2 * s[..., j, 0] + 2 * r11 * r12 * s[..., j, 1] + r12**2 * s[..., j, 2])
        return torch.sqrt(torch.stack(out, -1))

    def beam_sizes(self, controls: Tensor, quad_kg: Tensor, generator: torch.Generator | None = None) -> BeamSizes:
        """Measure ``n`` settings: controls ``(n, dc)``, quad ``(n,)`` -> sizes ``(n, 2)`` with errors; the noise
        is drawn from ``generator`` if given (a run's measurement context), else from the source's own."""
        sigma = self.true_sizes(controls, quad_kg)
        err = self.noise * sigma
        if self.noise > 0:
            gen = generator if generator is not None else self.generator
            sigma = sigma + err * torch.randn(sigma.shape, generator=gen, dtype=torch.float64)
        return BeamSizes(sigma=sigma, reasons=[None] * sigma.shape[0], sigma_err=err if self.noise > 0 else None)

    def true_emittance(self, controls: Tensor) -> Tensor:
        """sqrt(eps_nx eps_ny) (m rad) at controls ``(..., dc)``."""
        s = self.true_beam_matrices(controls)
        eps = torch.sqrt(s[..., 0] * s[..., 2] - s[..., 1] ** 2)
        return self.optics.beta_gamma * torch.sqrt(eps[..., 0] * eps[..., 1])

    @property
    def optimum_value(self) -> float:
        """The minimum of sqrt(eps_nx eps_ny) (m rad), reached at ``centre``."""
        return float(self.optics.beta_gamma * torch.sqrt(self.eps0[0] * self.eps0[1]))

    @property
    def optimum(self) -> KnownOptimum:
        """The known optimum of the emittance objective."""
        return KnownOptimum(self.centre.clone(), self.optimum_value)
