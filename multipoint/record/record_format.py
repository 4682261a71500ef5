"""The run record's format, defined once: ``run.json`` and every type of line of its JSON-lines files.

Each file of a run directory (:mod:`multipoint.record.store` writes and reads it) is one pydantic model here:

- ``run.json``: :class:`RunHeader`, one object written once: the problem, its options, the configuration,
  the seeds, the budget;
- ``measurements.jsonl``: :class:`MeasurementLine`, one line per measurement;
- ``steps.jsonl``: :class:`StepLine`, per step, how its point was chosen;
- ``estimates.jsonl``: :class:`EstimateLine`, per estimate of the optimum (each step's, and a run's final one);
- ``stops.jsonl``: :class:`StopLine`, per run that ended early;
- ``exits.jsonl``: :class:`ExitLine`, per ``multipoint run`` or ``resume`` process that ended;
- ``diagnostics.jsonl``: :class:`DiagnosticsLine`, per step's diagnostics (:mod:`multipoint.optimiser.diagnostics`);
- ``verification.jsonl``: :class:`VerificationLine`, per ``multipoint run --verify`` query at the estimate.

The writer makes each line with :meth:`RecordLine.of` from Python values (tensors become lists, NaN and
infinities ``null``), which validates it exactly as the reader does (:func:`validate_line`): a record can only
hold what can be read back. A line holds every field of its model, in the model's order. A run record is the
same whether it was written by the command line or from Python.

``run.json``'s ``record_format`` is the version (:data:`RECORD_FORMAT`); every earlier one still reads:

- 1: the first records; no ``record_format`` field, no checksums;
- 2: every JSON line carries the CRC-32 of each of its fields (``"crc"``, :mod:`multipoint.record.store`); a record
  written from Python had no ``problem_name``, ``problem_options`` nor ``known_optimum``;
- 3: ``run.json`` always holds ``problem_name`` and ``problem_options`` (``null`` for a problem that was not
  built through the registry) and ``known_optimum`` (``null`` if there is none), from the command line and from
  Python alike; estimate lines always hold ``final``, diagnostics lines ``scan``.

Fields that later formats added are optional here (``None``: the record is older than the field), so an older
line validates as it was written. Unknown fields are kept (``model_extra``) and never written by this code.
Errors (:class:`RecordError`) name the file, the line, the field, the value and what was expected.
"""

from __future__ import annotations

import json
import math
from typing import Any, Literal, TypeVar

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator
from pydantic_core import ErrorDetails

RECORD_FORMAT = 3
"""The version of the record this code writes (``run.json``'s ``record_format``); it reads 1 to this one."""

RUN_FILE = "run.json"


class RecordError(ValueError):
    """A damaged run record: the message names the file, the line and the field, and what was expected."""


def jsonable(value: Any) -> Any:
    """``value`` as the record holds it once read back: NaN/inf as None, tensors and tuples as lists, mapping keys
    as strings.

    Raises:
        TypeError: a value JSON cannot hold (e.g. a path or an object), naming its type.
    """
    return json.loads(json.dumps(_clean(value), allow_nan=False))


def _clean(v: Any) -> Any:
    """JSON-safe: NaN/inf become None, tensors and arrays lists."""
    if hasattr(v, "tolist") and not isinstance(v, (str, bytes)):  # torch tensors, numpy arrays and scalars
        v = v.tolist()
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    return v


class RecordModel(BaseModel):
    """The base of every model of the record: strict types as JSON has them (a number is not a text, ``true`` is
    not a number), finite numbers (a missing value is ``null``), unknown fields kept."""

    model_config = ConfigDict(extra="allow", strict=True, allow_inf_nan=False)


_Line = TypeVar("_Line", bound="RecordLine")


