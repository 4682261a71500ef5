"""An injector surrogate in the LUME model format, evaluated through ``lume-torch`` by PV name.

The format is lume-torch's (PyPI ``lume-torch``, SLAC; formerly ``lume-model``): a ``model_config.yaml``
with ``model_class: TorchModel``, ``input_variables`` / ``output_variables`` (per variable its name, a PV
name where one exists, ``variable_class``, ``default_value``, ``value_range``, ``unit``, ``read_only``),
``model`` (a pickled ``torch.nn.Module``) and ``input_transformers`` / ``output_transformers`` (botorch
``AffineInputTransform`` files, each honouring its own ``reverse`` flag). The published LCLS Cu injector
surrogate (GitHub ``slaclab/lcls_cu_injector_ml_model``, ``lcls_cu_inj_model/resources/``; no licence, so
never shipped here) is one such model: 16 inputs in machine units, outputs ``OTRS:IN20:571:XRMS`` /
``YRMS`` in ``um``, ``sigma_z`` in ``m`` and the network's own normalised emittances ``norm_emit_x`` /
``norm_emit_y`` in ``m.rad`` (all from its ``model_config.yaml``). ``lume_torch.models.TorchModel`` evaluates
it (``evaluate({pv_name: value})``); this module adds what an emittance problem needs on top:

- a *map* (YAML, :class:`LumeMap`; bundled: ``lume_maps/lcls-cu-injector.yaml``) naming the beamline and
  which model variables are its controls (by PV name, default: each beamline control's ``pv``), its scan
  quad, its two beam sizes and, optionally, its own emittance outputs (``emittance: {x: ..., y: ...}``;
  :meth:`LumeInjector.network_emittances`);
- units from the config's unit strings, converted to the problem's (kG, kG m, metres); a unit this module
  does not know is refused, never guessed;
- every input not mapped stays at the config's ``default_value`` (the model's operating point), or at a
  value given by name in ``fixed`` (checked against its ``value_range``; a ``read_only`` input cannot be
  moved off its default);
- ranges: each control bound must lie inside the variable's ``value_range`` (else an error naming both);
  the scan range is the intersection of the beamline's and the scan quad's ``value_range``, so the network
  is not asked to extrapolate. A scan range of one's own (``scan_range_kg``) must lie inside the scan quad's
  ``value_range`` too, unless ``allow_outside_value_range`` says otherwise: then every input used outside its
  ``value_range`` is named in an :class:`ExtrapolationWarning` and in :attr:`LumeInjector.outside_value_range`
  (the paper scanned Q5 over -6 ... 0 kG, the rough scan of ``slaclab/PyEmittance``, while the published
  network's QE04 ``value_range`` ends at -1.08 kG).

Files are opened with ``torch.load(weights_only=True)`` and an allow-list of module classes, so no code in a
file runs; ``trust_pickles=True`` hands the paths to lume-torch's own loader (``weights_only=False``) for
models built from other classes. lume-torch is an optional dependency: ``pip install -e '.[lume]'``.
"""

from __future__ import annotations

import hashlib
import logging
import math
import os
import re
import warnings
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import torch
import yaml
from botorch.models.transforms.input import AffineInputTransform, Normalize
from pydantic import ValidationError
from torch import Tensor, nn

from multipoint.common.config import FrozenConfig

from ..beamline import Beamline, load_beamline

log = logging.getLogger(__name__)

ENV_VAR = "MULTIPOINT_LCLS_NN_DIR"
CONFIG_NAME = "model_config.yaml"
DEFAULT_MAP = "lcls-cu-injector"

#: module classes a model or transformer file may hold (``torch.load(weights_only=True)`` refuses others)
SAFE_CLASSES = [
    nn.Sequential,
    nn.ModuleList,
    nn.Linear,
    nn.ELU,
    nn.ReLU,
    nn.LeakyReLU,
    nn.Tanh,
    nn.Sigmoid,
    nn.SiLU,
    nn.GELU,
    nn.Softplus,
    nn.Dropout,
    nn.Identity,
    AffineInputTransform,
    Normalize,
]

