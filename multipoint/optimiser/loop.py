"""The run loop: suggest, measure, observe, report; sinks watch it.

The loop drives a :class:`Solver` (ask/tell: :class:`multipoint.optimiser.bax.MultipointBAX` is one) and imports none;
the types it hands around live in :mod:`multipoint.optimiser.steps`. Each measurement gets its randomness from a
:class:`~multipoint.common.seeding.MeasurementContext`. A *sink* is any object with optional methods
``on_start(info: dict)``, ``on_step(report: StepReport)``, ``on_end(result: RunResult)`` and
``on_stop(stop: RunStop)`` (the run ended early: an error or Ctrl-C): the durable record
(:mod:`multipoint.record.store`), a progress printer (:mod:`multipoint.views.progress`), a live monitor. The core calls
them; it depends on none of them.
"""

from __future__ import annotations

import time
import warnings
from typing import TYPE_CHECKING, Protocol, Sequence

from torch import Tensor

from multipoint.common.runtime import stop_reason
from multipoint.common.seeding import MeasurementContext, measure_with_context, takes_context
from multipoint.contract.registry import registration
from multipoint.optimiser.steps import Estimate, RunResult, RunStop, StepInfo, StepReport

if TYPE_CHECKING:  # pragma: no cover
    from multipoint.contract.problem import MultipointProblem
    from multipoint.record.store import RecordedRun


class Solver(Protocol):
    """What the run loop drives: an ask/tell optimiser (:class:`multipoint.optimiser.bax.MultipointBAX` is one).

    The loop imports no solver; anything with these members can be run by :func:`run_loop`.
    """

    X: Tensor  # (n, d) every joint point observed so far
    Y: Tensor  # (n, m) what was measured there (NaN: failed)
    reasons: list[str | None]  # n entries: why a measurement failed, else None
    last_step: StepInfo | None  # how the latest suggestion was made

    @property
    def n_observations(self) -> int:
        """Measurements observed so far, failed ones included."""

    @property
    def seed(self) -> int:
        """The seed of the solver's own random choices."""

    def describe(self) -> dict:
        """The solver's settings, JSON-ready, for the run record (``run.json``'s ``config``)."""

    def suggest(self) -> Tensor:
        """The next joint point to measure, ``(1, d)``; sets :attr:`last_step`."""

    def observe(self, points: Tensor, values: Tensor, reasons: Sequence[str | None] | None = None) -> None:
        """Take measurements ``(n, d)``, ``(n, m)`` in."""

    def estimate(self) -> Estimate | None:
        """The current estimate of the optimum (``None`` before there can be one)."""

    def checkpoint(self) -> list | None:
        """State to record with each measurement so that a resumed solver continues exactly (or ``None``)."""

    def restore(self, recorded: "RecordedRun") -> None:
        """Continue a recorded run (:func:`multipoint.record.store.read_record`): take its measurements in, with the
        state recorded with them (its ``checkpoint``s), so that the next suggestion is the one the uninterrupted
        run would have made. Needed only to resume (:func:`multipoint.optimiser.resuming.resume`)."""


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


def run_loop(
    solver: Solver, problem: "MultipointProblem", n_measurements: int, sinks: Sequence = (), estimate_every: int = 1
) -> RunResult:
    """Measure ``problem`` at the points ``solver`` suggests until ``n_measurements`` measurements exist.

    Earlier measurements (a resumed run) count. Measurement ``k`` is made with the context
    ``MeasurementContext.for_measurement(seed, k)``, ``seed`` from :func:`measurement_seed`: a problem that
    draws its noise from it measures after a resume exactly what the uninterrupted run did. After each step
    the sinks' ``on_step(report)`` is called with a :class:`~multipoint.optimiser.steps.StepReport`; the estimate is
    refreshed every ``estimate_every`` steps and at the end. On any exception (also Ctrl-C) the sinks'
    ``on_stop`` hears why, then it is raised again.

    A sink is any object with some of the hooks ``on_start(info: dict)`` (:func:`start_info`),
    ``on_step(report: StepReport)``, ``on_stop(stop: RunStop)`` and ``on_end(result: RunResult)``: each is
    optional, the loop calls the ones a sink has (:class:`multipoint.record.store.RunRecord` has all four).
    """
    if n_measurements < 1:
        raise ValueError(f"n_measurements={n_measurements}: expected at least 1")
    if estimate_every < 1:
        raise ValueError(f"estimate_every={estimate_every}: expected at least 1")
    _call(sinks, "on_start", start_info(solver, problem, n_measurements))
    try:
        return _measure(solver, problem, n_measurements, sinks, estimate_every)
    except BaseException as exc:  # also Ctrl-C: the sinks say why the run stopped, then the caller decides
        stop = RunStop(solver.n_observations, n_measurements, stop_reason(exc), isinstance(exc, KeyboardInterrupt))
        _call(sinks, "on_stop", stop, tolerant=True)  # a failing sink must not hide the error that stopped the run
        raise


