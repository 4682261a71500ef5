"""The durable run record: a directory that survives a crash, written and read by the same code.

Layout of ``RUN_DIR`` (each file's content is a model of :mod:`multipoint.record.record_format`):

- ``run.json`` (:class:`~multipoint.record.record_format.RunHeader`): the problem, the name it is registered as and its
  options, the optimiser's configuration, the seeds (``seeds``: the optimiser's and the measurements', see
  :mod:`multipoint.common.seeding`), the budget (written once, atomically);
- ``measurements.jsonl``: one line per measurement (step, joint point by name, observables, failure reason,
  wall time, the seed of its measurement context if the problem drew from it), appended, flushed and fsynced
  before the run goes on, so nothing measured is ever lost;
- ``estimates.jsonl``: the estimate of the optimum after each step (recommended controls, the estimate's own
  minimiser ``argmin`` that later recommendations average, the objective's statistics);
- ``steps.jsonl``: per step, how the point was chosen, how long each part took and how each observable's
  GP fit went (``fit``: converged, stopped at the iteration limit, or failed and why; see
  :class:`multipoint.model.gp_fit.FitReport`), the feasibility model's probability that the chosen measurement
  succeeds (``p_success``, 1 until a failure is seen) and how its classifier's fit went (``feasibility_fit``:
  lengthscales by variable, output scale, prior mean, log evidence; ``null`` while nothing is learned; see
  :mod:`multipoint.model.feasibility`), and the posterior samples its procedure failed on (``sample_failures``);
- ``stops.jsonl``: one line each time a run ended early (an error or Ctrl-C): how many measurements existed,
  the target, and why (a resumed run appends its own);
- ``exits.jsonl``: one line each time a ``multipoint run`` or ``resume`` process ended: its exit code and
  outcome, the warnings, and whether the problem put its system back as it found it (``restored``,
  ``not_restored``; see :mod:`multipoint.cli.exits`);
- ``diagnostics.jsonl`` (:mod:`multipoint.optimiser.diagnostics`) and ``verification.jsonl`` (``multipoint run
  --verify``).

Every line of the JSON-lines files carries a CRC-32 of each of its fields (``"crc"``), so a line changed after
it was written is found, with its field. Reading is strict (:func:`read_jsonl`, :func:`read_lines`,
:class:`RecordError`): a damaged line anywhere but at the very end refuses the record, naming the file, the line
and the field; the one repair is a torn last line (a crash in the middle of writing it: never completed, so
never relied on), which is cut before appending. :class:`RunRecord` is the sink of the run loop
(:mod:`multipoint.optimiser.loop`) that writes a record, from the command line and from Python alike;
:func:`read_record`
reads one back whole, checked (:class:`RecordedRun`: what ``multipoint report`` draws and
:func:`multipoint.optimiser.resuming.resume` continues).
"""

from __future__ import annotations

import json
import math
import os
import time
import warnings
import zlib
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from multipoint.record.record_format import (
    LINE_FILES,
    RECORD_FORMAT,
    RUN_FILE,
    EstimateLine,
    ExitLine,
    MeasurementLine,
    RecordError,
    RecordLine,
    RunHeader,
    StepLine,
    StopLine,
    _clean,
    jsonable,
    validate_header,
    validate_line,
)

__all__ = [
    "RECORD_FORMAT",
    "RecordError",
    "jsonable",
    "JsonLines",
    "repair_torn_tail",
    "read_jsonl",
    "read_lines",
    "write_json_atomic",
    "read_json",
    "describe_changes",
    "RunRecord",
    "append_exit",
    "load_run",
    "RecordedRun",
    "read_record",
]


def _crc(value: Any) -> int:
    """CRC-32 of a JSON value in one canonical spelling (sorted keys, no spaces)."""
    return zlib.crc32(json.dumps(value, sort_keys=True, separators=(",", ":"), allow_nan=False).encode())


