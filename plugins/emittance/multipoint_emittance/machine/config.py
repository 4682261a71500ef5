"""Machine configuration: one YAML file per machine, validated by pydantic.

Everything machine-specific lives here and in ``configs/<machine>.yaml``: PV names of the control magnets and
the scan quad (setpoint and readback), the diagnostic (wire scanner or OTR screen), the beam-state PVs, bounds,
readback tolerances, settle times, timeouts, and the parameters of the simulated IOC. No code in this package
names a PV. ``pv_sources`` gives every PV the public file it was found in, or ``verified: false``; a live run
refuses the unverified ones it writes or trusts unless overridden (:meth:`MachineConfig.unverified_pvs`).

Units: magnet settings in machine units (SOL1 kG m, quadrupoles kG), times in seconds, lengths in metres,
beam sizes on the wire in the unit given by ``size_unit``.

Use :func:`load_machine_config` (a machine name such as ``"lcls"`` or a path to a YAML file, plus optional
overrides merged before validation); a bad file raises :class:`ConfigError`, whose message names each bad
field, its value and what was expected.
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Annotated, Any, Literal, Union

import yaml
from pydantic import AfterValidator, Field, ValidationError, ValidationInfo, field_validator, model_validator

from multipoint.common.config import FrozenConfig

CONFIG_DIR = Path(__file__).parent / "configs"

# EPICS record names: letters, digits and _ - : . [ ] < > ; (no spaces, no quotes).
_PV_RE = re.compile(r"^[A-Za-z0-9_\-:.\[\]<>;]+$")

SIZE_UNITS = {"m": 1.0, "mm": 1e-3, "um": 1e-6}


class ConfigError(ValueError):
    """A machine configuration file or override is invalid; the message lists every problem."""


def _pv(value: str) -> str:
    if not isinstance(value, str) or not _PV_RE.match(value):
        raise ValueError("expected an EPICS PV name (letters, digits, _-:.[]<>; and no spaces)")
    return value


PVName = Annotated[str, AfterValidator(_pv)]


def _check_interval(v: tuple[float, float]) -> tuple[float, float]:
    lo, hi = v
    if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
        raise ValueError("expected finite [lower, upper] with lower < upper")
    return v


class MagnetConfig(FrozenConfig):
    """A magnet driven through its setpoint (BCTRL) and verified on its readback (BACT).

    ``bounds`` are the allowed settings for this application; the record's drive limits (the setpoint
    record's ``.DRVL``/``.DRVH`` fields when ``read_drive_limits``) are checked as well. The readback is
    within tolerance when ``|readback - setpoint| <= atol + rtol * |setpoint|``.
    """

    name: str = Field(min_length=1)
    setpoint_pv: PVName
    readback_pv: PVName
    units: str = "kG"
    bounds: tuple[float, float]
    atol: float = Field(default=1e-3, ge=0)
    rtol: float = Field(default=1e-3, ge=0)
    read_drive_limits: bool = True

    _bounds = field_validator("bounds")(_check_interval)

    @property
    def drive_limit_pvs(self) -> tuple[str, str]:
        """The setpoint record's drive-limit fields (low, high)."""
        return f"{self.setpoint_pv}.DRVL", f"{self.setpoint_pv}.DRVH"


class ScanQuadConfig(MagnetConfig):
    """The measurement quadrupole (Q5): a magnet plus its effective length."""

    length_m: float = Field(gt=0)


class StateCheck(FrozenConfig):
    """An enum PV read by its state string (pyepics ``as_string``), never by its index, against ``accepted``.

    SLAC code reads ``IOC:BSY0:MP01:PC_RATE`` and ``BCS:MCC0:1:BEAMPMSV`` as strings ("120 Hz", "OK"; GitHub
    SLAC-ML/Badger-Plugins, ``environments/lcls/__init__.py``, ``check_fault_status``): read as a float an enum
    gives its index, whose meaning depends on the record's state order.
    """

    pv: PVName
    accepted: tuple[str, ...] = Field(min_length=1)


