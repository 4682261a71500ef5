"""The progress curve shared by the baselines: what an optimiser knew after each full multipoint query.

A black-box baseline pays for a whole multipoint query (a scan of ``n`` observable measurements) per step.
After each query the curve records the cumulative number of measurements, the best controls so far (those
with the lowest *measured* objective among the accepted queries) and that measured value. The ground-truth
objective at those controls is filled in at the end in one batched call, for benchmark problems that have
one (:meth:`~multipoint.contract.problem.MultipointProblem.true_objective`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor

from multipoint.contract.problem import MultipointProblem, ObjectiveQuery


@dataclass
class QueryRecord:
    """One full query of a baseline.

    Attributes:
        controls: ``(dc,)`` physical controls queried; value: the measured objective (NaN if failed).
        n_measurements: what the query cost; accepted: whether the optimiser used the value.
        reason: why it was not accepted (failed scan, too uncertain), else ``None``.
    """

    controls: Tensor
    value: float
    n_measurements: int
    accepted: bool
    reason: str | None = None


@dataclass
class BaselineCurve:
    """Progress of one baseline run; all arrays have one row per query, in order.

    Attributes:
        measurements: ``(T,)`` cumulative observable measurements after each query.
        best_controls: ``(T, dc)`` best controls so far (NaN rows before the first accepted query).
        best_measured: ``(T,)`` measured objective at ``best_controls`` (non-increasing after the first
            accepted query; NaN before).
        best_true: ``(T,)`` ground-truth objective at ``best_controls`` (NaN if the problem has none).
        queries: every :class:`QueryRecord`.
    """

    measurements: Tensor
    best_controls: Tensor
    best_measured: Tensor
    best_true: Tensor
    queries: list[QueryRecord] = field(default_factory=list)

    @property
    def n_measurements(self) -> int:
        """Total measurements spent."""
        return int(self.measurements[-1]) if len(self.measurements) else 0

    def as_dict(self) -> dict:
        """JSON-ready lists (NaN kept as float nan; serialise with ``allow_nan``)."""
        return dict(
            measurements=self.measurements.tolist(),
            best_controls=self.best_controls.tolist(),
            best_measured=self.best_measured.tolist(),
            best_true=self.best_true.tolist(),
            n_failed=sum(not q.accepted for q in self.queries),
            n_queries=len(self.queries),
        )


class CurveRecorder:
    """Accumulates queries into a :class:`BaselineCurve` (the bookkeeping both baselines share)."""

    def __init__(self, problem: MultipointProblem):
        self.problem = problem
        self.records: list[QueryRecord] = []
        self._used = 0
        self._rows: list[tuple[int, Tensor, float]] = []
        self._best: tuple[Tensor, float] | None = None

    @property
    def used(self) -> int:
        """Measurements spent so far."""
        return self._used

    def add(self, controls: Tensor, query: ObjectiveQuery, accepted: bool, reason: str | None) -> None:
        """Record one query at ``controls (dc,)``; ``accepted`` queries compete for the best so far."""
        controls = torch.as_tensor(controls, dtype=torch.float64).reshape(-1).clone()
        self._used += int(query.n_measurements)
        self.records.append(QueryRecord(controls, float(query.value), int(query.n_measurements), accepted, reason))
        if accepted and (self._best is None or query.value < self._best[1]):
            self._best = (controls, float(query.value))
        if self._best is None:
            nan = torch.full_like(controls, float("nan"))
            self._rows.append((self._used, nan, float("nan")))
        else:
            self._rows.append((self._used, self._best[0], self._best[1]))

    def curve(self) -> BaselineCurve:
        """The curve so far, with the ground truth at the best controls where the problem has one."""
        dc = self.problem.domain.dc
        if not self._rows:
            empty = torch.empty(0, dtype=torch.float64)
            return BaselineCurve(empty, torch.empty(0, dc, dtype=torch.float64), empty, empty, self.records)
        meas = torch.tensor([r[0] for r in self._rows], dtype=torch.float64)
        ctrl = torch.stack([r[1] for r in self._rows])
        best = torch.tensor([r[2] for r in self._rows], dtype=torch.float64)
        true = torch.full_like(best, float("nan"))
        ok = torch.isfinite(ctrl).all(-1)
        if ok.any() and self.problem.capabilities.true_objective:
            # evaluate each distinct best setting once: the best changes rarely, truth can be costly
            uniq, inverse = torch.unique(ctrl[ok], dim=0, return_inverse=True)
            vals = torch.as_tensor(self.problem.true_objective(uniq), dtype=torch.float64).reshape(-1)
            true[ok] = vals[inverse]
        return BaselineCurve(meas, ctrl, best, true, self.records)


def accept_query(query: ObjectiveQuery, max_relative_uncertainty: float | None) -> tuple[bool, str | None]:
    """Whether a baseline should use a query's value, and why not.

    A NaN value (failed scan) is refused. If the query reports an ``uncertainty`` (a standard deviation of
    ``value``, same units: :attr:`multipoint.contract.problem.ObjectiveQuery.uncertainty`) larger than
    ``max_relative_uncertainty * |value|``, it is refused too.
    """
    if not (query.value == query.value) or query.value in (float("inf"), float("-inf")):
        return False, query.reason or "failed query"
    unc = query.uncertainty
    if max_relative_uncertainty is not None and unc is not None and unc == unc:
        if abs(unc) > max_relative_uncertainty * abs(query.value):
            return False, f"relative uncertainty {abs(unc) / abs(query.value):.2f} > {max_relative_uncertainty}"
    return True, None