class RecordLine(RecordModel):
    """One line of a JSON-lines file of the record."""

    @classmethod
    def of(cls: type[_Line], **fields: Any) -> _Line:
        """The line from Python values (tensors, NaN for a missing value: see :func:`jsonable`), validated as a
        read line is.

        Raises:
            TypeError: a field this line type does not have (the writer and the format disagree).
            RecordError: a value of the wrong kind (names the field, the value and what was expected).
        """
        unknown = [k for k in fields if k not in cls.model_fields]
        if unknown:
            raise TypeError(
                f"{cls.__name__}: fields {unknown} are not part of the record format; expected {list(cls.model_fields)}"
            )
        return validate_line(cls, jsonable(fields), f"a new {cls.__name__}")

    def fields(self) -> dict:
        """The JSON object the line is written as: every field of its model, in order (then any unknown ones)."""
        return self.model_dump(mode="json")


# -- run.json ---------------------------------------------------------------------------------------------


class VariableRecord(RecordModel):
    """One variable of the joint domain (:meth:`multipoint.contract.domain.JointDomain.describe`)."""

    name: str
    lower: float
    upper: float
    role: Literal["control", "measurement"]
    unit: str = ""

    @model_validator(mode="after")
    def _ordered(self):
        if not self.lower < self.upper:
            raise ValueError(f"lower {self.lower} and upper {self.upper}: expected lower < upper")
        return self


class ObjectiveDisplayRecord(RecordModel):
    """How people read the objective (:class:`multipoint.contract.problem.ObjectiveDisplay`)."""

    name: str
    unit: str = ""
    scale: float = 1.0


class ProblemRecord(RecordModel):
    """The problem as the measurements are read against it
    (:meth:`multipoint.contract.problem.MultipointProblem.describe`).

    Attributes:
        name: the problem's own name (not necessarily the name it is registered as: see
            :attr:`RunHeader.problem_name`).
        domain: the ``d`` variables, controls and measurement variables; observables: the ``m`` names.
        objective_display: ``None`` in records older than it.
    """

    name: str
    domain: list[VariableRecord] = Field(min_length=1)
    observables: list[str] = Field(min_length=1)
    objective_display: ObjectiveDisplayRecord | None = None


class KnownOptimumRecord(RecordModel):
    """A benchmark's known optimum: ``controls`` ``(dc,)`` and the objective ``value`` there."""

    controls: list[float]
    value: float


class SeedsRecord(RecordModel):
    """The seeds of a run (:func:`multipoint.optimiser.loop.run_seeds`): the optimiser's, and the one each measurement's
    context derives from (``None``: the problem's ``measure`` takes no context), with where it came from."""

    optimiser: int
    measurement: int | None
    measurement_from: str


class RunHeader(RecordModel):
    """``run.json``: what the run was, written once, atomically, when it starts.

    Attributes:
        record_format: :data:`RECORD_FORMAT` of the code that wrote it (1 if absent: the oldest records).
        created: when (seconds since the epoch).
        problem_name: the name the problem is registered as (an entry point of ``multipoint.problems``, which
            :func:`multipoint.contract.registry.make_problem` builds); ``None``: built otherwise, so it cannot be
            rebuilt
            from the record (``multipoint.resume`` then needs it passed in).
        problem_options: the options it was built with, validated, defaults included (``None`` with no name).
        n_measurements: the budget of the run that wrote it.
        known_optimum: a benchmark's known optimum, for the report (``None``: not known).
        problem: the domain and observables the measurements are read against.
        config: the optimiser's configuration (:meth:`multipoint.optimiser.loop.Solver.describe`; for
            :class:`multipoint.optimiser.bax.MultipointBAX` a :class:`~multipoint.optimiser.bax.BAXConfig`).
        seeds: the run's seeds (``None`` in records older than them).
        resumed_from: measurements that existed when the run that wrote it started (``None``: older records).
    """

    record_format: int = Field(ge=1)
    created: float | None = None
    problem_name: str | None
    problem_options: dict[str, Any] | None
    n_measurements: int = Field(ge=1)
    known_optimum: KnownOptimumRecord | None
    problem: ProblemRecord
    config: dict[str, Any]
    seeds: SeedsRecord | None = None
    resumed_from: int | None = None

    @model_validator(mode="before")
    @classmethod
    def _older_formats(cls, data: Any) -> Any:
        if not isinstance(data, dict):
            return data
        data = dict(data)
        data.setdefault("record_format", 1)
        version = data["record_format"]
        if isinstance(version, int) and not isinstance(version, bool) and version > RECORD_FORMAT:
            raise ValueError(
                f"record_format {version}: written by a newer multipoint; expected a record of "
                f"format 1 to {RECORD_FORMAT} (update multipoint to read it)"
            )
        if isinstance(version, int) and version < 3:  # fields a record written from Python did not hold
            for key in ("problem_name", "problem_options", "known_optimum"):
                data.setdefault(key, None)
        return data

    @field_validator("problem")
    @classmethod
    def _unique_names(cls, problem: ProblemRecord) -> ProblemRecord:
        names = [v.name for v in problem.domain]
        if len(set(names)) != len(names):
            raise ValueError(f"variable names {names}: expected each name once")
        return problem

    @property
    def checksums(self) -> bool:
        """Whether every line of the record carries its checksums (format 2 on)."""
        return self.record_format >= 2

    @property
    def variable_names(self) -> list[str]:
        return [v.name for v in self.problem.domain]

    @property
    def control_names(self) -> list[str]:
        return [v.name for v in self.problem.domain if v.role == "control"]

    def fields(self) -> dict:
        """The JSON object ``run.json`` holds."""
        return self.model_dump(mode="json")


