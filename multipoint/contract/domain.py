"""Joint control x measurement domains: named variables with bounds and units.

A multipoint problem lives on a *joint domain*: the control variables (what the optimiser tunes, e.g. the
solenoid of an injector) together with the measurement variables (what a multipoint query scans, e.g. the
scan quadrupole). Points are always in physical units at public boundaries, shape ``(..., n, d)`` with the
columns in the order the variables were given; models work in the unit cube.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable, Literal, Sequence

import torch
from torch import Tensor

Role = Literal["control", "measurement"]


class DomainError(ValueError):
    """A variable or domain definition, or a point given to a domain, is invalid."""


@dataclass(frozen=True)
class Variable:
    """One named variable of a joint domain.

    Attributes:
        name: unique name (a PV-like or descriptive label).
        lower, upper: bounds in physical units, finite, ``lower < upper``.
        role: ``"control"`` (tuned by the optimiser) or ``"measurement"`` (scanned by a multipoint query).
        unit: physical unit, for display only (e.g. ``"kG"``).
    """

    name: str
    lower: float
    upper: float
    role: Role = "control"
    unit: str = ""

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name.strip():
            raise DomainError(f"variable name={self.name!r}: expected a non-empty string")
        for field in ("lower", "upper"):
            value = getattr(self, field)
            if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
                raise DomainError(f"variable {self.name!r}: {field}={value!r}, expected a finite number")
        if not self.lower < self.upper:
            raise DomainError(f"variable {self.name!r}: lower={self.lower!r} must be below upper={self.upper!r}")
        if self.role not in ("control", "measurement"):
            raise DomainError(f"variable {self.name!r}: role={self.role!r}, expected 'control' or 'measurement'")


def control(name: str, lower: float, upper: float, unit: str = "") -> Variable:
    """Shorthand for a control variable."""
    return Variable(name, float(lower), float(upper), "control", unit)


def measurement(name: str, lower: float, upper: float, unit: str = "") -> Variable:
    """Shorthand for a measurement variable."""
    return Variable(name, float(lower), float(upper), "measurement", unit)


class JointDomain:
    """An ordered set of control and measurement variables.

    Column ``i`` of a joint point is ``variables[i]``. ``control_index`` and ``measurement_index`` give the
    columns of each role, so ``X[..., domain.control_index]`` are the controls of joint points ``X``.
    """

    def __init__(self, variables: Iterable[Variable]):
        self.variables: tuple[Variable, ...] = tuple(variables)
        seen: set[str] = set()
        for v in self.variables:
            if not isinstance(v, Variable):
                raise DomainError(f"variables: got {v!r}, expected a multipoint.Variable")
            if v.name in seen:
                raise DomainError(f"variable {v.name!r}: duplicate name in the domain")
            seen.add(v.name)
        if not any(v.role == "control" for v in self.variables):
            raise DomainError("domain: no control variable; a multipoint problem needs at least one")
        if not any(v.role == "measurement" for v in self.variables):
            raise DomainError("domain: no measurement variable; a multipoint problem needs at least one")
        self.names: tuple[str, ...] = tuple(v.name for v in self.variables)
        self.control_index: tuple[int, ...] = tuple(i for i, v in enumerate(self.variables) if v.role == "control")
        self.measurement_index: tuple[int, ...] = tuple(
            i for i, v in enumerate(self.variables) if v.role == "measurement"
        )
        self.control_names = tuple(self.names[i] for i in self.control_index)
        self.measurement_names = tuple(self.names[i] for i in self.measurement_index)
        self.bounds = torch.tensor(
            [[v.lower for v in self.variables], [v.upper for v in self.variables]], dtype=torch.float64
        )
        """Bounds of the joint domain, shape ``(2, d)``: row 0 lower, row 1 upper (physical units)."""
        self._control_bounds = self.bounds[:, list(self.control_index)]
        self._measurement_bounds = self.bounds[:, list(self.measurement_index)]

    # -- sizes ---------------------------------------------------------------------------------------
    @property
    def d(self) -> int:
        """Number of joint variables."""
        return len(self.variables)

    @property
    def dc(self) -> int:
        """Number of control variables."""
        return len(self.control_index)

    @property
    def dm(self) -> int:
        """Number of measurement variables."""
        return len(self.measurement_index)

    @property
    def control_bounds(self) -> Tensor:
        """Bounds of the controls, ``(2, dc)``."""
        return self._control_bounds

    @property
    def measurement_bounds(self) -> Tensor:
        """Bounds of the measurement variables, ``(2, dm)``."""
        return self._measurement_bounds

    def __repr__(self) -> str:
        inner = ", ".join(
            f"{v.name}[{v.role[0]}]({v.lower}, {v.upper}){v.unit and ' ' + v.unit}" for v in self.variables
        )
        return f"JointDomain({inner})"

    def describe(self) -> list[dict]:
        """A JSON-ready description of every variable."""
        return [dict(name=v.name, lower=v.lower, upper=v.upper, role=v.role, unit=v.unit) for v in self.variables]

    @classmethod
    def from_description(cls, rows: Sequence[dict]) -> "JointDomain":
        """Inverse of :meth:`describe`."""
        return cls(Variable(**row) for row in rows)

    # -- scaling -------------------------------------------------------------------------------------
    def to_unit(self, X: Tensor) -> Tensor:
        """Physical joint points ``(..., d)`` to the unit cube."""
        X = self._check(X, self.d, "X")
        lo, hi = self.bounds.to(X)
        return (X - lo) / (hi - lo)

    def from_unit(self, U: Tensor) -> Tensor:
        """Unit-cube points ``(..., d)`` to physical units."""
        U = self._check(U, self.d, "U")
        lo, hi = self.bounds.to(U)
        return lo + U * (hi - lo)

    def controls_to_unit(self, C: Tensor) -> Tensor:
        """Physical controls ``(..., dc)`` to the unit cube."""
        C = self._check(C, self.dc, "controls")
        lo, hi = self.control_bounds.to(C)
        return (C - lo) / (hi - lo)

    def controls_from_unit(self, U: Tensor) -> Tensor:
        """Unit-cube controls ``(..., dc)`` to physical units."""
        U = self._check(U, self.dc, "controls")
        lo, hi = self.control_bounds.to(U)
        return lo + U * (hi - lo)

    # -- composing joint points ----------------------------------------------------------------------
    def join(self, controls: Tensor, measurements: Tensor) -> Tensor:
        """Joint points from controls ``(..., dc)`` and measurement settings ``(..., dm)`` (broadcast)."""
        controls = self._check(controls, self.dc, "controls")
        measurements = self._check(measurements, self.dm, "measurements")
        shape = torch.broadcast_shapes(controls.shape[:-1], measurements.shape[:-1])
        out = torch.empty(*shape, self.d, dtype=controls.dtype, device=controls.device)
        out[..., list(self.control_index)] = controls.expand(*shape, self.dc)
        out[..., list(self.measurement_index)] = measurements.to(controls.dtype).expand(*shape, self.dm)
        return out

    def split(self, X: Tensor) -> tuple[Tensor, Tensor]:
        """Controls ``(..., dc)`` and measurement settings ``(..., dm)`` of joint points ``(..., d)``."""
        X = self._check(X, self.d, "X")
        return X[..., list(self.control_index)], X[..., list(self.measurement_index)]

    def contains(self, X: Tensor, atol: float = 1e-12) -> Tensor:
        """Boolean ``(...)``: which joint points lie inside the bounds."""
        X = self._check(X, self.d, "X")
        lo, hi = self.bounds.to(X)
        return ((X >= lo - atol) & (X <= hi + atol)).all(-1)

    def check_points(self, X: Tensor, name: str = "points") -> Tensor:
        """Validate joint points ``(n, d)``: finite and within bounds; raise naming the first offender."""
        X = self._check(X, self.d, name)
        if X.ndim != 2:
            raise DomainError(f"{name}: shape {tuple(X.shape)}, expected (n, {self.d})")
        bad = ~torch.isfinite(X)
        lo, hi = self.bounds.to(X)
        out = (X < lo - 1e-9 * (hi - lo)) | (X > hi + 1e-9 * (hi - lo))
        for mask, what in ((bad, "not finite"), (out, "outside its bounds")):
            if mask.any():
                i, j = (int(t) for t in mask.nonzero()[0])
                v = self.variables[j]
                raise DomainError(
                    f"{name}[{i}]: {v.name}={X[i, j].item()!r} is {what}; expected within [{v.lower}, {v.upper}]"
                )
        return X

    # -- designs -------------------------------------------------------------------------------------
    def random(self, n: int, generator: torch.Generator | None = None) -> Tensor:
        """``n`` uniform random joint points ``(n, d)`` in physical units."""
        U = torch.rand(n, self.d, generator=generator, dtype=torch.float64)
        return self.from_unit(U)

    def sobol(self, n: int, seed: int = 0) -> Tensor:
        """``n`` scrambled Sobol joint points ``(n, d)`` in physical units."""
        engine = torch.quasirandom.SobolEngine(self.d, scramble=True, seed=seed)
        return self.from_unit(engine.draw(n, dtype=torch.float64))

    def random_controls(self, n: int, generator: torch.Generator | None = None) -> Tensor:
        """``n`` uniform random control settings ``(n, dc)``."""
        U = torch.rand(n, self.dc, generator=generator, dtype=torch.float64)
        return self.controls_from_unit(U)

    def sobol_controls(self, n: int, seed: int = 0) -> Tensor:
        """``n`` scrambled Sobol control settings ``(n, dc)``."""
        engine = torch.quasirandom.SobolEngine(self.dc, scramble=True, seed=seed)
        return self.controls_from_unit(engine.draw(n, dtype=torch.float64))

    @staticmethod
    def _check(X: Tensor, width: int, name: str) -> Tensor:
        if not isinstance(X, Tensor):
            X = torch.as_tensor(X, dtype=torch.float64)
        if X.ndim == 0 or X.shape[-1] != width:
            raise DomainError(f"{name}: shape {tuple(X.shape)}, expected last dimension {width}")
        return X
