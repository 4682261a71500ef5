"""What a run produces, step by step: the types the optimiser, the run loop and its sinks share.

The optimiser (:mod:`multipoint.optimiser.bax`) makes :class:`StepInfo` (how it chose a point) and :class:`Estimate`
(where it believes the optimum is); the run loop (:mod:`multipoint.optimiser.loop`) wraps each measurement in a
:class:`StepReport` and ends with a :class:`RunResult` or a :class:`RunStop`; the sinks (record, progress,
monitor) read them. Living here, none of those modules needs another's types.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Sequence

from torch import Tensor

if TYPE_CHECKING:  # pragma: no cover
    from multipoint.contract.virtual import Execution


@dataclass
class Estimate:
    """The current estimate of the optimum.

    Attributes:
        controls: ``(dc,)`` the recommended controls: the mean of ``argmin`` and the minimisers of earlier
            estimates, weighted by recency (``BAXConfig.estimate_halflife``; ``n_effective`` of them, effectively).
        objective_mean, objective_std: the virtual objective at ``controls`` over the posterior samples
            (failed samples left out; ``n_valid`` of ``n_samples`` succeeded).
        objective_at_mean: the virtual objective at ``controls`` on the posterior mean function.
        samples: ``(S,)`` the objective at ``controls`` on each posterior sample (NaN where it failed).
        argmin: ``(dc,)`` this estimate's own minimiser of the expected objective (``controls`` if not given).
        fallback: ``None`` when ``controls`` is the recency-weighted average; where the objective is defined on no
            sample at that average, what is recommended instead: ``"minimiser"`` (``argmin``), ``"most defined
            candidate"`` (the minimiser's candidate defined on the most samples) or ``"none defined"`` (no
            candidate is defined on any sample: ``argmin``, with NaN statistics).
        interval: ``(lo, hi)`` the reported interval of the objective at ``controls``: the mean +- 2 std of the
            equal-weight mixture of the model (``objective_mean``, ``objective_std``), its rougher alternatives
            (``BAXConfig.interval_roughness``) and the runner-up mode of its fit while the data allow it
            (``BAXConfig.interval_runner_up_gap``); ``None`` where it was not computed (the model's own mean +- 2
            std stands for it).
        interval_members: per alternative, ``{"kind", "factor", "gap", "pooled", "mean", "std", "n_valid"}``:
            ``kind`` ``"rougher"`` (``factor``: its control-lengthscale factor), ``"runner-up"`` (``gap``: the
            nats by which the data prefer the model to it) or ``"runner-up rougher"`` (the runner-up's copy by
            ``factor``), whether it is in the interval's mixture, and the objective's statistics over its
            samples (``None`` for a runner-up beyond the gap: not drawn).
    """

    controls: Tensor
    objective_mean: float
    objective_std: float
    objective_at_mean: float
    samples: Tensor
    n_valid: int
    argmin: Tensor | None = None
    n_effective: float = 1.0
    fallback: str | None = None
    interval: tuple[float, float] | None = None
    interval_members: list[dict] | None = None

    def __post_init__(self) -> None:
        if self.argmin is None:  # an estimate that averages nothing recommends its own minimiser
            self.argmin = self.controls

    @property
    def bounds(self) -> tuple[float, float]:
        """The reported interval ``(lo, hi)``: :attr:`interval`, or ``objective_mean +- 2 objective_std``."""
        if self.interval is not None:
            return self.interval
        return (self.objective_mean - 2 * self.objective_std, self.objective_mean + 2 * self.objective_std)

    def as_dict(self, control_names: Sequence[str]) -> dict:
        return dict(
            controls=dict(zip(control_names, self.controls.tolist())),
            objective_mean=self.objective_mean,
            objective_std=self.objective_std,
            objective_at_mean=self.objective_at_mean,
            n_valid=self.n_valid,
            argmin=dict(zip(control_names, (self.controls if self.argmin is None else self.argmin).tolist())),
            n_effective=self.n_effective,
            fallback=self.fallback,
            interval=None if self.interval is None else list(self.interval),
        )


@dataclass
class StepInfo:
    """What one :meth:`MultipointBAX.suggest` did: the point, why, and how long each part took (s)."""

    step: int
    point: Tensor
    kind: str  # "initial", "eig", "explore" (EIG at fixed controls, BAXConfig.explore_every) or "entropy"
    acquisition_value: float = float("nan")
    timings: dict[str, float] = field(default_factory=dict)
    execution: "Execution | None" = None
    predicted_mean: Tensor | None = None  # (m,) model prediction at the point, before measuring
    predicted_std: Tensor | None = None  # (m,) predictive std (latent + noise)
    fit_report: list | None = None  # per observable, how the step's GP fit went (multipoint.model.gp_fit.FitReport)
    p_success: float = 1.0  # the feasibility model's P(success) at the point (multipoint.model.feasibility)
    feasibility_fit: dict | None = None  # how the feasibility classifier's fit went (None: nothing learned yet)
    sample_failures: dict[str, int] = field(default_factory=dict)  # posterior samples the procedure failed on,
    #   by reason (Execution.failure_counts); empty when it found a valid setting on every sample
    n_samples: int = 0  # posterior samples the step ran the virtual objective on (0: none, an initial point)


@dataclass
class StepReport:
    """One measurement of the run loop.

    Attributes:
        step: index of this measurement (0-based); point ``(d,)``; values ``(m,)`` (NaN on failure); reason.
        info: what the optimiser did to choose the point (timings, execution paths, prediction).
        model_state: the model's warm-start hyperparameters after this step's fit, kept in the record so that a
            resumed run fits exactly as the uninterrupted one would.
        estimate: the estimate of the optimum with the data before this measurement (None early on).
        measure_time: seconds spent measuring.
        measurement_seed: the seed of the measurement's context
            (:class:`~multipoint.common.seeding.MeasurementContext`) if the problem drew from it, else ``None`` (a
            machine, or a problem that draws its randomness elsewhere: a resumed run does not replay it).
    """

    step: int
    point: Tensor
    values: Tensor
    reason: str | None
    info: StepInfo
    estimate: Estimate | None
    measure_time: float
    wall_time: float = field(default_factory=time.time)
    model_state: list | None = None  # the fit's hyperparameters, where the next fit starts (for resume)
    measurement_seed: int | None = None


@dataclass
class RunResult:
    """Everything a run produced: the data (failures included) and the final estimate."""

    X: Tensor
    Y: Tensor
    reasons: list[str | None]
    estimate: Estimate | None
    estimates: list[tuple[int, Estimate]]


@dataclass
class RunStop:
    """Why a run ended before its last measurement; every measurement made so far was already reported.

    Attributes:
        n_measured: measurements that exist (earlier runs' included); n_measurements: the run's target.
        reason: the exception's type and message; interrupted: it was Ctrl-C or a stop signal (SIGTERM, SIGHUP).
    """

    n_measured: int
    n_measurements: int
    reason: str
    interrupted: bool