# -- the lines ----------------------------------------------------------------------------------------------


class MeasurementLine(RecordLine):
    """``measurements.jsonl``: one measurement, appended and synced before the run goes on.

    Attributes:
        step: its index, 0, 1, 2, ... in order (a resumed run continues the count).
        point: the joint point, by variable name (physical units); values: the observables by name (``None``:
            the measurement failed, or the value was not finite); reason: why it failed (``None``: it did not).
        time: when it was recorded (seconds since the epoch); measure_seconds: how long measuring took.
        model_state: the model's warm-start state after the step's fit
            (:meth:`multipoint.optimiser.loop.Solver.checkpoint`):
            where a resumed run's next fit starts.
        measurement_seed: the seed of its measurement context if the problem drew from it, else ``None``; a
            record older than the field has none (:attr:`seed_recorded` is false).
    """

    step: int
    point: dict[str, float]
    values: dict[str, float | None]
    reason: str | None
    time: float | None = None
    measure_seconds: float | None = None
    model_state: list | None = None
    measurement_seed: int | None = None

    @property
    def seed_recorded(self) -> bool:
        """Whether the line says which seed its measurement drew with (records older than the field do not)."""
        return "measurement_seed" in self.model_fields_set


class StepLine(RecordLine):
    """``steps.jsonl``: how one step chose its point (:class:`multipoint.optimiser.steps.StepInfo`).

    Attributes:
        step: the measurement it chose; kind: ``"initial"``, ``"eig"``, ``"explore"`` or ``"entropy"``.
        acquisition: the acquisition value at the point (``None``: none, e.g. an initial point).
        timings: seconds per part of the step (``fit``, ``sampling``, ..., ``total``).
        predicted_mean, predicted_std: ``(m,)`` the model's prediction at the point before measuring (``None``
            for an initial point).
        fit: per observable, how the step's GP fit went (:class:`multipoint.model.gp_fit.FitReport` with the
            observable by name; ``None``: no fit).
        p_success: the feasibility model's P(success) at the point; feasibility_fit: how its classifier's fit
            went (``None``: nothing learned yet); both ``None`` in records older than them.
        samples: posterior samples the step ran the virtual objective on; sample_failures: how many of them
            its procedure failed on, by reason; both ``None`` in records older than them.
    """

    step: int
    kind: str
    acquisition: float | None = None
    timings: dict[str, float] = Field(default_factory=dict)
    predicted_mean: list[float | None] | None = None
    predicted_std: list[float | None] | None = None
    fit: list[dict[str, Any]] | None = None
    p_success: float | None = None
    feasibility_fit: dict[str, Any] | None = None
    samples: int | None = None
    sample_failures: dict[str, int] | None = None