class BeamStateConfig(FrozenConfig):
    """Beam-state checks made before every measurement.

    Beam is on when ``rate`` reads one of its accepted states and ``permit`` (if given) one of its own.
    Without beam the adapter polls every ``poll_s`` for up to ``wait_s``.
    """

    rate: StateCheck
    permit: StateCheck | None = None
    wait_s: float = Field(default=5.0, ge=0)
    poll_s: float = Field(default=0.1, gt=0)

    def pvs(self) -> list[str]:
        """The beam-state PVs read."""
        return [self.rate.pv] + ([self.permit.pv] if self.permit else [])


class WireConfig(FrozenConfig):
    """A wire scan requested through a support PV, as PyEmittance runs one at LCLS (GitHub slaclab/PyEmittance,
    ``pyemittance/wire_io.py``; PVs in ``pyemittance/configs/LCLS_WS02/meas_pv_info.json``).

    Procedure: subscribe to ``scan_pv`` (a Channel Access monitor), then write ``request_value`` to it; within
    ``start_timeout_s`` it must show ``running_value`` (else the scan did not start); wait until it shows
    ``idle_value`` again (at most ``scan_timeout_s``; then ``abort_pv`` gets ``abort_value`` if given), wait
    ``after_scan_s`` (PyEmittance waits 3 s "to not break the wire scanner"), then read ``x_rms_pv``/``y_rms_pv``
    in ``size_unit``. No public source has an error PV for these sizes: each gets ``relative_error``
    (PyEmittance assumes 2%).

    The states are taken from the monitor's updates, which the server sends for every change in order: a scan
    over within a poll interval is still seen running, then idle (PyEmittance reads the PV once, 1 s after the
    request, and skips the scan unless it reads 2, so it misses a scan shorter than that). Whenever the monitor
    has been quiet for ``poll_s`` the PV is also read directly (a backstop), and a timeout names the value read
    then. The request going back to idle without the running state seen is not taken for a scan: it cannot be
    told from a refused request, after which the size PVs still hold the previous scan's sizes.
    """

    type: Literal["wire"]
    drift_m: float = Field(gt=0, description="scan-quad exit to the wire, m")
    scan_pv: PVName
    request_value: float = 1.0
    running_value: float = 2.0
    idle_value: float = 0.0
    start_timeout_s: float = Field(default=5.0, gt=0)
    after_scan_s: float = Field(default=3.0, ge=0)
    abort_pv: PVName | None = None
    abort_value: float = 1.0
    x_rms_pv: PVName
    y_rms_pv: PVName
    size_unit: Literal["m", "mm", "um"] = "um"
    relative_error: float = Field(default=0.02, gt=0)
    scan_timeout_s: float = Field(default=60.0, gt=0)
    poll_s: float = Field(default=0.2, gt=0, description="s without a monitor update before scan_pv is read")
    min_size_m: float = Field(default=5e-6, gt=0)
    max_size_m: float = Field(default=2e-3, gt=0)
    retries: int = Field(default=1, ge=0, description="extra attempts after a bad scan")
    design_beta_m: float | None = None
    design_alpha: float | None = None

    @field_validator("running_value", "idle_value")
    @classmethod
    def _distinct_states(cls, v: float, info: ValidationInfo) -> float:
        # Each state of scan_pv must be told from the others (the earlier fields are validated first).
        for other in ("request_value", "running_value"):
            if other != info.field_name and info.data.get(other) == v:
                raise ValueError(f"expected a value other than {other}={v:g} (each state of scan_pv its own value)")
        return v

    def read_pvs(self) -> list[str]:
        """Every PV the adapter reads (for connection checks)."""
        return [self.scan_pv, self.x_rms_pv, self.y_rms_pv]

    def write_pvs(self) -> list[str]:
        """Every PV the adapter writes."""
        return [self.scan_pv] + ([self.abort_pv] if self.abort_pv else [])


