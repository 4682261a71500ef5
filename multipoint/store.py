"""The durable run record: a directory that survives a crash.

Layout of ``RUN_DIR``:

- ``run.json``: problem description and options, optimiser configuration, the seeds (``seeds``: the
  optimiser's and the measurements', see :mod:`multipoint.seeding`), budget (written once, atomically);
- ``measurements.jsonl``: one line per measurement (step, joint point by name, observables, failure reason,
  wall time, the seed of its measurement context if the problem drew from it), appended, flushed and fsynced
  before the run goes on, so nothing measured is ever lost;
- ``estimates.jsonl``: the estimate of the optimum after each step (recommended controls, the estimate's own
  minimiser ``argmin`` that later recommendations average, the objective's statistics);
- ``steps.jsonl``: per step, how the point was chosen, how long each part took and how each observable's
  GP fit went (``fit``: converged, stopped at the iteration limit, or failed and why; see
  :class:`multipoint.gp_fit.FitReport`), the feasibility model's probability that the chosen measurement
  succeeds (``p_success``, 1 until a failure is seen) and how its classifier's fit went (``feasibility_fit``:
  lengthscales by variable, output scale, prior mean, log evidence; ``null`` while nothing is learned; see
  :mod:`multipoint.feasibility`);
- ``stops.jsonl``: one line each time a run ended early (an error or Ctrl-C): how many measurements existed,
  the target, and why (a resumed run appends its own);
- ``exits.jsonl``: one line each time a run or resume process ended: its exit code and outcome, the
  warnings, and whether the problem put its system back as it found it (``restored``, ``not_restored``;
  see :mod:`multipoint.exits`).

Every line of the JSON-lines files carries a CRC-32 of each of its fields (``"crc"``), so a line changed after
it was written is found, with its field. Reading is strict (:func:`read_jsonl`, :class:`RecordError`): a
damaged line anywhere but at the very end refuses the record, naming the file, the line and the field; the
one repair is a torn last line (a crash in the middle of writing it: never completed, so never relied on),
which is cut before appending. The record is a sink of the run loop (:mod:`multipoint.loop`);
:func:`load_run` (``run.json``), :func:`load_measurements` and :func:`load_argmins` read it back, checked.
"""

from __future__ import annotations

import json
import math
import os
import time
import zlib
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch
from torch import Tensor


def _clean(v: Any) -> Any:
    """JSON-safe: NaN/inf become None, tensors become lists."""
    if isinstance(v, Tensor):
        v = v.tolist()
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    return v


RECORD_FORMAT = 2
"""``run.json``'s ``record_format``: from 2 on, every JSON line of the record carries its checksums."""


class RecordError(ValueError):
    """A damaged run record: the message names the file, the line and the field, and what was expected."""


def _crc(value: Any) -> int:
    """CRC-32 of a JSON value in one canonical spelling (sorted keys, no spaces)."""
    return zlib.crc32(json.dumps(value, sort_keys=True, separators=(",", ":"), allow_nan=False).encode())


def jsonable(value: Any) -> Any:
    """``value`` as the record holds it once read back: NaN/inf as None, tensors and tuples as lists."""
    return json.loads(json.dumps(_clean(value), allow_nan=False))


class JsonLines:
    """An append-only JSON-lines file, each record flushed and fsynced before ``append`` returns.

    Each line is the record plus ``"crc"``: the CRC-32 of each field, checked by :func:`read_jsonl`. Opening
    repairs a torn last line (see :func:`repair_torn_tail`), so that appending starts on a fresh line.
    """

    def __init__(self, path: Path):
        self.path = Path(path)
        repair_torn_tail(self.path)
        self._fh = open(self.path, "a", encoding="utf-8")

    def append(self, record: dict) -> None:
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
        raise RecordError(f"{where}: field crc is missing: the run writes the checksums of every line, so this one "
                          "was changed or written by something else")
    if crc is None:
        return row
    if not isinstance(crc, dict):
        raise RecordError(f"{where}: field crc: {crc!r}, expected the checksum of each field")
    for k in sorted(set(row) | set(crc)):
        if k not in row:
            raise RecordError(f"{where}: field {k!r} is missing (its checksum is there): the line was changed")
        if crc.get(k) != _crc(row[k]):
            raise RecordError(f"{where}: field {k!r}: {json.dumps(row[k])[:80]} does not match its checksum: "
                              "changed after it was written")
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
        raise RecordError(f"{path}, line {exc.lineno}: not valid JSON ({exc.msg} at column {exc.colno}); "
                          "the record is damaged") from None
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
    same = recorded == now and type(recorded) is type(now) or (
        isinstance(recorded, (int, float)) and isinstance(now, (int, float)) and not isinstance(recorded, bool)
        and not isinstance(now, bool) and float(recorded) == float(now))
    return [] if same else [f"{where}: recorded {json.dumps(recorded)}, now {json.dumps(now)}"]


