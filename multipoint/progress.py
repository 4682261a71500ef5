"""A plain-text progress sink for the console: one line per measurement.

Shows the measurement count, how the point was chosen, the current estimate with its spread over posterior
samples, any failure reason, and the step time, so an operator can follow a run without a viewer.
"""

from __future__ import annotations

import sys
import time
from typing import TextIO


def _fmt(v: float) -> str:
    return "nan" if v != v else f"{v:.4g}"


class ProgressPrinter:
    """Prints ``[ step/total] kind  estimate ± spread  controls  step time`` lines to ``stream``."""

    def __init__(self, total: int, control_names: tuple[str, ...], stream: TextIO | None = None):
        self.total = total
        self.control_names = control_names
        self.stream = stream or sys.stderr
        self._t = time.perf_counter()

    def on_start(self, info: dict) -> None:
        done = info.get("resumed_from", 0)
        where = f", resuming after {done} measurements" if done else ""
        print(f"multipoint: {info['problem']['name']}: {self.total} measurements{where}", file=self.stream, flush=True)

    def on_step(self, report) -> None:
        now = time.perf_counter()
        dt, self._t = now - self._t, now
        width = len(str(self.total))
        line = f"[{report.step + 1:>{width}}/{self.total}] {report.info.kind:<7}"
        est = report.estimate
        if est is not None:
            ctl = " ".join(f"{n}={v:.4g}" for n, v in zip(self.control_names, est.controls.tolist()))
            line += f" objective {_fmt(est.objective_mean)} ± {_fmt(est.objective_std)}  at {ctl}"
        if report.reason:
            line += f"  FAILED: {report.reason}"
        line += f"  ({dt:.2f} s)"
        print(line, file=self.stream, flush=True)
