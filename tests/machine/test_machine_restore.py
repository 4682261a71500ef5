"""A machine run never leaves the magnets in an unknown state and never says "fine" when they are not back
(against the real simulated IOC on loopback, with its fault switches, ``kill -9`` and a changed machine YAML).

Oracles: the IOC's own setpoints and put record, and its starting setpoints (``simulation.initial``).
"""

from __future__ import annotations

import json
import os
import signal

import pytest
import yaml
from ioc_helpers import caget, caput
from test_machine_cli_run import _live_run_past_three_rows, write_inputs

from multipoint.cli.main import main
from multipoint.contract import registry
from multipoint.record.store import read_jsonl

FAULT = "SIM:LCLS:FAULT:"


class FaultAfter:
    """A real machine problem whose measurement number ``at`` (1-based) is followed by ``fault()``, as when a
    magnet sticks or a PV drops out between the last measurement and the end of the run."""

    def __init__(self, inner, at: int, fault):
        self.inner, self.at, self.fault, self.calls = inner, at, fault, 0

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def measure(self, points):
        out = self.inner.measure(points)
        self.calls += 1
        if self.calls == self.at:
            self.fault()
        return out


def _fault_after(monkeypatch, at: int, fault) -> None:
    real = registry.make_problem
    monkeypatch.setattr(registry, "make_problem", lambda name, **options: FaultAfter(real(name, **options), at, fault))


def _live(out, n, machine_yaml, run_yaml, *extra):
    return [
        "run",
        "emittance-lcls-machine",
        "-n",
        str(n),
        "--out",
        str(out),
        "--config",
        str(run_yaml),
        "-o",
        f"config={machine_yaml}",
        "-o",
        "dry_run=false",
        "--quiet",
        *extra,
    ]


def _setpoints(cfg) -> dict[str, float]:
    return {m.name: caget(m.setpoint_pv) for m in cfg.magnets}


@pytest.mark.parametrize("fault, magnet", [("STUCK", "Q5"), ("DISCONNECT", "SOL1")])
def test_a_magnet_not_verified_back_at_the_end_is_exit_4_named_on_the_console_and_in_the_record(
    own_lcls_ioc, tmp_path, monkeypatch, capsys, one_thread, fault, magnet
):
    """Q5's readback sticks (it stays where the last measurement put it), or SOL1's readback PV drops out,
    between the last measurement and the restore."""
    cfg, machine_yaml, run_yaml = write_inputs(tmp_path)
    readback = {m.name: m.readback_pv for m in cfg.magnets}[magnet]
    value, what = {
        "STUCK": (magnet, f"readback {readback}="),
        "DISCONNECT": (readback, f"PV {readback} did not answer: not verified"),
    }[fault]
    out, n = tmp_path / "live", 3
    _fault_after(monkeypatch, n, lambda: caput(FAULT + fault, value))
    try:
        code = main(_live(out, n, machine_yaml, run_yaml))
    finally:
        caput(FAULT + fault, "")
    err = capsys.readouterr().err
    assert code == 4, err
    (line,) = [ln for ln in err.splitlines() if ln.startswith(f"  {magnet}: ")]  # the summary names it, once
    assert what in line, line
    (end,) = read_jsonl(out / "exits.jsonl")
    assert end["exit_code"] == 4 and end["restored"] is False and list(end["not_restored"]) == [magnet]
    assert what in end["not_restored"][magnet]
    others = [m for m in cfg.magnets if m.name != magnet]
    for m in others:  # every other magnet was put back all the same
        assert caget(m.setpoint_pv) == cfg.simulation.initial[m.name], m.name
    if fault == "STUCK":  # the value the operator must know: where Q5 really is
        rb = float(line.split("BACT=")[1].split()[0])
        assert rb == pytest.approx(caget(cfg.scan_quad.readback_pv), abs=1e-4) and abs(rb - (-3.0)) > 0.01