class OtrConfig(FrozenConfig):
    """An OTR screen: average ``n_images`` background-subtracted images and fit each projection.

    The image PV holds a flattened array of ``height x width`` pixels in ``order`` ("C": row-major, rows
    along y). ``width_pv``/``height_pv`` give the current size; ``counter_pv`` advances with each new frame.
    ``resolution_pv`` is in micrometres per pixel. A background image is read from ``background_pv`` if
    given, else estimated from the image border (``border_px`` wide).
    """

    type: Literal["otr"]
    drift_m: float = Field(gt=0, description="scan-quad exit to the screen, m")
    image_pv: PVName
    width_pv: PVName
    height_pv: PVName
    counter_pv: PVName
    resolution_pv: PVName
    background_pv: PVName | None = None
    order: Literal["C", "F"] = "C"
    n_images: int = Field(default=4, ge=1)
    frame_timeout_s: float = Field(default=2.0, gt=0)
    poll_s: float = Field(default=0.02, gt=0)
    border_px: int = Field(default=4, ge=1)
    min_snr: float = Field(default=5.0, gt=0, description="fitted amplitude over background noise")
    min_sigma_px: float = Field(default=1.0, gt=0)
    max_sigma_fraction: float = Field(default=0.35, gt=0, le=1, description="sigma over projection length")
    retries: int = Field(default=2, ge=0, description="extra attempts after bad beam")
    design_beta_m: float | None = None
    design_alpha: float | None = None

    def read_pvs(self) -> list[str]:
        """Every PV the adapter reads (for connection checks)."""
        pvs = [self.image_pv, self.width_pv, self.height_pv, self.counter_pv, self.resolution_pv, self.background_pv]
        return [p for p in pvs if p]

    def write_pvs(self) -> list[str]:
        """Every PV the adapter writes: none (a screen is only read)."""
        return []


DiagnosticConfig = Annotated[Union[WireConfig, OtrConfig], Field(discriminator="type")]


class PVSource(FrozenConfig):
    """Where a PV's name and meaning were found: a public file (``source``: repository and path), or
    ``verified: false`` (with a ``note``) when no public source has it. A live run refuses unverified PVs that
    it writes or trusts unless the operator overrides (see :meth:`MachineConfig.unverified_pvs`)."""

    source: str | None = None
    verified: bool = True
    note: str = ""

    @model_validator(mode="after")
    def _sourced(self) -> "PVSource":
        if self.verified and not self.source:
            raise ValueError("a verified PV needs its public source (repository and path); else verified: false")
        return self


class TimingConfig(FrozenConfig):
    """Waits and timeouts of the adapter (seconds)."""

    settle_s: float = Field(default=3.0, ge=0, description="after all readbacks are within tolerance")
    magnet_timeout_s: float = Field(default=10.0, gt=0, description="for a readback to reach tolerance")
    poll_s: float = Field(default=0.1, gt=0, description="readback polling period")
    connection_timeout_s: float = Field(default=5.0, gt=0)
    put_timeout_s: float = Field(default=5.0, gt=0)


class SafetyConfig(FrozenConfig):
    """When going on is unsafe: the adapter restores the magnets and raises ``MachineUnsafe``."""

    max_magnet_failures: int = Field(default=2, ge=1, description="consecutive magnets not reaching setpoint")
    max_consecutive_failures: int = Field(default=10, ge=1, description="consecutive failed measurements")


class SimulationConfig(FrozenConfig):
    """Parameters of the simulated IOC only (``multipoint emittance ioc``); ignored by the adapter.

    ``initial`` and ``drive_limits`` are keyed by magnet name. Fault-switch PVs are
    ``<fault_prefix>FAULT:<NAME>``.
    """

    fault_prefix: PVName
    initial: dict[str, float]
    drive_limits: dict[str, tuple[float, float]]
    ramp_delay_s: float = Field(default=0.2, ge=0)
    ramp_rate: float = Field(default=5.0, gt=0, description="machine units per second")
    readback_noise: float = Field(default=0.0, ge=0, description="rms, machine units")
    wire_scan_s: float = Field(
        default=18.0,
        ge=0,
        description=(
            "s a wire scan runs (plus its pickup, at most 0.05 s): a scan can be shorter than the adapter's poll_s"
        ),
    )
    wire_noise: float = Field(default=0.03, ge=0, description="relative rms size error")
    frame_period_s: float = Field(default=0.1, gt=0)
    image_width: int = Field(default=128, ge=16)
    image_height: int = Field(default=96, ge=16)
    resolution_um: float = Field(default=12.0, gt=0)
    image_amplitude: float = Field(default=1500.0, gt=0, description="counts at the beam centre")
    image_noise: float = Field(default=8.0, ge=0, description="counts rms")
    image_background: float = Field(default=100.0, ge=0, description="counts")
    enum_states: dict[str, tuple[str, ...]] = Field(
        default_factory=dict,
        description=("state strings of each enum PV served (the beam-state PVs): the simulation's own order"),
    )
    no_beam_states: dict[str, str] = Field(
        default_factory=dict,
        description=("the state each beam-state PV shows without beam (default: its first state not accepted)"),
    )

    _bounds = field_validator("drive_limits")(lambda v: {k: _check_interval(b) for k, b in v.items()})


