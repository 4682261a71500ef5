"""The plugin contract: a multipoint problem.

A problem bundles the joint domain, the names of the directly measured observables, a way to measure them
(a machine or a simulator), and the virtual objective that turns observables into the quantity to minimise.
What it can offer beyond that (a known optimum, a true objective, its noise, features of the measurement
variables) it declares in its :class:`Capabilities`, which the core reads. Plugins subclass
:class:`MultipointProblem` and register a factory under the entry-point group ``multipoint.problems`` (see
:mod:`multipoint.contract.registry`; typed options: :mod:`multipoint.contract.options`).
"""

from __future__ import annotations

import math
import re
from abc import ABC, abstractmethod
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Callable, Sequence

import torch
from torch import Tensor

from multipoint.common.seeding import MeasurementContext
from multipoint.contract.domain import JointDomain

if TYPE_CHECKING:  # pragma: no cover
    from multipoint.contract.virtual import VirtualObjective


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


#: what a :class:`NamedTruth`'s name may look like: it keys tables, records and JSON fields
TRUTH_NAME = re.compile(r"[a-z][a-z0-9_-]{0,31}")


@dataclass(frozen=True, eq=False)
class NamedTruth:
    """Another definition of a benchmark's true objective, next to the problem's own (``true_objective``).

    Some benchmarks have more than one defensible ground truth: a neural-network surrogate of an injector
    predicts both beam sizes and its own emittance, and the emittance fitted from its sizes is not its own
    emittance. The problem's :meth:`MultipointProblem.true_objective` and ``optimum`` stay the one truth the
    core uses; each named truth is an extra yardstick a benchmark may also report (``bench/paper.py`` does).

    Attributes:
        name: a short identifier (lower case, digits, ``_`` or ``-``; at most 32 characters), e.g.
            ``"network"``; it names the truth in tables, records and JSON keys.
        objective: ``controls (C, dc)`` (physical units) ``-> (C,)``, the noise-free objective by this
            definition in the problem's objective units; NaN where it is undefined.
        optimum: its minimum over the control box, a :class:`KnownOptimum`.
        definition: what this truth is and how its optimum was found, in words (kept with the results).
    """

    name: str
    objective: "Callable[[Tensor], Tensor]"
    optimum: KnownOptimum
    definition: str

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not TRUTH_NAME.fullmatch(self.name):
            raise ValueError(
                f"NamedTruth.name={self.name!r}: expected 1-32 characters of a-z, 0-9, '_' or '-', "
                "starting with a letter"
            )
        if not callable(self.objective):
            raise TypeError(
                f"NamedTruth {self.name!r}: objective={self.objective!r}, expected a function of "
                "controls (C, dc) returning (C,)"
            )
        if not isinstance(self.optimum, KnownOptimum):
            raise TypeError(
                f"NamedTruth {self.name!r}: optimum is a {type(self.optimum).__name__}, expected a KnownOptimum"
            )
        if not (isinstance(self.definition, str) and self.definition.strip()):
            raise ValueError(
                f"NamedTruth {self.name!r}: definition={self.definition!r}, expected words saying what this truth is"
            )