#: unit strings by quantity, with the factor to the quantity's reference unit (first entry)
UNITS: dict[str, dict[str, float]] = {
    "length": {"m": 1.0, "mm": 1e-3, "um": 1e-6, "µm": 1e-6, "μm": 1e-6, "micron": 1e-6, "nm": 1e-9},
    "integrated gradient": {"kG": 1.0, "T": 10.0},  # a quadrupole's BCTRL (SLAC: kG)
    "integrated field": {"kG*m": 1.0, "kG m": 1.0, "kG.m": 1.0, "kGm": 1.0, "T*m": 10.0, "T m": 10.0, "T.m": 10.0},
    # a normalised emittance; the published config writes "m.rad" (µm alone is a length here, never an emittance)
    "emittance": {
        "m rad": 1.0,
        "m.rad": 1.0,
        "m*rad": 1.0,
        "mm mrad": 1e-6,
        "mm.mrad": 1e-6,
        "mm*mrad": 1e-6,
        "um rad": 1e-6,
        "um.rad": 1e-6,
        "um*rad": 1e-6,
        "nm rad": 1e-9,
        "nm.rad": 1e-9,
        "nm*rad": 1e-9,
    },
}


class LumeModelError(ValueError):
    """A LUME model, its map or an option is unusable; the message names the file or field, value, expectation."""


class ExtrapolationWarning(UserWarning):
    """A model input is used outside its ``value_range`` because the caller asked for it
    (``allow_outside_value_range``): the network answers there from no training data."""


def _quantity(unit: str) -> str | None:
    for quantity, table in UNITS.items():
        if unit in table:
            return quantity
    return None


def unit_factor(unit: str | None, to_unit: str, what: str) -> float:
    """The factor ``f`` with ``value[to_unit] = f * value[unit]``; a missing, unknown or mismatched unit raises.

    ``what`` names the variable in the error (e.g. ``"input QUAD:IN20:525:BCTRL"``).
    """
    known = {q: sorted(t) for q, t in UNITS.items()}
    if not unit or not to_unit:
        raise LumeModelError(f"{what}: no unit in the model config; give one in the map's 'units' (known: {known})")
    for u in (unit, to_unit):
        if _quantity(u) is None:
            raise LumeModelError(f"{what}: unit {u!r} is not one this loader knows; expected one of {known}")
    q_from, q_to = _quantity(unit), _quantity(to_unit)
    if q_from != q_to:
        raise LumeModelError(f"{what}: unit {unit!r} ({q_from}) cannot be converted to {to_unit!r} ({q_to})")
    return UNITS[q_from][unit] / UNITS[q_to][to_unit]


# -- files ------------------------------------------------------------------------------------------------


def resolve_config(path: str | os.PathLike | None = None) -> Path:
    """The model config from a folder (holding ``model_config.yaml``), a config path, or ``$MULTIPOINT_LCLS_NN_DIR``."""
    raw = path if path is not None else os.environ.get(ENV_VAR)
    if not raw:
        raise FileNotFoundError(
            f"LUME model: none given; pass directory=FOLDER_OR_CONFIG or set {ENV_VAR} to the "
            f"folder holding {CONFIG_NAME} and the files it names"
        )
    p = Path(raw).expanduser()
    if p.is_dir():
        if not (p / CONFIG_NAME).is_file():
            found = sorted(x.name for x in p.glob("*.yaml")) + sorted(x.name for x in p.glob("*.yml"))
            raise FileNotFoundError(
                f"LUME model folder {str(p)!r}: no {CONFIG_NAME} (YAML files there: {found}); "
                "pass the config's path instead"
            )
        p = p / CONFIG_NAME
    if not p.is_file():
        raise FileNotFoundError(
            f"LUME model {str(p)!r}: missing; expected the folder holding {CONFIG_NAME} or the config's path"
        )
    return p


def _read_config(path: Path) -> dict:
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise LumeModelError(f"{path}: not valid YAML: {exc}") from None
    if not isinstance(data, dict):
        raise LumeModelError(f"{path}: top level is {type(data).__name__}, expected a mapping")
    if data.get("model_class", "TorchModel") != "TorchModel":
        raise LumeModelError(f"{path}: model_class={data['model_class']!r}, expected 'TorchModel'")
    for key in ("input_variables", "output_variables", "model"):
        if key not in data:
            raise LumeModelError(f"{path}: missing {key!r}, a lume-torch TorchModel config needs it")
    for key in ("input_variables", "output_variables"):
        variables = data[key]
        if isinstance(variables, dict):  # lume-torch accepts {name: {...}} and [{name: ..., ...}]
            variables = [{**v, "name": n} for n, v in variables.items()]
        data[key] = [_normalise_variable(dict(v), path) for v in variables]
    return data


