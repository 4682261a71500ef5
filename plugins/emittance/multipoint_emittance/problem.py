"""The emittance problem: a beamline, the control variables and a source of beam sizes, as a MultipointProblem.

The joint domain is the controls (machine units) plus one measurement variable, the scan quad (kG, its
bounds from the beamline). Observables are the squared sizes ``("sigma_x^2", "sigma_y^2")`` in m^2 (the
default, ``observable="sigma2"``: smooth in the scan quad, no cusp at the waist; with a known relative size
error the model weights each point by it), the sizes ``("sigma_x", "sigma_y")`` in metres
(``observable="sigma"``), or ``log(sigma / 1 m)`` (``observable="log_sigma"``: a relative noise becomes
constant). ``bench/results/NOTES.md`` has the measurements behind the default. ``measure`` asks the source;
``query_objective``
runs the machine-side adaptive scan on the source (what a black-box baseline pays, about 18 beam sizes);
the virtual objective is :class:`~multipoint_emittance.virtual_emittance.VirtualEmittance`.

What the problem offers it declares in its :class:`~multipoint.contract.problem.Capabilities`, from what the source
is: a :class:`~multipoint_emittance.source.SimulatedSource` (a simulator) gives its noise level and seed; a
:class:`~multipoint_emittance.source.GroundTruthSource` (``true_beam_matrices(controls (C, dc)) -> (C, 2, 3)``,
the beam-matrix elements per plane at the quad entrance, such as
:class:`~multipoint_emittance.analytic.AnalyticBeam`) gives the true objective and the optimum (the
argument's, else the source's). A machine adapter is neither.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np
import torch
from pydantic import Field
from torch import Tensor

from multipoint.common.config import StrictConfig
from multipoint.common.seeding import MeasurementContext
from multipoint.contract.domain import JointDomain, Variable, control, measurement
from multipoint.contract.problem import (
    Capabilities,
    KnownOptimum,
    Measurements,
    MultipointProblem,
    ObjectiveDisplay,
    ObjectiveQuery,
)
from multipoint.contract.virtual import MinimiserConfig

from .adaptive_scan import AdaptiveScanConfig, adaptive_scan
from .batched_fit import _bmag
from .beamline import Beamline, load_beamline
from .source import BeamSizeSource, GroundTruthSource, SimulatedSource
from .virtual_emittance import EmittanceMinimiserConfig, Objective, Observable, VirtualEmittance, VirtualScanConfig

DEFAULT_RELATIVE_NOISE = 0.1
"""Relative rms error of one beam-size measurement assumed when neither the caller nor the source gives one."""

OBSERVABLES = {
    "sigma": ("sigma_x", "sigma_y"),
    "sigma2": ("sigma_x^2", "sigma_y^2"),
    "log_sigma": ("log_sigma_x", "log_sigma_y"),
}


class EmittanceOptions(StrictConfig):
    """The options every registered emittance problem takes (``-o KEY=VALUE``): the JSON-ready arguments of
    :class:`EmittanceProblem` (the beamline, the source and the controls are the factory's own)."""

    observable: Observable = Field(
        "sigma2",
        description="what the model learns: the squared sizes 'sigma2' (m^2), the sizes 'sigma' (m) or 'log_sigma'",
    )
    objective: Objective = Field(
        "emittance",
        description="'emittance': the geometric mean of the normalised "
        "emittances; 'emittance_bmag': each times its plane's bmag",
    )
    virtual: VirtualScanConfig = Field(
        default_factory=VirtualScanConfig, description="the virtual scan run on the posterior samples"
    )
    adaptive: AdaptiveScanConfig = Field(
        default_factory=AdaptiveScanConfig, description="the machine-side adaptive scan of a full query (baselines)"
    )
    minimiser: EmittanceMinimiserConfig = Field(
        default_factory=EmittanceMinimiserConfig,
        description="how the virtual emittance is minimised over the controls",
    )
    failure_penalty: float | None = Field(
        None, description="objective of a failed virtual fit (None: left out of the argmin)"
    )
    max_relative_error: float | None = Field(
        0.7,
        gt=0,
        description="machine-side fits with a larger relative emittance error fail (the paper: 0.7); None: no limit",
    )
    noise_std: tuple[float, float] | None = Field(
        None, description="known measurement noise per observable, in its units (None: from relative_noise)"
    )
    relative_noise: float | None = Field(
        None,
        gt=0,
        description="relative error of one beam-size measurement "
        "the model assumes (0.1: 10%); None: the source's, else 0.1",
    )
    thin: bool = Field(False, description="thin-lens scan quad instead of the thick-lens matrices")

    def problem_arguments(self, exclude: Sequence[str] = ()) -> dict:
        """The keyword arguments of :class:`EmittanceProblem`, nested settings as their config objects."""
        return {name: getattr(self, name) for name in EmittanceOptions.model_fields if name not in exclude}


class EmittanceProblem(MultipointProblem):
    """Minimise the emittance (or emittance x bmag) over the controls of a beamline.

    Args:
        beamline: a :class:`~multipoint_emittance.beamline.Beamline` or the name/path of one.
        source: the beam sizes (simulator or machine); its ``control_names`` must equal the controls'.
        controls: names of beamline controls, or :class:`multipoint.Variable` objects (for controls the
            beamline does not list, e.g. an analytic source); default: the source's control names.
        observable, objective: see :class:`VirtualEmittance`.
        virtual, adaptive, minimiser: settings of the virtual scan, the machine-side scan, the minimiser
            (config objects or dicts of their fields).
        failure_penalty: objective value of a failed virtual fit (``None``: excluded from the argmin).
        max_relative_error: machine-side fits with a larger relative error of the emittance are NaN (the
            paper ignored emittances above 70% uncertainty).
        noise_std: ``(2,)`` measurement noise per observable, if known; optimum: the known optimum.
        relative_noise: the relative error of one beam-size measurement (0.1: 10%); default: the source's
            ``relative_noise`` if it is a :class:`SimulatedSource` with noise, else :data:`DEFAULT_RELATIVE_NOISE` (a
            machine: the
            model's noise prior, as the paper's noise level estimated offline). It sets the problem's noise per
            observable: ``relative_noise_std`` = r for sigma, 2 r for sigma^2 (first order), and ``noise_std``
            = r for log(sigma), whose noise is then constant. A model with ``noise="learned"`` ignores it.
    """

    def __init__(
        self,
        beamline: Beamline | str,
        source: BeamSizeSource,
        controls: Sequence[str | Variable] | None = None,
        observable: Observable = "sigma2",
        objective: Objective = "emittance",
        virtual: VirtualScanConfig | None = None,
        adaptive: AdaptiveScanConfig | None = None,
        minimiser: MinimiserConfig | None = None,
        failure_penalty: float | None = None,
        max_relative_error: float | None = 0.7,
        noise_std: Tensor | None = None,
        optimum: KnownOptimum | None = None,
        relative_noise: float | None = None,
        thin: bool = False,
    ):
        self.beamline = load_beamline(beamline) if not isinstance(beamline, Beamline) else beamline
        if observable not in OBSERVABLES:
            raise ValueError(f"observable={observable!r}: expected one of {sorted(OBSERVABLES)}")
        self.source = source
        self.optics = self.beamline.optics(thin=thin)
        variables = [self._variable(c) for c in (controls if controls is not None else source.control_names)]
        names = tuple(v.name for v in variables)
        if tuple(source.control_names) != names:
            raise ValueError(
                f"source.control_names={tuple(source.control_names)!r}: expected {names!r}, the problem's "
                "controls in the same order"
            )
        quad = self.beamline.scan_quad
        self.domain = JointDomain([*variables, measurement(quad.name, *quad.bounds_kg, "kG")])
        self.name = f"emittance-{self.beamline.name}"
        self.observable = observable
        self.observable_names = OBSERVABLES[observable]
        virtual = VirtualScanConfig.model_validate(virtual or {})  # nested settings also as dicts
        self.virtual_objective = VirtualEmittance(
            self.domain, self.optics, observable, objective, virtual, minimiser, failure_penalty
        )
        self.adaptive = AdaptiveScanConfig.model_validate(adaptive or {}).model_copy(
            update={"max_relative_error": max_relative_error} if max_relative_error is not None else {}
        )
        self.simulated = isinstance(source, SimulatedSource)  # draws its noise from the run's context
        noise = None if noise_std is None else torch.as_tensor(noise_std, dtype=torch.float64)
        relative_std = None
        if relative_noise is None:  # a noiseless simulator (0) leaves the model its default noise prior
            relative_noise = (source.relative_noise if self.simulated else None) or DEFAULT_RELATIVE_NOISE
        if not (math.isfinite(relative_noise) and relative_noise > 0):
            raise ValueError(f"relative_noise={relative_noise!r}: expected a positive relative error (0.1: 10%)")
        if observable == "log_sigma":
            if noise is None:
                noise = torch.full((2,), float(relative_noise), dtype=torch.float64)
        else:
            factor = 1.0 if observable == "sigma" else 2.0
            relative_std = torch.full((2,), factor * relative_noise, dtype=torch.float64)
        truth = isinstance(source, GroundTruthSource)
        if optimum is None and truth and objective == "emittance":  # a source's optimum is the emittance's
            optimum = source.optimum
        if optimum is not None and not isinstance(optimum, KnownOptimum):  # e.g. a simulator's InjectorOptimum
            optimum = KnownOptimum(torch.as_tensor(optimum.controls, dtype=torch.float64), float(optimum.value))
        self.capabilities = Capabilities(
            optimum=optimum,
            true_objective=truth,
            noise_std=noise,
            relative_noise_std=relative_std,
            # sigma^2 at the screen is linear in the beam matrix at the scan quad: a model can use that exactly
            measurement_features=self.beam_matrix_features if observable == "sigma2" else None,
            # thin kicks upstream: sigma^2 is quadratic in their strengths (sigma and log(sigma) are not)
            quadratic_controls=tuple(
                c for c in getattr(source, "thin_quad_controls", ()) if c in names and observable == "sigma2"
            ),
            noise_seed=source.seed if self.simulated else None,
        )
        # normalised emittances (m rad) read in µm (mm mrad), as at the console
        self.objective_display = ObjectiveDisplay(
            "emittance" if objective == "emittance" else "emittance x bmag", "µm", 1e6
        )

    def _variable(self, c: str | Variable) -> Variable:
        if isinstance(c, Variable):
            return c
        for cv in self.beamline.controls:
            if cv.name == c:
                return control(cv.name, cv.lower, cv.upper, cv.unit)
        known = [cv.name for cv in self.beamline.controls]
        raise ValueError(
            f"controls: {c!r} is not a control of beamline {self.beamline.name!r}; expected one of {known}"
        )

    def beam_matrix_features(self, settings: Tensor) -> Tensor:
        """Features ``(..., 2, 3)`` of sigma_x^2, sigma_y^2 at scan-quad settings ``settings (..., 1)`` (kG).

        With ``R`` the quad-entrance-to-screen matrix of a plane, ``sigma^2 = R11^2 s11 + 2 R11 R12 s12 +
        R12^2 s22`` for the beam matrix ``(s11, s12, s22)`` at the quad entrance, which depends on the
        controls only: the features are ``(R11^2, 2 R11 R12, R12^2)``. Used by ``measurement_kernel="features"``
        with ``observable="sigma2"``.
        """
        q = torch.as_tensor(settings, dtype=torch.float64)[..., 0]
        out = []
        for plane in ("x", "y"):
            R = self.optics.matrices(q, plane)
            r11, r12 = R[..., 0, 0], R[..., 0, 1]
            out.append(torch.stack([r11 * r11, 2 * r11 * r12, r12 * r12], -1))
        return torch.stack(out, -2)

    # -- measuring -----------------------------------------------------------------------------------------
    def _to_observable(self, sigma: Tensor) -> Tensor:
        if self.observable == "log_sigma":
            return torch.log(sigma)  # NaN (failed) stays NaN
        return sigma if self.observable == "sigma" else sigma**2

    def bind_run_dir(self, run_dir) -> None:
        """A machine source logs every get and put into the run directory (``machine-events.jsonl``)."""
        log_to = getattr(self.source, "log_events_to", None)
        if log_to is not None:
            from pathlib import Path

            log_to(Path(run_dir) / "machine-events.jsonl")

    def close(self) -> None:
        """Close the source if it can be closed (a machine adapter restores its starting setpoints)."""
        close = getattr(self.source, "close", None)
        if close is not None:
            close()

    def measure(self, points: Tensor, context: MeasurementContext | None = None) -> Measurements:
        """Beam sizes at joint points ``(n, d)``: values ``(n, 2)`` in m (or m^2), NaN with a reason on failure.

        A simulated source draws its noise from ``context`` (default: the problem's own stream); a machine
        measures the beam."""
        X = self.domain.check_points(torch.as_tensor(points, dtype=torch.float64))
        controls, q = self.domain.split(X)
        if self.simulated:
            context = self.own_context if context is None else context
            res = self.source.beam_sizes(controls, q[:, 0], generator=context.generator)
        else:
            res = self.source.beam_sizes(controls, q[:, 0])
        sigma = torch.as_tensor(res.sigma, dtype=torch.float64).reshape(X.shape[0], 2)
        reasons = list(res.reasons) if res.reasons else [None] * X.shape[0]
        bad = ~torch.isfinite(sigma).all(-1)
        reasons = [r if r is not None or not b else "non-finite beam size" for r, b in zip(reasons, bad.tolist())]
        return Measurements(self._to_observable(sigma), reasons)

    def adaptive_scan_at(self, controls: Tensor):
        """The machine-side adaptive scan at controls ``(dc,)``: an :class:`AdaptiveScan` (points and fit)."""
        c = torch.as_tensor(controls, dtype=torch.float64).reshape(self.domain.dc)

        def measure(q: np.ndarray):
            return self.source.beam_sizes(c.expand(len(q), -1), torch.as_tensor(q, dtype=torch.float64))

        return adaptive_scan(measure, self.optics, self.adaptive)

    def query_objective(self, controls: Tensor) -> ObjectiveQuery:
        """One full emittance measurement at controls ``(dc,)`` by the adaptive scan on the source."""
        c = torch.as_tensor(controls, dtype=torch.float64).reshape(self.domain.dc)
        scan = self.adaptive_scan_at(c)
        fit = scan.fit
        interval = None
        if self.virtual_objective.objective == "emittance":
            value = fit.geometric_mean
            # the fit's 1-sigma error of the geometric mean: at 10% noise, at the controls Multipoint-BAX
            # recommended, +-2 sigma covered the true emittance in 96.8% of the scans on emittance-lcls-sim and
            # 90.5% on emittance-lcls-nn (bench/results/verification_coverage.md)
            if fit.ok and math.isfinite(fit.geometric_mean_err):
                interval = (value - 2 * fit.geometric_mean_err, value + 2 * fit.geometric_mean_err)
        else:  # no error of bmag's product is propagated: no interval
            value = float(np.sqrt(fit.x.norm_emittance * fit.x.bmag * fit.y.norm_emittance * fit.y.bmag))
        n = scan.n_measurements
        q = torch.as_tensor(scan.q, dtype=torch.float64).reshape(n, 1)
        points = self.domain.join(c.expand(n, -1), q)
        values = self._to_observable(torch.as_tensor(scan.sigma, dtype=torch.float64))
        return ObjectiveQuery(value, n, points, values, fit.reason, interval)

    # -- ground truth --------------------------------------------------------------------------------------
    def true_objective(self, controls: Tensor) -> Tensor:
        """Exact objective ``(C,)`` from the source's ``true_beam_matrices`` (no scan, no fit)."""
        if not self.capabilities.true_objective:
            raise NotImplementedError(f"problem {self.name!r}: the source has no true_beam_matrices()")
        C = torch.as_tensor(controls, dtype=torch.float64).reshape(-1, self.domain.dc)
        s = self.source.true_beam_matrices(C)  # (C, 2, 3)
        eps = torch.sqrt(s[..., 0] * s[..., 2] - s[..., 1] ** 2) * self.optics.beta_gamma
        if self.virtual_objective.objective == "emittance_bmag":
            eps = eps * _bmag(s, self.optics)
        return torch.sqrt(eps[..., 0] * eps[..., 1])

    def describe(self) -> dict:
        out = super().describe()
        out.update(beamline=self.beamline.name, objective=self.virtual_objective.objective, observable=self.observable)
        return out


def make_emittance_problem(beamline: Beamline | str, source: BeamSizeSource, **kwargs) -> EmittanceProblem:
    """Factory: an :class:`EmittanceProblem` (see its arguments)."""
    return EmittanceProblem(beamline, source, **kwargs)
