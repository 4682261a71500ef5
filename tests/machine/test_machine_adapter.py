"""The adapter against the real simulated IOC over Channel Access on loopback (LCLS: wire WS02, screen OTR2).

Oracles: the IOC's own record of every put it received, the analytic beam's noise-free sizes, and the
starting setpoints read from the IOC.
"""

from __future__ import annotations

import pytest
import torch
from ioc_helpers import WIRE_SCAN_S, caget, caput, client_config, fast_config, no_beam
from multipoint_emittance.machine.adapter import MachineAdapter
from multipoint_emittance.machine.backend import analytic_backend, true_sizes
from multipoint_emittance.machine.config import load_machine_config
from multipoint_emittance.machine.errors import MachineUnsafe
from multipoint_emittance.machine.events import MemoryEventLog
from multipoint_emittance.machine.ioc import WIRE_PICKUP_S

CONTROLS = [0.47, 0.004, -0.003]
FAULT = "SIM:LCLS:FAULT:"


def _rows(*qs, controls=CONTROLS):
    return torch.tensor([controls] * len(qs), dtype=torch.float64), torch.tensor(qs, dtype=torch.float64)


def _magnet_puts(ioc, cfg):
    names = {m.setpoint_pv: m for m in cfg.magnets}
    return [(names[p["pv"]], p["value"]) for p in ioc.puts() if p["pv"] in names]


def _assert_no_put_outside_limits(ioc, cfg):
    sim = cfg.simulation
    for magnet, value in _magnet_puts(ioc, cfg):
        lo, hi = magnet.bounds
        dlo, dhi = sim.drive_limits[magnet.name]
        start = sim.initial[magnet.name]
        assert (lo <= value <= hi or value == start) and dlo <= value <= dhi, (magnet.name, value)


def _assert_restored(ioc, cfg):
    """The last put to every magnet is its starting setpoint, and the IOC's setpoints read it back."""
    last = {}
    for magnet, value in _magnet_puts(ioc, cfg):
        last[magnet.name] = value
    for m in cfg.magnets:
        start = cfg.simulation.initial[m.name]
        assert last.get(m.name, start) == start, m.name
        assert caget(m.setpoint_pv) == start, m.name


@pytest.fixture
def cfg(request):
    """The test configuration; for a test run against each server (``lcls_server``), that server's client's."""
    if "lcls_server" in request.fixturenames:
        return client_config(request.getfixturevalue("lcls_server"))
    return fast_config("lcls")


def test_wire_sizes_match_the_beam_and_every_access_is_logged(lcls_server, cfg):
    events = MemoryEventLog()
    n_puts = len(lcls_server.puts())
    with MachineAdapter(cfg, event_log=events) as machine:
        assert machine.start_setpoints == cfg.simulation.initial
        out = machine.beam_sizes(*_rows(-3.0, -5.0, -1.0))
    assert out.reasons == [None, None, None]
    truth = analytic_backend(cfg, "WS02")
    for i, q in enumerate([-3.0, -5.0, -1.0]):
        sx, sy = true_sizes(truth, CONTROLS, q)
        # 3% wire noise: 5 sigma bounds; no error PV is public, so each size carries the configured relative error
        assert abs(out.sigma[i, 0] - sx) < 0.15 * sx and abs(out.sigma[i, 1] - sy) < 0.15 * sy
        torch.testing.assert_close(out.sigma_err[i], cfg.selected_diagnostic.relative_error * out.sigma[i])
    puts = [e for e in events.events if e["op"] == "put"]
    ioc_puts = lcls_server.puts()[n_puts:]
    assert [(e["pv"], e["value"]) for e in puts] == [(p["pv"], p["value"]) for p in ioc_puts]
    assert all({"t", "op", "pv", "value", "ok"} <= set(e) for e in events.events)
    assert [e["t"] for e in events.events] == sorted(e["t"] for e in events.events)
    gets = {e["pv"] for e in events.events if e["op"] == "get"}
    assert {m.readback_pv for m in cfg.magnets} <= gets and cfg.beam_state.rate.pv in gets
    _assert_restored(lcls_server, cfg)


def test_out_of_bounds_and_out_of_drive_limit_setpoints_are_refused_before_any_write(lcls_server, cfg):
    n_puts = len(lcls_server.puts())
    caput("QUAD:IN20:525:BCTRL.DRVL", -6.0)  # the record's limit is now tighter than the configured bounds
    try:
        with MachineAdapter(cfg) as machine:
            out = machine.beam_sizes(*_rows(-3.0, -8.0, -2.0, controls=[0.47, 0.05, 0.0]))
            assert all("CQ1=0.05" in r and "configured bounds [-0.015, 0.015]" in r for r in out.reasons)
            out = machine.beam_sizes(*_rows(-8.0, -3.0))
    finally:
        caput("QUAD:IN20:525:BCTRL.DRVL", cfg.simulation.drive_limits["Q5"][0])
    assert "Q5=-8 kG outside the drive limits [-6, 20]" in out.reasons[0] and out.reasons[1] is None
    assert torch.isnan(out.sigma[0]).all() and torch.isfinite(out.sigma[1]).all()
    new = [p for p in lcls_server.puts()[n_puts:] if p["pv"].endswith(":BCTRL")]
    assert new and all(p["value"] not in (0.05, -8.0) for p in new)
    _assert_no_put_outside_limits(lcls_server, cfg)
    _assert_restored(lcls_server, cfg)


