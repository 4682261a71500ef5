"""The virtual emittance: the adaptive quad scan and fit run on a batch of beam-size functions at once.

For every (sample s, candidate control c) the scan is, as in the paper's simulation (all counts
configurable):

1. ``n_initial`` settings evenly over the scan quad's bounds, both planes;
2. per plane, a parabola in sigma^2 fitted to them; the window is re-centred on its vertex, between the
   settings where it reaches ``level`` x its minimum (at most ``max_half_width_kg`` each side, at least
   ``min_width_kg`` wide, shifted into the bounds); a concave or flat rough scan gets the widest window
   around the smallest size;
3. ``n_final`` settings evenly over each plane's window (both observables are evaluated there);
4. each plane fitted (:func:`~multipoint_emittance.batched_fit.fit_batched`) on its own final points
   (``fit_on="window"``) or on all points (``fit_on="all"``).

``mode="dense"`` replaces all of this by one fixed scan of ``n_dense`` settings. Everything is batched in
torch over ``(S, C)`` and differentiable in the controls (the window moves smoothly with them).

The objective is sqrt(eps_nx eps_ny) (normalised, m rad), or with ``objective="emittance_bmag"``
sqrt(eps_nx bmag_x eps_ny bmag_y), the geometric mean of the effective emittances (the paper's future work).
A setting whose fit fails on a sample (non-physical, waist outside the bounds, ...) gets NaN, which the
core minimiser treats as +inf (excluded from the argmin); with ``failure_penalty`` set it gets that finite
value instead.
"""

from __future__ import annotations

from typing import Literal

import torch
from pydantic import Field
from torch import Tensor

from multipoint.contract.domain import JointDomain
from multipoint.contract.virtual import FunctionBatch, MinimiserConfig, ScanEvaluator, ScanObjective, ScanResult

from .adaptive_scan import WindowConfig
from .batched_fit import FIT_FAILURES, BatchedFit, fit_batched
from .optics import ScanOptics

Observable = Literal["sigma", "sigma2", "log_sigma"]
Objective = Literal["emittance", "emittance_bmag"]


class EmittanceMinimiserConfig(MinimiserConfig):
    """The emittance objective's minimiser: the core's :class:`~multipoint.contract.virtual.MinimiserConfig`
    with a quadratic refinement that moves at most 0.05 of the control box per round (the core's 0.25 let
    the posterior samples' minimisers jump to spurious minima at the box's edge, and the execution paths with
    them: on emittance-lcls-nn at 10% noise seeds that ended 5-9% above the optimum with SQ1 at the box's edge
    end at 1.003-1.038 with this; bench/results/NOTES.md, 2026-12-24). Same cost per step."""

    max_step: float = Field(
        0.05,
        gt=0,
        le=1.0,
        description="the quadratic refinement's largest step and stencil radius (unit cube): here 0.05, "
        "the core's 0.25 sent samples' minimisers to the box's edge",
    )


class VirtualScanConfig(WindowConfig):
    """Settings of the virtual scan (see the module docstring; window settings: :class:`WindowConfig`)."""

    mode: Literal["adaptive", "dense"] = "adaptive"
    n_initial: int = Field(default=10, ge=3)
    n_final: int = Field(default=10, ge=3)
    n_dense: int = Field(default=30, ge=3)
    fit_on: Literal["window", "all"] = "window"
    weighting: Literal["relative", "uniform"] = "relative"
    path: Literal["fit", "all"] = Field(
        default="fit",
        description="execution path given to the EIG: 'fit' the window points the fit uses "
        "(a cropped path: measurements go where the emittance is decided), 'all' the rough scan too",
    )
    interpolation_grid: int | None = Field(
        default=64,
        ge=4,
        description="dense quad grid the samples are evaluated on, then interpolated at the "
        "scan's settings (fast; 64 moves the samples' minimisers by ~1e-7 of the control range from 256); None "
        "evaluates every setting exactly",
    )
    max_relative_error: float | None = Field(
        default=None,
        gt=0,
        description="a sample's scan fails where its fitted emittance's relative error, estimated from the "
        "fit's residuals, exceeds this (a sample is noise-free, so the error is the sample's departure from the "
        "fit's model in the window: where the procedure could not tell the emittance even without noise); "
        "None: no such check",
    )


