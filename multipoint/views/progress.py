"""Console progress of a run: a live bar on a terminal, one line per measurement otherwise.

Shows the measurement count, how the point was chosen, the current estimate with its spread over posterior
samples, any failure reason (of the measurement, or of the step's GP fit), the step time and the time left,
so an operator can follow a run without a viewer. On a terminal the bar is redrawn in place (failures and the
initial design still get their own
lines, so nothing is lost from the scrollback); when the stream is a file or a pipe (a log, CI) every
measurement is one line.
"""

from __future__ import annotations

import shutil
import sys
import time
from typing import TextIO

from multipoint.contract.problem import ObjectiveDisplay


def _duration(seconds: float) -> str:
    s = int(round(seconds))
    if s < 60:
        return f"{s}s"
    if s < 3600:
        return f"{s // 60}m{s % 60:02d}s"
    return f"{s // 3600}h{(s % 3600) // 60:02d}m"


class ProgressPrinter:
    """Sink of the run loop printing progress to ``stream`` (default stderr), the objective as the problem's
    ``objective_display`` says (read from the run information at ``on_start``).

    Args:
        total: the measurement budget of the run.
        control_names: names of the controls, to print the estimated optimum.
        stream: where to print.
        live: redraw a bar in place; default: whether ``stream`` is a terminal.
        dry_run: the problem measures nothing by design: a measurement's reason is shown as ``dry:``, not as a
            failure.
    """

    def __init__(
        self,
        total: int,
        control_names: tuple[str, ...],
        stream: TextIO | None = None,
        live: bool | None = None,
        dry_run: bool = False,
    ):
        self.total = total
        self.dry_run = dry_run
        self.control_names = tuple(control_names)
        self.stream = stream or sys.stderr
        if live is None:
            isatty = getattr(self.stream, "isatty", None)
            live = bool(isatty and isatty())
        self.live = live
        self._t = time.perf_counter()
        self._start_step = 0
        self._model_seconds = 0.0
        self._model_steps = 0
        self._bar_shown = False
        self.display = ObjectiveDisplay()  # the problem's, from on_start
        self.observables: tuple[str, ...] = ()  # the problem's, from on_start

    def _print(self, text: str) -> None:
        if self._bar_shown:  # wipe the bar before a normal line
            self.stream.write("\r\033[K")
            self._bar_shown = False
        print(text, file=self.stream, flush=True)

    def on_start(self, info: dict) -> None:
        done = info.get("resumed_from", 0)
        self._start_step = done
        self.display = ObjectiveDisplay.from_description(info["problem"].get("objective_display"))
        self.observables = tuple(info["problem"].get("observables", ()))
        where = f", resuming after {done} measurements" if done else ""
        self._print(f"multipoint: {info['problem']['name']}: {self.total} measurements{where}")
        self._t = time.perf_counter()

    def describe(self, report, dt: float) -> str:
        """The status of one step as one line (without the bar)."""
        width = len(str(self.total))
        line = f"[{report.step + 1:>{width}}/{self.total}] {report.info.kind:<7}"
        est = report.estimate
        if est is not None:
            ctl = " ".join(f"{n}={v:.4g}" for n, v in zip(self.control_names, est.controls.tolist()))
            line += f" {self.display.name} {self.display.format(est.objective_mean, est.objective_std)}"
            if est.n_valid < est.samples.numel():  # a vague model: the procedure failed on some samples there
                line += f" (on {est.n_valid} of {est.samples.numel()} samples)"
            if est.fallback is not None:  # the average of the minimisers is defined on no sample
                line += f" [{est.fallback}: the averaged controls are defined on no sample]"
            line += f"  at {ctl}"
        failures = report.info.sample_failures
        if failures:  # the procedure found no valid setting on these samples: say why, not just how many
            why = ", ".join(f"{reason} {count}" for reason, count in failures.items())
            line += f"  {sum(failures.values())} of {report.info.n_samples} samples failed ({why})"
        if report.reason:
            line += f"  {'dry' if self.dry_run else 'FAILED'}: {report.reason}"
        for r in self._failed_fits(report):
            name = self.observables[r.observable] if r.observable < len(self.observables) else r.observable
            line += f"  FIT FAILED for {name} (its starting hyperparameters kept): {r.reason[:120]}"
        line += f"  ({dt:.2f} s)"
        return line

    @staticmethod
    def _failed_fits(report) -> list:
        return [r for r in (report.info.fit_report or []) if r.status == "failed"]

    def _eta(self, report) -> str:
        left = self.total - report.step - 1
        if left <= 0 or not self._model_steps:
            return ""
        # model-based steps dominate; the initial design costs next to nothing
        return f" ~{_duration(left * self._model_seconds / self._model_steps)} left"

    def on_step(self, report) -> None:
        now = time.perf_counter()
        dt, self._t = now - self._t, now
        if report.info.kind != "initial":
            self._model_seconds += dt
            self._model_steps += 1
        line = self.describe(report, dt)
        if not self.live:
            self._print(line)
            return
        if report.reason or self._failed_fits(report):
            self._print(line)
        done = report.step + 1
        cols = shutil.get_terminal_size((100, 20)).columns
        n = max(10, min(30, cols // 5))
        filled = int(n * done / max(self.total, 1))
        bar = f"{'#' * filled}{'.' * (n - filled)}{self._eta(report)}  {line}"
        self.stream.write("\r\033[K" + bar[: cols - 1])
        self.stream.flush()
        self._bar_shown = True

    def on_end(self, result) -> None:
        self._end_bar()

    def on_stop(self, stop) -> None:
        self._end_bar()  # the bar stays, showing the last step; the caller says why the run stopped

    def _end_bar(self) -> None:
        if self._bar_shown:
            self.stream.write("\n")
            self.stream.flush()
            self._bar_shown = False
