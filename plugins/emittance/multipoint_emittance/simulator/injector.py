"""A photoinjector in linear optics with longitudinal slices: the physics bench with a known answer.

The bunch leaves the gun as a few longitudinal slices (see :class:`.config.BunchConfig`), each with its own
momentum and phase-space orientation. The line, in beam order:

1. the quadrupole field error of SOL1 plus the corrector coils CQ1 (normal) and SQ1 (skew), one thin kick at
   the solenoid entrance; ``CQ1, SQ1 = -quad_error_kg`` cancels it exactly for every slice;
2. SOL1, a hard-edge solenoid whose strength scales with each slice's momentum (focusing plus x-y rotation,
   so an uncancelled quad error couples the planes);
3. a drift and the linac: acceleration to the scan quad's energy. The linac is phased so that every slice
   leaves at the reference energy; normalised emittance is conserved (adiabatic damping);
4. a fixed uncoupled matching section (:class:`.config.MatchConfig`) to the scan-quad entrance, then the
   scan quad (thick) and a drift to the wire or screen.

Emittance compensation: the solenoid's chromatic focusing changes the slices' relative orientation, so one
SOL1 strength lines them up and minimises the projected emittance. Downstream of the linac the optics is
the same for every slice, so the projected moments at the quad entrance determine the beam sizes exactly.

Shapes: controls ``(C, 3)`` as (SOL1 kG m, CQ1 kG, SQ1 kG); ``S`` slices; moments are 4x4 in
``(x, x', y, y')`` (m, rad). float64 throughout, no Python loop over settings.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from ..optics import (
    ELECTRON_MASS_EV,
    SPEED_OF_LIGHT,
    drift,
    relativistic_beta_gamma,
    scan_matrices,
)
from .config import InjectorConfig
from .coupled_optics import block_diag2, drift4, solenoid, thin_quad4, transport

CONTROL_NAMES = ("SOL1", "CQ1", "SQ1")


def _beta_gamma(energy_ev: float) -> float:
    beta, gamma = relativistic_beta_gamma(energy_ev)
    return beta * gamma


def _twiss_map(beta1: Tensor, alpha1: Tensor, beta2: float, alpha2: float, phase: float) -> Tensor:
    """2x2 map taking Twiss (beta1, alpha1) to (beta2, alpha2) with phase advance ``phase`` (rad)."""
    c, s = math.cos(phase), math.sin(phase)
    sq = torch.sqrt(beta1 * beta2)
    r = torch.sqrt(beta2 / beta1)
    return torch.stack(
        [
            torch.stack([r * (c + alpha1 * s), sq * s]),
            torch.stack([((alpha1 - alpha2) * c - (1 + alpha1 * alpha2) * s) / sq, (c - alpha2 * s) / r]),
        ]
    )


def as_controls(controls: Tensor, where: str = "controls") -> Tensor:
    """Coerce control settings to a ``(C, 3)`` float64 tensor, raising a clear error for a wrong shape."""
    c = torch.as_tensor(controls, dtype=torch.float64)
    if c.ndim == 1 and c.shape[0] == 3:
        c = c.unsqueeze(0)
    if c.ndim != 2 or c.shape[1] != 3:
        raise ValueError(f"{where}: shape {tuple(c.shape)}, expected (C, 3) columns {CONTROL_NAMES}")
    return c


def as_scan_settings(controls: Tensor, quad_kg: Tensor) -> tuple[Tensor, Tensor]:
    """Controls ``(n, 3)`` and scan-quad settings ``(n,)`` (kG) as float64, one setting per control row."""
    controls = as_controls(controls)
    quad_kg = torch.as_tensor(quad_kg, dtype=torch.float64).reshape(-1)
    if quad_kg.shape[0] != controls.shape[0]:
        raise ValueError(
            f"quad_kg: {quad_kg.shape[0]} settings for {controls.shape[0]} control rows, expected one per row"
        )
    return controls, quad_kg


class InjectorOptics:
    """Noise-free optics of one injector configuration: moments, true emittances, beam sizes."""

    control_names = CONTROL_NAMES

    def __init__(self, config: InjectorConfig):
        self.config = config
        b = config.bunch
        zeta = (
            torch.linspace(-1.0, 1.0, b.n_slices, dtype=torch.float64)
            if b.n_slices > 1
            else torch.zeros(1, dtype=torch.float64)
        )
        w = torch.exp(-0.5 * (zeta / b.weight_width) ** 2)
        self.zeta = zeta
        self.weights = w / w.sum()  # (S,)
        p1, p2 = b.momentum_offset
        delta = p1 * zeta + p2 * zeta**2
        if bool((delta <= -0.5).any()):
            raise ValueError(
                f"bunch.momentum_offset={b.momentum_offset!r}: slice momenta drop below half the reference"
            )
        self.bg_gun = _beta_gamma(config.gun_energy_ev) * (1.0 + delta)  # (S,) beta*gamma per slice
        r1, r2 = b.solenoid_response
        self.response = 1.0 + r1 * zeta + r2 * zeta**2  # (S,) space-charge stand-in, multiplies k_sol
        if bool((self.response <= 0).any()):
            raise ValueError(f"bunch.solenoid_response={b.solenoid_response!r}: a slice's response is not positive")
        self.bg_quad = _beta_gamma(config.quad_energy_ev)
        self.slice_emittance = b.slice_emittance_m * (1.0 + b.emittance_curvature * zeta**2)  # (S,) normalised
        # B rho per slice in T m: p / e with p = beta gamma m c.
        self._brho = self.bg_gun * ELECTRON_MASS_EV / SPEED_OF_LIGHT
        self._linac = self._linac_maps()
        corr = self._compensated_correlations() + b.residual_per_m * zeta**2
        self._sigma_gun = self._initial_moments(b.rms_size_m, corr)
        self._match = self._matching_section()

    # ----- construction -------------------------------------------------------------------------------
    def _initial_moments(self, size: float, corr: Tensor) -> Tensor:
        """Round, uncoupled slice moments ``(S, 4, 4)`` at the solenoid entrance (geometric)."""
        eps = self.slice_emittance / self.bg_gun
        s11 = torch.full_like(corr, size**2)
        block = torch.stack(
            [torch.stack([s11, corr * s11], -1), torch.stack([corr * s11, corr**2 * s11 + eps**2 / s11], -1)], -2
        )
        return block_diag2(block, block)

    def _compensated_correlations(self) -> Tensor:
        """Slice correlations ``c_s`` (1/m) that the compensating SOL1 lines up at the linac exit, ``(S,)``.

        With coupling cancelled every slice is round, so one plane in the Larmor frame suffices: the
        solenoid focuses as ``[[C, S/k], [-k S, C]]``, then the drift and linac act. A slice on the line
        ``x' = c x`` leaves on ``x' = m x`` with ``m = (a21 + a22 c) / (a11 + a12 c)``; invert for ``c``.
        """
        b = self.config.bunch
        L = self.config.solenoid_length_m
        k = self._k_solenoid(torch.tensor(b.compensating_sol1_kgm, dtype=torch.float64))
        C, S = torch.cos(k * L), torch.sin(k * L)
        sol = torch.stack([torch.stack([C, S / k], -1), torch.stack([-k * S, C], -1)], -2)
        a = self._linac[:, :2, :2] @ sol  # (S, 2, 2)
        centre = b.n_slices // 2
        c0 = b.centre_correlation_per_m
        a0 = a[centre]
        m = (a0[1, 0] + a0[1, 1] * c0) / (a0[0, 0] + a0[0, 1] * c0)
        return (m * a[:, 0, 0] - a[:, 1, 0]) / (a[:, 1, 1] - m * a[:, 0, 1])

    def _linac_maps(self) -> Tensor:
        """Drift + linac map per slice ``(S, 4, 4)``, from the solenoid exit to the linac exit.

        In canonical momentum ``P = beta gamma x'`` a linac with a linear energy ramp is a drift of
        ``L (acosh g_f - acosh g_i) / (g_f - g_i)`` (the integral of dz / beta gamma); converting back to
        geometric angles at the exit energy gives the adiabatic damping ``bg_i / bg_f``.
        """
        cfg = self.config
        g_i = torch.sqrt(1.0 + self.bg_gun**2)
        g_f = math.sqrt(1.0 + self.bg_quad**2)
        d_canon = cfg.linac_length_m * (math.acosh(g_f) - torch.acosh(g_i)) / (g_f - g_i)
        one, zero = torch.ones_like(d_canon), torch.zeros_like(d_canon)
        m2 = torch.stack(
            [torch.stack([one, d_canon * self.bg_gun], -1), torch.stack([zero, self.bg_gun / self.bg_quad], -1)], -2
        )
        return block_diag2(m2, m2) @ drift4(torch.tensor(cfg.drift_to_linac_m, dtype=torch.float64))

    def _matching_section(self) -> Tensor:
        """The fixed 4x4 uncoupled map from the linac exit to the scan-quad entrance (design Twiss there)."""
        m = self.config.match
        design = torch.tensor([[m.design_sol1_kgm, *(-e for e in self.config.quad_error_kg)]], dtype=torch.float64)
        sig = (self.weights[:, None, None] * self._slices_at_linac_exit(design)[0]).sum(0)
        maps = []
        planes = ((m.beta_x, m.alpha_x, m.phase_x_deg), (m.beta_y, m.alpha_y, m.phase_y_deg))
        for i, (beta2, alpha2, phase) in enumerate(planes):
            blk = sig[2 * i : 2 * i + 2, 2 * i : 2 * i + 2]
            eps = torch.sqrt(torch.linalg.det(blk))
            maps.append(_twiss_map(blk[0, 0] / eps, -blk[0, 1] / eps, beta2, alpha2, math.radians(phase)))
        return block_diag2(maps[0], maps[1])

    # ----- transport ----------------------------------------------------------------------------------
    def _slices_at_linac_exit(self, controls: Tensor) -> Tensor:
        """Slice moments ``(C, S, 4, 4)`` at the linac exit."""
        cfg = self.config
        cq1, sq1 = controls[:, 1:2], controls[:, 2:3]  # (C, 1) each
        # Integrated gradients (T) of error + correctors, then kL = G L / B rho per slice; (C, S).
        scale = 0.1 * cfg.corrector_transfer
        kn = scale * (cq1 + cfg.quad_error_kg[0]) / self._brho
        ks = scale * (sq1 + cfg.quad_error_kg[1]) / self._brho
        # SOL1 (kG m) -> integrated field (T m) -> average field over the hard-edge length.
        m = self._linac @ solenoid(self._k_solenoid(controls[:, 0]), cfg.solenoid_length_m) @ thin_quad4(kn, ks)
        return transport(self._sigma_gun, m)

    def _k_solenoid(self, sol1_kgm: Tensor) -> Tensor:
        """Solenoid strength ``k = B / (2 B rho)`` (1/m) per slice, ``(...,) -> (..., S)``.

        SOL1 (kG m) is the integrated field; over the hard-edge length it gives ``B = 0.1 SOL1 / L`` (T).
        """
        b_field = 0.1 * sol1_kgm / self.config.solenoid_length_m
        return b_field[..., None] / (2.0 * self._brho) * self.response

    def slice_moments(self, controls: Tensor) -> Tensor:
        """Slice second moments ``(C, S, 4, 4)`` at the scan-quad entrance (geometric, at the quad energy)."""
        return transport(self._slices_at_linac_exit(as_controls(controls)), self._match)

    def moments(self, controls: Tensor) -> Tensor:
        """Projected (all-slice) second moments ``(C, 4, 4)`` at the scan-quad entrance."""
        return (self.weights[:, None, None] * self.slice_moments(controls)).sum(-3)

    def true_emittance(self, controls: Tensor) -> Tensor:
        """Normalised projected emittances ``(C, 2)`` (m rad), (x, y), from the moments at the quad entrance."""
        sig = self.moments(controls)
        ex = torch.linalg.det(sig[..., :2, :2]).clamp_min(0).sqrt()
        ey = torch.linalg.det(sig[..., 2:, 2:]).clamp_min(0).sqrt()
        return self.bg_quad * torch.stack([ex, ey], -1)

    def true_objective(self, controls: Tensor) -> Tensor:
        """The paper's objective ``sqrt(eps_nx eps_ny)`` (m rad), shape ``(C,)``."""
        return self.true_emittance(controls).prod(-1).sqrt()

    @property
    def lower_bound(self) -> float:
        """Exact lower bound of :meth:`true_objective`: the weighted mean slice emittance (m rad).

        Linear transport conserves each slice's 4-D emittance; projecting onto x and y cannot shrink it
        (Fischer's inequality, ``eps_x eps_y >= sqrt(det Sigma_4)``) and mixing slices cannot either
        (Minkowski's determinant inequality). It is reached only when the slices are lined up and the
        coupling is cancelled.
        """
        return float((self.weights * self.slice_emittance).sum())

    def scan_maps(self, quad_kg: Tensor) -> tuple[Tensor, Tensor]:
        """2x2 maps ``(n, 2, 2)`` for x and y from the quad entrance to the screen at settings ``(n,)`` kG."""
        cfg = self.config
        d = drift(torch.tensor(cfg.screen_drift_m, dtype=torch.float64))
        mx, my = (scan_matrices(quad_kg, p, cfg.quad_energy_ev, cfg.quad_length_m, d) for p in ("x", "y"))
        return mx, my

    def sizes(self, controls: Tensor, quad_kg: Tensor) -> Tensor:
        """Noise-free rms beam sizes ``(n, 2)`` (m) at the screen for controls ``(n, 3)`` and quads ``(n,)``."""
        controls, quad_kg = as_scan_settings(controls, quad_kg)
        sig = self.moments(controls)
        mx, my = self.scan_maps(quad_kg)
        sx2 = (mx @ sig[:, :2, :2] @ mx.transpose(-1, -2))[:, 0, 0]
        sy2 = (my @ sig[:, 2:, 2:] @ my.transpose(-1, -2))[:, 0, 0]
        return torch.stack([sx2, sy2], -1).clamp_min(0).sqrt()