class VirtualEmittance(ScanObjective):
    """Virtual emittance objective of an emittance problem.

    Args:
        domain: joint domain; its single measurement variable is the scan quad (kG).
        optics: the scan beamline; the scan always covers ``optics.quad_bounds_kg`` (never a shrunk domain).
        observable: whether the functions return sigma (m), sigma^2 (m^2) or log(sigma / m), columns (x, y).
        objective: ``"emittance"`` or ``"emittance_bmag"``.
        scan: :class:`VirtualScanConfig`; minimiser: settings of the core's batched minimiser (None or a dict:
            :class:`EmittanceMinimiserConfig`'s defaults under it).
        failure_penalty: value for failed fits (``None``: NaN, i.e. excluded from the argmin).
    """

    def __init__(
        self,
        domain: JointDomain,
        optics: ScanOptics,
        observable: Observable = "sigma",
        objective: Objective = "emittance",
        scan: VirtualScanConfig | None = None,
        minimiser: MinimiserConfig | dict | None = None,
        failure_penalty: float | None = None,
    ):
        if domain.dm != 1:
            raise ValueError(f"domain: {domain.dm} measurement variables, expected 1 (the scan quad)")
        if observable not in ("sigma", "sigma2", "log_sigma"):
            raise ValueError(f"observable={observable!r}: expected 'sigma', 'sigma2' or 'log_sigma'")
        if objective not in ("emittance", "emittance_bmag"):
            raise ValueError(f"objective={objective!r}: expected 'emittance' or 'emittance_bmag'")
        self.optics, self.observable, self.objective = optics, observable, objective
        self.config = scan or VirtualScanConfig()
        self.failure_penalty = failure_penalty
        lo, hi = optics.quad_bounds_kg
        grid = torch.linspace(lo, hi, self.config.n_dense, dtype=torch.float64).unsqueeze(-1)
        # a base MinimiserConfig given explicitly is kept as it is; None or a dict gets the emittance defaults
        own = (
            minimiser
            if isinstance(minimiser, MinimiserConfig)
            else EmittanceMinimiserConfig.model_validate(minimiser or {})
        )
        super().__init__(domain, reduce=self._unused_reduce, grid=grid, minimiser=own)

    @staticmethod
    def _unused_reduce(settings: Tensor, observations: Tensor) -> Tensor:  # pragma: no cover
        raise RuntimeError("VirtualEmittance overrides scan(); reduce is not used")

    # -- the scan ----------------------------------------------------------------------------------------
    def _query(self, f: FunctionBatch, controls: Tensor, q: Tensor) -> tuple[Tensor, Tensor]:
        """Evaluate ``f`` exactly at controls ``(S or 1, C, dc)`` and settings ``q (S or 1, C, M)``.

        Returns points ``(S, C, M, d)`` and observations ``(S, C, M, m)``; a leading 1 (shared by every
        member) is passed to ``f`` as such, which broadcasts it over its members.
        """
        return ScanEvaluator(f, self.domain, controls, n_grid=None)(q)

    def _sig2(self, obs: Tensor) -> Tensor:
        if self.observable == "log_sigma":
            return torch.exp(2 * obs)
        return obs**2 if self.observable == "sigma" else obs

    def _windows(self, q: Tensor, sig2: Tensor) -> tuple[Tensor, Tensor]:
        """Per-plane windows ``lo, hi (S, C, 2)`` (kG) from rough settings ``q (M,)`` and ``sig2 (S, C, M, 2)``."""
        cfg = self.config
        lo_b, hi_b = self.optics.quad_bounds_kg
        mid, span = 0.5 * (lo_b + hi_b), 0.5 * (hi_b - lo_b)
        u = (q - mid) / span
        V = torch.stack([u * u, u, torch.ones_like(u)], -1)  # (M, 3)
        y = sig2.transpose(-1, -2)  # (S, C, 2, M)
        finite = torch.isfinite(y)
        if bool(finite.all()):
            coef = torch.einsum("km,scmp->scpk", torch.linalg.pinv(V), sig2)  # (S, C, 2, 3) = a, b, c
            enough = torch.ones(y.shape[:-1], dtype=torch.bool, device=y.device)
        else:  # settings the experiment could not measure are left out, as adaptive_scan.fine_window does
            w = finite.to(y.dtype)
            y = torch.where(finite, y, torch.zeros_like(y))
            G = torch.einsum("scpm,mk,ml->scpkl", w, V, V)
            enough = w.sum(-1) >= 3
            eye = torch.eye(3, dtype=y.dtype, device=y.device)
            G = torch.where(enough[..., None, None], G, eye)
            coef = torch.linalg.solve(G, torch.einsum("scpm,mk->scpk", w * y, V))
            y = torch.where(finite, y, torch.full_like(y, float("inf")))  # for the smallest measured size
        a, b, c = coef.unbind(-1)
        ymin, imin = y.min(-1)
        ymin = torch.where(torch.isfinite(ymin), ymin, torch.ones_like(ymin))
        convex = enough & (a > 1e-12 * torch.where(torch.isfinite(y), y.abs(), torch.zeros_like(y)).amax(-1))
        a_safe = torch.where(convex, a, torch.ones_like(a))
        vertex = -b / (2 * a_safe)
        m = c - b * b / (4 * a_safe)
        base = torch.where(m > 0, m, ymin)
        hw = torch.sqrt(torch.clamp((cfg.level * base - m) / a_safe, min=1e-12))
        centre = torch.where(convex, mid + span * vertex, q[imin])
        half = torch.where(
            convex, torch.clamp(span * hw, max=cfg.max_half_width_kg), torch.full_like(hw, cfg.max_half_width_kg)
        )
        width = torch.clamp(2 * half, min=cfg.min_width_kg, max=hi_b - lo_b)
        lo = torch.minimum(torch.clamp(centre - width / 2, min=lo_b), hi_b - width)
        return lo, lo + width

    def scan(self, f: FunctionBatch, controls: Tensor) -> ScanResult:
        """Run the virtual scan at controls ``(S, C, dc)`` or shared ``(1, C, dc)``.

        Returns ``values (S, C)``, ``points (S, C, M, d)``, ``observations (S, C, M, m)``.
        """
        return self.scan_with_fit(f, controls)[2]

    def scan_with_fit(
        self, f: FunctionBatch, controls: Tensor, with_errors: bool = False
    ) -> tuple[Tensor, BatchedFit, ScanResult]:
        """As :meth:`scan`, also returning the :class:`BatchedFit` (errors assume 1/std weights if asked)."""
        cfg = self.config
        S, (S1, C, _) = f.n_samples, controls.shape
        if S1 not in (1, S):
            raise ValueError(f"controls: shape {tuple(controls.shape)}, expected (1 or {S}, C, {self.domain.dc})")
        lo_b, hi_b = self.optics.quad_bounds_kg
        # one dense-grid evaluation of the samples serves every request of this scan (see ScanEvaluator)
        query = ScanEvaluator(f, self.domain, controls, n_grid=cfg.interpolation_grid)
        if cfg.mode == "dense":
            q = self.grid[:, 0].to(controls).expand(1, C, -1)
            obs = query.values(q)
            pts = lambda: query.points(q)  # noqa: E731 - built only if the path is read
            q_fit, sig2_fit = q.expand(S, C, -1), self._sig2(obs)
        else:
            q0 = torch.linspace(lo_b, hi_b, cfg.n_initial, dtype=torch.float64, device=controls.device)
            obs0 = query.values(q0.expand(1, C, -1))
            lo, hi = self._windows(q0, self._sig2(obs0))
            t = torch.linspace(0.0, 1.0, cfg.n_final, dtype=torch.float64, device=controls.device)
            qw = lo.unsqueeze(-1) + (hi - lo).unsqueeze(-1) * t  # (S, C, 2, n_final)
            q1 = qw.reshape(S, C, 2 * cfg.n_final)
            obs1 = query.values(q1)
            obs = torch.cat([obs0, obs1], 2)

            def pts() -> Tensor:  # built only if the execution path is read
                return torch.cat([query.points(q0.expand(1, C, -1)), query.points(q1)], 2)

            if cfg.path == "fit" and cfg.fit_on == "window":
                # the cropped execution path: the window points the fit uses; the rough scan only placed them
                obs = obs1

                def pts() -> Tensor:  # noqa: F811 - the cropped path replaces the full one
                    return query.points(q1)

            if cfg.fit_on == "all":
                q_fit = torch.cat([q0.expand(S, C, -1), qw.reshape(S, C, -1)], -1)
                sig2_fit = self._sig2(torch.cat([obs0, obs1], 2))
            else:
                s2 = self._sig2(obs1).reshape(S, C, 2, cfg.n_final, 2)  # window plane, point, observable
                q_fit = qw.transpose(-1, -2)  # (S, C, n_final, 2)
                sig2_fit = torch.stack([s2[:, :, 0, :, 0], s2[:, :, 1, :, 1]], -1)
        inv_std = None
        if cfg.weighting == "relative":
            # constant relative noise in sigma: std(sigma^2) is proportional to sigma^2
            mag = sig2_fit.detach().abs()
            inv_std = 1.0 / (mag + 1e-3 * mag.mean(-2, keepdim=True) + 1e-300)
        fit = fit_batched(
            q_fit,
            sig2_fit,
            self.optics,
            inv_std=inv_std,
            require_waist=cfg.require_waist,
            with_bmag=self.objective == "emittance_bmag",
            with_errors=with_errors,
            max_relative_error=cfg.max_relative_error,
        )
        values = self.values_from_fit(fit)
        return values, fit, ScanResult(values, pts, obs, self._failures(values, fit))

    failure_reasons = ("",) + tuple(f"{p}: {r}" for p in "xy" for r in FIT_FAILURES[1:]) + ("bmag not computed",)

    def _failures(self, values: Tensor, fit: BatchedFit) -> Tensor:
        """Why each scan ``(S, C)`` gave no value: an index into :attr:`failure_reasons` (x's reason first)."""
        n = len(FIT_FAILURES) - 1
        cx, cy = fit.failure.unbind(-1)
        code = torch.where(cx > 0, cx, torch.where(cy > 0, n + cy, 2 * n + 1))
        return torch.where(torch.isfinite(values), torch.zeros_like(code), code)

    def values_from_fit(self, fit: BatchedFit) -> Tensor:
        """The objective ``(S, C)`` from a fit, with the failure policy applied."""
        if self.objective == "emittance":
            values = fit.geometric_mean
        else:
            # safe substitutes before the product keep gradients finite where a plane failed
            ok = fit.ok & torch.isfinite(fit.bmag)
            one = torch.ones_like(fit.bmag)
            eff = torch.where(ok, fit.norm_emittance, one) * torch.where(ok, fit.bmag, one)
            both = ok.all(-1)
            values = torch.where(
                both, torch.sqrt(eff[..., 0] * eff[..., 1]), torch.full_like(eff[..., 0], float("nan"))
            )
        if self.failure_penalty is not None:
            values = torch.where(torch.isfinite(values), values, torch.full_like(values, self.failure_penalty))
        return values