def test_dry_run_reads_everything_and_makes_no_put(lcls_server, cfg):
    events = MemoryEventLog()
    n_puts = len(lcls_server.puts())
    with MachineAdapter(cfg, dry_run=True, event_log=events) as machine:
        out = machine.beam_sizes(*_rows(-3.0, -4.0))
    assert lcls_server.puts()[n_puts:] == []
    assert all(r.startswith("dry-run: nothing written (would set SOL1=0.47") for r in out.reasons)
    skipped = [e for e in events.events if e["op"] == "put"]
    assert skipped and all(e["skipped"] == "dry-run" for e in skipped)
    gets = {e["pv"] for e in events.events if e["op"] == "get"}
    assert set(cfg.selected_diagnostic.read_pvs()) <= gets and cfg.beam_state.permit.pv in gets


def test_no_beam_fails_each_measurement_with_its_reason_and_the_run_goes_on(lcls_server, cfg):
    with MachineAdapter(cfg) as machine:
        with no_beam(cfg):
            out = machine.beam_sizes(*_rows(-3.0, -4.0))
        after = machine.beam_sizes(*_rows(-3.0))
    # read as its state string: "0 Hz" is the enum's index 1, which a number check (>= 1 Hz) took for beam
    assert all(
        r.startswith("no beam: IOC:BSY0:MP01:PC_RATE='0 Hz' (rate), expected one of ['120 Hz']") for r in out.reasons
    )
    assert torch.isnan(out.sigma).all() and after.reasons == [None]
    _assert_restored(lcls_server, cfg)


def test_too_many_failures_in_a_row_stop_cleanly_with_magnets_restored(lcls_ioc):
    cfg = fast_config("lcls", safety={"max_consecutive_failures": 2})
    with no_beam(cfg):
        with pytest.raises(MachineUnsafe, match="2 measurements failed in a row; last: no beam") as err:
            with MachineAdapter(cfg) as machine:
                machine.beam_sizes(*_rows(-3.0, -4.0, -5.0))
    assert err.value.restored is True
    _assert_restored(lcls_ioc, cfg)


def test_stuck_magnet_fails_then_stops_cleanly_with_magnets_restored(lcls_server, cfg):
    caput(FAULT + "STUCK", "CQ1")
    try:
        with pytest.raises(MachineUnsafe, match="magnets did not follow 2 times") as err:
            with MachineAdapter(cfg) as machine:
                out = machine.beam_sizes(*_rows(-3.0, controls=[0.47, 0.01, 0.0]))
                assert "CQ1 readback QUAD:IN20:121:BACT=0 did not reach 0.01 kG" in out.reasons[0]
                machine.beam_sizes(*_rows(-3.0, controls=[0.47, -0.01, 0.0]))
    finally:
        caput(FAULT + "STUCK", "")
    # CQ1's readback never moved, so the restore verified at once; all setpoints are back.
    assert err.value.restored is True
    _assert_restored(lcls_server, cfg)
    _assert_no_put_outside_limits(lcls_server, cfg)


def test_slow_wire_scan_times_out_is_aborted_and_the_next_scan_works(lcls_ioc):
    cfg = fast_config("lcls", diagnostics={"WS02": {"scan_timeout_s": 0.3, "poll_s": 0.02}})
    with MachineAdapter(cfg) as machine:
        caput(FAULT + "WIRE_DELAY", 5.0)
        try:
            out = machine.beam_sizes(*_rows(-3.0))
        finally:
            caput(FAULT + "WIRE_DELAY", 0.0)
        after = machine.beam_sizes(*_rows(-3.0))
    assert out.reasons == [
        "wire scan did not finish within 0.3 s (aborted: WIRE:IN20:561:MOTR.STOP=1); SIOC:SYS0:ML01:AO020 reads 2"
    ]
    assert any(p["pv"] == "WIRE:IN20:561:MOTR.STOP" for p in lcls_ioc.puts())
    assert after.reasons == [None]


