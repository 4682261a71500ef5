"""Registered machine problems: emittance tuning on LCLS or FACET-II over EPICS.

    multipoint run emittance-lcls-machine -n 60                       # dry run (the default): reads only
    multipoint run emittance-lcls-machine -n 60 -o dry_run=false      # writes magnets, measures beam
    multipoint run emittance-facet2-machine -o config=my-facet2.yaml -o dry_run=false

The control bounds are the machine configuration's (never wider than what it allows); the adapter also
refuses anything outside the records' drive limits. The options (:class:`MachineOptions`) are validated
before anything else, so a bad one never reaches the machine. The adapter is opened (every PV connected,
starting setpoints saved) when the problem is built and restored when the run ends, also on an error or
Ctrl-C. The starting setpoints and the configuration go to ``machine-start.json`` in the run directory before
the first write (a resumed run goes back to them; see :mod:`.machine_problem`); every get and put goes to
``machine-events.jsonl`` there.

A live run refuses to start while a PV it writes or trusts is ``verified: false`` in the machine YAML's
``pv_sources`` (they are listed); ``-o allow_unverified_pvs=true`` overrides once they are checked on the
machine. A dry run lists them and goes on. The scan range is the beamline's cut to the machine's scan-quad
bounds (e.g. PyEmittance's -8.5 ... -2.0 kG for FACET-II's QUAD:IN10:525).

The model assumes each beam size is measured to ``relative_noise`` (default 0.1, i.e. 10%); give your
diagnostic's figure with ``-o relative_noise=0.05``.
"""

from __future__ import annotations

from pathlib import Path

from pydantic import Field, StrictBool

from multipoint.contract.domain import control
from multipoint.contract.options import problem_factory

from ..beamline import load_beamline
from ..problem import EmittanceOptions, EmittanceProblem
from .adapter import MachineAdapter
from .config import load_machine_config
from .machine_problem import MachineProblem

# which physics beamline (optics from the scan quad to the diagnostic) goes with each diagnostic
BEAMLINE_OF_DIAGNOSTIC = {("lcls", "WS02"): "lcls-ws02", ("lcls", "OTR2"): "lcls-otr2", ("facet2", "OTR"): "facet-ii"}


class MachineOptions(EmittanceOptions):
    """Options of the machine problems: which configuration and diagnostic, whether to write to the machine,
    and every emittance option. Validated before the machine is connected to."""

    config: str | None = Field(
        None, description="machine configuration: a bundled name or a YAML path (None: the machine's own)"
    )
    diagnostic: str | None = Field(None, description="the diagnostic to measure on (None: the configuration's)")
    dry_run: StrictBool = Field(
        True, description="true: read the machine only; false: write the magnets and measure beam (restored at the end)"
    )
    allow_unverified_pvs: StrictBool = Field(
        False,
        description="let a live run start although PVs it writes or trusts are 'verified: false' in the "
        "machine YAML's pv_sources (check them on the machine first); a dry run only lists them",
    )
    event_log: str | None = Field(
        None, description="where every get and put is logged (None: machine-events.jsonl in the run directory)"
    )
    beamline: str | None = Field(None, description="beamline name or path (None: the diagnostic's default)")


def _machine_problem(machine: str, name: str, options: MachineOptions) -> EmittanceProblem:
    cfg = load_machine_config(options.config or machine)
    diag = options.diagnostic or cfg.diagnostic
    beamline = options.beamline
    if beamline is None:
        key = (machine, diag)
        if key not in BEAMLINE_OF_DIAGNOSTIC:
            raise ValueError(
                f"diagnostic={diag!r}: no default beamline for {machine}; pass beamline=NAME or PATH "
                f"(known: {sorted(d for m, d in BEAMLINE_OF_DIAGNOSTIC if m == machine)})"
            )
        beamline = BEAMLINE_OF_DIAGNOSTIC[key]
    controls = [control(m.name, *m.bounds, m.units) for m in cfg.magnets if m.name in cfg.control_names]
    beamline = load_beamline(beamline).with_scan_bounds(*cfg.scan_quad.bounds)
    adapter = MachineAdapter(
        cfg,
        diagnostic=diag,
        dry_run=options.dry_run,
        event_log=options.event_log,
        allow_unverified_pvs=options.allow_unverified_pvs,
    )
    adapter.open()
    try:
        problem = MachineProblem(beamline, adapter, controls=controls, **options.problem_arguments())
    except Exception:
        adapter.close()
        raise
    problem.name = name
    return problem


@problem_factory(MachineOptions)
def make_lcls_machine(options: MachineOptions) -> EmittanceProblem:
    """``emittance-lcls-machine``: SOL1, CQ1, SQ1 at LCLS, Q525 scanned onto WS02 (or OTR2)."""
    return _machine_problem("lcls", "emittance-lcls-machine", options)


@problem_factory(MachineOptions)
def make_facet2_machine(options: MachineOptions) -> EmittanceProblem:
    """``emittance-facet2-machine``: SOL1, CQ1, SQ1 at FACET-II, IN10 Q525 scanned onto the OTR screen."""
    return _machine_problem("facet2", "emittance-facet2-machine", options)


def event_log_path(run_dir: str | Path) -> Path:
    """Where a machine run writes its event log inside its run directory."""
    return Path(run_dir) / "machine-events.jsonl"