class JsonLines:
    """An append-only JSON-lines file, each line flushed and fsynced before ``append`` returns.

    Each line is the record plus ``"crc"``: the CRC-32 of each field, checked by :func:`read_jsonl`. Opening
    repairs a torn last line (see :func:`repair_torn_tail`), so that appending starts on a fresh line.

    Args:
        path: the file (created if missing).
        line_type: the model of its lines (:data:`multipoint.record.record_format.LINE_FILES`): ``append`` then takes a
            line of that type, or its fields as a mapping, validated by
            :meth:`~multipoint.record.record_format.RecordLine.of`; without one, any JSON-ready mapping (a file that is
            not part of the run record).
    """

    def __init__(self, path: Path, line_type: type[RecordLine] | None = None):
        self.path = Path(path)
        self.line_type = line_type
        repair_torn_tail(self.path)
        self._fh = open(self.path, "a", encoding="utf-8")

    def append(self, record: dict | RecordLine) -> None:
        if self.line_type is not None:
            if not isinstance(record, self.line_type):
                if isinstance(record, RecordLine):
                    raise TypeError(f"{self.path}: a {type(record).__name__}, expected a {self.line_type.__name__}")
                record = self.line_type.of(**record)
            record = record.fields()
        elif isinstance(record, RecordLine):
            record = record.fields()
        # the checksums are of the fields as they will read back (JSON keys are strings, tuples lists)
        fields = jsonable(record)
        line = json.dumps({**fields, "crc": {k: _crc(v) for k, v in fields.items()}}, allow_nan=False)
        self._fh.write(line + "\n")
        self._fh.flush()
        os.fsync(self._fh.fileno())

    def close(self) -> None:
        self._fh.close()


def repair_torn_tail(path: Path) -> str | None:
    """Repair a last line that a crash left without its newline; say what was done (``None``: nothing to do).

    A complete record that lost only its newline gets it back; anything else is the unfinished start of a
    line, never completed and so never read or relied on: it is cut. Nothing that was written whole is lost.
    """
    path = Path(path)
    if not path.exists() or path.stat().st_size == 0:
        return None
    data = path.read_bytes()
    if data.endswith(b"\n"):
        return None
    keep = data.rfind(b"\n") + 1
    line_no = data.count(b"\n") + 1
    try:
        _parse_line(path, line_no, data[keep:].decode("utf-8"))
        complete = True
    except (RecordError, UnicodeDecodeError):
        complete = False
    with open(path, "r+b") as fh:
        if complete:
            fh.seek(0, os.SEEK_END)
            fh.write(b"\n")
        else:
            fh.truncate(keep)
        fh.flush()
        os.fsync(fh.fileno())
    if complete:
        return f"{path}, line {line_no}: a complete record without its newline: the newline added"
    return f"{path}, line {line_no}: torn by a crash while it was written ({len(data) - keep} bytes): cut"


def _parse_line(path: Path, line_no: int, line: str, checksums: bool = False) -> dict:
    """One record of a JSON-lines file, its checksums verified and removed; without ``checksums`` a line without
    any is accepted (records older than :data:`RECORD_FORMAT` 2)."""
    where = f"{path}, line {line_no}"
    try:
        row = json.loads(line)
    except json.JSONDecodeError as exc:
        raise RecordError(f"{where}: not valid JSON ({exc.msg} at column {exc.colno}); the record is damaged") from None
    if not isinstance(row, dict):
        raise RecordError(f"{where}: {type(row).__name__} {line[:40]!r}, expected a JSON object")
    crc = row.pop("crc", None)
    if crc is None and checksums:
        raise RecordError(
            f"{where}: field crc is missing: the run writes the checksums of every line, so this one "
            "was changed or written by something else"
        )
    if crc is None:
        return row
    if not isinstance(crc, dict):
        raise RecordError(f"{where}: field crc: {crc!r}, expected the checksum of each field")
    for k in sorted(set(row) | set(crc)):
        if k not in row:
            raise RecordError(f"{where}: field {k!r} is missing (its checksum is there): the line was changed")
        if crc.get(k) != _crc(row[k]):
            raise RecordError(
                f"{where}: field {k!r}: {json.dumps(row[k])[:80]} does not match its checksum: "
                "changed after it was written"
            )
    return row


