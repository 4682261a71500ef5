"""Beamline configurations: one YAML file per emittance station, validated by pydantic.

A configuration names the scan quad, the screen or wire, the beam energy, the optics from the quad exit to
the screen, the design Twiss at the screen and the control variables with their PVs and bounds. The bundled
ones live in ``multipoint_emittance/configs``; a user adds one without code by passing the path of a YAML
file, or by putting it in a directory listed in the environment variable ``MULTIPOINT_EMITTANCE_CONFIGS``
(``os.pathsep``-separated) and using its file name (without ``.yaml``) as the name.

Machine-specific facts the public sources disagree on (the sign of a quad's setting, PV names) belong here,
never in code.
"""

from __future__ import annotations

import os
from importlib import resources
from pathlib import Path
from typing import Literal

import yaml
from pydantic import Field, ValidationError, model_validator

from multipoint.common.config import FrozenConfig

from .optics import ScanOptics

ENV_VAR = "MULTIPOINT_EMITTANCE_CONFIGS"


class BeamlineConfigError(ValueError):
    """A beamline configuration is missing or invalid; the message names the file, field, value, expectation."""


class ScanQuad(FrozenConfig):
    """The scan quadrupole: its name, PV, effective length, setting range and rough-scan settings (kG)."""

    name: str
    pv: str
    length_m: float = Field(gt=0)
    bounds_kg: tuple[float, float]
    rough_kg: tuple[float, ...] = Field(min_length=3)
    polarity: Literal[1, -1] = 1

    @model_validator(mode="after")
    def _check(self) -> "ScanQuad":
        lo, hi = self.bounds_kg
        if not lo < hi:
            raise ValueError(f"bounds_kg={list(self.bounds_kg)}: expected [lower, upper] with lower < upper")
        outside = [q for q in self.rough_kg if not lo <= q <= hi]
        if outside:
            raise ValueError(f"rough_kg: {outside} outside bounds_kg={list(self.bounds_kg)}")
        return self


class Screen(FrozenConfig):
    """Where the beam size is measured."""

    name: str
    pv: str
    kind: Literal["otr", "wire", "yag"]


class Downstream(FrozenConfig):
    """Optics from the quad exit to the screen: a drift, or a 2x2 matrix per plane."""

    drift_m: float | None = Field(default=None, gt=0)
    matrix_x: tuple[tuple[float, float], tuple[float, float]] | None = None
    matrix_y: tuple[tuple[float, float], tuple[float, float]] | None = None

    @model_validator(mode="after")
    def _one_form(self) -> "Downstream":
        has_matrix = self.matrix_x is not None or self.matrix_y is not None
        if (self.drift_m is None) == (not has_matrix):
            raise ValueError("expected either drift_m or both matrix_x and matrix_y")
        if has_matrix:
            for name in ("matrix_x", "matrix_y"):
                m = getattr(self, name)
                if m is None:
                    raise ValueError(f"{name} missing: give both matrix_x and matrix_y")
                det = m[0][0] * m[1][1] - m[0][1] * m[1][0]
                if abs(det - 1.0) > 1e-6:
                    raise ValueError(f"{name}={m}: determinant {det:.6g}, expected 1 (symplectic 2x2 transport)")
        return self

    def matrices(self) -> dict:
        if self.drift_m is not None:
            d = ((1.0, self.drift_m), (0.0, 1.0))
            return {"x": d, "y": d}
        return {"x": self.matrix_x, "y": self.matrix_y}


class Twiss(FrozenConfig):
    beta: float = Field(gt=0)
    alpha: float


class DesignTwiss(FrozenConfig):
    """Design Twiss at the screen, per plane; ``quad_kg``: the scan-quad setting at which they hold (optional)."""

    x: Twiss
    y: Twiss
    quad_kg: float | None = None


class ControlVariable(FrozenConfig):
    """A tuning variable: its short name, setpoint PV, bounds and unit (machine units)."""

    name: str
    pv: str
    lower: float
    upper: float
    unit: str = ""

    @model_validator(mode="after")
    def _bounds(self) -> "ControlVariable":
        if not self.lower < self.upper:
            raise ValueError(f"lower={self.lower} upper={self.upper}: expected lower < upper")
        return self


