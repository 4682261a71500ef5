"""Lost PVs (the IOC's DISCONNECT switch): a diagnostic PV fails the measurement, a magnet PV stops the run.

Each test has its own IOC: pyepics would otherwise wait out its search back-off for the lost channel.
"""

from __future__ import annotations

import pytest
from ioc_helpers import caput, fast_config
from multipoint_emittance.machine.adapter import MachineAdapter
from multipoint_emittance.machine.errors import MachineUnsafe
from test_machine_adapter import FAULT, _assert_no_put_outside_limits, _assert_restored, _rows


@pytest.fixture
def cfg():
    return fast_config("lcls")


def test_a_lost_diagnostic_pv_fails_the_measurement(own_lcls_ioc, cfg):
    with MachineAdapter(cfg) as machine:
        caput(FAULT + "DISCONNECT", "WIRE:IN20:561:XRMS")
        try:
            out = machine.beam_sizes(*_rows(-3.0))
        finally:
            caput(FAULT + "DISCONNECT", "")
    assert out.reasons == ["diagnostic PV lost: PV WIRE:IN20:561:XRMS did not answer"]
    _assert_restored(own_lcls_ioc, cfg)


def test_a_lost_magnet_pv_stops_cleanly_and_restores_the_others(own_lcls_ioc, cfg):
    lost = cfg.controls[2].readback_pv  # SQ1's BACT
    with pytest.raises(MachineUnsafe, match=f"magnet PV lost: PV {lost} did not answer") as err:
        with MachineAdapter(cfg) as machine:
            caput(FAULT + "DISCONNECT", lost)
            machine.beam_sizes(*_rows(-4.0, controls=[0.475, 0.002, 0.002]))
    caput(FAULT + "DISCONNECT", "")
    # SQ1 could not be verified without its readback, so the restore is reported as incomplete,
    # but every setpoint, SQ1's included, was written back.
    assert err.value.restored is False
    _assert_restored(own_lcls_ioc, cfg)
    _assert_no_put_outside_limits(own_lcls_ioc, cfg)


def test_the_wire_support_pv_lost_during_a_scan_fails_the_measurement_at_once(own_lcls_ioc, cfg):
    """The subscription hears of the lost channel: the measurement fails with that reason, not a scan timeout."""
    wire = cfg.diagnostics["WS02"]
    events = []

    def sink(event):
        events.append(event)
        if event["op"] == "put" and event["pv"] == wire.scan_pv:  # the scan was requested: lose its PV now
            caput(FAULT + "DISCONNECT", wire.scan_pv)

    caput(FAULT + "WIRE_DELAY", 30.0)  # longer than the scan timeout: only the lost PV can end the wait early
    try:
        with MachineAdapter(cfg, event_log=sink) as machine:
            out = machine.beam_sizes(*_rows(-3.0))
    finally:
        caput(FAULT + "DISCONNECT", "")
    assert out.reasons == [f"diagnostic PV lost: PV {wire.scan_pv} disconnected while subscribed"]
    lost = [e for e in events if e["op"] == "monitor" and not e["ok"]]
    assert [e.get("error") for e in lost] == ["disconnected"] and wire.abort_pv not in [e["pv"] for e in events]
    _assert_restored(own_lcls_ioc, cfg)
