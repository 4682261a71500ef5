"""``multipoint emittance restore RUN_DIR [--write]``: put the magnets back to a run's original settings.

For a run killed outright (``kill -9``, a power cut) that could not restore the magnets itself, or one that
exited with code 4 (a magnet not verified back). The original settings are the starting setpoints recorded in
``RUN_DIR/machine-start.json`` before the run's first write, with the machine configuration (PV names, drive
limits, tolerances) the run used. Only the magnets' PVs are needed: a diagnostic or beam-state PV that is down
does not stop a restore.

Without ``--write`` it is a dry run: it reads each magnet's setpoint and readback and shows the change it would
make. With ``--write`` it writes the starting setpoints (BCTRL, never BACT; each checked against the record's
drive limits), reads them back and waits for every readback, each magnet tried whatever happens to the
others, with stop signals held until it is done. Every get and put is appended to the run's
``machine-events.jsonl``. Exit codes (:mod:`multipoint.cli.exits`): 0 every magnet at its starting setpoint (or,
dry, shown), 2 refused (no or a damaged record, no magnet PV connected), 4 a magnet not verified back.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TextIO

from multipoint.cli.exits import ExitCode
from multipoint.common.runtime import hold_stop_signals
from multipoint.record.store import RecordError

from .epics_io import EpicsIO
from .errors import PVDisconnected
from .events import JsonlEventLog
from .machine_problem import read_start
from .magnets import restore_setpoints, within


def _read(io: EpicsIO, pv: str) -> float | None:
    try:
        return io.get_float(pv)
    except PVDisconnected:
        return None


def _show(value: float | None) -> str:
    return "no answer" if value is None else f"{value:.6g}"


def restore_run(run_dir: str | Path, write: bool = False, out: TextIO | None = None) -> int:
    """Show (and with ``write``, make) the change that puts the magnets of ``run_dir`` back; the exit code."""
    out = out or sys.stdout
    run_dir = Path(run_dir)
    try:
        config, setpoints, _ = read_start(run_dir)
    except RecordError as exc:
        print(f"error: {run_dir}: {exc}", file=sys.stderr)
        return ExitCode.REFUSED
    log = JsonlEventLog(run_dir / "machine-events.jsonl")
    t = config.timing
    io = EpicsIO(log, dry_run=not write, connection_timeout=t.connection_timeout_s, put_timeout=t.put_timeout_s)
    try:
        pvs = [
            pv
            for m in config.magnets
            for pv in (m.setpoint_pv, m.readback_pv, *(m.drive_limit_pvs if m.read_drive_limits else ()))
        ]
        missing = io.connect(pvs)
        if len(missing) == len(pvs):
            print(
                f"error: no magnet PV of {config.name} connected ({', '.join(missing[:4])}, ...); nothing written",
                file=sys.stderr,
            )
            return ExitCode.REFUSED
        targets = [(m, setpoints[m.name]) for m in config.magnets]
        print(f"{run_dir}: the starting setpoints of {config.name}, recorded before the run's first write", file=out)
        moved = []
        for m, value in targets:
            now, rb = _read(io, m.setpoint_pv), _read(io, m.readback_pv)
            change = (
                "unchanged"
                if now is not None and within(now, value, 0.0, 1e-9)
                else (f"change {value - now:+.6g}" if now is not None else "setpoint unknown")
            )
            if change != "unchanged" or rb is None or not within(rb, value, m.atol, m.rtol):
                moved.append(m.name)
            print(
                f"  {m.name:<5} {m.setpoint_pv}: now {_show(now)} (readback {_show(rb)}), start {value:.6g} "
                f"{m.units}: {change}",
                file=out,
            )
        if not write:
            print(
                f"dry run: nothing written; {len(moved)} magnet(s) not at their start"
                + (f" ({', '.join(moved)}); add --write to put them back" if moved else ""),
                file=out,
            )
            return ExitCode.OK
        with hold_stop_signals():
            report = restore_setpoints(io, targets, config.timing)
        left = {k: v for k, v in report.items() if v is not None}
        for name, why in report.items():
            print(
                f"  {name}: " + ("verified back at its starting setpoint" if why is None else f"NOT RESTORED: {why}"),
                file=out,
            )
        print(
            (
                "every magnet is back at its starting setpoint"
                if not left
                else f"{len(left)} magnet(s) not verified back: {', '.join(left)}; check them before going on"
            ),
            file=out,
        )
        return ExitCode.NOT_RESTORED if left else ExitCode.OK
    finally:
        io.disconnect()
        log.close()


def _run(args: argparse.Namespace) -> int:
    return restore_run(args.run_dir, write=args.write)


def add_restore_command(subparsers) -> None:
    """Add the ``restore`` command to an argparse ``subparsers`` object (the ``emittance`` group's)."""
    p = subparsers.add_parser(
        "restore",
        help="put the magnets back to a run's recorded starting setpoints (dry unless --write)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("run_dir", help="the run directory (with machine-start.json)")
    p.add_argument("--write", action="store_true", help="write the setpoints (default: show the change only)")
    p.set_defaults(func=_run)