def _normalise_variable(var: dict, path: Path) -> dict:
    # The published LCLS config spells one output's unit "units:"; lume-torch forbids unknown keys.
    if "units" in var and "unit" not in var:
        log.info("%s: variable %s: reading 'units' as 'unit'", path, var.get("name"))
        var["unit"] = var.pop("units")
    return var


def file_names(config: Path) -> list[Path]:
    """The config and every file it names (model, transformers), in order: what the model's hash covers."""
    data = yaml.safe_load(config.read_text())
    names = [data["model"], *(data.get("input_transformers") or []), *(data.get("output_transformers") or [])]
    return [config] + [config.parent / n for n in names]


def files_hash(paths: list[Path]) -> str:
    """SHA-256 over the bytes of ``paths`` (each length-prefixed, in order)."""
    h = hashlib.sha256()
    for p in paths:
        data = p.read_bytes()
        h.update(len(data).to_bytes(8, "little"))
        h.update(data)
    return h.hexdigest()


def _safe_load(path: Path) -> Any:
    if not path.is_file():
        raise FileNotFoundError(f"{path}: named in the model config but missing")
    try:
        with torch.serialization.safe_globals(SAFE_CLASSES):
            return torch.load(path, weights_only=True, map_location="cpu")
    except Exception as exc:  # the unpickler's message names the class that is not allowed
        found = re.search(r"Unsupported global: GLOBAL (\S+)", str(exc))
        why = f"it holds {found.group(1)}, not in" if found else f"{type(exc).__name__}: {str(exc)[:200]}; with"
        raise LumeModelError(
            f"{path}: could not be read with torch.load(weights_only=True): {why} the allow-list "
            f"{[c.__name__ for c in SAFE_CLASSES]}. If you trust the file, pass trust_pickles=True"
        ) from None


def load_torch_model(config: str | os.PathLike | None = None, trust_pickles: bool = False):
    """A ``lume_torch.models.TorchModel`` from a config (or its folder); see the module docstring."""
    try:
        with warnings.catch_warnings():  # its dependencies' deprecation notices at import are not ours to show
            warnings.simplefilter("ignore", (DeprecationWarning, PendingDeprecationWarning))
            from lume_torch.base import parse_config
            from lume_torch.models import TorchModel
    except ImportError as exc:
        raise ImportError(f"LUME models need lume-torch: pip install -e '.[lume]' ({exc})") from None
    path = resolve_config(config)
    data = _read_config(path)
    d = path.parent
    files = {
        "model": data["model"],
        "input_transformers": data.get("input_transformers") or [],
        "output_transformers": data.get("output_transformers") or [],
    }
    if trust_pickles:
        data.update(
            model=str(d / files["model"]),
            input_transformers=[str(d / f) for f in files["input_transformers"]],
            output_transformers=[str(d / f) for f in files["output_transformers"]],
        )
    else:
        data.update(
            model=_safe_load(d / files["model"]),
            input_transformers=[_safe_load(d / f) for f in files["input_transformers"]],
            output_transformers=[_safe_load(d / f) for f in files["output_transformers"]],
        )
        if not isinstance(data["model"], nn.Module):
            raise LumeModelError(
                f"{d / files['model']}: holds a {type(data['model']).__name__}, expected a torch.nn.Module"
            )
    try:
        return TorchModel(**parse_config(data))
    except (ValidationError, ValueError, TypeError, KeyError) as exc:
        raise LumeModelError(f"{path}: lume-torch refused the config: {exc}") from None


# -- the map ----------------------------------------------------------------------------------------------


class SizeOutputs(FrozenConfig):
    """The model outputs that are the rms beam sizes at the beamline's screen."""

    x: str
    y: str


class EmittanceOutputs(FrozenConfig):
    """The model outputs that are the network's own normalised emittances (e.g. the published ``norm_emit_x``,
    ``norm_emit_y``, unit ``m.rad``)."""

    x: str
    y: str