def test_a_stop_whose_restore_fails_tries_it_once_and_exits_4(
    own_lcls_ioc, tmp_path, monkeypatch, capsys, caplog, one_thread
):
    """Q5 sticks after the second measurement; the next two do not settle, the adapter stops the run and
    restores: Q5 cannot come back. One restore (one "not restored" line), the stop and the exit recorded."""
    cfg, machine_yaml, run_yaml = write_inputs(tmp_path)
    out = tmp_path / "live"
    _fault_after(monkeypatch, 2, lambda: caput(FAULT + "STUCK", "Q5"))
    try:
        code = main(_live(out, 6, machine_yaml, run_yaml))
    finally:
        caput(FAULT + "STUCK", "")
    err = capsys.readouterr().err
    assert code == 4, err
    assert "MachineUnsafe: magnets did not follow 2 times in a row" in err
    logged = [r.getMessage() for r in caplog.records if r.name.startswith("multipoint_emittance")]
    assert sum(m.startswith("not restored: Q5: ") for m in logged) == 1, logged  # tried once, not on close again
    assert not any("restore" in m and "failed" in m or "could not restore" in m for m in logged), logged
    assert sum(ln.startswith("  Q5: readback QUAD:IN20:525:BACT=") for ln in err.splitlines()) == 1, err
    (stop,) = read_jsonl(out / "stops.jsonl")
    assert "magnets did not follow" in stop["reason"]
    (end,) = read_jsonl(out / "exits.jsonl")
    assert end["restored"] is False and list(end["not_restored"]) == ["Q5"] and end["exit_code"] == 4


def test_after_kill_9_the_record_keeps_the_original_setpoints_restore_shows_them_and_resume_returns_to_them(
    own_lcls_ioc, tmp_path, capsys, one_thread
):
    cfg, machine_yaml, run_yaml = write_inputs(tmp_path)
    initial = dict(cfg.simulation.initial)
    out, n = tmp_path / "live", 12
    run, record = _live_run_past_three_rows(out, n, machine_yaml, run_yaml)
    os.kill(run.pid, signal.SIGKILL)  # no clean-up at all: the magnets stay where the run put them
    run.communicate(timeout=60)
    left = _setpoints(cfg)
    assert left != initial
    start = json.loads((out / "machine-start.json").read_text())
    assert start["setpoints"] == initial  # recorded before the first write

    n_puts = len(own_lcls_ioc.puts())
    capsys.readouterr()
    assert main(["emittance", "restore", str(out)]) == 0  # dry by default: shows the change
    shown = capsys.readouterr().out
    assert len(own_lcls_ioc.puts()) == n_puts and _setpoints(cfg) == left
    for m in cfg.magnets:
        (row,) = [ln for ln in shown.splitlines() if ln.strip().startswith(f"{m.name} ")]
        assert f"start {initial[m.name]:.6g}" in row and f"now {left[m.name]:.6g}" in row
        assert ("unchanged" in row) == (left[m.name] == initial[m.name])
    assert "add --write to put them back" in shown

    # the resumed run ends at the original setpoints, not at where the killed run left the magnets
    assert main(["resume", str(out), "--quiet"]) in (0, 3)
    assert _setpoints(cfg) == initial
    rows = read_jsonl(record)
    assert [r["step"] for r in rows] == list(range(n))

    caput(cfg.controls[1].setpoint_pv, 0.01)  # someone moves CQ1 by hand; the command puts it back
    assert main(["emittance", "restore", str(out), "--write"]) == 0
    assert _setpoints(cfg) == initial
    assert "every magnet is back at its starting setpoint" in capsys.readouterr().out
    events = [json.loads(x) for x in (out / "machine-events.jsonl").read_text().splitlines()]
    assert events[-1]["op"] == "get" and any(
        e["op"] == "put" and e["pv"] == cfg.controls[1].setpoint_pv and e["value"] == 0.0 for e in events[-20:]
    )