class RunRecord:
    """Sink of the run loop that writes the durable record to ``run_dir``.

    Args:
        run_dir: created if missing.
        metadata: extra JSON-ready fields for ``run.json`` (e.g. the problem name and its options).
    """

    def __init__(self, run_dir: str | Path, metadata: dict | None = None):
        self.dir = Path(run_dir)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.metadata = dict(metadata or {})
        self.measurements = JsonLines(self.dir / "measurements.jsonl")
        self.estimates = JsonLines(self.dir / "estimates.jsonl")
        self.steps = JsonLines(self.dir / "steps.jsonl")
        self._names: tuple[str, ...] = ()
        self._obs: tuple[str, ...] = ()
        self._controls: tuple[str, ...] = ()

    def on_start(self, info: dict) -> None:
        prob = info["problem"]
        self._names = tuple(v["name"] for v in prob["domain"])
        self._controls = tuple(v["name"] for v in prob["domain"] if v["role"] == "control")
        self._obs = tuple(prob["observables"])
        path = self.dir / "run.json"
        if not path.exists():
            write_json_atomic(path, {**self.metadata, **info, "record_format": RECORD_FORMAT, "created": time.time()})

    def on_step(self, report) -> None:
        # The estimate first: a crash after the measurement's line can then never lose the estimate the resumed
        # run's recommendations need; one made for a measurement that was not recorded is ignored on resume
        # (load_argmins) and made again, so it may appear twice.
        if report.estimate is not None:
            self.estimates.append(dict(step=report.step, **report.estimate.as_dict(self._controls)))
        self.measurements.append(dict(
            step=report.step, point=dict(zip(self._names, report.point.tolist())),
            values=dict(zip(self._obs, report.values.tolist())), reason=report.reason,
            time=report.wall_time, measure_seconds=report.measure_time, model_state=report.model_state,
            measurement_seed=report.measurement_seed))
        info = report.info
        self.steps.append(dict(step=report.step, kind=info.kind, acquisition=info.acquisition_value,
                               timings=info.timings,
                               predicted_mean=None if info.predicted_mean is None else info.predicted_mean.tolist(),
                               predicted_std=None if info.predicted_std is None else info.predicted_std.tolist(),
                               fit=None if info.fit_report is None else [
                                   dict(asdict(r), observable=self._obs[r.observable]) for r in info.fit_report],
                               p_success=info.p_success, feasibility_fit=info.feasibility_fit,
                               samples=info.n_samples, sample_failures=info.sample_failures))

    def on_end(self, result) -> None:
        if result.estimate is not None:
            self.estimates.append(dict(step=int(result.X.shape[0]), final=True,
                                       **result.estimate.as_dict(self._controls)))
        self._close()

    def on_stop(self, stop) -> None:
        """The run ended early (:class:`multipoint.steps.RunStop`): say why in ``stops.jsonl``."""
        stops = JsonLines(self.dir / "stops.jsonl")
        stops.append(dict(asdict(stop), time=time.time()))
        stops.close()
        self._close()

    def _close(self) -> None:
        for f in (self.measurements, self.estimates, self.steps):
            f.close()