def test_a_wire_scan_shorter_than_the_poll_interval_is_measured(lcls_server):
    """The test IOC's scan (its pickup, then WIRE_SCAN_S running) is over well within LCLS's poll interval:
    polls of the support PV would read the request, then idle, never the running state; the scan must count."""
    poll_s = load_machine_config("lcls").diagnostics["WS02"].poll_s
    assert min(WIRE_PICKUP_S, WIRE_SCAN_S) + WIRE_SCAN_S < poll_s  # the premise: the scan fits between two polls
    cfg = client_config(lcls_server, diagnostics={"WS02": {"poll_s": poll_s}})
    wire = cfg.diagnostics["WS02"]
    n_puts = len(lcls_server.puts())
    with MachineAdapter(cfg) as machine:
        out = machine.beam_sizes(*_rows(-3.0, -5.0))
        last = [caget(wire.x_rms_pv), caget(wire.y_rms_pv)]  # what the IOC simulated for the last scan
    assert out.reasons == [None, None]
    torch.testing.assert_close(out.sigma[1], torch.tensor(last, dtype=torch.float64) * 1e-6, rtol=1e-12, atol=0)
    truth = analytic_backend(cfg, "WS02")
    for i, q in enumerate([-3.0, -5.0]):
        sx, sy = true_sizes(truth, CONTROLS, q)
        # 3% wire noise: 5 sigma bounds
        assert abs(out.sigma[i, 0] - sx) < 0.15 * sx and abs(out.sigma[i, 1] - sy) < 0.15 * sy
    puts = [p["pv"] for p in lcls_server.puts()[n_puts:]]
    assert puts.count(wire.scan_pv) == 2 and wire.abort_pv not in puts  # one request per scan, none aborted
    _assert_restored(lcls_server, cfg)


def test_a_wire_scan_that_never_starts_fails_naming_the_pv_and_the_value_read(lcls_ioc, cfg):
    wire = cfg.diagnostics["WS02"]
    with MachineAdapter(cfg) as machine:
        caput(FAULT + "WIRE_NO_START", 1)
        try:
            out = machine.beam_sizes(*_rows(-3.0))
        finally:
            caput(FAULT + "WIRE_NO_START", 0)
            caput(wire.scan_pv, wire.idle_value)  # the request left pending: as the shared IOC was before
        after = machine.beam_sizes(*_rows(-3.0))
    reason = (
        "wire scan did not start: SIOC:SYS0:ML01:AO020 never read 2 (running) within 1 s of the request; "
        "SIOC:SYS0:ML01:AO020 reads 1"
    )
    assert out.reasons == [reason] and torch.isnan(out.sigma).all()  # a start failure is not retried (not bad beam)
    assert after.reasons == [None]
    _assert_restored(lcls_ioc, cfg)


def test_otr_sizes_match_the_beam(lcls_server, cfg):
    # OTR2's size and counter PVs are unverified: a live run on the simulated IOC needs the override
    with MachineAdapter(cfg, diagnostic="OTR2", allow_unverified_pvs=True) as machine:
        out = machine.beam_sizes(*_rows(-3.0, -6.0))
    truth = analytic_backend(cfg, "OTR2")
    assert out.reasons == [None, None]
    for i, q in enumerate([-3.0, -6.0]):
        for j, s in enumerate(true_sizes(truth, CONTROLS, q)):
            # pixelisation and noise: a few percent
            assert abs(out.sigma[i, j] - s) < 0.05 * s
            assert 0 < out.sigma_err[i, j] < 0.05 * s


def test_corrupted_images_are_retried_then_fail_with_their_reason(lcls_ioc, cfg):
    events = MemoryEventLog()
    image_pv = cfg.diagnostics["OTR2"].image_pv
    with MachineAdapter(cfg, diagnostic="OTR2", event_log=events, allow_unverified_pvs=True) as machine:
        caput(FAULT + "CORRUPT_IMAGES", 1)
        retried = machine.beam_sizes(*_rows(-3.0))
        reads_one = sum(e["pv"] == image_pv for e in events.events)
        caput(FAULT + "CORRUPT_IMAGES", -1)
        try:
            failed = machine.beam_sizes(*_rows(-3.0))
        finally:
            caput(FAULT + "CORRUPT_IMAGES", 0)
    n, retries = cfg.diagnostics["OTR2"].n_images, cfg.diagnostics["OTR2"].retries
    assert retried.reasons == [None] and reads_one == 2 * n  # an attempt with one bad frame, then a good one
    assert failed.reasons[0].startswith("bad beam") and failed.reasons[0].endswith(f"(after {retries + 1} attempts)")
    _assert_restored(lcls_ioc, cfg)


def test_ctrl_c_mid_measurement_restores_the_starting_setpoints(lcls_server, cfg):
    def interrupt_on_q5(event):
        if event["op"] == "put" and event["pv"] == cfg.scan_quad.setpoint_pv and event["value"] == -7.0:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        with MachineAdapter(cfg, event_log=interrupt_on_q5) as machine:
            machine.beam_sizes(*_rows(-2.0, -7.0, -1.0))
    _assert_restored(lcls_server, cfg)


