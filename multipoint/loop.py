"""The run loop: suggest, measure, observe, report; sinks watch it.

A *sink* is any object with optional methods ``on_start(info: dict)``, ``on_step(report: StepReport)``,
``on_end(result: RunResult)`` and ``on_stop(stop: RunStop)`` (the run ended early: an error or Ctrl-C): the
durable record (:mod:`multipoint.store`), a progress printer (:mod:`multipoint.progress`), a live monitor. The
core calls them; it depends on none of them.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Sequence

from torch import Tensor

if TYPE_CHECKING:  # pragma: no cover
    from .bax import Estimate, MultipointBAX, StepInfo
    from .problem import MultipointProblem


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
    """

    step: int
    point: Tensor
    values: Tensor
    reason: str | None
    info: "StepInfo"
    estimate: "Estimate | None"
    measure_time: float
    wall_time: float = field(default_factory=time.time)
    model_state: list | None = None  # the fit's hyperparameters, where the next fit starts (for resume)


@dataclass
class RunResult:
    """Everything a run produced: the data (failures included) and the final estimate."""

    X: Tensor
    Y: Tensor
    reasons: list[str | None]
    estimate: "Estimate | None"
    estimates: list[tuple[int, "Estimate"]]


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


class Terminated(KeyboardInterrupt):
    """The process was asked to stop by a signal other than Ctrl-C (``signame``: ``"SIGTERM"``, ``"SIGHUP"``).

    A KeyboardInterrupt, so that every clean-up that Ctrl-C runs (a machine restoring its magnets) runs too.
    """

    def __init__(self, signame: str):
        super().__init__(signame)
        self.signame = signame


def stop_reason(exc: BaseException) -> str:
    """How a run that ended with ``exc`` says why: ``"interrupted (Ctrl-C)"``, ``"terminated (SIGTERM)"`` or
    ``"Type: message"``."""
    if isinstance(exc, Terminated):
        return f"terminated ({exc.signame})"
    return "interrupted (Ctrl-C)" if isinstance(exc, KeyboardInterrupt) else f"{type(exc).__name__}: {exc}"


def _call(sinks: Sequence, method: str, arg, tolerant: bool = False) -> None:
    """Call ``method(arg)`` on every sink that has it; ``tolerant``: a failing sink is a warning, the rest go on."""
    for s in sinks:
        fn = getattr(s, method, None)
        try:
            if fn is not None:
                fn(arg)
        except Exception as exc:
            if not tolerant:
                raise
            warnings.warn(f"{type(s).__name__}.{method} failed: {type(exc).__name__}: {exc}", stacklevel=2)


def run_loop(bax: "MultipointBAX", problem: "MultipointProblem", n_measurements: int, sinks: Sequence = (),
             estimate_every: int = 1) -> RunResult:
    """See :meth:`multipoint.bax.MultipointBAX.run`."""
    if n_measurements < 1:
        raise ValueError(f"n_measurements={n_measurements}: expected at least 1")
    if estimate_every < 1:
        raise ValueError(f"estimate_every={estimate_every}: expected at least 1")
    _call(sinks, "on_start", dict(problem=problem.describe(), config=bax.config.model_dump(),
                                  n_measurements=n_measurements, resumed_from=bax.n_observations))
    try:
        return _measure(bax, problem, n_measurements, sinks, estimate_every)
    except BaseException as exc:  # also Ctrl-C: the sinks say why the run stopped, then the caller decides
        stop = RunStop(bax.n_observations, n_measurements, stop_reason(exc), isinstance(exc, KeyboardInterrupt))
        _call(sinks, "on_stop", stop, tolerant=True)  # a failing sink must not hide the error that stopped the run
        raise


def _measure(bax: "MultipointBAX", problem: "MultipointProblem", n_measurements: int, sinks: Sequence,
             estimate_every: int) -> RunResult:
    estimates: list[tuple[int, Estimate]] = []
    est = None
    while bax.n_observations < n_measurements:
        point = bax.suggest()
        info = bax.last_step
        step = bax.n_observations
        if info.kind != "initial" and (step % estimate_every == 0):
            est = bax.estimate()
            if est is not None:
                estimates.append((step, est))
        problem.prepare_measurement(step)
        t0 = time.perf_counter()
        res = problem.measure(point)
        dt = time.perf_counter() - t0
        bax.observe(point, res.values, res.reasons)
        report = StepReport(step, point[0], res.values[0], res.reasons[0], info, est, dt,
                            model_state=bax.model.warm_start)
        _call(sinks, "on_step", report)
    final = bax.estimate()
    if final is not None:
        estimates.append((bax.n_observations, final))
    result = RunResult(bax.X, bax.Y, list(bax.reasons), final, estimates)
    _call(sinks, "on_end", result)
    return result