class EstimateLine(RecordLine):
    """``estimates.jsonl``: one estimate of the optimum (:class:`multipoint.optimiser.steps.Estimate`).

    Attributes:
        step: the measurements it was made with; final: the run's estimate after its last measurement.
        controls: the recommended controls by name; argmin: the estimate's own minimiser (``None`` in records
            older than it, whose ``controls`` were the minimiser), which later recommendations average.
        objective_mean, objective_std, objective_at_mean: the virtual objective at ``controls`` over the posterior
            samples and on the posterior mean (``None``: not defined); n_valid: samples it was defined on.
        n_effective: how many minimisers ``controls`` averages, effectively; fallback: what was recommended
            instead of the average, if anything (see :class:`multipoint.optimiser.steps.Estimate`); both ``None`` in
            records older than them.
        interval: ``[lo, hi]`` the reported interval of the objective at ``controls`` (mean +- 2 std of the
            model pooled with its rougher alternatives, ``BAXConfig.interval_roughness``, and its fit's runner-up
            mode, ``interval_runner_up_gap``); ``None`` in records
            older than it, or a bound ``None`` where no member was defined.
    """

    step: int
    final: bool = False
    controls: dict[str, float]
    objective_mean: float | None
    objective_std: float | None
    objective_at_mean: float | None = None
    n_valid: int
    argmin: dict[str, float] | None = None
    n_effective: float | None = None
    fallback: str | None = None
    interval: list[float | None] | None = None


class StopLine(RecordLine):
    """``stops.jsonl``: a run that ended early (:class:`multipoint.optimiser.steps.RunStop`): how many measurements
    existed, the target, why, whether it was a stop signal or Ctrl-C, and when."""

    n_measured: int
    n_measurements: int
    reason: str
    interrupted: bool
    time: float


class ExitLine(RecordLine):
    """``exits.jsonl``: how a ``multipoint run`` or ``resume`` process ended (:mod:`multipoint.cli.exits`).

    Attributes:
        exit_code, outcome: the code and what it means; reason: why it stopped early (``None``: it did not).
        n_measured, n_measurements: measurements that exist, and the target; dry_run: it measured nothing.
        warnings: the run's warnings; restored: whether the problem put its system back as it found it (``None``:
            nothing to put back); not_restored: what it could not put back, and why; time: when.
    """

    exit_code: int
    outcome: str
    reason: str | None
    n_measured: int
    n_measurements: int
    dry_run: bool
    warnings: list[str]
    restored: bool | None
    not_restored: dict[str, str]
    time: float


class ScanMeasuredRecord(RecordModel):
    """The measurements near a posterior scan's controls: the scanned variable, their steps, observables."""

    settings: list[float]
    steps: list[int]
    values: dict[str, list[float | None]]


class PosteriorScanRecord(RecordModel):
    """A posterior scan (:class:`multipoint.optimiser.diagnostics.PosteriorScan`): along ``variable`` at ``settings``
    ``(M,)``, per observable each sample's curve ``(S, M)`` and the posterior mean ``(M,)``."""

    variable: str
    settings: list[float]
    radius: float
    samples: dict[str, list[list[float | None]]]
    mean: dict[str, list[float | None]]
    measured: ScanMeasuredRecord


class DiagnosticsLine(RecordLine):
    """``diagnostics.jsonl``: one step's diagnostics, or the final ones
    (:class:`multipoint.optimiser.diagnostics.Diagnostics`).

    Attributes:
        step: the measurement (or, ``kind == "final"``, the measurements of the final estimate); kind:
            ``"step"`` or ``"final"``; seconds: how long they took.
        true_objective: the true objective at the estimate (benchmarks; else ``None``); controls: the estimate's.
        prediction_error, z_score: per observable, measured minus predicted, and that over the predictive std.
        scan: the posterior scan at the estimate (``None``: no estimate yet).
    """

    step: int
    kind: str
    seconds: float | None = None
    true_objective: float | None = None
    controls: dict[str, float] | None = None
    prediction_error: dict[str, float | None] | None = None
    z_score: dict[str, float | None] | None = None
    scan: PosteriorScanRecord | None = None