def test_a_put_the_server_clips_is_caught_by_reading_the_setpoint_back(lcls_server):
    # Without the drive-limit check the adapter relies on the read-back: pyepics reports the clipped put as done.
    cfg = client_config(lcls_server, scan_quad={"read_drive_limits": False})
    caput("QUAD:IN20:525:BCTRL.DRVL", -6.0)
    try:
        with MachineAdapter(cfg) as machine:
            out = machine.beam_sizes(*_rows(-7.0))
    finally:
        caput("QUAD:IN20:525:BCTRL.DRVL", cfg.simulation.drive_limits["Q5"][0])
    assert out.reasons == [
        "Q5: wrote -7 to QUAD:IN20:525:BCTRL but it reads back -6 (refused or clipped by the server); "
        "the batch was put back"
    ]
    _assert_restored(lcls_server, cfg)


def test_a_batch_the_server_refuses_after_writing_is_put_back_whole(lcls_ioc):
    """Q5's drive limits not read: the IOC clips Q5, the last magnet of the batch, after SOL1, CQ1 and SQ1 were
    written. Every magnet of the batch goes back to its setpoint before the batch, before the next measurement."""
    cfg = fast_config("lcls", scan_quad={"read_drive_limits": False})
    n_puts = len(lcls_ioc.puts())
    caput("QUAD:IN20:525:BCTRL.DRVL", -6.0)
    try:
        with MachineAdapter(cfg) as machine:
            out = machine.beam_sizes(*_rows(-7.0))  # CONTROLS differ from the starting setpoints
            between = {m.name: caget(m.setpoint_pv) for m in cfg.magnets}
    finally:
        caput("QUAD:IN20:525:BCTRL.DRVL", cfg.simulation.drive_limits["Q5"][0])
    assert out.reasons[0].endswith("(refused or clipped by the server); the batch was put back")
    assert between == cfg.simulation.initial
    written = [(p["pv"], p["value"]) for p in lcls_ioc.puts()[n_puts:] if p["pv"].endswith(":BCTRL")]
    assert written[:4] == [(m.setpoint_pv, v) for m, v in zip(cfg.magnets, [*CONTROLS, -7.0])]
    assert written[4:8] == [(m.setpoint_pv, cfg.simulation.initial[m.name]) for m in cfg.magnets]


def test_events_go_to_a_json_lines_file(lcls_ioc, cfg, tmp_path):
    import json

    path = tmp_path / "events.jsonl"
    with MachineAdapter(cfg, event_log=path) as machine:
        machine.beam_sizes(*_rows(-2.5))
    events = [json.loads(line) for line in path.read_text().splitlines()]
    ops = {e["op"] for e in events}
    assert ops == {"get", "put", "monitor"} and all(isinstance(e["t"], float) and e["ok"] for e in events)
    assert all(e["received"] <= e["t"] for e in events if e["op"] == "monitor")
    assert any(e["op"] == "put" and e["pv"] == "QUAD:IN20:525:BCTRL" and e["value"] == -2.5 for e in events)


@pytest.mark.parametrize("signame", ["SIGINT", "SIGTERM", "SIGHUP"])
def test_a_stop_signal_during_the_restore_is_held_until_every_magnet_is_back(lcls_ioc, cfg, signame):
    import os
    import signal

    from multipoint.common.runtime import stop_on_signals

    sol1 = cfg.controls[0]
    sent = []
    signum = getattr(signal, signame)

    def interrupt_at_first_restore_put(event):
        # The first put of SOL1's starting value is the restore's first write.
        if (
            event["op"] == "put"
            and event["pv"] == sol1.setpoint_pv
            and event["value"] == cfg.simulation.initial["SOL1"]
            and not sent
        ):
            sent.append(True)
            os.kill(os.getpid(), signum)

    # SIGINT goes to Python's own handler (KeyboardInterrupt), the others to stop_on_signals (Terminated). The
    # handler a test process inherits for SIGINT depends on what ran before it in the same worker (a library
    # may leave its own), so this test installs Python's default for its duration.
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with pytest.raises(KeyboardInterrupt) as stopped:
            with stop_on_signals(), MachineAdapter(cfg, event_log=interrupt_at_first_restore_put) as machine:
                machine.beam_sizes(*_rows(-2.0))
    finally:
        signal.signal(signal.SIGINT, previous)
    assert sent and getattr(stopped.value, "signame", "SIGINT") == signame  # delivered once the restore was done
    _assert_restored(lcls_ioc, cfg)


def test_measuring_without_opening_is_a_clear_error(cfg):
    with pytest.raises(RuntimeError, match="not open: use `with adapter:`"):
        MachineAdapter(cfg).beam_sizes(*_rows(-2.0))
