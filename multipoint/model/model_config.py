"""The settings of the observable GPs: kernel, measurement structure, noise model, fit (:class:`ModelConfig`)."""

from __future__ import annotations

import math
from typing import Literal, Sequence

from pydantic import Field, field_validator

from multipoint.common.config import StrictConfig
from multipoint.model.structures import structure_class


class ModelConfig(StrictConfig):
    """How the observable GPs are built and fitted.

    kernel: ``"rbf"`` (the paper), ``"matern52"`` or ``"matern32"``, ARD over every joint variable.
    noise: ``"learned"`` (by marginal likelihood, floor ``min_noise_std``), ``"fixed"`` (the paper: a
    noise level estimated offline, ``noise_std`` per observable in physical units, else the problem's),
    ``"relative"`` (a known std proportional to the value) or ``"auto"`` (relative if known, else learned).
    """

    kernel: Literal["rbf", "matern52", "matern32"] = "rbf"
    measurement_kernel: str = Field(
        "auto",
        description="'auto' or a registered measurement structure (multipoint.model.structures). 'auto': "
        "'quadratic_controls' over the controls the problem declares its observables quadratic in "
        "(Capabilities.quadratic_controls) or those of quadratic_controls below, else 'stationary'. "
        "'stationary': the kernel above over every variable; 'polynomial': the kernel "
        "over the controls times (z z' + offset)^p over the one measurement variable z (unit cube), i.e. every "
        "function is a polynomial of degree p = measurement_degree in z whose coefficients vary smoothly with the "
        "controls (sigma^2 of a quad scan: 2 for a thin quad, 4 for a thick one); 'quadratic': the same with p = 2; "
        "'features': every function is sum_i phi_i(z) g_i(controls) with phi the problem's known measurement "
        "features (MultipointProblem.measurement_features) and each g_i its own GP over the controls; "
        "'quadratic_controls': the kernel over the other variables times (a a' + offset)^2 over the controls "
        "quadratic_controls (a: centred on the box), every function quadratic in those",
    )
    measurement_degree: int = Field(4, ge=1, le=8, description="p of measurement_kernel='polynomial'")
    quadratic_controls: list[str] | None = Field(
        None,
        description="names of the controls every function is a quadratic polynomial in, for "
        "measurement_kernel='quadratic_controls' or 'auto' (sigma^2 at a screen is quadratic in a thin quad's "
        "strength); None: the problem's Capabilities.quadratic_controls",
    )
    quadratic_residual: bool = Field(
        False,
        description="with measurement_kernel='quadratic_controls': add a stationary residual in those controls, "
        "k(x_r, x_r') ((a a' + offset)^2 + c k_q(a, a')) with c and k_q's lengthscales fitted, so that a "
        "function the data show is not quadratic in them is not forced to be",
    )
    noise: Literal["auto", "learned", "fixed", "relative"] = Field(
        "auto",
        description="'relative': a known noise std proportional to the value, relative_noise[j] * |y| "
        "per observable (a beam size measured to 10%); the GP's noise then differs per point. 'auto': "
        "'relative' when a relative noise is known (config or problem), else 'learned'",
    )
    noise_std: list[float] | None = None
    relative_noise: list[float] | None = Field(
        None,
        description="noise std per observable as a fraction of the value (noise='relative'); default: "
        "the problem's relative_noise_std",
    )
    min_noise_std: float = Field(1e-3, gt=0, description="floor of a learned noise std, in standardised units")
    max_lengthscale: float | None = Field(
        None,
        gt=0,
        description="upper bound of every lengthscale (unit cube). A lengthscale well beyond 1 says "
        "a variable hardly matters over its range; a small effect confined to part of the domain (a corrector "
        "seen only at the beam waist) is then fitted that way and the model cannot represent the optimum it "
        "makes. A bound of about 1 keeps every variable in play. None: unbounded (the prior alone)",
    )
    fit_maxiter: int = Field(200, ge=1)
    fit_ftol: float = Field(
        1e-5,
        gt=0,
        lt=1,
        description="L-BFGS-B stops once an iteration improves the per-point MAP loss by less "
        "than this (relative to max(|loss|, 1)): 1e-5 is 1.5e-3 nats over 150 points, far inside the "
        "hyperparameters' posterior. scipy's default 2.2e-9 reaches the same MAP values with about 1.8x the "
        "evaluations (an emittance run's fits: 44% less CPU)",
    )
    warm_start: bool = Field(True, description="start each fit from the previous fit's hyperparameters")
    restart_every: int = Field(
        10,
        ge=0,
        description="with warm starts, also fit from the prior mode when the "
        "number of observations is a multiple of this, keeping the better fit (0: never)",
    )
    restart_until: int = Field(
        100,
        ge=0,
        description="no such restarts beyond this many observations: poor "
        "modes come from sparse early data, and a cold fit of a large data set is slow",
    )

    @field_validator("noise_std", "relative_noise")
    @classmethod
    def _positive(cls, v: list[float] | None, info) -> list[float] | None:
        if v is not None:
            for i, s in enumerate(v):
                if not (math.isfinite(s) and s > 0):
                    unit = "in physical units" if info.field_name == "noise_std" else "as a fraction of the value"
                    raise ValueError(f"{info.field_name}[{i}]={s!r}: expected a positive finite std {unit}")
        return v

    @field_validator("measurement_kernel")
    @classmethod
    def _registered(cls, v: str) -> str:
        if v != "auto":
            structure_class(v)  # a ValueError naming the registered structures
        return v

    def for_problem(self, quadratic_controls: Sequence[str] = ()) -> "ModelConfig":
        """This config with ``measurement_kernel="auto"`` resolved for a problem that declares its observables
        quadratic in the controls ``quadratic_controls`` (``Capabilities.quadratic_controls``; empty: none).

        ``"auto"`` becomes ``"quadratic_controls"`` over this config's ``quadratic_controls`` if set, else over
        the problem's, and ``"stationary"`` when neither names any; the problem's names also fill
        ``quadratic_controls`` for an explicit ``"quadratic_controls"``. Any other config is returned as is.
        """
        names = list(self.quadratic_controls or quadratic_controls)
        if self.measurement_kernel == "auto":
            kernel = "quadratic_controls" if names else "stationary"
            return self.model_copy(update={"measurement_kernel": kernel, "quadratic_controls": names or None})
        if self.measurement_kernel == "quadratic_controls" and not self.quadratic_controls and names:
            return self.model_copy(update={"quadratic_controls": names})
        return self