class Beamline(FrozenConfig):
    """One emittance station. Energies in MeV, lengths in metres, quad settings in kG."""

    name: str
    description: str = ""
    energy_mev: float = Field(gt=0.511)
    charge_pc: float | None = Field(default=None, gt=0)
    scan_quad: ScanQuad
    screen: Screen
    downstream: Downstream
    design_twiss: DesignTwiss
    controls: tuple[ControlVariable, ...] = Field(min_length=1)

    @model_validator(mode="after")
    def _unique_controls(self) -> "Beamline":
        names = [c.name for c in self.controls]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(f"controls: duplicate names {dup}")
        return self

    def with_scan_bounds(self, lower: float, upper: float) -> "Beamline":
        """A copy whose scan range is cut to ``[lower, upper]`` kG (rough scan: 4 settings evenly over the cut)."""
        lo, hi = max(self.scan_quad.bounds_kg[0], lower), min(self.scan_quad.bounds_kg[1], upper)
        if not lo < hi:
            raise BeamlineConfigError(
                f"beamline {self.name!r}: scan range {list(self.scan_quad.bounds_kg)} kG and "
                f"[{lower:g}, {upper:g}] kG do not overlap"
            )
        if (lo, hi) == tuple(self.scan_quad.bounds_kg):
            return self
        data = self.model_dump()
        data["scan_quad"].update(bounds_kg=(lo, hi), rough_kg=(lo, lo + (hi - lo) / 3, hi - (hi - lo) / 3, hi))
        return Beamline.model_validate(data)

    def optics(self, thin: bool = False) -> ScanOptics:
        """The :class:`ScanOptics` the fits use."""
        return ScanOptics(
            energy_ev=self.energy_mev * 1e6,
            quad_length=self.scan_quad.length_m,
            downstream=self.downstream.matrices(),
            quad_bounds_kg=tuple(self.scan_quad.bounds_kg),
            polarity=float(self.scan_quad.polarity),
            thin=thin,
            design_twiss={
                p: (getattr(self.design_twiss, p).beta, getattr(self.design_twiss, p).alpha) for p in ("x", "y")
            },
            design_quad_kg=self.design_twiss.quad_kg,
        )


def _search_dirs() -> list[Path]:
    extra = [Path(p) for p in os.environ.get(ENV_VAR, "").split(os.pathsep) if p]
    return extra + [Path(str(resources.files("multipoint_emittance") / "configs"))]


def available_beamlines() -> list[str]:
    """Names of every configuration found (user directories first, then the bundled ones)."""
    names: list[str] = []
    for d in _search_dirs():
        if d.is_dir():
            names += [p.stem for p in sorted(d.glob("*.yaml")) if p.stem not in names]
    return names


def load_beamline(name_or_path: str | os.PathLike) -> Beamline:
    """Load a configuration by name (see :func:`available_beamlines`) or from a YAML file path."""
    path = Path(name_or_path)
    if not (path.suffix in (".yaml", ".yml") and path.exists()):
        found = [d / f"{name_or_path}.yaml" for d in _search_dirs() if (d / f"{name_or_path}.yaml").exists()]
        if not found:
            raise BeamlineConfigError(
                f"beamline {str(name_or_path)!r}: not a YAML file and not a known name; expected one of "
                f"{available_beamlines()} or a path to a .yaml file"
            )
        path = found[0]
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise BeamlineConfigError(f"{path}: not valid YAML: {exc}") from exc
    return parse_beamline(data, source=str(path))


def parse_beamline(data: object, source: str = "<data>") -> Beamline:
    """Validate a mapping as a :class:`Beamline`; errors name each field, its value and what was expected."""
    if not isinstance(data, dict):
        raise BeamlineConfigError(f"{source}: top level is {type(data).__name__}, expected a mapping")
    try:
        return Beamline.model_validate(data)
    except ValidationError as exc:
        lines = []
        for e in exc.errors():
            loc = ".".join(str(p) for p in e["loc"]) or "<top>"
            if e["type"] == "missing":
                lines.append(f"  {loc}: missing: this field is required")
            else:
                lines.append(f"  {loc}: value={e.get('input')!r}: {e['msg']}")
        raise BeamlineConfigError(f"{source}: invalid beamline configuration\n" + "\n".join(lines)) from None