def read_jsonl(path: Path, checksums: bool = False) -> list[dict]:
    """Records of a JSON-lines file, each a JSON object whose checksums (if it has them) match its fields, which
    are returned without them; ``[]`` if there is no file.

    ``checksums``: every line must carry its checksums (a record of :data:`RECORD_FORMAT` 2 or later).

    A torn last line (no newline: a crash while writing it) is left out, as :class:`JsonLines` cuts it.

    Raises:
        RecordError: any other line that is not a complete, unchanged record (the file, line and field).
    """
    path = Path(path)
    if not path.exists():
        return []
    try:
        text = path.read_bytes().decode("utf-8")
    except UnicodeDecodeError as exc:
        line_no = path.read_bytes()[: exc.start].count(b"\n") + 1
        raise RecordError(f"{path}, line {line_no}: not UTF-8 text; the record is damaged") from None
    lines = text.split("\n")
    tail = lines.pop()  # "" when the file ends with a newline
    out = [_parse_line(path, i, line, checksums) for i, line in enumerate(lines, start=1)]
    if tail:
        try:
            out.append(_parse_line(path, len(lines) + 1, tail, checksums))
        except RecordError:
            pass  # torn: never completed
    return out


def read_lines(path: Path, line_type: type[RecordLine], checksums: bool = False) -> list:
    """The lines of a JSON-lines file of the record as ``line_type``
    (:data:`multipoint.record.record_format.LINE_FILES`), each checked (see :func:`read_jsonl`) and validated; ``[]`` if
    there is no file.

    Raises:
        RecordError: a damaged line, or a field missing or of the wrong kind (the file, the line, the field, the
            value and what was expected).
    """
    path = Path(path)
    return [
        validate_line(line_type, row, f"{path}, line {i}") for i, row in enumerate(read_jsonl(path, checksums), start=1)
    ]


def write_json_atomic(path: Path, data: dict) -> None:
    """Write ``data`` to ``path`` durably: a temporary file, fsynced, renamed, and the directory fsynced (so the
    rename survives a power cut as well); never a half-written file."""
    path = Path(path)
    tmp = path.with_suffix(path.suffix + ".tmp")
    with open(tmp, "w", encoding="utf-8") as fh:
        json.dump(_clean(data), fh, indent=2)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def read_json(path: Path) -> dict:
    """A JSON object from ``path``.

    Raises:
        RecordError: missing, not JSON (names the line and column) or not an object.
    """
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise RecordError(f"{path}: no such file") from None
    except UnicodeDecodeError:
        raise RecordError(f"{path}: not UTF-8 text; the record is damaged") from None
    except json.JSONDecodeError as exc:
        raise RecordError(
            f"{path}, line {exc.lineno}: not valid JSON ({exc.msg} at column {exc.colno}); the record is damaged"
        ) from None
    if not isinstance(data, dict):
        raise RecordError(f"{path}: {type(data).__name__}, expected a JSON object")
    return data


def describe_changes(recorded: Any, now: Any, where: str = "") -> list[str]:
    """How ``now`` differs from ``recorded`` (JSON-like values), one ``"path: recorded X, now Y"`` per change."""
    if isinstance(recorded, dict) and isinstance(now, dict):
        out = []
        for k in list(recorded) + [k for k in now if k not in recorded]:
            key = f"{where}.{k}" if where else str(k)
            if k not in now:
                out.append(f"{key}: recorded {json.dumps(recorded[k])}, now absent")
            elif k not in recorded:
                out.append(f"{key}: not recorded, now {json.dumps(now[k])}")
            else:
                out += describe_changes(recorded[k], now[k], key)
        return out
    if isinstance(recorded, list) and isinstance(now, list) and len(recorded) == len(now):
        return [c for i, (a, b) in enumerate(zip(recorded, now)) for c in describe_changes(a, b, f"{where}[{i}]")]
    same = (
        recorded == now
        and type(recorded) is type(now)
        or (
            isinstance(recorded, (int, float))
            and isinstance(now, (int, float))
            and not isinstance(recorded, bool)
            and not isinstance(now, bool)
            and float(recorded) == float(now)
        )
    )
    return [] if same else [f"{where}: recorded {json.dumps(recorded)}, now {json.dumps(now)}"]


