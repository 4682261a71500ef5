"""What only the EPICS base IOC (pythonSoftIOC) serves, or refuses: alarm severities, record clipping, and the
PVs and faults it cannot serve. The tests run against both servers are in test_machine_adapter.py and
test_machine_pv_semantics.py (``lcls_server``).

Oracles: EPICS's alarm severities as a client reads them (0 NO_ALARM, 2 MAJOR, 3 INVALID), the ``ao`` record's
drive limits, and the IOC's record of every put it accepted.
"""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
from extras_helpers import require_extra
from ioc_helpers import _with_pv, caget, caput, client_config, no_beam, settled

require_extra("softioc", "softioc")

FAULT = "SIM:LCLS:FAULT:"
NO_ALARM, MAJOR, INVALID = 0, 2, 3


def _severity(pv: str) -> int:
    return _with_pv(pv, lambda p: (p.get(use_monitor=False), p.severity)[1])


@pytest.fixture
def softioc(_lcls_softioc):
    from ioc_helpers import use_ioc

    use_ioc(_lcls_softioc)
    return _lcls_softioc


def test_beam_state_records_raise_a_major_alarm_without_beam(softioc):
    cfg = client_config(softioc)
    pvs = [cfg.beam_state.rate.pv, cfg.beam_state.permit.pv]
    assert [_severity(pv) for pv in pvs] == [NO_ALARM, NO_ALARM]
    caput(FAULT + "NO_BEAM", 1)
    try:
        states = settled(
            lambda: [_with_pv(pv, lambda p: p.get(use_monitor=False, as_string=True)) for pv in pvs], ["0 Hz", "NOT OK"]
        )
        assert states == ["0 Hz", "NOT OK"] and [_severity(pv) for pv in pvs] == [MAJOR, MAJOR]
    finally:
        caput(FAULT + "NO_BEAM", 0)
    assert settled(lambda: [_severity(pv) for pv in pvs], [NO_ALARM, NO_ALARM]) == [NO_ALARM, NO_ALARM]


def _scan(wire) -> None:
    """Request a wire scan on the support PV and follow it to idle (bounded polls of the IOC's own state)."""
    caput(wire.scan_pv, wire.request_value)
    seen = [caget(wire.scan_pv) for _ in range(400) if caget(wire.scan_pv) != wire.idle_value]
    assert len(seen) < 400, "the wire scan did not finish"


def test_a_wire_scan_without_beam_serves_invalid_sizes(softioc):
    wire = client_config(softioc).diagnostics["WS02"]
    with no_beam(client_config(softioc)):
        _scan(wire)
        assert _severity(wire.x_rms_pv) == INVALID and _severity(wire.y_rms_pv) == INVALID
    _scan(wire)
    assert _severity(wire.x_rms_pv) == NO_ALARM and caget(wire.x_rms_pv) > 0


def test_the_ao_record_clips_a_put_to_its_drive_limits_and_the_put_record_shows_what_it_accepted(softioc):
    cfg = client_config(softioc)
    q5 = cfg.scan_quad
    hi = cfg.simulation.drive_limits["Q5"][1]
    start = cfg.simulation.initial["Q5"]
    n = len(softioc.puts())
    caput(q5.setpoint_pv, hi + 5.0)
    try:
        assert caget(q5.setpoint_pv) == hi
    finally:
        caput(q5.setpoint_pv, start)
    assert [p["value"] for p in softioc.puts()[n:] if p["pv"] == q5.setpoint_pv] == [hi, start]


def test_faults_it_cannot_serve_are_refused(softioc):
    caput(FAULT + "DISCONNECT", "QUAD:IN20:525:BACT")  # the put reaches the record, which refuses it
    assert caget(FAULT + "DISCONNECT") == ""
    assert caget("QUAD:IN20:525:BACT") is not None


def test_a_field_of_a_record_outside_epics_base_is_refused_naming_the_pv():
    cmd = [
        sys.executable,
        "-m",
        "multipoint_emittance.machine.softioc_ioc",
        "--machine",
        "lcls",
        "--port",
        "45999",
        "--backend",
        "analytic",
    ]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=120, env={**os.environ})
    assert out.returncode == 2 and out.stdout == ""
    assert "WIRE:IN20:561:MOTR.STOP" in out.stderr and "--omit-pv WIRE:IN20:561:MOTR.STOP" in out.stderr