@dataclass(frozen=True, eq=False)
class Capabilities:
    """What a problem offers beyond the contract's minimum, declared by the problem and read by the core.

    Every field's default means "not offered", so a problem declares only what it has, and a capability added
    later changes no problem written before it. A problem sets ``self.capabilities = Capabilities(...)``, or one
    field at a time through
    its attributes of the same names (``self.optimum = KnownOptimum(...)``).

    Attributes:
        optimum: the known optimum (benchmarks): the console, the record and the report compare with it.
        true_objective: whether :meth:`MultipointProblem.true_objective` gives the noise-free objective
            (benchmarks); the console, the diagnostics and the baselines' curves then show it.
        noise_std: ``(m,)`` measurement noise std per observable, physical units; a model with
            ``noise="fixed"`` uses it.
        relative_noise_std: ``(m,)`` noise std per observable as a fraction of the measured value; a model with
            ``noise="relative"`` (or ``"auto"``) uses it.
        measurement_features: maps measurement settings ``(..., dm)`` (physical) to features ``(..., m, F)``
            such that each observable is ``sum_i phi_i(z) g_i(controls)`` for unknown ``g_i``; a model with
            ``measurement_kernel="features"`` uses it.
        quadratic_controls: names of controls every observable is known to be a quadratic polynomial in, jointly
            (total degree 2; e.g. a beam size squared at a screen in the strengths of thin quadrupoles upstream,
            in linear optics); a model with ``measurement_kernel="auto"`` (the default) then uses the
            ``"quadratic_controls"`` structure over them. Declare it only where it is exact: a function that is
            not quadratic in them cannot be represented.
        noise_seed: the seed of a simulated problem's measurement noise (its ``seed`` option): each
            measurement's :class:`~multipoint.common.seeding.MeasurementContext` in a run is derived from it and the
            measurement's index (``None``: from the optimiser's seed).
        feasible: a known constraint in closed form: joint points ``(n, d)`` (physical) -> ``(n,)`` bool, whether
            a measurement there can succeed. The optimiser never measures where it is ``False`` (the
            probability of success is 0 there) and learns the rest from the failures
            (:mod:`multipoint.model.feasibility`); without it, every failure is learned.
        extra_truths: other definitions of the true objective (benchmarks), each a :class:`NamedTruth` with
            its own optimum; the core never reads them (its truth is ``true_objective`` and ``optimum``), a
            benchmark may report by each (``bench/paper.py``). Names are unique; ``problem.extra_truth(name)``
            looks one up.
    """

    optimum: KnownOptimum | None = None
    true_objective: bool = False
    noise_std: Tensor | None = None
    relative_noise_std: Tensor | None = None
    measurement_features: "Callable[[Tensor], Tensor] | None" = None
    quadratic_controls: tuple[str, ...] = ()
    noise_seed: int | None = None
    feasible: "Callable[[Tensor], Tensor] | None" = None
    extra_truths: tuple[NamedTruth, ...] = ()

    def __post_init__(self) -> None:
        for name in ("noise_std", "relative_noise_std"):
            v = getattr(self, name)
            if v is None:
                continue
            t = torch.as_tensor(v, dtype=torch.float64)
            if t.ndim != 1 or not bool((torch.isfinite(t) & (t >= 0)).all()):
                raise ValueError(
                    f"Capabilities.{name}: {t.tolist()}, expected (m,) finite values >= 0, one per observable"
                )
            object.__setattr__(self, name, t)
        if self.optimum is not None and not isinstance(self.optimum, KnownOptimum):
            raise TypeError(f"Capabilities.optimum: {type(self.optimum).__name__}, expected a KnownOptimum")
        if self.measurement_features is not None and not callable(self.measurement_features):
            raise TypeError("Capabilities.measurement_features: expected a function of settings (..., dm)")
        if self.feasible is not None and not callable(self.feasible):
            raise TypeError(
                f"Capabilities.feasible: {self.feasible!r}, expected a function of joint points (n, d) "
                "returning (n,) booleans"
            )
        names = self.quadratic_controls
        if isinstance(names, str) or not all(isinstance(n, str) and n for n in names) or len(set(names)) != len(names):
            raise ValueError(f"Capabilities.quadratic_controls: {names!r}, expected a tuple of distinct control names")
        object.__setattr__(self, "quadratic_controls", tuple(names))
        if self.noise_seed is not None and not isinstance(self.noise_seed, int):
            raise TypeError(f"Capabilities.noise_seed: {self.noise_seed!r}, expected an integer or None")
        truths = tuple(self.extra_truths)
        for truth in truths:
            if not isinstance(truth, NamedTruth):
                raise TypeError(
                    f"Capabilities.extra_truths: holds a {type(truth).__name__}, expected NamedTruth entries"
                )
        truth_names = [t.name for t in truths]
        if len(set(truth_names)) != len(truth_names):
            raise ValueError(f"Capabilities.extra_truths: names {truth_names}, expected each once")
        object.__setattr__(self, "extra_truths", truths)


