"""The emittance problem on a machine, and what its run directory keeps of the machine.

``machine-start.json`` in the run directory holds the machine configuration the run uses and the setpoint of
every magnet when the run first opened the machine. It is written (atomically, fsynced) when the run binds its
directory, before the first write to any magnet. A resumed run finds it and adopts those starting setpoints,
so every restore goes back to them (not to wherever a killed run left the magnets), and refuses a machine
configuration that changed since, naming each change. A record made before this file existed gets it from
``machine-events.jsonl`` (each magnet's setpoint read before its first write), or is not resumed. ``multipoint
emittance restore RUN_DIR`` puts the
magnets back to them by hand (:mod:`.restore`).

Closing restores the magnets once and returns each magnet it could not verify back, which the command line
reports (exit code 4, :mod:`multipoint.cli.exits`).
"""

from __future__ import annotations

import json
import logging
import math
import time
from pathlib import Path

from multipoint.record.store import RecordError, describe_changes, read_json, write_json_atomic

from ..problem import EmittanceProblem
from .adapter import MachineAdapter
from .config import MachineConfig

log = logging.getLogger(__name__)

START_FILE = "machine-start.json"


def read_start(run_dir: str | Path) -> tuple[MachineConfig, dict[str, float], dict]:
    """The recorded ``machine-start.json`` of a run directory: the machine configuration the run used (validated,
    and as recorded JSON) and the starting setpoints by magnet name (machine units).

    Raises:
        RecordError: missing, damaged, or without a valid configuration and a finite starting setpoint for each
            of its magnets.
    """
    path = Path(run_dir) / START_FILE
    start = read_json(path)
    try:
        config = MachineConfig.model_validate(start.get("config"))
    except ValueError as exc:
        raise RecordError(f"{path}: field config: not the machine configuration the run used ({exc})") from None
    setpoints, names = start.get("setpoints"), [m.name for m in config.magnets]
    if (
        not isinstance(setpoints, dict)
        or sorted(setpoints) != sorted(names)
        or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in setpoints.values()
        )
    ):
        raise RecordError(
            f"{path}: field setpoints: {json.dumps(setpoints)[:120]}, expected a number for each magnet {names}"
        )
    return config, {k: float(v) for k, v in setpoints.items()}, start["config"]


def start_from_events(run_dir: str | Path, config: MachineConfig) -> dict[str, float] | None:
    """For a record made before ``machine-start.json`` existed: each magnet's first setpoint read logged in
    ``machine-events.jsonl`` before any put to it, which is its starting setpoint (the adapter reads a setpoint
    before it writes it, and nothing else wrote before the run). ``None`` unless every magnet has one."""
    path = Path(run_dir) / "machine-events.jsonl"
    if not path.exists():
        return None
    magnet_of = {m.setpoint_pv: m.name for m in config.magnets}
    found: dict[str, float] = {}
    written: set[str] = set()
    for line in path.read_text(encoding="utf-8", errors="replace").splitlines():
        try:
            event = json.loads(line)
        except json.JSONDecodeError:
            continue  # a line torn by the crash
        pv = event.get("pv")
        if event.get("op") == "put" and not event.get("skipped"):
            written.add(pv)
        elif (
            event.get("op") == "get"
            and event.get("ok")
            and pv in magnet_of
            and pv not in written
            and magnet_of[pv] not in found
            and isinstance(event.get("value"), (int, float))
        ):
            found[magnet_of[pv]] = float(event["value"])
    return found if len(found) == len(magnet_of) else None


class MachineProblem(EmittanceProblem):
    """:class:`~multipoint_emittance.problem.EmittanceProblem` on a :class:`~.adapter.MachineAdapter`.

    Args:
        beamline, adapter (open), kwargs: as for ``EmittanceProblem`` (the adapter is its source).

    Attributes:
        dry_run: the adapter writes nothing; every measurement is NaN with the reason ``"dry-run: ..."``.
    """

    def __init__(self, beamline, adapter: MachineAdapter, **kwargs):
        super().__init__(beamline, adapter, **kwargs)
        self.adapter = adapter
        self.dry_run = adapter.dry_run
        self.run_dir: Path | None = None

    def bind_run_dir(self, run_dir) -> None:
        """Record the starting setpoints and the configuration in ``run_dir`` before anything is written, or, on
        resume, adopt the recorded ones; then log every get and put to ``machine-events.jsonl`` there.

        Raises:
            ValueError: the machine configuration differs from the recorded one (each change named) or the
                record is damaged; nothing was written.
        """
        run_dir = Path(run_dir)
        path = run_dir / START_FILE
        config = json.loads(self.adapter.config.model_dump_json())
        if path.exists():
            _, setpoints, recorded = read_start(run_dir)
            changes = describe_changes(recorded, config)
            if changes:
                raise ValueError(
                    f"the machine configuration changed since the run started ({len(changes)} change"
                    f"{'s' if len(changes) > 1 else ''}: {'; '.join(changes[:8])}{'; ...' if len(changes) > 8 else ''})"
                    f"; a resumed run uses the configuration it was started with ({path}): put the file back as it "
                    "was, or start a new run. Nothing was written; the magnets are where the run left them "
                    f"(multipoint emittance restore {run_dir} shows them)"
                )
            self.adapter.adopt_start(setpoints)
        else:
            cfg = self.adapter.config
            extra = {}
            measured = run_dir / "measurements.jsonl"
            if measured.exists() and measured.stat().st_size:  # a record made before this file was written
                start = start_from_events(run_dir, cfg)
                if start is None:
                    raise ValueError(
                        f"{path}: missing, and machine-events.jsonl does not show every magnet's setpoint "
                        "before its first write: the run's original setpoints are unknown, so it is not "
                        "resumed (the magnets are where it left them; nothing was written)"
                    )
                self.adapter.adopt_start(start)
                extra = dict(recovered_from="machine-events.jsonl")
            write_json_atomic(
                path,
                dict(
                    machine=cfg.name,
                    dry_run=self.dry_run,
                    setpoints=self.adapter.start_setpoints,
                    setpoint_pvs={m.name: m.setpoint_pv for m in cfg.magnets},
                    time=time.time(),
                    config=config,
                    **extra,
                ),
            )
        super().bind_run_dir(run_dir)
        self.run_dir = run_dir

    def close(self) -> dict[str, str]:
        """Restore the starting setpoints (once) and disconnect; return each magnet not verified back, with why."""
        self.adapter.close()
        left = dict(self.adapter.not_restored)
        if left and self.run_dir is not None:
            log.error("put them back with: multipoint emittance restore %s --write", self.run_dir)
        return left