def recorded_measurement_seeds(run_dir: str | Path) -> list[int | None] | None:
    """Per recorded measurement, the seed of the context it drew its randomness from (``None``: it drew none);
    ``None`` for a record made before measurements recorded it."""
    rows = read_jsonl(Path(run_dir) / "measurements.jsonl")
    if any("measurement_seed" not in r for r in rows):
        return None
    return [r["measurement_seed"] for r in rows]


def append_exit(run_dir: str | Path, entry: dict) -> None:
    """Append how a run or resume process ended to ``exits.jsonl`` (exit code, outcome, warnings, restored)."""
    exits = JsonLines(Path(run_dir) / "exits.jsonl")
    exits.append(dict(entry, time=time.time()))
    exits.close()


def _number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _field(meta: dict, path: str, kind: type | tuple, where: str) -> Any:
    value: Any = meta
    for k in path.split("."):
        if not isinstance(value, dict) or k not in value:
            raise RecordError(f"{where}: field {path} is missing; the record is damaged")
        value = value[k]
    if not isinstance(value, kind) or isinstance(value, bool) and kind is int:
        raise RecordError(f"{where}: field {path}: {json.dumps(value)[:60]}, expected {getattr(kind, '__name__', kind)}")
    return value


def load_run(run_dir: str | Path) -> dict:
    """``run.json`` of a record, checked: the problem's name and options, the configuration, the budget, and the
    domain and observables the measurements are read against.

    Raises:
        RecordError: missing, damaged, or a field missing or of the wrong kind (names the file and the field).
    """
    where = Path(run_dir) / "run.json"
    meta = read_json(where)
    _field(meta, "problem_name", str, where)
    _field(meta, "config", dict, where)
    if _field(meta, "n_measurements", int, where) < 1:
        raise RecordError(f"{where}: field n_measurements: {meta['n_measurements']}, expected at least 1")
    if not isinstance(meta.get("problem_options", {}), dict):
        raise RecordError(f"{where}: field problem_options: {meta['problem_options']!r}, expected an object")
    domain = _field(meta, "problem.domain", list, where)
    for i, v in enumerate(domain):
        if not (isinstance(v, dict) and isinstance(v.get("name"), str) and v.get("role") in ("control", "measurement")
                and _number(v.get("lower")) and _number(v.get("upper")) and v["lower"] < v["upper"]):
            raise RecordError(f"{where}: field problem.domain[{i}]: {json.dumps(v)[:80]}, expected a variable with "
                              "name, role (control or measurement) and finite lower < upper")
    observables = _field(meta, "problem.observables", list, where)
    if not observables or not all(isinstance(o, str) for o in observables):
        raise RecordError(f"{where}: field problem.observables: {observables!r}, expected a list of names")
    return meta


def last_model_state(run_dir: str | Path) -> list | None:
    """The model's warm-start state recorded with the last measurement (``None`` if none was recorded)."""
    rows = read_jsonl(Path(run_dir) / "measurements.jsonl")
    return rows[-1].get("model_state") if rows else None