class LumeMap(FrozenConfig):
    """How an emittance problem's variables meet a LUME model's (all model variables named by PV name).

    Attributes:
        beamline: the beamline (name or YAML path) whose screen the model's sizes are at.
        controls: control name -> model input; ``None``: each beamline control's ``pv``.
        scan_quad: the model input of the scan quad's setting.
        sizes: the model outputs of the rms sizes ``x`` and ``y``.
        emittance: the model outputs of its own normalised emittances ``x`` and ``y`` (an emittance unit:
            ``m.rad``, ``mm.mrad``, ...), or ``None``: the model's own emittance is not used. Named, they give
            the problem a second truth (:func:`.nn_truth.network_truth`).
        units: units for model variables whose config gives none (a unit the config gives wins if equal,
            and a different one is an error).
        fixed: model inputs held at other values than their ``default_value``, by name (model units).
    """

    beamline: str
    controls: dict[str, str] | None = None
    scan_quad: str
    sizes: SizeOutputs
    emittance: EmittanceOutputs | None = None
    units: dict[str, str] = {}
    fixed: dict[str, float] = {}


def load_lume_map(name_or_path: str | os.PathLike | None = None) -> LumeMap:
    """A map by bundled name (``lume_maps/NAME.yaml``, default ``lcls-cu-injector``) or from a YAML path."""
    raw = str(name_or_path) if name_or_path is not None else DEFAULT_MAP
    path = Path(raw)
    if path.suffix not in (".yaml", ".yml"):
        bundled = resources.files("multipoint_emittance").joinpath("simulator", "lume_maps", f"{raw}.yaml")
        if not bundled.is_file():
            names = sorted(
                p.name[:-5]
                for p in resources.files("multipoint_emittance").joinpath("simulator", "lume_maps").iterdir()
                if p.name.endswith(".yaml")
            )
            raise LumeModelError(f"map={raw!r}: not a YAML path and not a bundled map; expected one of {names}")
        path = Path(str(bundled))
    try:
        data = yaml.safe_load(path.read_text())
        return LumeMap.model_validate(data)
    except (OSError, yaml.YAMLError) as exc:
        raise LumeModelError(f"map {path}: cannot be read: {exc}") from None
    except ValidationError as exc:
        lines = [f"  {'.'.join(map(str, e['loc']))}: value={e.get('input')!r}: {e['msg']}" for e in exc.errors()]
        raise LumeModelError(f"map {path}: invalid\n" + "\n".join(lines)) from None


# -- the surrogate in the problem's terms -----------------------------------------------------------------


@dataclass(frozen=True)
class InputInfo:
    """One model input: its name (PV), unit, default (the operating point) and training range."""

    name: str
    unit: str | None
    default: float
    value_range: tuple[float, float]
    read_only: bool


def _input_info(var) -> InputInfo:
    lo, hi = var.value_range if var.value_range is not None else (-math.inf, math.inf)
    default = float(var.default_value)
    return InputInfo(var.name, var.unit, default, (float(lo), float(hi)), bool(var.read_only))