class RunRecord:
    """Sink of the run loop that writes the durable record to ``run_dir``, the same from the command line and
    from Python.

    ``run.json`` is written when the run starts, unless it exists (a resumed run keeps the first one). It
    records the name the problem is registered as and its options when the problem was built by
    :func:`multipoint.contract.registry.make_problem` (as ``multipoint run`` builds it), so that ``multipoint resume``
    and
    :func:`multipoint.resume` can rebuild it; a problem built otherwise is recorded with ``problem_name`` null
    (the record can be reported; resuming it needs the problem passed in), unless ``problem_name`` says how.

    Args:
        run_dir: created if missing.
        problem_name: the registered name that rebuilds the problem with ``problem_options`` (default: what
            :func:`~multipoint.contract.registry.make_problem` recorded on the problem, if it built it).
        problem_options: with ``problem_name``: its options (default ``{}``).
    """

    def __init__(self, run_dir: str | Path, *, problem_name: str | None = None, problem_options: dict | None = None):
        if problem_options is not None and problem_name is None:
            raise ValueError("problem_options without problem_name: expected the registered name they are options of")
        self.dir = Path(run_dir)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.problem_name, self.problem_options = problem_name, problem_options
        self.measurements = JsonLines(self.dir / "measurements.jsonl", MeasurementLine)
        self.estimates = JsonLines(self.dir / "estimates.jsonl", EstimateLine)
        self.steps = JsonLines(self.dir / "steps.jsonl", StepLine)
        self._names: tuple[str, ...] = ()
        self._obs: tuple[str, ...] = ()
        self._controls: tuple[str, ...] = ()

    def header(self, info: dict) -> RunHeader:
        """``run.json`` of a run that starts with ``info`` (what :func:`multipoint.optimiser.loop.run_loop` tells its
        sinks: ``problem``, ``config``, ``seeds``, ``n_measurements``, ``resumed_from``, ``registration``,
        ``known_optimum``).

        Options that JSON cannot hold (of a factory that declares none) cannot rebuild the problem: it is then
        recorded as not registered (``problem_name`` null), with a warning.
        """
        name, options = self.problem_name, self.problem_options
        if name is None and info.get("registration") is not None:
            name, options = info["registration"]["name"], info["registration"]["options"]
        if name is not None:
            try:
                options = jsonable(dict(options or {}))
            except (TypeError, ValueError) as exc:
                warnings.warn(
                    f"problem {name!r}: options {options!r}: {exc}: the run record cannot keep them, so it "
                    "records the problem as not rebuildable (problem_name null); resume it with "
                    "multipoint.resume(run_dir, problem=...)",
                    stacklevel=2,
                )
                name = None
        fields = dict(
            record_format=RECORD_FORMAT,
            created=time.time(),
            problem_name=name,
            problem_options=options if name is not None else None,
            n_measurements=info["n_measurements"],
            known_optimum=info.get("known_optimum"),
            problem=info["problem"],
            config=info["config"],
            seeds=info.get("seeds"),
            resumed_from=info.get("resumed_from"),
        )
        return validate_header(jsonable(fields), f"{self.dir / RUN_FILE} (to be written)")

    def on_start(self, info: dict) -> None:
        prob = info["problem"]
        self._names = tuple(v["name"] for v in prob["domain"])
        self._controls = tuple(v["name"] for v in prob["domain"] if v["role"] == "control")
        self._obs = tuple(prob["observables"])
        path = self.dir / RUN_FILE
        if not path.exists():
            write_json_atomic(path, self.header(info).fields())

    def on_step(self, report) -> None:
        reason = report.reason if report.reason is None or isinstance(report.reason, str) else str(report.reason)
        measurement = MeasurementLine.of(
            step=report.step,
            point=dict(zip(self._names, report.point.tolist())),
            values=dict(zip(self._obs, report.values.tolist())),
            reason=reason,
            time=report.wall_time,
            measure_seconds=report.measure_time,
            model_state=report.model_state,
            measurement_seed=report.measurement_seed,
        )
        info = report.info
        try:
            estimate = (
                None
                if report.estimate is None
                else EstimateLine.of(step=report.step, **report.estimate.as_dict(self._controls))
            )
            step = StepLine.of(
                step=report.step,
                kind=info.kind,
                acquisition=info.acquisition_value,
                timings=info.timings,
                predicted_mean=info.predicted_mean,
                predicted_std=info.predicted_std,
                fit=None
                if info.fit_report is None
                else [dict(asdict(r), observable=self._obs[r.observable]) for r in info.fit_report],
                p_success=info.p_success,
                feasibility_fit=info.feasibility_fit,
                samples=info.n_samples,
                sample_failures=info.sample_failures,
            )
        except (RecordError, TypeError):
            self.measurements.append(measurement)  # a line that cannot be written never costs a measurement
            raise
        # The estimate first: a crash after the measurement's line can then never lose the estimate the resumed
        # run's recommendations need; one made for a measurement that was not recorded is ignored on resume
        # (read_record) and made again, so it may appear twice.
        if estimate is not None:
            self.estimates.append(estimate)
        self.measurements.append(measurement)
        self.steps.append(step)

    def on_end(self, result) -> None:
        if result.estimate is not None:
            self.estimates.append(
                dict(step=int(result.X.shape[0]), final=True, **result.estimate.as_dict(self._controls))
            )
        self._close()

    def on_stop(self, stop) -> None:
        """The run ended early (:class:`multipoint.optimiser.steps.RunStop`): say why in ``stops.jsonl``."""
        stops = JsonLines(self.dir / "stops.jsonl", StopLine)
        stops.append(dict(asdict(stop), time=time.time()))
        stops.close()
        self._close()

    def _close(self) -> None:
        for f in (self.measurements, self.estimates, self.steps):
            f.close()


