"""Machine configuration: one YAML file per machine, validated by pydantic.

Everything machine-specific lives here and in ``configs/<machine>.yaml``: PV names of the control magnets and
the scan quad (setpoint and readback), the diagnostic (wire scanner or OTR screen), the beam-state PVs, bounds,
readback tolerances, settle times, timeouts, and the parameters of the simulated IOC. No code in this package
names a PV.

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
from pydantic import AfterValidator, BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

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


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


def _check_interval(v: tuple[float, float]) -> tuple[float, float]:
    lo, hi = v
    if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
        raise ValueError("expected finite [lower, upper] with lower < upper")
    return v


class MagnetConfig(_Strict):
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


class BeamStateConfig(_Strict):
    """Beam-state checks made before every measurement.

    Beam is on when the rate PV reads at least ``min_rate_hz`` and the permit PV reads one of
    ``permit_ok_values``. Without beam the adapter polls every ``poll_s`` for up to ``wait_s``.
    """

    rate_pv: PVName
    min_rate_hz: float = Field(default=1.0, ge=0)
    permit_pv: PVName | None = None
    permit_ok_values: tuple[float, ...] = (1.0,)
    wait_s: float = Field(default=5.0, ge=0)
    poll_s: float = Field(default=0.1, gt=0)



class WireConfig(_Strict):
    """A wire scanner: trigger a scan, wait for it to finish, read the rms sizes.

    A scan is finished when ``count_pv`` has advanced past its value before the trigger and ``status_pv``
    reads ``done_value``; ``failed_value`` means the scanner gave up (e.g. no signal). Sizes are read from
    ``x_rms_pv``/``y_rms_pv`` (and their errors, if given) in ``size_unit``.
    """

    type: Literal["wire"]
    drift_m: float = Field(gt=0, description="scan-quad exit to the wire, m")
    trigger_pv: PVName
    abort_pv: PVName | None = None
    status_pv: PVName
    count_pv: PVName
    done_value: int = 2
    failed_value: int = 3
    x_rms_pv: PVName
    y_rms_pv: PVName
    x_rms_err_pv: PVName | None = None
    y_rms_err_pv: PVName | None = None
    size_unit: Literal["m", "mm", "um"] = "um"
    scan_timeout_s: float = Field(default=60.0, gt=0)
    poll_s: float = Field(default=0.2, gt=0)
    min_size_m: float = Field(default=5e-6, gt=0)
    max_size_m: float = Field(default=2e-3, gt=0)
    retries: int = Field(default=1, ge=0, description="extra attempts after a bad scan")
    design_beta_m: float | None = None
    design_alpha: float | None = None


    def read_pvs(self) -> list[str]:
        """Every PV the adapter reads (for connection checks)."""
        pvs = [self.status_pv, self.count_pv, self.x_rms_pv, self.y_rms_pv, self.x_rms_err_pv, self.y_rms_err_pv]
        return [p for p in pvs if p]


class OtrConfig(_Strict):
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


DiagnosticConfig = Annotated[Union[WireConfig, OtrConfig], Field(discriminator="type")]


class TimingConfig(_Strict):
    """Waits and timeouts of the adapter (seconds)."""

    settle_s: float = Field(default=3.0, ge=0, description="after all readbacks are within tolerance")
    magnet_timeout_s: float = Field(default=10.0, gt=0, description="for a readback to reach tolerance")
    poll_s: float = Field(default=0.1, gt=0, description="readback polling period")
    connection_timeout_s: float = Field(default=5.0, gt=0)
    put_timeout_s: float = Field(default=5.0, gt=0)


class SafetyConfig(_Strict):
    """When going on is unsafe: the adapter restores the magnets and raises ``MachineUnsafe``."""

    max_magnet_failures: int = Field(default=2, ge=1, description="consecutive magnets not reaching setpoint")
    max_consecutive_failures: int = Field(default=10, ge=1, description="consecutive failed measurements")


class SimulationConfig(_Strict):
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
    wire_scan_s: float = Field(default=18.0, ge=0)
    wire_noise: float = Field(default=0.03, ge=0, description="relative rms size error")
    frame_period_s: float = Field(default=0.1, gt=0)
    image_width: int = Field(default=128, ge=16)
    image_height: int = Field(default=96, ge=16)
    resolution_um: float = Field(default=12.0, gt=0)
    image_amplitude: float = Field(default=1500.0, gt=0, description="counts at the beam centre")
    image_noise: float = Field(default=8.0, ge=0, description="counts rms")
    image_background: float = Field(default=100.0, ge=0, description="counts")
    rate_hz: float = Field(default=120.0, gt=0)

    _bounds = field_validator("drive_limits")(lambda v: {k: _check_interval(b) for k, b in v.items()})


class MachineConfig(_Strict):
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
        return self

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
        raise ConfigError(f"invalid machine configuration {source}: expected a mapping at the top level, "
                          f"got {type(data).__name__}")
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