class LumeInjector:
    """A LUME injector model seen as beam sizes at a beamline's screen, in the problem's units.

    Args:
        model: a ``lume_torch.models.TorchModel`` (see :func:`load_torch_model`).
        mapping: a :class:`LumeMap`.
        fixed: more fixed inputs by name (model units), on top of the map's ``fixed``.
        control_bounds: the problem's bounds per control name (the beamline's when ``None``), in the
            beamline's units; each must lie inside the mapped input's ``value_range``.
        scan_range_kg: the scan quad's range ``(lower, upper)`` in kG; ``None``: the beamline's cut to the
            scan quad's ``value_range``. It must lie inside the beamline's scan-quad range, and inside the
            ``value_range`` unless ``allow_outside_value_range``.
        allow_outside_value_range: let ``scan_range_kg`` reach beyond the scan quad's ``value_range``; each
            input so used is then named in an :class:`ExtrapolationWarning` and in
            :attr:`outside_value_range` (which the problem's record keeps). Never silently.

    Attributes:
        control_names: the controls, in the beamline's order.
        beamline: the map's beamline with its scan range cut to the scan quad's ``value_range`` (or set to
            ``scan_range_kg``).
        inputs: every model input's :class:`InputInfo`, by name; ``fixed_values``: the value each unmapped
            input is held at (model units).
        emittance_outputs: the model outputs of its own emittances ``(x, y)``, or ``None`` (the map names none).
        outside_value_range: one entry per input used outside its ``value_range`` (``input``, ``unit``,
            ``value_range``, ``used``: ranges in the model's units); empty unless allowed.
    """

    def __init__(
        self,
        model,
        mapping: LumeMap,
        fixed: dict[str, float] | None = None,
        control_bounds: dict[str, tuple[float, float]] | None = None,
        scan_range_kg: tuple[float, float] | None = None,
        allow_outside_value_range: bool = False,
    ):
        self.model = model
        self.mapping = mapping
        self.inputs = {v.name: _input_info(v) for v in model.input_variables}
        outputs = {v.name: v for v in model.output_variables}
        base = load_beamline(mapping.beamline)
        controls = mapping.controls if mapping.controls is not None else {c.name: c.pv for c in base.controls}
        known = {c.name: c for c in base.controls}
        unknown = sorted(set(controls) - set(known))
        if unknown:
            raise LumeModelError(f"map controls {unknown}: not controls of beamline {base.name!r} ({sorted(known)})")
        self.control_names = tuple(c.name for c in base.controls if c.name in controls)
        for name, var in (*((n, controls[n]) for n in self.control_names), ("scan_quad", mapping.scan_quad)):
            if var not in self.inputs:
                raise LumeModelError(f"map {name}={var!r}: not an input of the model; inputs: {sorted(self.inputs)}")
        for plane, var in (("x", mapping.sizes.x), ("y", mapping.sizes.y)):
            if var not in outputs:
                raise LumeModelError(
                    f"map sizes.{plane}={var!r}: not an output of the model; outputs: {sorted(outputs)}"
                )
        if mapping.emittance is not None:
            for plane, var in (("x", mapping.emittance.x), ("y", mapping.emittance.y)):
                if var not in outputs:
                    raise LumeModelError(
                        f"map emittance.{plane}={var!r}: not an output of the model; outputs: "
                        f"{sorted(outputs)} (a map without 'emittance' uses the sizes alone)"
                    )
        self.control_inputs = tuple(controls[n] for n in self.control_names)
        # problem units -> model units (inputs); model units -> metres (outputs)
        self.control_factors = tuple(
            unit_factor(known[n].unit, self._unit(controls[n], self.inputs), f"input {controls[n]}")
            for n in self.control_names
        )
        self.quad_factor = unit_factor("kG", self._unit(mapping.scan_quad, self.inputs), f"input {mapping.scan_quad}")
        self.size_outputs = (mapping.sizes.x, mapping.sizes.y)
        self.size_factors = tuple(unit_factor(self._unit(o, outputs), "m", f"output {o}") for o in self.size_outputs)
        self.emittance_outputs = None if mapping.emittance is None else (mapping.emittance.x, mapping.emittance.y)
        self.emittance_factors = (
            None
            if self.emittance_outputs is None
            else tuple(unit_factor(self._unit(o, outputs), "m rad", f"output {o}") for o in self.emittance_outputs)
        )
        self.fixed_values = self._fixed({**mapping.fixed, **(fixed or {})})
        self._units = {n: known[n].unit for n in self.control_names}
        bounds = control_bounds or {c.name: (c.lower, c.upper) for c in base.controls}
        self.check_control_bounds(bounds)
        self.beamline = self._scan_range(base, scan_range_kg, allow_outside_value_range)
        self.outside_value_range = self._outside_value_range(bounds)
        for entry in self.outside_value_range:
            warnings.warn(outside_message(entry), ExtrapolationWarning, stacklevel=2)
        self._check_at_operating_point()

    def _unit(self, name: str, variables: dict) -> str | None:
        given = self.mapping.units.get(name)
        var = variables[name]
        own = var.unit
        if given is not None and own and given != own:
            raise LumeModelError(f"map units.{name}={given!r}: the model config says {own!r}")
        return own or given

    def _fixed(self, overrides: dict[str, float]) -> dict[str, float]:
        mapped = set(self.control_inputs) | {self.mapping.scan_quad}
        out = {}
        for name, value in overrides.items():
            if name not in self.inputs:
                raise LumeModelError(f"fixed: {name!r} is not an input of the model; inputs: {sorted(self.inputs)}")
            if name in mapped:
                raise LumeModelError(f"fixed: {name!r} is a control or the scan quad of the problem, not a fixed input")
            info = self.inputs[name]
            v = float(value)
            lo, hi = info.value_range
            if not (math.isfinite(v) and lo <= v <= hi):
                raise LumeModelError(
                    f"fixed.{name}={value!r}: expected inside its value_range [{lo:g}, {hi:g}] "
                    f"{info.unit or ''}".rstrip()
                )
            if info.read_only and v != info.default:
                raise LumeModelError(
                    f"fixed.{name}={value!r}: the model config marks it read_only at its default_value {info.default:g}"
                )
            if v != info.default:
                out[name] = v
        return out

    def check_control_bounds(self, bounds: dict[str, tuple[float, float]]) -> None:
        """Refuse a control's bounds (by name, beamline units) outside its model input's ``value_range``."""
        for name, var, factor in zip(self.control_names, self.control_inputs, self.control_factors):
            if name not in bounds:
                continue
            info = self.inputs[var]
            lo, hi = sorted(b * factor for b in bounds[name])
            rlo, rhi = info.value_range
            if lo < rlo or hi > rhi:
                raise LumeModelError(
                    f"control {name} bounds [{bounds[name][0]:g}, {bounds[name][1]:g}] {self._units[name]}: outside "
                    f"the value_range [{rlo:g}, {rhi:g}] {info.unit} of model input {info.name} (the network "
                    "would extrapolate); narrow the bounds"
                )

    def _scan_range(self, base: Beamline, requested: tuple[float, float] | None, allow: bool) -> Beamline:
        """The beamline with its scan range: cut to the scan quad's ``value_range``, or ``requested`` (kG)."""
        info = self.inputs[self.mapping.scan_quad]
        rlo, rhi = sorted(v / self.quad_factor for v in info.value_range)
        if requested is None:
            try:
                return base.with_scan_bounds(rlo, rhi)
            except ValueError as exc:
                raise LumeModelError(f"scan quad {info.name}: its value_range [{rlo:g}, {rhi:g}] kG: {exc}") from None
        lo, hi = (float(v) for v in requested)
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise LumeModelError(
                f"scan_range_kg={list(requested)!r}: expected [lower, upper] in kG, finite, lower < upper"
            )
        blo, bhi = base.scan_quad.bounds_kg
        if lo < blo or hi > bhi:
            raise LumeModelError(
                f"scan_range_kg [{lo:g}, {hi:g}] kG: outside the setting range [{blo:g}, {bhi:g}] kG "
                f"of scan quad {base.scan_quad.name} in beamline {base.name!r}"
            )
        if (lo < rlo or hi > rhi) and not allow:
            raise LumeModelError(
                f"scan_range_kg [{lo:g}, {hi:g}] kG: outside the value_range [{rlo:g}, {rhi:g}] kG of model input "
                f"{info.name} (the network was not trained there and would extrapolate); pass "
                "allow_outside_value_range=true to scan there anyway, or a range inside it"
            )
        return base.with_scan_bounds(lo, hi)

    def _outside_value_range(self, bounds: dict[str, tuple[float, float]]) -> tuple[dict, ...]:
        """Every input whose used range (model units) leaves its ``value_range``: the scan quad over the scan
        range, each control over its bounds (refused before this, so never listed), each fixed input."""
        used = {
            var: sorted(b * f for b in bounds[n])
            for n, var, f in zip(self.control_names, self.control_inputs, self.control_factors)
            if n in bounds
        }
        used[self.mapping.scan_quad] = sorted(b * self.quad_factor for b in self.beamline.scan_quad.bounds_kg)
        used.update({name: [v, v] for name, v in self.fixed_values.items()})
        out = []
        for name, (lo, hi) in used.items():
            info = self.inputs[name]
            rlo, rhi = info.value_range
            if lo < rlo or hi > rhi:
                out.append(dict(input=name, unit=info.unit, value_range=[rlo, rhi], used=[lo, hi]))
        return tuple(out)

    def _check_at_operating_point(self) -> None:
        """Sizes at the defaults must be finite and positive: a wrong unit or file shows up here, at load."""
        c = torch.tensor(
            [[self.inputs[i].default / f for i, f in zip(self.control_inputs, self.control_factors)]],
            dtype=torch.float64,
        )
        q = torch.tensor([self.inputs[self.mapping.scan_quad].default / self.quad_factor], dtype=torch.float64)
        s = self.sizes(c, q)
        if not (torch.isfinite(s).all() and (s > 0).all()):
            raise LumeModelError(
                f"model outputs {self.size_outputs} at the config's defaults: {s[0].tolist()} m; "
                "expected finite positive beam sizes"
            )
        if self.emittance_outputs is not None:
            e = self.network_emittances(c)
            if not (torch.isfinite(e).all() and (e > 0).all()):
                raise LumeModelError(
                    f"model outputs {self.emittance_outputs} at the config's defaults: "
                    f"{e[0].tolist()} m rad; expected finite positive emittances"
                )

    def input_dict(self, controls: Tensor, quad_kg: Tensor) -> dict[str, Tensor]:
        """The model inputs by name ``(n,)`` each, model units, for controls ``(n, dc)`` and settings ``(n,)`` kG."""
        out = {name: controls[:, j] * f for j, (name, f) in enumerate(zip(self.control_inputs, self.control_factors))}
        out[self.mapping.scan_quad] = quad_kg * self.quad_factor
        n = controls.shape[0]
        out.update({name: torch.full((n,), v, dtype=torch.float64) for name, v in self.fixed_values.items()})
        return out

    def sizes(self, controls: Tensor, quad_kg: Tensor) -> Tensor:
        """Noise-free rms sizes ``(n, 2)`` in metres at controls ``(n, dc)`` (beamline units), settings ``(n,)`` kG."""
        controls = torch.as_tensor(controls, dtype=torch.float64)
        quad_kg = torch.as_tensor(quad_kg, dtype=torch.float64).reshape(-1)
        if controls.ndim != 2 or controls.shape[1] != len(self.control_names) or controls.shape[0] != quad_kg.shape[0]:
            raise ValueError(
                f"controls {tuple(controls.shape)}, quad_kg {tuple(quad_kg.shape)}: expected (n, "
                f"{len(self.control_names)}) columns {self.control_names} and (n,)"
            )
        with torch.no_grad():
            out = self.model.evaluate(self.input_dict(controls, quad_kg))
        cols = [out[name].reshape(-1).to(torch.float64) * f for name, f in zip(self.size_outputs, self.size_factors)]
        return torch.stack(cols, -1)

    def network_emittances(self, controls: Tensor) -> Tensor:
        """The network's own normalised emittances ``(n, 2)`` (m rad; x, y) at controls ``(n, dc)`` (beamline
        units), every other input at its operating point: the scan quad at its ``default_value``, the unmapped
        inputs at their defaults or ``fixed`` values. A network's emittance output may depend on the scan quad
        (the published one's moves by a few percent over QE04's range): its default is the setting of record.

        Raises:
            LumeModelError: the map names no emittance outputs.
        """
        if self.emittance_outputs is None:
            raise LumeModelError(
                f"map: no 'emittance' outputs named (model outputs: "
                f"{sorted(v.name for v in self.model.output_variables)}); the network's own "
                "emittance needs emittance: {x: OUTPUT, y: OUTPUT}"
            )
        controls = torch.as_tensor(controls, dtype=torch.float64)
        if controls.ndim != 2 or controls.shape[1] != len(self.control_names):
            raise ValueError(
                f"controls {tuple(controls.shape)}: expected (n, {len(self.control_names)}) columns "
                f"{self.control_names}"
            )
        q = torch.full(
            (controls.shape[0],), self.inputs[self.mapping.scan_quad].default / self.quad_factor, dtype=torch.float64
        )
        with torch.no_grad():
            out = self.model.evaluate(self.input_dict(controls, q))
        cols = [
            out[n].reshape(-1).to(torch.float64) * f for n, f in zip(self.emittance_outputs, self.emittance_factors)
        ]
        return torch.stack(cols, -1)

    def operating_point(self) -> dict[str, float]:
        """Every input's value when nothing is set: the defaults with the fixed overrides (model units)."""
        return {name: self.fixed_values.get(name, info.default) for name, info in self.inputs.items()}


def outside_message(entry: dict) -> str:
    """``"model input QUAD:IN20:525:BCTRL used over [-6, 0] kG, outside its value_range [-7.55793, -1.08003] kG
    (allow_outside_value_range): the network extrapolates there"``."""
    unit = f" {entry['unit']}" if entry.get("unit") else ""
    (lo, hi), (rlo, rhi) = entry["used"], entry["value_range"]
    return (
        f"model input {entry['input']} used over [{lo:g}, {hi:g}]{unit}, outside its value_range "
        f"[{rlo:g}, {rhi:g}]{unit} (allow_outside_value_range): the network extrapolates there"
    )
