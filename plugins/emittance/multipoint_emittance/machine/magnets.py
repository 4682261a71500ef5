"""Setting magnets safely: check limits, write, verify the setpoint, wait for the readback, settle.

Settings are in machine units (kG m for the solenoid, kG for quadrupoles). All checks happen before the
first write, so a refused batch writes nothing; a batch the server refuses after the write (a clipped put) is
put back. :func:`restore_setpoints` puts magnets back to where they started, trying each once.
"""

from __future__ import annotations

import math
import time

from .config import MagnetConfig, TimingConfig
from .epics_io import EpicsIO
from .errors import MagnetNotSettled, PVDisconnected, SetpointRefused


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


def apply_setpoints(
    io: EpicsIO,
    targets: list[tuple[MagnetConfig, float]],
    timing: TimingConfig,
    use_bounds: bool = True,
    settle: bool = True,
) -> list[str]:
    """Set several magnets together and wait until all have arrived; a batch is all or nothing.

    Steps: check every target (nothing written if one fails); write those whose setpoint differs; read each
    written setpoint back (a server may clip or refuse a put that pyepics reports as done; then every magnet
    of the batch is put back to its setpoint before the batch, and the batch is refused); poll the readbacks
    until all are within tolerance or ``timing.magnet_timeout_s`` passes; then settle for ``timing.settle_s``
    if anything was written.

    Returns:
        The names of the magnets that were written.

    Raises:
        SetpointRefused: a target outside bounds or drive limits (nothing written), or a setpoint that read
            back different (the batch was put back).
        MagnetNotSettled: a readback not within tolerance in time (names the magnet, values and tolerance).
        PVDisconnected: a magnet PV did not answer.
    """
    for magnet, value in targets:
        check_setpoint(io, magnet, value, use_bounds=use_bounds)
    before: dict[str, float] = {}  # each magnet's setpoint before this batch: where a refused batch goes back to
    written = []
    for magnet, value in targets:
        before[magnet.name] = io.get_float(magnet.setpoint_pv)
        if not _same_setpoint(before[magnet.name], value):
            io.put(magnet.setpoint_pv, float(value))
            written.append((magnet, value))
    if io.dry_run:
        return [m.name for m, _ in written]
    for magnet, value in written:
        readback_sp = io.get_float(magnet.setpoint_pv)
        if not _same_setpoint(readback_sp, value):
            _put_back(io, written, before)
            raise SetpointRefused(
                f"{magnet.name}: wrote {value:.6g} to {magnet.setpoint_pv} but it reads back {readback_sp:.6g} "
                f"(refused or clipped by the server); the batch was put back"
            )
    late = _await_readbacks(io, targets, timing)
    if late:
        magnet, value, rb = late[0]
        raise MagnetNotSettled(
            f"{magnet.name} readback {magnet.readback_pv}={rb:.6g} did not reach {value:.6g} {magnet.units} "
            f"within {magnet.atol:g} + {magnet.rtol:g}*|set| after {timing.magnet_timeout_s:g} s"
        )
    if written and settle and timing.settle_s > 0:
        time.sleep(timing.settle_s)
    return [m.name for m, _ in written]


def _put_back(io: EpicsIO, written: list[tuple[MagnetConfig, float]], before: dict[str, float]) -> None:
    """Write the setpoints a refused batch started from back to the magnets it wrote, and check they hold.

    Raises:
        PVDisconnected: a setpoint did not answer or did not take its old value (the caller stops the run).
    """
    for magnet, _ in written:
        io.put(magnet.setpoint_pv, before[magnet.name])
    for magnet, _ in written:
        now = io.get_float(magnet.setpoint_pv)
        if not _same_setpoint(now, before[magnet.name]):
            raise PVDisconnected(magnet.setpoint_pv, f"did not take back {before[magnet.name]:.6g} (reads {now:.6g})")


def _await_readbacks(
    io: EpicsIO, targets: list[tuple[MagnetConfig, float]], timing: TimingConfig, lost: dict[str, str] | None = None
) -> list[tuple[MagnetConfig, float, float]]:
    """Poll the readbacks of ``targets`` until each is within tolerance or ``timing.magnet_timeout_s`` passes.

    Returns ``(magnet, target, last readback)`` of each magnet still outside tolerance (empty: all arrived).
    A readback that does not answer raises :class:`PVDisconnected`, or, given ``lost``, is recorded there by
    magnet name and no longer waited for.
    """
    pending = {m.name: (m, v) for m, v in targets}
    deadline = time.monotonic() + timing.magnet_timeout_s
    last: dict[str, float] = {}
    while True:
        for name, (magnet, value) in list(pending.items()):
            try:
                rb = io.get_float(magnet.readback_pv)
            except PVDisconnected as err:
                if lost is None:
                    raise
                lost[name] = str(err)
                del pending[name]
                continue
            last[name] = rb
            if within(rb, value, magnet.atol, magnet.rtol):
                del pending[name]
        if not pending or time.monotonic() >= deadline:
            return [(m, v, last[name]) for name, (m, v) in pending.items()]
        time.sleep(timing.poll_s)


def restore_setpoints(
    io: EpicsIO, targets: list[tuple[MagnetConfig, float]], timing: TimingConfig
) -> dict[str, str | None]:
    """Put magnets back to ``targets`` (e.g. their starting setpoints) and verify them: one attempt, each magnet
    tried whatever happens to the others.

    Each target is checked against the record's drive limits only (a start may lie outside the scan bounds),
    written to the setpoint (BCTRL, never the readback) if it differs, and read back; then all readbacks are
    polled together for at most one ``timing.magnet_timeout_s``.

    Returns:
        By magnet name: ``None`` if verified back within tolerance, else why not, naming the PV and its value.
    """
    report: dict[str, str | None] = {}
    waiting = []
    for magnet, value in targets:
        try:
            check_setpoint(io, magnet, value, use_bounds=False)
            if not _same_setpoint(io.get_float(magnet.setpoint_pv), value):
                io.put(magnet.setpoint_pv, float(value))
            if not io.dry_run:
                now = io.get_float(magnet.setpoint_pv)
                if not _same_setpoint(now, value):
                    report[magnet.name] = (
                        f"setpoint {magnet.setpoint_pv}={now:.6g} {magnet.units}, not {value:.6g} "
                        "(refused or clipped by the server)"
                    )
                    continue
        except (SetpointRefused, PVDisconnected) as err:
            report[magnet.name] = f"{err} (start {value:.6g} {magnet.units})"
            continue
        waiting.append((magnet, value))
    if io.dry_run:
        return {m.name: report.get(m.name) for m, _ in targets}
    lost: dict[str, str] = {}
    late = _await_readbacks(io, waiting, timing, lost)
    for name, why in lost.items():
        report[name] = f"{why}: not verified (setpoint written)"
    for magnet, value, rb in late:
        report[magnet.name] = (
            f"readback {magnet.readback_pv}={rb:.6g} {magnet.units}, not within {magnet.atol:g} + "
            f"{magnet.rtol:g}*|set| of the start {value:.6g} after {timing.magnet_timeout_s:g} s "
            "(setpoint written)"
        )
    return {m.name: report.get(m.name) for m, _ in targets}