def append_exit(run_dir: str | Path, entry: dict) -> None:
    """Append how a run or resume process ended to ``exits.jsonl`` (an
    :class:`~multipoint.record.record_format.ExitLine`
    without its ``time``: exit code, outcome, warnings, restored)."""
    exits = JsonLines(Path(run_dir) / "exits.jsonl", ExitLine)
    exits.append(dict(entry, time=time.time()))
    exits.close()


def load_run(run_dir: str | Path) -> RunHeader:
    """``run.json`` of a record, checked, of any record format from 1 on.

    Raises:
        RecordError: missing, damaged, or a field missing or of the wrong kind (names the file and the field).
    """
    where = Path(run_dir) / RUN_FILE
    return validate_header(read_json(where), str(where))


@dataclass
class RecordedRun:
    """A run record read back whole, every file and line checked: what ``multipoint report`` draws and a resumed
    run continues (:meth:`multipoint.optimiser.loop.Solver.restore`).

    Attributes:
        dir: the run directory; header: its ``run.json``.
        lines: every line of every JSON-lines file, by file name (:data:`multipoint.record.record_format.LINE_FILES`;
            ``[]`` for a file that does not exist), as written (a torn last line left out).
        X: ``(n, d)`` the measured joint points, in the order of ``header.problem.domain``; Y: ``(n, m)`` the
            observables (NaN: failed); reasons: ``n`` entries, why each failed (``None``: it did not).
        model_state: the model's warm-start state recorded with the last measurement (``None``: none).
        argmins: ``[(measurements, (dc,) minimiser)]`` of the estimates a continuing run would have made before the
            ``n`` measurements (not one made for a measurement that was not recorded, nor a final one).
        measurement_seeds: per measurement, the seed of the context it drew from (``None``: none drawn);
            ``None`` for a record older than the field.
    """

    dir: Path
    header: RunHeader
    lines: dict[str, list]
    X: Tensor
    Y: Tensor
    reasons: list[str | None]
    model_state: list | None
    argmins: list[tuple[int, Tensor]]
    measurement_seeds: list[int | None] | None

    @property
    def n_measured(self) -> int:
        """Measurements recorded, failed ones included."""
        return int(self.X.shape[0])

    @property
    def measurements(self) -> list[MeasurementLine]:
        return self.lines["measurements.jsonl"]

    @property
    def steps(self) -> list[StepLine]:
        return self.lines["steps.jsonl"]

    @property
    def estimates(self) -> list[EstimateLine]:
        return self.lines["estimates.jsonl"]