class MachineConfig(FrozenConfig):
    """One machine: its magnets, diagnostics, beam-state PVs, timing and safety rules.

    ``controls`` are in order (their names are the adapter's ``control_names``); ``diagnostic`` names the
    entry of ``diagnostics`` used by default.
    """

    name: str = Field(min_length=1)
    description: str = ""
    energy_mev: float = Field(gt=0.511)
    controls: tuple[MagnetConfig, ...] = Field(min_length=1)
    scan_quad: ScanQuadConfig
    beam_state: BeamStateConfig
    diagnostic: str
    diagnostics: dict[str, DiagnosticConfig] = Field(min_length=1)
    timing: TimingConfig = TimingConfig()
    safety: SafetyConfig = SafetyConfig()
    pv_sources: dict[str, PVSource]
    simulation: SimulationConfig | None = None

    @property
    def magnets(self) -> tuple[MagnetConfig, ...]:
        """Controls then the scan quad."""
        return (*self.controls, self.scan_quad)

    @property
    def control_names(self) -> tuple[str, ...]:
        return tuple(m.name for m in self.controls)

    @model_validator(mode="after")
    def _consistent(self) -> MachineConfig:
        names = [m.name for m in self.magnets]
        if len(set(names)) != len(names):
            raise ValueError(f"magnet names {names} must be unique")
        pvs = [p for m in self.magnets for p in (m.setpoint_pv, m.readback_pv)]
        if len(set(pvs)) != len(pvs):
            raise ValueError(f"magnet PV names {pvs} must be unique")
        if self.diagnostic not in self.diagnostics:
            raise ValueError(f"diagnostic={self.diagnostic!r}: expected one of {sorted(self.diagnostics)}")
        named = self.all_pvs()
        missing = [p for p in named if p not in self.pv_sources]
        if missing:
            raise ValueError(f"pv_sources: no entry for {missing}; give each PV its public source or verified: false")
        extra = sorted(set(self.pv_sources) - set(named))
        if extra:
            raise ValueError(f"pv_sources: {extra} are not PVs of this configuration")
        sim = self.simulation
        if sim is not None:
            for field, table in (("initial", sim.initial), ("drive_limits", sim.drive_limits)):
                if set(table) != set(names):
                    raise ValueError(f"simulation.{field} keys {sorted(table)}: expected exactly {sorted(names)}")
            for m in self.magnets:
                lo, hi = sim.drive_limits[m.name]
                if not (lo <= m.bounds[0] and m.bounds[1] <= hi):
                    raise ValueError(
                        f"{m.name} bounds {list(m.bounds)}: expected inside simulation.drive_limits [{lo}, {hi}]"
                    )
                if not lo <= sim.initial[m.name] <= hi:
                    raise ValueError(
                        f"simulation.initial.{m.name}={sim.initial[m.name]}: expected inside drive limits [{lo}, {hi}]"
                    )
            for check in (self.beam_state.rate, self.beam_state.permit):
                if check is None:
                    continue
                states = sim.enum_states.get(check.pv, ())
                if not set(check.accepted) <= set(states) or all(st in check.accepted for st in states):
                    raise ValueError(
                        f"simulation.enum_states[{check.pv!r}]={states!r}: expected the states "
                        f"{list(check.accepted)} and at least one other (the no-beam state)"
                    )
                off = sim.no_beam_states.get(check.pv)
                if off is not None and (off not in states or off in check.accepted):
                    raise ValueError(
                        f"simulation.no_beam_states[{check.pv!r}]={off!r}: expected one of "
                        f"{[st for st in states if st not in check.accepted]}"
                    )
        return self

    def all_pvs(self) -> list[str]:
        """Every PV the configuration names (the setpoint records' DRVL/DRVH fields are the records' own)."""
        pvs = [p for m in self.magnets for p in (m.setpoint_pv, m.readback_pv)] + self.beam_state.pvs()
        for d in self.diagnostics.values():
            pvs += d.read_pvs() + d.write_pvs()
        return list(dict.fromkeys(pvs))

    def run_pvs(self) -> list[str]:
        """The PVs a run with the selected diagnostic writes or trusts: magnets, beam state, diagnostic."""
        d = self.selected_diagnostic
        pvs = [p for m in self.magnets for p in (m.setpoint_pv, m.readback_pv)] + self.beam_state.pvs()
        return list(dict.fromkeys(pvs + d.read_pvs() + d.write_pvs()))

    def no_beam_state(self, check: StateCheck) -> str:
        """The state the simulated IOC shows on ``check.pv`` without beam."""
        states = self.simulation.enum_states[check.pv]
        return self.simulation.no_beam_states.get(check.pv, next(st for st in states if st not in check.accepted))

    def unverified_pvs(self) -> list[str]:
        """The PVs of :meth:`run_pvs` marked ``verified: false`` in ``pv_sources``."""
        return [p for p in self.run_pvs() if not self.pv_sources[p].verified]

    def with_diagnostic(self, name: str) -> MachineConfig:
        """A copy that uses diagnostic ``name`` (one of ``diagnostics``)."""
        return _validate({**self.model_dump(), "diagnostic": name}, source=f"{self.name} (diagnostic override)")

    @property
    def selected_diagnostic(self) -> WireConfig | OtrConfig:
        return self.diagnostics[self.diagnostic]


