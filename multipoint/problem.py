"""The plugin contract: a multipoint problem.

A problem bundles the joint domain, the names of the directly measured observables, a way to measure them
(a machine or a simulator), and the virtual objective that turns observables into the quantity to minimise.
Plugins subclass :class:`MultipointProblem` and register a factory under the entry-point group
``multipoint.problems`` (see :mod:`multipoint.registry`).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Callable, Sequence

import torch
from torch import Tensor

from .domain import JointDomain

if TYPE_CHECKING:  # pragma: no cover
    from .virtual import VirtualObjective


@dataclass
class Measurements:
    """Result of measuring ``n`` joint points.

    Attributes:
        values: ``(n, m)`` observables in physical units; NaN where a measurement failed.
        reasons: ``n`` entries, ``None`` for a good measurement, else why it failed (kept in the record).
    """

    values: Tensor
    reasons: list[str | None] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.values = torch.as_tensor(self.values, dtype=torch.float64)
        if self.values.ndim != 2:
            raise ValueError(f"Measurements.values: shape {tuple(self.values.shape)}, expected (n, m)")
        n = self.values.shape[0]
        if not self.reasons:
            self.reasons = [None if torch.isfinite(row).all() else "non-finite value" for row in self.values]
        if len(self.reasons) != n:
            raise ValueError(f"Measurements.reasons: {len(self.reasons)} entries for {n} points")


@dataclass(frozen=True)
class KnownOptimum:
    """The true optimum of a benchmark problem: controls ``(dc,)`` and objective value."""

    controls: Tensor
    value: float


@dataclass(frozen=True)
class ObjectiveDisplay:
    """How people read the objective: ``value * scale`` in ``unit``, called ``name`` (e.g. an emittance in
    m rad shown as ``"emittance", "µm", 1e6``).

    Display only (the console, the final summary, the report): records, recordings, the API and the
    benchmarks keep the problem's own units.
    """

    name: str = "objective"
    unit: str = ""
    scale: float = 1.0

    def __post_init__(self):
        if not self.name.strip():
            raise ValueError("ObjectiveDisplay.name: empty, expected what the objective is called (e.g. 'emittance')")
        if not (math.isfinite(self.scale) and self.scale > 0):
            raise ValueError(f"ObjectiveDisplay.scale: {self.scale!r}, expected a finite number > 0")

    @property
    def label(self) -> str:
        """An axis label: ``"emittance [µm]"``, or the name alone without a unit."""
        return f"{self.name} [{self.unit}]" if self.unit else self.name

    def value(self, v: float) -> float:
        """``v`` (problem units) in display units."""
        return v * self.scale

    def number(self, v: float, digits: int = 4) -> str:
        """``v`` (problem units) in display units to ``digits`` significant digits, without the unit."""
        return "nan" if v != v else f"{self.value(v):.{digits}g}"

    def format(self, mean: float, std: float | None = None, digits: int = 4, std_digits: int | None = None) -> str:
        """``"0.4567 ± 0.0177 µm"`` (``std`` optional), from values in problem units; NaN as ``nan``."""
        text = self.number(mean, digits)
        if std is not None:
            text += f" ± {self.number(std, std_digits or digits)}"
        return f"{text} {self.unit}" if self.unit else text

    def describe(self) -> dict:
        """JSON-ready, for the run record (:meth:`from_description` reads it back)."""
        return dict(name=self.name, unit=self.unit, scale=self.scale)

    @classmethod
    def from_description(cls, d: dict | None) -> "ObjectiveDisplay":
        """From :meth:`describe`'s dict; the default display for ``None`` (records made before it existed)."""
        return cls(**d) if d else cls()


@dataclass
class ObjectiveQuery:
    """One full multipoint query on the real (or simulated) system, as a black-box optimiser pays for it.

    Attributes:
        value: the objective computed from the measurements (NaN if the procedure failed).
        n_measurements: how many observable measurements it cost.
        points: ``(N, d)`` joint points measured; values: ``(N, m)`` what came back.
        reason: why the value is NaN, if it is.
    """

    value: float
    n_measurements: int
    points: Tensor
    values: Tensor
    reason: str | None = None


