"""The durable run record: a directory that survives a crash.

Layout of ``RUN_DIR``:

- ``run.json``: problem description, optimiser configuration, seed, budget (written once, atomically);
- ``measurements.jsonl``: one line per measurement (step, joint point by name, observables, failure reason,
  wall time), appended, flushed and fsynced before the run goes on, so nothing measured is ever lost;
- ``estimates.jsonl``: the estimate of the optimum after each step (recommended controls, the estimate's own
  minimiser ``argmin`` that later recommendations average, the objective's statistics);
- ``steps.jsonl``: per step, how the point was chosen and how long each part took;
- ``stops.jsonl``: one line each time a run ended early (an error or Ctrl-C): how many measurements existed,
  the target, and why (a resumed run appends its own).

The record is a sink of the run loop (:mod:`multipoint.loop`); :func:`load_measurements` and
:func:`load_argmins` read it back.
"""

from __future__ import annotations

import json
import math
import os
import time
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


class JsonLines:
    """An append-only JSON-lines file, each record flushed and fsynced before ``append`` returns."""

    def __init__(self, path: Path):
        self.path = Path(path)
        _drop_torn_tail(self.path)
        self._fh = open(self.path, "a", encoding="utf-8")

    def append(self, record: dict) -> None:
        self._fh.write(json.dumps(_clean(record), allow_nan=False) + "\n")
        self._fh.flush()
        os.fsync(self._fh.fileno())

    def close(self) -> None:
        self._fh.close()


def _drop_torn_tail(path: Path) -> None:
    """Cut a last line that a crash left without its newline, so appending starts on a fresh line."""
    if not path.exists() or path.stat().st_size == 0:
        return
    data = path.read_bytes()
    if data.endswith(b"\n"):
        return
    keep = data.rfind(b"\n") + 1
    with open(path, "r+b") as fh:
        fh.truncate(keep)
        fh.flush()
        os.fsync(fh.fileno())


def read_jsonl(path: Path) -> list[dict]:
    """Records of a JSON-lines file; a torn last line (a crash mid-write) is ignored."""
    out = []
    path = Path(path)
    if not path.exists():
        return out
    for line in path.read_text(encoding="utf-8").splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            break
    return out


def write_json_atomic(path: Path, data: dict) -> None:
    """Write ``data`` to ``path`` via a temporary file and rename (never a half-written file)."""
    path = Path(path)
    tmp = path.with_suffix(path.suffix + ".tmp")
    with open(tmp, "w", encoding="utf-8") as fh:
        json.dump(_clean(data), fh, indent=2)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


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
            write_json_atomic(path, {**self.metadata, **info, "created": time.time()})

    def on_step(self, report) -> None:
        self.measurements.append(dict(
            step=report.step, point=dict(zip(self._names, report.point.tolist())),
            values=dict(zip(self._obs, report.values.tolist())), reason=report.reason,
            time=report.wall_time, measure_seconds=report.measure_time, model_state=report.model_state))
        info = report.info
        self.steps.append(dict(step=report.step, kind=info.kind, acquisition=info.acquisition_value,
                               timings=info.timings,
                               predicted_mean=None if info.predicted_mean is None else info.predicted_mean.tolist(),
                               predicted_std=None if info.predicted_std is None else info.predicted_std.tolist()))
        if report.estimate is not None:
            self.estimates.append(dict(step=report.step, **report.estimate.as_dict(self._controls)))

    def on_end(self, result) -> None:
        if result.estimate is not None:
            self.estimates.append(dict(step=int(result.X.shape[0]), final=True,
                                       **result.estimate.as_dict(self._controls)))
        self._close()

    def on_stop(self, stop) -> None:
        """The run ended early (:class:`multipoint.loop.RunStop`): say why in ``stops.jsonl``."""
        stops = JsonLines(self.dir / "stops.jsonl")
        stops.append(dict(asdict(stop), time=time.time()))
        stops.close()
        self._close()

    def _close(self) -> None:
        for f in (self.measurements, self.estimates, self.steps):
            f.close()


def last_model_state(run_dir: str | Path) -> list | None:
    """The model's warm-start state recorded with the last measurement (``None`` if none was recorded)."""
    rows = read_jsonl(Path(run_dir) / "measurements.jsonl")
    return rows[-1].get("model_state") if rows else None


def load_measurements(run_dir: str | Path, variable_names: list[str], observable_names: list[str]
                      ) -> tuple[Tensor, Tensor, list[str | None]]:
    """Joint points ``(n, d)``, observables ``(n, m)`` (NaN for failures) and reasons from a record."""
    rows = read_jsonl(Path(run_dir) / "measurements.jsonl")
    X = torch.tensor([[r["point"][k] for k in variable_names] for r in rows], dtype=torch.float64).reshape(
        -1, len(variable_names))
    Y = torch.tensor([[float("nan") if r["values"][k] is None else r["values"][k] for k in observable_names]
                      for r in rows], dtype=torch.float64).reshape(-1, len(observable_names))
    return X, Y, [r.get("reason") for r in rows]


def load_argmins(run_dir: str | Path, control_names: list[str]) -> list[tuple[int, Tensor]]:
    """The minimiser ``(dc,)`` found by each recorded estimate, with the measurement count it was made at.

    What :meth:`multipoint.bax.MultipointBAX.restore_argmins` takes on resume. Records written before estimates
    kept their ``argmin`` recommended the minimiser itself, as ``controls``.
    """
    rows = read_jsonl(Path(run_dir) / "estimates.jsonl")
    return [(int(r["step"]), torch.tensor([(r.get("argmin") or r["controls"])[k] for k in control_names],
                                          dtype=torch.float64)) for r in rows]