def available_machines() -> list[str]:
    """Names of the bundled machine configurations."""
    return sorted(p.stem for p in CONFIG_DIR.glob("*.yaml"))


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


def _format_errors(err: ValidationError, source: str) -> str:
    lines = [f"invalid machine configuration {source}:"]
    for e in err.errors():
        loc = ".".join(str(p) for p in e["loc"]) or "<top level>"
        msg = e["msg"].removeprefix("Value error, ")
        if e["type"] == "missing":
            lines.append(f"  {loc}: missing: a value is required")
        else:
            lines.append(f"  {loc}: got {e.get('input')!r}: {msg}")
    return "\n".join(lines)


def _validate(data: Any, source: str) -> MachineConfig:
    if not isinstance(data, dict):
        raise ConfigError(
            f"invalid machine configuration {source}: expected a mapping at the top level, got {type(data).__name__}"
        )
    try:
        return MachineConfig.model_validate(data)
    except ValidationError as err:
        raise ConfigError(_format_errors(err, source)) from None


def load_machine_config(machine: str | Path, overrides: dict[str, Any] | None = None) -> MachineConfig:
    """Load and validate a machine configuration.

    Args:
        machine: a bundled machine name (see :func:`available_machines`) or a path to a YAML file.
        overrides: nested values merged over the file before validation, e.g.
            ``{"timing": {"settle_s": 0.0}}``.

    Raises:
        ConfigError: unknown machine, unreadable or malformed YAML, or a value that fails validation.
    """
    path = Path(machine)
    if path.suffix not in (".yaml", ".yml"):
        if str(machine) not in available_machines():
            raise ConfigError(f"machine={str(machine)!r}: expected one of {available_machines()} or a .yaml path")
        path = CONFIG_DIR / f"{machine}.yaml"
    try:
        text = path.read_text()
    except OSError as err:
        raise ConfigError(f"cannot read machine configuration {path}: {err.strerror}") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as err:
        raise ConfigError(f"invalid YAML in {path}: {err}") from None
    if overrides and isinstance(data, dict):
        data = _merge(data, overrides)
    return _validate(data, source=str(path))