class VerificationLine(RecordLine):
    """``verification.jsonl``: the objective measured at the recommended controls by one full query
    (``multipoint run --verify``).

    Attributes:
        controls: where, by name; model_mean, model_std: what the model expected there.
        value: the measured objective (``None``: the query failed); interval: its interval (``None``: none);
            reason: why it failed (``None``: it did not).
        n_measurements: the query's measurements; points ``(k, d)`` and values ``(k, m)``: each of them.
        time: when.
    """

    controls: dict[str, float]
    model_mean: float | None
    model_std: float | None
    time: float
    value: float | None
    interval: list[float | None] | None
    reason: str | None
    n_measurements: int
    points: list[list[float]]
    values: list[list[float | None]]


LINE_FILES: dict[str, type[RecordLine]] = {
    "measurements.jsonl": MeasurementLine,
    "steps.jsonl": StepLine,
    "estimates.jsonl": EstimateLine,
    "stops.jsonl": StopLine,
    "exits.jsonl": ExitLine,
    "diagnostics.jsonl": DiagnosticsLine,
    "verification.jsonl": VerificationLine,
}
"""Every JSON-lines file of a run record, with the model of its lines."""


# -- validation with errors that name the field -------------------------------------------------------------

_EXPECTED = {
    "float_type": "a number",
    "finite_number": "a finite number (a missing value is written null)",
    "int_type": "an integer",
    "string_type": "a text",
    "bool_type": "true or false",
    "dict_type": "an object",
    "model_type": "an object",
    "list_type": "a list",
    "none_required": "null",
}


def _field_path(loc: tuple) -> str:
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out


def _dump(value: Any) -> str:
    try:
        return json.dumps(value)[:80]
    except (TypeError, ValueError):
        return repr(value)[:80]


def _expected(error: ErrorDetails) -> str:
    kind, ctx = error["type"], error.get("ctx") or {}
    if kind in _EXPECTED:
        return _EXPECTED[kind]
    if kind == "literal_error":
        return f"one of {ctx.get('expected')}"
    if kind in ("greater_than_equal", "greater_than", "less_than_equal", "less_than"):
        word = {
            "greater_than_equal": "at least",
            "greater_than": "more than",
            "less_than_equal": "at most",
            "less_than": "less than",
        }[kind]
        return f"{word} {next(iter(ctx.values()))}"
    if kind == "too_short":
        return f"at least {ctx.get('min_length')} entries"
    if kind == "value_error":
        return str(ctx.get("error", error["msg"]))
    return error["msg"][0].lower() + error["msg"][1:]


def describe_validation_error(exc: ValidationError, where: str, model: type[BaseModel]) -> str:
    """The first error of ``exc`` in the record's words: ``"WHERE: field a.b: VALUE, expected WHAT"``."""
    error = exc.errors()[0]
    path = _field_path(error["loc"])
    if error["type"] == "missing":
        required = [k for k, f in model.model_fields.items() if f.is_required()]
        return f"{where}: field {path} is missing; expected every field of a {model.__name__}: {', '.join(required)}"
    if error["type"] == "value_error" and (not path or isinstance(error["input"], dict)):  # a check of an object
        return f"{where}: {f'field {path}: ' if path else ''}{_expected(error)}"
    if not path:  # the line as a whole
        return f"{where}: {_dump(error['input'])}, expected {_expected(error)}"
    return f"{where}: field {path}: {_dump(error['input'])}, expected {_expected(error)}"


def validate_line(model: type[_Line], row: Any, where: str) -> _Line:
    """``row`` (a JSON object, its checksums already checked and removed) as a line of type ``model``.

    Raises:
        RecordError: a field missing or of the wrong kind; the message names ``where``, the field, the value
            and what was expected.
    """
    try:
        return model.model_validate(row)
    except ValidationError as exc:
        raise RecordError(describe_validation_error(exc, where, model)) from None


def validate_header(data: Any, where: str) -> RunHeader:
    """``run.json``'s object as a :class:`RunHeader`, of any format from 1 to :data:`RECORD_FORMAT`.

    Raises:
        RecordError: a field missing or of the wrong kind, or a format newer than this code reads.
    """
    try:
        return RunHeader.model_validate(data)
    except ValidationError as exc:
        raise RecordError(describe_validation_error(exc, where, RunHeader)) from None