def load_measurements(run_dir: str | Path, domain: list[dict], observable_names: list[str], checksums: bool = False
                      ) -> tuple[Tensor, Tensor, list[str | None]]:
    """Joint points ``(n, d)``, observables ``(n, m)`` (NaN for failures) and reasons from a record, checked.

    Args:
        domain: the recorded variables (``run.json``'s ``problem.domain``: name, lower, upper).
        checksums: every line must carry its checksums (see :func:`read_jsonl`).

    Raises:
        RecordError: a line that is damaged (see :func:`read_jsonl`), lacks a field, holds a point that is not
            a number within its variable's bounds, a value that is neither a number nor null, or a step out of
            sequence (a measurement lost or recorded twice); the message names the file, the line and the field.
    """
    path = Path(run_dir) / "measurements.jsonl"
    rows = read_jsonl(path, checksums)
    for i, r in enumerate(rows):
        where = f"{path}, line {i + 1}"
        for key in ("step", "point", "values", "reason"):
            if key not in r:
                raise RecordError(f"{where}: field {key} is missing; expected step, point, values and reason")
        if r["step"] != i or isinstance(r["step"], bool):
            raise RecordError(f"{where}: field step: {json.dumps(r['step'])}, expected {i} (the steps run 0, 1, 2, ..."
                              " in order: a measurement was lost or recorded twice)")
        for key, names in (("point", [v["name"] for v in domain]), ("values", observable_names)):
            if not isinstance(r[key], dict) or set(r[key]) != set(names):
                got = sorted(r[key]) if isinstance(r[key], dict) else json.dumps(r[key])[:60]
                raise RecordError(f"{where}: field {key}: {got}, expected the names {names}")
        for v in domain:
            x, lo, hi = r["point"][v["name"]], v["lower"], v["upper"]
            slack = 1e-9 * (hi - lo)  # as MultipointBAX checks points
            if not (_number(x) and lo - slack <= x <= hi + slack):
                raise RecordError(f"{where}: field point.{v['name']}: {json.dumps(x)}, expected a number within "
                                  f"[{lo}, {hi}]")
        for k in observable_names:
            if not (r["values"][k] is None or _number(r["values"][k])):
                raise RecordError(f"{where}: field values.{k}: {json.dumps(r['values'][k])}, expected a number "
                                  "(or null for a failed measurement)")
        if not (r["reason"] is None or isinstance(r["reason"], str)):
            raise RecordError(f"{where}: field reason: {json.dumps(r['reason'])[:60]}, expected a text or null")
    names = [v["name"] for v in domain]
    X = torch.tensor([[r["point"][k] for k in names] for r in rows], dtype=torch.float64).reshape(-1, len(names))
    Y = torch.tensor([[float("nan") if r["values"][k] is None else r["values"][k] for k in observable_names]
                      for r in rows], dtype=torch.float64).reshape(-1, len(observable_names))
    return X, Y, [r["reason"] for r in rows]


def check_step_lines(run_dir: str | Path, n_measured: int) -> None:
    """``steps.jsonl`` and ``estimates.jsonl`` agree with ``n_measured`` measurements: every step recorded at most
    once, none beyond the measurements (more would mean measurements were lost).

    Raises:
        RecordError: naming the file, the line and the step.
    """
    for name, at_most in (("steps.jsonl", n_measured - 1), ("estimates.jsonl", n_measured)):
        path = Path(run_dir) / name
        last = -1
        for i, r in enumerate(read_jsonl(path), start=1):
            step = r.get("step")
            if not isinstance(step, int) or isinstance(step, bool) or step > at_most:
                raise RecordError(f"{path}, line {i}: field step: {json.dumps(step)}, expected at most {at_most}: "
                                  f"measurements.jsonl holds {n_measured} measurements (some were lost?)")
            if name == "steps.jsonl" and step <= last:
                raise RecordError(f"{path}, line {i}: field step: {step} after {last}, expected each step once, "
                                  "in order")
            last = step


def load_argmins(run_dir: str | Path, control_names: list[str], n_measured: int | None = None
                 ) -> list[tuple[int, Tensor]]:
    """The minimiser ``(dc,)`` found by each recorded estimate, with the measurement count it was made at.

    What :meth:`multipoint.bax.MultipointBAX.restore_argmins` takes on resume. Records written before estimates
    kept their ``argmin`` recommended the minimiser itself, as ``controls``. With ``n_measured`` (the recorded
    measurements), only the estimates a continuing run would have made before them: not those made for a
    measurement that was not recorded, nor a finished run's final one, which the resumed run makes again.

    Raises:
        RecordError: a damaged line, or one without a finite minimiser for each control.
    """
    path = Path(run_dir) / "estimates.jsonl"
    out = []
    for i, r in enumerate(read_jsonl(path), start=1):
        argmin = r.get("argmin") or r.get("controls")
        if not (isinstance(argmin, dict) and all(_number(argmin.get(k)) for k in control_names)
                and isinstance(r.get("step"), int)):
            raise RecordError(f"{path}, line {i}: fields step and argmin: {json.dumps(r.get('step'))}, "
                              f"{json.dumps(argmin)[:80]}, expected a step and a number for each of {control_names}")
        if n_measured is None or (r["step"] < n_measured and not r.get("final")):
            out.append((r["step"], torch.tensor([argmin[k] for k in control_names], dtype=torch.float64)))
    return out