def start_info(solver: Solver, problem: "MultipointProblem", n_measurements: int) -> dict:
    """What the sinks' ``on_start`` hears, JSON-ready: the problem (``describe()``), the solver's settings
    (``config``), the seeds (:func:`run_seeds`), the target ``n_measurements``, the measurements that exist
    (``resumed_from``), how the registry built the problem (``registration``: ``{"name", "options"}``, ``None`` if
    it did not; :func:`multipoint.contract.registry.registration`) and a benchmark's ``known_optimum`` (``{"controls":
    (dc,), "value"}`` or ``None``). The run record (:class:`multipoint.record.store.RunRecord`) writes ``run.json``
    from it."""
    reg = registration(problem)
    optimum = problem.capabilities.optimum
    return dict(
        problem=problem.describe(),
        config=solver.describe(),
        seeds=run_seeds(solver, problem),
        n_measurements=n_measurements,
        resumed_from=solver.n_observations,
        registration=None if reg is None else reg.describe(),
        known_optimum=None if optimum is None else dict(controls=optimum.controls.tolist(), value=float(optimum.value)),
    )


def measurement_seed(solver: Solver, problem: "MultipointProblem") -> int:
    """The seed the run's measurement contexts derive from: the problem's ``capabilities.noise_seed``, else the
    solver's own seed."""
    seed = problem.capabilities.noise_seed
    return solver.seed if seed is None else seed


def run_seeds(solver: Solver, problem: "MultipointProblem") -> dict:
    """Which seeds a run uses, for its record: the optimiser's, and the one each measurement's context derives
    from (``None`` if the problem's ``measure`` takes no context), with where that one came from."""
    if not takes_context(problem):
        return dict(optimiser=solver.seed, measurement=None, measurement_from="none: measure() takes no context")
    source = "the optimiser's seed" if problem.capabilities.noise_seed is None else "the problem's noise_seed"
    return dict(optimiser=solver.seed, measurement=measurement_seed(solver, problem), measurement_from=source)


def _measure(
    solver: Solver, problem: "MultipointProblem", n_measurements: int, sinks: Sequence, estimate_every: int
) -> RunResult:
    estimates: list[tuple[int, Estimate]] = []
    est = None
    noise_seed = measurement_seed(solver, problem)
    while solver.n_observations < n_measurements:
        point = solver.suggest()
        info = solver.last_step
        if info is None:
            raise RuntimeError(f"{type(solver).__name__}.suggest() left last_step None; a Solver's suggest sets it")
        step = solver.n_observations
        if info.kind != "initial" and (step % estimate_every == 0):
            est = solver.estimate()
            if est is not None:
                estimates.append((step, est))
        context = MeasurementContext.for_measurement(noise_seed, step)  # depends on (seed, step) alone
        t0 = time.perf_counter()
        res = measure_with_context(problem, point, context)
        dt = time.perf_counter() - t0
        solver.observe(point, res.values, res.reasons)
        report = StepReport(
            step,
            point[0],
            res.values[0],
            res.reasons[0],
            info,
            est,
            dt,
            model_state=solver.checkpoint(),
            measurement_seed=context.seed if context.drawn else None,
        )
        _call(sinks, "on_step", report)
    final = solver.estimate()
    if final is not None:
        estimates.append((solver.n_observations, final))
    result = RunResult(solver.X, solver.Y, list(solver.reasons), final, estimates)
    _call(sinks, "on_end", result)
    return result
