"""Per-step diagnostics of a run: what the model believes at the estimate, and how well it predicts.

Computed from the optimiser's state right after each measurement, before the next fit, so everything refers to
the model that chose the measurement and produced the step's estimate:

- the *posterior scan* at the estimated optimum: each posterior sample and the posterior mean along one
  measurement variable with the controls held at the estimate, and the measurements taken near those
  controls (the paper's figures 9 and 10);
- the *EIG slice*: the information gain over a 2-D slice of the joint domain through the chosen point, and
  on the same grid the feasibility model's probability that a measurement succeeds (once a failure has been
  seen, :mod:`multipoint.model.feasibility`);
- the *prediction error*: the measured value minus the model's prediction at that point, and its ratio to
  the predictive standard deviation (the paper's convergence monitor: it falls to the noise level as the
  model learns);
- the true objective at the estimate, for benchmark problems with a ground truth.

:class:`Diagnostics` is a sink of the run loop; with a ``run_dir`` it appends ``diagnostics.jsonl`` to the
run record, which :mod:`multipoint.views.report` reads. The live monitor (:mod:`multipoint.views.monitor`) draws the
same
objects, computed once per step.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

import torch
from torch import Tensor

from multipoint.model.samples import PosteriorMean
from multipoint.optimiser.acquisition import PathEIG
from multipoint.record.record_format import DiagnosticsLine
from multipoint.record.store import JsonLines

if TYPE_CHECKING:  # pragma: no cover
    from multipoint.contract.problem import MultipointProblem
    from multipoint.optimiser.bax import MultipointBAX
    from multipoint.optimiser.steps import Estimate, RunResult, StepReport

DIAGNOSTICS_FILE = "diagnostics.jsonl"


@dataclass
class PosteriorScan:
    """The posterior along one measurement variable at fixed controls.

    Attributes:
        controls: ``(dc,)`` the controls held fixed (physical units).
        variable: name of the scanned measurement variable; the others sit at the middle of their range.
        settings: ``(M,)`` values of the scanned variable.
        samples: ``(S, M, m)`` each posterior sample there; mean: ``(M, m)`` the posterior mean.
        measured_settings: ``(k,)`` the scanned variable of the measurements whose controls lie within
            ``radius`` of ``controls``; measured_values: ``(k, m)`` their observables (NaN: failed);
            measured_steps: their step indices.
        radius: the neighbourhood, as a distance in the unit cube of the controls divided by ``sqrt(dc)``.
    """

    controls: Tensor
    variable: str
    settings: Tensor
    samples: Tensor
    mean: Tensor
    measured_settings: Tensor
    measured_values: Tensor
    measured_steps: list[int]
    radius: float


@dataclass
class EIGSlice:
    """The EIG (nats) on a grid over two joint variables, the others at the chosen point.

    Attributes:
        axes: the two variable names (horizontal, vertical); a: ``(na,)`` and b: ``(nb,)`` their grid values.
        values: ``(nb, na)`` EIG, row ``i`` at ``b[i]``.
        point: ``(2,)`` the chosen point on the two axes; path: ``(P, 2)`` execution-path points there.
        p_success: ``(nb, na)`` the feasibility model's P(success) on the same grid (``None`` while it is
            inactive: no failure seen, no known constraint); the acquisition maximised is EIG x P(success).
    """

    axes: tuple[str, str]
    a: Tensor
    b: Tensor
    values: Tensor
    point: Tensor
    path: Tensor
    p_success: Tensor | None = None


@dataclass
class StepDiagnostics:
    """The diagnostics of one step (``kind="step"``) or of the final estimate (``kind="final"``).

    ``prediction_error (m,)`` is measured minus predicted (physical units), ``z_score (m,)`` that divided by the
    predictive std; both ``None`` for the initial random points. ``seconds`` is the time spent computing this.
    """

    step: int
    kind: str
    controls: Tensor | None = None
    scan: PosteriorScan | None = None
    eig: EIGSlice | None = None
    prediction_error: Tensor | None = None
    z_score: Tensor | None = None
    true_objective: float | None = None
    seconds: float = 0.0


def posterior_scan(
    bax: "MultipointBAX",
    samples,
    controls: Tensor,
    X: Tensor,
    Y: Tensor,
    n_points: int = 41,
    radius: float = 0.15,
    variable: str | None = None,
) -> PosteriorScan:
    """The posterior of ``bax.model`` and ``samples`` along a measurement variable at ``controls (dc,)``.

    ``X (n, d)``, ``Y (n, m)`` are the measurements to pick the neighbours from. ``variable`` defaults to the
    first measurement variable.
    """
    dom = bax.domain
    names = list(dom.measurement_names)
    variable = variable or names[0]
    if variable not in names:
        raise ValueError(f"variable={variable!r}: expected a measurement variable, one of {names}")
    j = names.index(variable)
    lo, hi = dom.measurement_bounds
    grid = ((lo + hi) / 2).repeat(n_points, 1)
    grid[:, j] = torch.linspace(float(lo[j]), float(hi[j]), n_points, dtype=torch.float64)
    c = torch.as_tensor(controls, dtype=torch.float64).reshape(1, 1, dom.dc)
    with torch.no_grad():
        curves = samples.scan_grid(c, grid)[:, 0]  # (S, M, m)
        mean = PosteriorMean(bax.model)(dom.join(c[0], grid).unsqueeze(0))[0]  # (M, m)
    Xc, Xz = dom.split(X)
    dist = (dom.controls_to_unit(Xc) - dom.controls_to_unit(c[0])).norm(dim=-1) / math.sqrt(dom.dc)
    near = dist <= radius
    return PosteriorScan(
        c[0, 0].clone(),
        variable,
        grid[:, j].clone(),
        curves,
        mean,
        Xz[near, j].clone(),
        Y[near].clone(),
        near.nonzero().reshape(-1).tolist(),
        radius,
    )


def eig_slice(
    bax: "MultipointBAX", execution, point: Tensor, axes: Sequence[str] | None = None, n: int = 32
) -> EIGSlice | None:
    """The path EIG of ``bax.model`` given ``execution`` on an ``n x n`` grid through ``point (d,)``.

    ``axes`` defaults to (first control, first measurement variable). ``None`` if no sample gave a path.
    """
    dom = bax.domain
    names = list(dom.names)
    if axes is None:
        axes = (dom.control_names[0], dom.measurement_names[0])
    for a in axes:
        if a not in names:
            raise ValueError(f"eig axes: {a!r} is not a variable; expected two of {names}")
    ia, ib = (names.index(a) for a in axes)
    ok = torch.isfinite(execution.best_values) & torch.isfinite(execution.path_x).all(-1).all(-1)
    if not ok.any():
        return None
    acq = PathEIG(bax.model, execution.path_x[ok], bax.config.acquisition.jitter)
    t = torch.linspace(0.0, 1.0, n, dtype=torch.float64)
    U = dom.to_unit(torch.as_tensor(point, dtype=torch.float64).reshape(1, dom.d)).repeat(n * n, 1)
    U[:, ia] = t.repeat(n)  # column index varies fastest: row i of the image is b[i]
    U[:, ib] = t.repeat_interleave(n)
    X = dom.from_unit(U)
    feas = bax.feasibility
    with torch.no_grad():
        values = acq(X).reshape(n, n)
        p_success = feas.probability(X).reshape(n, n) if feas.active else None
    path = execution.path_x[ok].reshape(-1, dom.d)[:, [ia, ib]]
    return EIGSlice(
        (axes[0], axes[1]),
        X[:n, ia].clone(),
        X[::n, ib].clone(),
        values,
        torch.as_tensor(point, dtype=torch.float64).reshape(-1)[[ia, ib]],
        path.clone(),
        p_success,
    )


class Diagnostics:
    """Sink that computes :class:`StepDiagnostics` once per step; other sinks share them via :meth:`for_step`.

    Args:
        bax: the optimiser of the run (read only: its model and samples are never refitted here).
        problem: for the true objective at the estimate, when it has a ground truth.
        run_dir: if given, each step's diagnostics are appended to ``run_dir/diagnostics.jsonl``.
        scan_points: ``M`` of the posterior scan; radius: its neighbourhood (see :class:`PosteriorScan`).
        eig_points: grid size per axis of the EIG slice; eig_axes: its two variables (default: first
            control, first measurement variable); eig: whether to compute it (only the monitor draws it).
    """

    def __init__(
        self,
        bax: "MultipointBAX",
        problem: "MultipointProblem | None" = None,
        run_dir: str | Path | None = None,
        scan_points: int = 41,
        radius: float = 0.15,
        eig_points: int = 32,
        eig_axes: Sequence[str] | None = None,
        eig: bool = False,
    ):
        self.bax = bax
        self.problem = problem
        self.scan_points, self.radius = scan_points, radius
        self.eig_points, self.eig_axes, self.eig = eig_points, eig_axes, eig
        self._file = None
        if run_dir is not None:
            Path(run_dir).mkdir(parents=True, exist_ok=True)
            self._file = JsonLines(Path(run_dir) / DIAGNOSTICS_FILE, DiagnosticsLine)
        self._cache: StepDiagnostics | None = None
        self.final: StepDiagnostics | None = None

    def _true(self, controls: Tensor) -> float | None:
        if self.problem is None or not self.problem.capabilities.true_objective:
            return None
        return float(self.problem.true_objective(controls.reshape(1, -1))[0])

    def for_step(self, report: "StepReport") -> StepDiagnostics:
        """The diagnostics of ``report``'s step (computed on the first call for that step)."""
        if self._cache is not None and self._cache.step == report.step:
            return self._cache
        t0 = time.perf_counter()
        bax, info, est = self.bax, report.info, report.estimate
        out = StepDiagnostics(report.step, "step")
        if info.predicted_mean is not None and info.predicted_std is not None:  # set together
            out.prediction_error = report.values - info.predicted_mean
            out.z_score = out.prediction_error / info.predicted_std
        samples = bax.fitted_samples
        if est is not None and samples is not None:
            out.controls = est.controls.clone()
            out.scan = posterior_scan(bax, samples, est.controls, bax.X, bax.Y, self.scan_points, self.radius)
            out.true_objective = self._true(est.controls)
        if self.eig and info.execution is not None and info.kind == "eig":
            out.eig = eig_slice(bax, info.execution, report.point, self.eig_axes, self.eig_points)
        out.seconds = time.perf_counter() - t0
        self._cache = out
        return out

    def for_end(self, result: "RunResult") -> StepDiagnostics | None:
        """The posterior scan at the final estimate, with every measurement (``None`` without an estimate)."""
        if self.final is not None or result.estimate is None:
            return self.final
        t0 = time.perf_counter()
        est: Estimate = result.estimate
        out = StepDiagnostics(int(result.X.shape[0]), "final", est.controls.clone())
        samples = self.bax.fitted_samples  # the final estimate fitted all the data
        if samples is not None:
            out.scan = posterior_scan(
                self.bax, samples, est.controls, result.X, result.Y, self.scan_points, self.radius
            )
        out.true_objective = self._true(est.controls)
        out.seconds = time.perf_counter() - t0
        self.final = out
        return out

    def on_step(self, report: "StepReport") -> None:
        d = self.for_step(report)
        if self._file is not None:
            self._file.append(self.as_dict(d))

    def on_end(self, result: "RunResult") -> None:
        d = self.for_end(result)
        if self._file is not None:
            if d is not None:
                self._file.append(self.as_dict(d))
            self._file.close()

    def as_dict(self, d: StepDiagnostics) -> dict:
        """JSON-ready form of ``d`` (observables and controls by name; the EIG slice is not stored)."""
        obs = self.bax.observable_names
        dom = self.bax.domain
        controls = dom.control_names
        out: dict = dict(
            step=d.step,
            kind=d.kind,
            seconds=d.seconds,
            true_objective=d.true_objective,
            controls=None if d.controls is None else dict(zip(controls, d.controls.tolist())),
            prediction_error=None if d.prediction_error is None else dict(zip(obs, d.prediction_error.tolist())),
            z_score=None if d.z_score is None else dict(zip(obs, d.z_score.tolist())),
        )
        s = d.scan
        if s is not None:
            out["scan"] = dict(
                variable=s.variable,
                settings=s.settings.tolist(),
                radius=s.radius,
                samples={o: s.samples[..., k].tolist() for k, o in enumerate(obs)},
                mean={o: s.mean[:, k].tolist() for k, o in enumerate(obs)},
                measured=dict(
                    settings=s.measured_settings.tolist(),
                    steps=s.measured_steps,
                    values={o: s.measured_values[:, k].tolist() for k, o in enumerate(obs)},
                ),
            )
        return out
