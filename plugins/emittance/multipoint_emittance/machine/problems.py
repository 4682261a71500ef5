"""Registered machine problems: emittance tuning on LCLS or FACET-II over EPICS.

    multipoint run emittance-lcls-machine -n 60                       # dry run (the default): reads only
    multipoint run emittance-lcls-machine -n 60 -o dry_run=false      # writes magnets, measures beam
    multipoint run emittance-facet2-machine -o config=my-facet2.yaml -o dry_run=false

The control bounds are the machine configuration's (never wider than what it allows); the adapter also
refuses anything outside the records' drive limits. The adapter is opened (starting setpoints saved) when the
problem is built and restored when the run ends, also on an error or Ctrl-C. Every get and put goes to
``machine-events.jsonl`` in the run directory.

The model assumes each beam size is measured to ``relative_noise`` (default 0.1, i.e. 10%); give your
diagnostic's figure with ``-o relative_noise=0.05``.
"""

from __future__ import annotations

from pathlib import Path

from multipoint.domain import control

from ..problem import EmittanceProblem, make_emittance_problem
from .adapter import MachineAdapter
from .config import load_machine_config

# which physics beamline (optics from the scan quad to the diagnostic) goes with each diagnostic
BEAMLINE_OF_DIAGNOSTIC = {("lcls", "WS02"): "lcls-ws02", ("lcls", "OTR2"): "lcls-otr2", ("facet2", "OTR"): "facet-ii"}


def _machine_problem(machine: str, name: str, config: str | None, diagnostic: str | None, dry_run: bool,
                     event_log: str | None, beamline: str | None, **options) -> EmittanceProblem:
    if not isinstance(dry_run, bool):
        raise ValueError(f"dry_run={dry_run!r}: expected true or false")
    cfg = load_machine_config(config or machine)
    diag = diagnostic or cfg.diagnostic
    if beamline is None:
        key = (machine, diag)
        if key not in BEAMLINE_OF_DIAGNOSTIC:
            raise ValueError(f"diagnostic={diag!r}: no default beamline for {machine}; pass beamline=NAME or PATH "
                             f"(known: {sorted(d for m, d in BEAMLINE_OF_DIAGNOSTIC if m == machine)})")
        beamline = BEAMLINE_OF_DIAGNOSTIC[key]
    controls = [control(m.name, *m.bounds, m.units) for m in cfg.magnets if m.name in cfg.control_names]
    adapter = MachineAdapter(cfg, diagnostic=diag, dry_run=dry_run, event_log=event_log)
    adapter.open()
    try:
        problem = make_emittance_problem(beamline, adapter, controls=controls, **options)
    except Exception:
        adapter.close()
        raise
    problem.name = name
    return problem


def make_lcls_machine(config: str | None = None, diagnostic: str | None = None, dry_run: bool = True,
                      event_log: str | None = None, beamline: str | None = None, **options) -> EmittanceProblem:
    """``emittance-lcls-machine``: SOL1, CQ1, SQ1 at LCLS, Q525 scanned onto WS02 (or OTR2)."""
    return _machine_problem("lcls", "emittance-lcls-machine", config, diagnostic, dry_run, event_log, beamline,
                            **options)


def make_facet2_machine(config: str | None = None, diagnostic: str | None = None, dry_run: bool = True,
                        event_log: str | None = None, beamline: str | None = None, **options) -> EmittanceProblem:
    """``emittance-facet2-machine``: SOL1, CQ1, SQ1 at FACET-II, IN10 Q525 scanned onto the OTR screen."""
    return _machine_problem("facet2", "emittance-facet2-machine", config, diagnostic, dry_run, event_log, beamline,
                            **options)


def event_log_path(run_dir: str | Path) -> Path:
    """Where a machine run writes its event log inside its run directory."""
    return Path(run_dir) / "machine-events.jsonl"