class _Declared:
    """A problem attribute that reads and sets one field of the problem's :class:`Capabilities`."""

    def __set_name__(self, owner, name: str) -> None:
        self.name = name

    def __get__(self, problem, owner=None):
        return self if problem is None else getattr(problem.capabilities, self.name)

    def __set__(self, problem, value) -> None:
        problem.capabilities = replace(problem.capabilities, **{self.name: value})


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

    def format_interval(self, interval: tuple[float, float], digits: int = 4) -> str:
        """``"[0.4312, 0.52] µm"`` from ``(lo, hi)`` in problem units."""
        text = f"[{self.number(interval[0], digits)}, {self.number(interval[1], digits)}]"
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
        interval: ``(lo, hi)``, a 95% interval of the value from the measurement noise (the procedure's own,
            e.g. a fit's error, or :func:`multipoint.contract.query_interval.scan_bootstrap_interval`); ``None`` where
            the
            problem cannot say.
        uncertainty: a standard deviation of ``value`` (same units) where the problem reports one: the
            baselines refuse a value more uncertain than their ``max_relative_uncertainty``
            (:func:`multipoint.baselines.curve.accept_query`); ``None``: not reported.
    """

    value: float
    n_measurements: int
    points: Tensor
    values: Tensor
    reason: str | None = None
    interval: tuple[float, float] | None = None
    uncertainty: float | None = None


class MultipointProblem(ABC):
    """Base class of every multipoint problem.

    Subclasses set ``name``, ``domain``, ``observable_names`` and ``virtual_objective`` and implement
    :meth:`measure`. What else they offer they declare in ``capabilities`` (:class:`Capabilities`: a known
    optimum, a true objective, the noise, measurement features, the noise seed); ``optimum``, ``noise_std``,
    ``relative_noise_std``, ``measurement_features`` and ``quadratic_controls`` read and set the fields of the
    same names. ``objective_display`` says how people read the objective (name, unit, scale; display only). ``dry_run``
    true: the problem measures nothing by design (every value NaN with its reason, e.g. a machine adapter that
    only checks each point), so NaN rows are not failures to warn about.
    """

    name: str = "unnamed"
    domain: JointDomain
    observable_names: tuple[str, ...]
    virtual_objective: "VirtualObjective"
    capabilities: Capabilities = Capabilities()
    optimum = _Declared()
    noise_std = _Declared()
    relative_noise_std = _Declared()
    measurement_features = _Declared()
    quadratic_controls = _Declared()
    objective_display: ObjectiveDisplay = ObjectiveDisplay()
    dry_run: bool = False

    @property
    def m(self) -> int:
        """Number of observables."""
        return len(self.observable_names)

    @abstractmethod
    def measure(self, points: Tensor, context: MeasurementContext) -> Measurements:
        """Measure the observables at joint points ``(n, d)`` in physical units.

        ``context`` (:class:`~multipoint.common.seeding.MeasurementContext`) is the measurement's randomness, handed
        over by the run loop: a simulated problem draws its noise from ``context.generator`` (torch) or
        ``context.numpy``, and then a run resumed from its record measures exactly what the uninterrupted run
        would have; a machine ignores it. To measure by hand, pass :attr:`own_context`. (A problem whose
        ``measure`` takes only ``points`` still runs, but its randomness is its own, and ``multipoint resume``
        warns that it is not replayed.)

        Must not raise for a failed measurement: return NaN in that row with the reason.
        """

    @property
    def own_context(self) -> MeasurementContext:
        """The context of measurements made outside a run loop (by hand, a baseline's full scans): one stream,
        seeded with ``capabilities.noise_seed`` (0 if none), that every such measurement continues."""
        ctx = self.__dict__.get("_own_context")
        if ctx is None:
            seed = self.capabilities.noise_seed
            ctx = self.__dict__["_own_context"] = MeasurementContext(None, 0 if seed is None else seed)
        return ctx

    def true_objective(self, controls: Tensor) -> Tensor:
        """Noise-free objective ``(C,)`` of control settings ``(C, dc)``; benchmarks only (declared by
        ``capabilities.true_objective``)."""
        raise NotImplementedError(f"problem {self.name!r} has no ground-truth objective")

    def extra_truth(self, name: str) -> NamedTruth:
        """The :class:`NamedTruth` called ``name`` in ``capabilities.extra_truths``; ``KeyError`` naming the
        ones there are otherwise."""
        for t in self.capabilities.extra_truths:
            if t.name == name:
                return t
        raise KeyError(
            f"problem {self.name!r}: no extra truth {name!r}; it has {[t.name for t in self.capabilities.extra_truths]}"
        )

    def query_objective(self, controls: Tensor) -> ObjectiveQuery:
        """Run the full multipoint query at one control setting ``(dc,)`` by measuring for real.

        The default runs the virtual objective's scan procedure on :meth:`measure` instead of on a model
        sample, with the bootstrap interval of :func:`~multipoint.contract.query_interval.scan_bootstrap_interval` where
        the noise is declared; problems whose machine-side procedure differs (e.g. an adaptive quad scan)
        override it.
        """
        from multipoint.contract.query_interval import scan_bootstrap_interval
        from multipoint.contract.virtual import measured_function

        f, log = measured_function(self)
        controls = torch.as_tensor(controls, dtype=torch.float64).reshape(1, 1, self.domain.dc)
        value = self.virtual_objective.evaluate(f, controls)[0, 0].item()
        points, values, reasons = log.concatenated()
        reason = None if value == value else "objective could not be computed from the scan"
        interval = scan_bootstrap_interval(self, points, values, value) if reason is None else None
        return ObjectiveQuery(value, points.shape[0], points, values, reason, interval)

    def describe(self) -> dict:
        """A JSON-ready description (for the run record)."""
        return dict(
            name=self.name,
            domain=self.domain.describe(),
            observables=list(self.observable_names),
            objective_display=self.objective_display.describe(),
        )

    def bind_run_dir(self, run_dir) -> None:
        """Called with the run directory before a recorded run starts: a problem may keep its own logs there
        (e.g. every read and write of a machine). The default does nothing."""

    def close(self) -> dict[str, str] | None:
        """Release machine connections or other resources; the default does nothing. A problem that changes a
        machine may return what it could not put back as found, ``{what: why}`` (``None`` or ``{}``: nothing);
        a run from the command line then ends with :attr:`multipoint.cli.exits.ExitCode.NOT_RESTORED`."""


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
