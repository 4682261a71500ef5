"""Configuration of the linear-optics injector simulator (pydantic v2, ``extra="forbid"``).

Every number that shapes the simulated beam lives here, in SI units unless the name says otherwise, so
that a machine preset (:mod:`.machines`) is pure data. Control settings use machine units: SOL1 in kG m,
CQ1 / SQ1 and the scan quad in kG (integrated gradient).
"""

from __future__ import annotations

import math

from pydantic import Field, field_validator, model_validator

from multipoint.common.config import FrozenConfig


class Bounds(FrozenConfig):
    """A closed interval ``(lower, upper)`` in the variable's machine unit."""

    lower: float
    upper: float

    @model_validator(mode="after")
    def _ordered(self) -> "Bounds":
        if not (math.isfinite(self.lower) and math.isfinite(self.upper) and self.lower < self.upper):
            raise ValueError(f"bounds ({self.lower!r}, {self.upper!r}): expected finite lower < upper")
        return self


class BunchConfig(FrozenConfig):
    """The bunch at the solenoid entrance, as longitudinal slices.

    Slice ``s`` sits at ``zeta_s`` in [-1, 1] (head to tail) and carries weight ``exp(-zeta^2 / 2 w^2)``
    (normalised), with ``w = weight_width``. Each slice is round and uncoupled, of rms size ``rms_size_m``,
    with relative momentum offset ``delta_s = p1 zeta + p2 zeta^2`` (RF phase and curvature) and normalised
    slice emittance ``e0 (1 + e2 zeta^2)``.

    Response to SOL1: besides the momentum scaling, slice ``s`` feels the solenoid strength times
    ``1 + r1 zeta + r2 zeta^2`` (``solenoid_response``). This is the linear stand-in for space charge: a
    slice's own defocusing depends on its current, so slices of different current respond differently to
    the same solenoid, which is what makes emittance compensation work on a real gun.

    Orientation (space charge gives each slice its own): the centre slice diverges as ``x' = c0 x``; every
    other slice has the correlation that SOL1 at ``compensating_sol1_kgm`` lines up with the centre slice at
    the linac exit (same ``x'/x`` there, coupling cancelled), plus ``residual_per_m * zeta^2`` that no
    solenoid setting removes, so the optimum stays above the slice-emittance bound.
    """

    n_slices: int = Field(7, ge=1, le=41)
    weight_width: float = Field(0.6, gt=0.0)
    rms_size_m: float = Field(gt=0.0, lt=0.05)
    slice_emittance_m: float = Field(gt=0.0, lt=1e-4)
    emittance_curvature: float = Field(0.0, ge=-0.9)
    momentum_offset: tuple[float, float] = (0.0, 0.0)
    solenoid_response: tuple[float, float] = (0.0, 0.0)
    centre_correlation_per_m: float
    compensating_sol1_kgm: float = Field(gt=0.0)
    residual_per_m: float = 0.0

    @field_validator("n_slices")
    @classmethod
    def _odd(cls, v: int) -> int:
        if v % 2 == 0:
            raise ValueError(f"n_slices={v}: expected an odd number (a centre slice at zeta = 0)")
        return v


class DiagnosticConfig(FrozenConfig):
    """The wire scanner or screen at the end of the line: what it can measure and how noisy it is.

    Sizes outside ``[min_sigma_m, max_sigma_m]`` come back as failed measurements. ``relative_noise`` is the
    rms of the multiplicative Gaussian noise on each beam size (0.1 = the paper's 10 %).
    """

    kind: str = Field("wire", pattern="^(wire|screen)$")
    name: str = "WIRE"
    min_sigma_m: float = Field(5e-6, gt=0.0)
    max_sigma_m: float = Field(2e-3, gt=0.0)
    relative_noise: float = Field(0.1, ge=0.0, le=1.0)

    @model_validator(mode="after")
    def _range(self) -> "DiagnosticConfig":
        if not self.min_sigma_m < self.max_sigma_m:
            raise ValueError(f"min_sigma_m={self.min_sigma_m!r} must be below max_sigma_m={self.max_sigma_m!r}")
        return self


class MatchConfig(FrozenConfig):
    """Design Twiss parameters at the scan-quad entrance (beta in m).

    The section from the linac exit to the scan quad (the matching quads) is a fixed uncoupled map, built
    once so that the beam at ``design_sol1_kgm`` with the quad error cancelled arrives with these Twiss
    parameters, with phase advances ``phase_x_deg`` / ``phase_y_deg``; other control settings arrive mismatched, which
    moves the waist along the scan.
    """

    beta_x: float = Field(gt=0.0)
    alpha_x: float
    beta_y: float = Field(gt=0.0)
    alpha_y: float
    phase_x_deg: float = 0.0
    phase_y_deg: float = 0.0
    design_sol1_kgm: float


class InjectorConfig(FrozenConfig):
    """A whole simulated injector: bunch, solenoid with quad error and correctors, linac, scan quad, screen."""

    name: str
    bunch: BunchConfig
    gun_energy_ev: float = Field(gt=0.6e6, description="total energy of the reference slice at SOL1")
    solenoid_length_m: float = Field(gt=0.0)
    quad_error_kg: tuple[float, float] = Field(description="(normal, skew) error in CQ1 / SQ1 units, kG")
    corrector_transfer: float = Field(
        gt=0.0, description="integrated gradient reaching the beam per unit setting, as a fraction of 0.1 T/kG"
    )
    drift_to_linac_m: float = Field(ge=0.0)
    linac_length_m: float = Field(gt=0.0)
    quad_energy_ev: float = Field(gt=1e6)
    match: MatchConfig
    quad_length_m: float = Field(0.108, gt=0.0)
    screen_drift_m: float = Field(gt=0.0)
    diagnostic: DiagnosticConfig = DiagnosticConfig()
    sol1_bounds: Bounds
    corrector_bounds: Bounds
    scan_bounds: Bounds

    @model_validator(mode="after")
    def _energies(self) -> "InjectorConfig":
        if not self.quad_energy_ev > self.gun_energy_ev:
            raise ValueError(
                f"quad_energy_ev={self.quad_energy_ev!r}: expected above gun_energy_ev={self.gun_energy_ev!r}"
            )
        return self
