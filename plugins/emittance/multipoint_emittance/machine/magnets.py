"""Setting magnets safely: check limits, write, verify the setpoint, wait for the readback, settle.

Settings are in machine units (kG m for the solenoid, kG for quadrupoles). All checks happen before the
first write, so a refused batch writes nothing.
"""

from __future__ import annotations

import math
import time

from .config import MagnetConfig, TimingConfig
from .epics_io import EpicsIO
from .errors import MagnetNotSettled, SetpointRefused


def within(readback: float, setpoint: float, atol: float, rtol: float) -> bool:
    """True when ``|readback - setpoint| <= atol + rtol * |setpoint|``."""
    return abs(readback - setpoint) <= atol + rtol * abs(setpoint)


def _same_setpoint(a: float, b: float) -> bool:
    # Setpoint records hold doubles; allow only rounding differences.
    return abs(a - b) <= 1e-9 * max(1.0, abs(a), abs(b))


def drive_limits(io: EpicsIO, magnet: MagnetConfig) -> tuple[float, float] | None:
    """The setpoint record's (DRVL, DRVH), or ``None`` when not configured or unset (DRVL == DRVH)."""
    if not magnet.read_drive_limits:
        return None
    lo_pv, hi_pv = magnet.drive_limit_pvs
    lo, hi = io.get_float(lo_pv), io.get_float(hi_pv)
    return None if lo == hi else (lo, hi)


def check_setpoint(io: EpicsIO, magnet: MagnetConfig, value: float, use_bounds: bool = True) -> None:
    """Refuse ``value`` outside the configured bounds (if ``use_bounds``) or the record's drive limits.

    Raises:
        SetpointRefused: with the magnet, the value and the violated interval.
    """
    if not math.isfinite(value):
        raise SetpointRefused(f"{magnet.name}={value!r} is not finite; nothing written")
    lo, hi = magnet.bounds
    if use_bounds and not lo <= value <= hi:
        raise SetpointRefused(
            f"{magnet.name}={value:.6g} {magnet.units} outside the configured bounds [{lo:g}, {hi:g}]; nothing written"
        )
    limits = drive_limits(io, magnet)
    if limits is not None and not limits[0] <= value <= limits[1]:
        raise SetpointRefused(
            f"{magnet.name}={value:.6g} {magnet.units} outside the drive limits [{limits[0]:g}, {limits[1]:g}] "
            f"of {magnet.setpoint_pv}; nothing written"
        )


def apply_setpoints(io: EpicsIO, targets: list[tuple[MagnetConfig, float]], timing: TimingConfig,
                    use_bounds: bool = True, settle: bool = True) -> list[str]:
    """Set several magnets together and wait until all have arrived.

    Steps: check every target (nothing written if one fails); write those whose setpoint differs; read each
    written setpoint back (a server may clip or refuse a put that pyepics reports as done); poll the
    readbacks until all are within tolerance or ``timing.magnet_timeout_s`` passes; then settle for
    ``timing.settle_s`` if anything was written.

    Returns:
        The names of the magnets that were written.

    Raises:
        SetpointRefused: a target outside bounds or drive limits, or a setpoint that read back different.
        MagnetNotSettled: a readback not within tolerance in time (names the magnet, values and tolerance).
        PVDisconnected: a magnet PV did not answer.
    """
    for magnet, value in targets:
        check_setpoint(io, magnet, value, use_bounds=use_bounds)
    written = []
    for magnet, value in targets:
        current = io.get_float(magnet.setpoint_pv)
        if not _same_setpoint(current, value):
            io.put(magnet.setpoint_pv, float(value))
            written.append(magnet)
    if io.dry_run:
        return [m.name for m in written]
    for magnet in written:
        value = dict((m.name, v) for m, v in targets)[magnet.name]
        readback_sp = io.get_float(magnet.setpoint_pv)
        if not _same_setpoint(readback_sp, value):
            raise SetpointRefused(
                f"{magnet.name}: wrote {value:.6g} to {magnet.setpoint_pv} but it reads back {readback_sp:.6g} "
                f"(refused or clipped by the server)"
            )
    pending = {m.name: (m, v) for m, v in targets}
    deadline = time.monotonic() + timing.magnet_timeout_s
    last: dict[str, float] = {}
    while True:
        for name, (magnet, value) in list(pending.items()):
            rb = io.get_float(magnet.readback_pv)
            last[name] = rb
            if within(rb, value, magnet.atol, magnet.rtol):
                del pending[name]
        if not pending:
            break
        if time.monotonic() >= deadline:
            name, (magnet, value) = next(iter(pending.items()))
            raise MagnetNotSettled(
                f"{name} readback {magnet.readback_pv}={last[name]:.6g} did not reach {value:.6g} {magnet.units} "
                f"within {magnet.atol:g} + {magnet.rtol:g}*|set| after {timing.magnet_timeout_s:g} s"
            )
        time.sleep(timing.poll_s)
    if written and settle and timing.settle_s > 0:
        time.sleep(timing.settle_s)
    return [m.name for m in written]