class MultipointProblem(ABC):
    """Base class of every multipoint problem.

    Subclasses set ``name``, ``domain``, ``observable_names`` and ``virtual_objective`` and implement
    :meth:`measure`. Benchmarks with a ground truth also implement :meth:`true_objective` and ``optimum``.
    ``noise_std`` ``(m,)``, when known, is the measurement noise per observable in physical units; a model
    configured with fixed noise uses it. ``relative_noise_std`` ``(m,)``, when known, is the noise std per
    observable as a fraction of the measured value; a model configured with relative noise uses it.
    ``measurement_features``, when known, maps physical measurement settings ``(..., dm)`` to features
    ``(..., m, F)`` such that each observable is ``sum_i phi_i(z) g_i(controls)`` for unknown ``g_i``; a model
    with ``measurement_kernel="features"`` uses it.
    ``objective_display`` says how people read the objective (name, unit, scale; display only).
    """

    name: str = "unnamed"
    domain: JointDomain
    observable_names: tuple[str, ...]
    virtual_objective: "VirtualObjective"
    noise_std: Tensor | None = None
    relative_noise_std: Tensor | None = None
    measurement_features: "Callable[[Tensor], Tensor] | None" = None
    optimum: KnownOptimum | None = None
    objective_display: ObjectiveDisplay = ObjectiveDisplay()

    @property
    def m(self) -> int:
        """Number of observables."""
        return len(self.observable_names)

    @abstractmethod
    def measure(self, points: Tensor) -> Measurements:
        """Measure the observables at joint points ``(n, d)`` in physical units.

        Must not raise for a failed measurement: return NaN in that row with the reason.
        """

    def prepare_measurement(self, step: int) -> None:
        """Called by the run loop before measurement number ``step`` (0-based).

        Simulated problems reseed their noise from ``(seed, step)`` here, so that a run resumed from its record
        measures exactly what the uninterrupted run would have; a real machine ignores it (the default).
        """

    def true_objective(self, controls: Tensor) -> Tensor:
        """Noise-free objective ``(C,)`` of control settings ``(C, dc)``; benchmarks only."""
        raise NotImplementedError(f"problem {self.name!r} has no ground-truth objective")

    def query_objective(self, controls: Tensor) -> ObjectiveQuery:
        """Run the full multipoint query at one control setting ``(dc,)`` by measuring for real.

        The default runs the virtual objective's scan procedure on :meth:`measure` instead of on a model
        sample; problems whose machine-side procedure differs (e.g. an adaptive quad scan) override it.
        """
        from .virtual import measured_function

        f, log = measured_function(self)
        controls = torch.as_tensor(controls, dtype=torch.float64).reshape(1, 1, self.domain.dc)
        value = self.virtual_objective.evaluate(f, controls)[0, 0].item()
        points, values, reasons = log.concatenated()
        reason = None if value == value else "objective could not be computed from the scan"
        return ObjectiveQuery(value, points.shape[0], points, values, reason)

    def describe(self) -> dict:
        """A JSON-ready description (for the run record)."""
        return dict(name=self.name, domain=self.domain.describe(), observables=list(self.observable_names),
                    objective_display=self.objective_display.describe())

    def bind_run_dir(self, run_dir) -> None:
        """Called with the run directory before a recorded run starts: a problem may keep its own logs there
        (e.g. every read and write of a machine). The default does nothing."""

    def close(self) -> None:
        """Release machine connections or other resources; the default does nothing."""


def validate_values(values: Tensor, n: int, m: int, where: str = "values") -> Tensor:
    """Check an ``(n, m)`` block of observables and return it as float64."""
    values = torch.as_tensor(values, dtype=torch.float64)
    if values.shape != (n, m):
        raise ValueError(f"{where}: shape {tuple(values.shape)}, expected ({n}, {m})")
    return values


def as_points(points: Tensor | Sequence[Sequence[float]], d: int, where: str = "points") -> Tensor:
    """Coerce to an ``(n, d)`` float64 tensor, raising a clear error for a wrong shape."""
    X = torch.as_tensor(points, dtype=torch.float64)
    if X.ndim == 1:
        X = X.unsqueeze(0)
    if X.ndim != 2 or X.shape[1] != d:
        raise ValueError(f"{where}: shape {tuple(X.shape)}, expected (n, {d})")
    return X