@pytest.mark.parametrize(
    "field, index, named",
    [
        ("bounds", 1, "domain[0].upper"),  # SOL1's upper bound: the problem's domain changes (the core's check)
        ("atol", None, "controls[0].atol"),  # a readback tolerance: only the machine configuration changes
    ],
)
def test_resume_refuses_a_machine_configuration_that_changed_and_names_the_change(
    lcls_ioc, tmp_path, capsys, one_thread, field, index, named
):
    cfg, machine_yaml, run_yaml = write_inputs(tmp_path)
    out = tmp_path / "live"
    assert main(_live(out, 2, machine_yaml, run_yaml)) == 3  # finished: two measurements give no estimate
    data = yaml.safe_load(machine_yaml.read_text())
    sol1 = data["controls"][0]
    old = sol1[field] if index is None else sol1[field][index]
    new = old + 0.005
    if index is None:
        sol1[field] = new
    else:
        sol1[field][index] = new
    named += f": recorded {old}, now {new}"
    machine_yaml.write_text(yaml.safe_dump(data))  # the operator edits the YAML, then resumes
    before = (out / "measurements.jsonl").read_bytes()
    n_puts = len(lcls_ioc.puts())
    capsys.readouterr()
    assert main(["resume", str(out), "--measurements", "4", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert named in err, err
    assert len(lcls_ioc.puts()) == n_puts and (out / "measurements.jsonl").read_bytes() == before


def test_a_typo_in_a_diagnostic_pv_refuses_the_live_run_before_any_write(lcls_ioc, tmp_path, capsys):
    cfg, machine_yaml, run_yaml = write_inputs(tmp_path)
    # the typo keeps its entry in pv_sources, as an operator's edit might: the connection check must still catch it
    data = yaml.safe_load(machine_yaml.read_text())
    data["diagnostics"]["WS02"]["x_rms_pv"] = "WIRE:IN20:561:XRMSS"
    data["pv_sources"]["WIRE:IN20:561:XRMSS"] = data["pv_sources"].pop("WIRE:IN20:561:XRMS")
    machine_yaml.write_text(yaml.safe_dump(data))
    n_puts = len(lcls_ioc.puts())
    assert main(_live(tmp_path / "live", 3, machine_yaml, run_yaml)) == 2
    assert "PVs did not connect: ['WIRE:IN20:561:XRMSS']; nothing written" in capsys.readouterr().err
    assert len(lcls_ioc.puts()) == n_puts


def test_a_record_made_before_machine_start_json_resumes_back_to_the_setpoints_its_event_log_shows(
    own_lcls_ioc, tmp_path, one_thread
):
    """Such a record kept its originals only in machine-events.jsonl: the resume takes them from there (each
    setpoint as read before its first write), not from where the killed run left the magnets."""
    cfg, machine_yaml, run_yaml = write_inputs(tmp_path)
    out = tmp_path / "live"
    run, _ = _live_run_past_three_rows(out, 12, machine_yaml, run_yaml)
    os.kill(run.pid, signal.SIGKILL)
    run.communicate(timeout=60)
    (out / "machine-start.json").unlink()
    assert _setpoints(cfg) != cfg.simulation.initial
    assert main(["resume", str(out), "--measurements", "5", "--quiet"]) in (0, 3)
    assert _setpoints(cfg) == cfg.simulation.initial
    start = json.loads((out / "machine-start.json").read_text())
    assert start["setpoints"] == cfg.simulation.initial and start["recovered_from"] == "machine-events.jsonl"

    (out / "machine-start.json").unlink()
    (out / "machine-events.jsonl").write_text("")  # nothing shows the originals: refused, nothing written
    n_puts = len(own_lcls_ioc.puts())
    assert main(["resume", str(out), "--measurements", "6", "--quiet"]) == 2
    assert len(own_lcls_ioc.puts()) == n_puts
