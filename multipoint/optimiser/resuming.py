"""Continue a recorded run from Python as ``multipoint resume`` does: :func:`resume` (``multipoint.resume``).

A run record (:mod:`multipoint.record.store`) holds what a resumed run needs: the problem's registered name and
options (``run.json``'s ``problem_name``, ``problem_options``), the optimiser's configuration, the budget, and
with every measurement the state the optimiser continues from. :func:`resume` reads it checked
(:func:`multipoint.record.store.read_record`: a damaged record is refused and nothing is changed), rebuilds the problem
through the registry (or takes the one passed in, for a problem that is not registered), refuses a problem
whose domain or observables differ from the recorded ones, restores the optimiser
(:meth:`multipoint.optimiser.loop.Solver.restore`) and measures on, appending to the same record. The command line's
``multipoint resume`` is built of the same pieces (:func:`why_not_rebuildable`, :func:`problem_changes`,
:func:`recorded_config`, :func:`repair_record`, :func:`replay_warning`).
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

from multipoint.common.seeding import takes_context
from multipoint.contract.registry import make_problem, registration, validate_problem_options
from multipoint.optimiser.bax import BAXConfig, MultipointBAX
from multipoint.optimiser.diagnostics import Diagnostics
from multipoint.optimiser.loop import run_loop
from multipoint.record.record_format import LINE_FILES, RUN_FILE
from multipoint.record.store import (
    RecordedRun,
    RecordError,
    RunRecord,
    describe_changes,
    jsonable,
    read_record,
    repair_torn_tail,
)

if TYPE_CHECKING:  # pragma: no cover
    from multipoint.contract.problem import MultipointProblem
    from multipoint.optimiser.loop import Solver
    from multipoint.optimiser.steps import RunResult


class ResumeWarning(UserWarning):
    """Something a resumed run should say: a repaired torn line, a problem whose measurements do not replay, a
    problem that could not put its system back as it found it."""


class ProblemMismatchError(ValueError):
    """The problem to resume with is not the recorded one (the message says what differs)."""


def recorded_config(recorded: RecordedRun) -> BAXConfig:
    """The recorded optimiser configuration (``run.json``'s ``config``) as a
    :class:`~multipoint.optimiser.bax.BAXConfig`.

    Raises:
        RecordError: not a valid configuration (names the file, the field and pydantic's reason).
    """
    try:
        return BAXConfig(**recorded.header.config)
    except Exception as exc:  # pydantic's message names the field
        raise RecordError(f"{recorded.dir / RUN_FILE}: field config: {exc}") from None


def why_not_rebuildable(recorded: RecordedRun) -> str | None:
    """Why the record cannot rebuild its problem (``None``: it can, from its ``problem_name`` and options)."""
    header = recorded.header
    if header.problem_name is not None:
        return None
    why = (
        "recorded from Python before record format 3, which keeps the name a problem is registered as"
        if header.record_format < 3
        else "recorded with a problem not built by multipoint.contract.registry.make_problem"
    )
    return (
        f"{recorded.dir / RUN_FILE}: field problem_name: null: the run was {why}, so the record cannot rebuild "
        f"its problem {header.problem.name!r}; resume it from Python with the problem: "
        f"multipoint.resume({str(recorded.dir)!r}, problem=...)"
    )


def rebuild_problem(recorded: RecordedRun) -> "MultipointProblem":
    """The recorded problem, built again by :func:`multipoint.contract.registry.make_problem` from its recorded name and
    options.

    Raises:
        ProblemMismatchError: the record has no ``problem_name`` (see :func:`why_not_rebuildable`).
        multipoint.contract.registry.UnknownProblemError, multipoint.contract.options.OptionsError: the problem is not
        installed,
            or its recorded options are no longer valid (the messages name them).
    """
    name, why = recorded.header.problem_name, why_not_rebuildable(recorded)
    if name is None or why:  # why says it exactly when there is no name
        raise ProblemMismatchError(why or "the record has no problem_name")
    return make_problem(name, **(recorded.header.problem_options or {}))


def problem_changes(recorded: RecordedRun, problem: "MultipointProblem") -> list[str]:
    """How ``problem`` differs from the recorded one, one ``"field: recorded X, now Y"`` per change (``[]``: it is
    the recorded one): its domain and observables, and, if both are known, its registered name and options (the
    recorded options validated as the registry records them now, so an option added since, at its default, is
    no change)."""
    recorded_problem = recorded.header.problem
    was = dict(
        domain=[v.model_dump(include={"name", "lower", "upper", "role", "unit"}) for v in recorded_problem.domain],
        observables=list(recorded_problem.observables),
    )
    described = problem.describe()
    changes = describe_changes(jsonable(was), jsonable({k: described[k] for k in ("domain", "observables")}))
    reg, header = registration(problem), recorded.header
    if reg is not None and header.problem_name is not None:
        options = header.problem_options or {}
        if reg.name == header.problem_name:
            try:  # as the registry records them now: defaults added since the record was made are no change
                options = validate_problem_options(header.problem_name, options)
            except Exception:  # noqa: BLE001 - no longer valid: compared as recorded
                pass
        changes += describe_changes(
            jsonable(dict(problem_name=header.problem_name, problem_options=options)),
            jsonable(dict(problem_name=reg.name, problem_options=reg.options)),
        )
    return changes


def repair_record(run_dir: str | Path) -> list[str]:
    """Repair the one thing a crash can leave, a torn last line, in every JSON-lines file of the record; what was
    done, one note per file repaired (see :func:`multipoint.record.store.repair_torn_tail`)."""
    notes = [repair_torn_tail(Path(run_dir) / name) for name in LINE_FILES]
    return [n for n in notes if n]


def replay_warning(problem, seeds: list | None) -> str | None:
    """Why a resumed run will not measure what the uninterrupted run would have, if that is so: the problem's
    ``measure`` takes no context, or none of the recorded measurements drew from it (``seeds``: their
    ``measurement_seed``; ``None``: a record too old to say)."""
    name = problem.name
    if not takes_context(problem):
        return (
            f"problem {name!r}: measure() takes no measurement context, so its randomness is its own: the "
            "measurements this resumed run makes are not those the uninterrupted run would have made (what is "
            "recorded, and the optimiser's own choices, are unaffected). To replay exactly, draw the noise "
            "from the context: measure(points, context), see docs/plugins.md"
        )
    if seeds and all(s is None for s in seeds):
        return (
            f"problem {name!r}: none of the {len(seeds)} recorded measurements drew randomness from its "
            "measurement context. If they are random (a simulator with a generator of its own), this resumed run "
            "does not measure what the uninterrupted run would have (draw the noise from context.generator, see "
            "docs/plugins.md); a noiseless problem or a real machine is unaffected"
        )
    return None


def restored_solver(recorded: RecordedRun, problem: "MultipointProblem") -> MultipointBAX:
    """A :class:`~multipoint.optimiser.bax.MultipointBAX` for ``problem`` with the recorded configuration, restored to
    where
    the record ends (:meth:`~multipoint.optimiser.bax.MultipointBAX.restore`).

    Raises:
        RecordError: the recorded configuration is not valid.
    """
    solver = MultipointBAX.for_problem(problem, recorded_config(recorded))
    solver.restore(recorded)
    return solver


def resume(
    run_dir: str | Path,
    problem: "MultipointProblem | None" = None,
    n_measurements: int | None = None,
    sinks: Sequence = (),
    solver: "Solver | None" = None,
    diagnostics: bool = True,
) -> "RunResult":
    """Continue the run recorded in ``run_dir`` as ``multipoint resume RUN_DIR`` does, appending to its record.

    Args:
        run_dir: a run record, written from the command line or from Python
            (:class:`multipoint.record.store.RunRecord`).
        problem: the problem to measure; default: rebuilt from the record (its registered name and options),
            and closed at the end. A problem built without the registry must be passed (the record cannot
            rebuild it); it must have the recorded domain and observables.
        n_measurements: the target (default: the recorded one); measurements already made count.
        sinks: more sinks of the run loop (a progress printer, a monitor); the record itself and, with
            ``diagnostics``, its ``diagnostics.jsonl`` (as the command line writes them) are always appended.
        solver: an optimiser to restore and drive instead of a :class:`~multipoint.optimiser.bax.MultipointBAX` with the
            recorded configuration (it must have :meth:`~multipoint.optimiser.loop.Solver.restore`).

    Returns:
        The :class:`~multipoint.optimiser.steps.RunResult` of the whole run, earlier measurements included: the same as
        the
        uninterrupted run's when the problem draws its noise from the measurement context.

    Raises:
        RecordError: a damaged record (names the file, the line and the field); nothing is changed.
        ProblemMismatchError: no problem to resume with, or one that is not the recorded one.
    """
    run_dir = Path(run_dir)
    recorded = read_record(run_dir)
    if solver is None:
        recorded_config(recorded)  # a bad configuration is refused before the problem is built (or connected)
    own = problem is None
    if problem is None:
        problem = rebuild_problem(recorded)
    try:
        changes = problem_changes(recorded, problem)
        if changes:
            raise ProblemMismatchError(
                f"{run_dir}: the problem {'rebuilt from' if own else 'given for'} the record is "
                f"not the recorded one ({'; '.join(changes)}); a resume continues only the "
                "problem it recorded: start a new run"
            )
        problem.bind_run_dir(run_dir)
        for note in repair_record(run_dir):
            warnings.warn(note, ResumeWarning, stacklevel=2)
        if solver is None:
            solver = restored_solver(recorded, problem)
        else:
            solver.restore(recorded)
        if recorded.n_measured:
            why = replay_warning(problem, recorded.measurement_seeds)
            if why:
                warnings.warn(why, ResumeWarning, stacklevel=2)
        record: list = [RunRecord(run_dir)]
        if diagnostics and isinstance(solver, MultipointBAX):
            record.append(Diagnostics(solver, problem, run_dir=run_dir))
        return run_loop(solver, problem, n_measurements or recorded.header.n_measurements, [*record, *sinks])
    finally:
        if own:
            left = problem.close()
            if left:
                warnings.warn(f"problem {problem.name!r}: not put back as found: {left}", ResumeWarning, stacklevel=2)