def read_record(run_dir: str | Path) -> RecordedRun:
    """The record of ``run_dir``, read and checked whole; nothing is changed.

    Checks, beyond each line's checksums and fields (:func:`read_lines`; every line of a record of format 2 on
    must carry its checksums): every measurement's point within its variable's bounds, its observables those
    recorded, its step next in sequence (none lost or recorded twice); steps and estimates at most one past the
    measurements, each step once and in order; every estimate's minimiser a number for each control.

    Raises:
        RecordError: anything damaged, missing or inconsistent (names the file, the line and the field).
    """
    run_dir = Path(run_dir)
    header = load_run(run_dir)
    measured = read_lines(run_dir / "measurements.jsonl", MeasurementLine, header.checksums)
    X, Y, reasons = _check_measurements(run_dir / "measurements.jsonl", measured, header)  # first: the data
    lines = {
        name: measured if model is MeasurementLine else read_lines(run_dir / name, model, header.checksums)
        for name, model in LINE_FILES.items()
    }
    n = int(X.shape[0])
    _check_step_lines(run_dir, lines, n)
    return RecordedRun(
        run_dir,
        header,
        lines,
        X,
        Y,
        reasons,
        model_state=measured[-1].model_state if measured else None,
        argmins=_argmins(run_dir / "estimates.jsonl", lines["estimates.jsonl"], header.control_names, n),
        measurement_seeds=[m.measurement_seed for m in measured] if all(m.seed_recorded for m in measured) else None,
    )


def _check_measurements(
    path: Path, rows: list[MeasurementLine], header: RunHeader
) -> tuple[Tensor, Tensor, list[str | None]]:
    """Joint points ``(n, d)``, observables ``(n, m)`` (NaN for failures) and reasons of checked lines."""
    domain, observables = header.problem.domain, header.problem.observables
    names = header.variable_names
    for i, r in enumerate(rows):
        where = f"{path}, line {i + 1}"
        if r.step != i:
            raise RecordError(
                f"{where}: field step: {r.step}, expected {i} (the steps run 0, 1, 2, ... in order: a "
                "measurement was lost or recorded twice)"
            )
        for key, expected in (("point", names), ("values", observables)):
            if set(getattr(r, key)) != set(expected):
                raise RecordError(f"{where}: field {key}: {sorted(getattr(r, key))}, expected the names {expected}")
        for v in domain:
            x, lo, hi = r.point[v.name], v.lower, v.upper
            slack = 1e-9 * (hi - lo)  # as MultipointBAX checks points
            if not lo - slack <= x <= hi + slack:
                raise RecordError(
                    f"{where}: field point.{v.name}: {json.dumps(x)}, expected a number within [{lo}, {hi}]"
                )
    X = torch.tensor([[r.point[k] for k in names] for r in rows], dtype=torch.float64).reshape(-1, len(names))
    Y = torch.tensor(
        [[math.nan if r.values[k] is None else r.values[k] for k in observables] for r in rows], dtype=torch.float64
    ).reshape(-1, len(observables))
    return X, Y, [r.reason for r in rows]


def _check_step_lines(run_dir: Path, lines: dict[str, list], n_measured: int) -> None:
    """``steps.jsonl`` and ``estimates.jsonl`` agree with ``n_measured`` measurements: every step recorded at most
    once, none beyond the measurements (more would mean measurements were lost)."""
    for name, at_most in (("steps.jsonl", n_measured - 1), ("estimates.jsonl", n_measured)):
        path = run_dir / name
        last = -1
        for i, r in enumerate(lines[name], start=1):
            if r.step > at_most:
                raise RecordError(
                    f"{path}, line {i}: field step: {r.step}, expected at most {at_most}: "
                    f"measurements.jsonl holds {n_measured} measurements (some were lost?)"
                )
            if name == "steps.jsonl" and r.step <= last:
                raise RecordError(
                    f"{path}, line {i}: field step: {r.step} after {last}, expected each step once, in order"
                )
            last = r.step


def _argmins(
    path: Path, rows: list[EstimateLine], control_names: list[str], n_measured: int
) -> list[tuple[int, Tensor]]:
    """The minimiser ``(dc,)`` of each estimate a continuing run would have made before ``n_measured``
    measurements, with the measurement count it was made at (what
    :meth:`multipoint.optimiser.bax.MultipointBAX.restore_argmins` takes). Records written before estimates kept their
    ``argmin`` recommended the minimiser itself, as ``controls``."""
    out = []
    for i, r in enumerate(rows, start=1):
        argmin = r.argmin if r.argmin is not None else r.controls
        if set(argmin) != set(control_names):
            raise RecordError(
                f"{path}, line {i}: field {'argmin' if r.argmin is not None else 'controls'}: "
                f"{sorted(argmin)}, expected a number for each of {control_names}"
            )
        if r.step < n_measured and not r.final:
            out.append((r.step, torch.tensor([argmin[k] for k in control_names], dtype=torch.float64)))
    return out
