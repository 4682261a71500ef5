"""`multipoint run emittance-lcls-machine` at the console: dry run by default, then a real run that restores
the magnets and logs every get and put into the run directory, and a run that loses the beam midway and is
resumed (against the real IOC on loopback)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest
import yaml
from ioc_helpers import caget, caput, fast_config

from multipoint.cli.main import main

SMALL = {
    "bax": {
        "n_initial": 4,
        "n_samples": 4,
        "n_features": 128,
        "seed": 1,
        "model": {"fit_maxiter": 20},
        "acquisition": {"n_candidates": 64, "n_starts": 2, "steps": 3},
    },
    "problem": {"minimiser": None},
}


def write_inputs(tmp_path, **machine):
    cfg = fast_config("lcls", **machine)
    machine_yaml = tmp_path / "lcls-fast.yaml"
    machine_yaml.write_text(yaml.safe_dump(json.loads(cfg.model_dump_json())))
    run_yaml = tmp_path / "run.yaml"
    small = {"bax": SMALL["bax"]}
    run_yaml.write_text(yaml.safe_dump(small))
    return cfg, machine_yaml, run_yaml


def test_dry_run_is_the_default_and_writes_nothing(lcls_ioc, tmp_path, one_thread, capsys):
    cfg, machine_yaml, run_yaml = write_inputs(tmp_path)
    n_puts = len(lcls_ioc.puts())
    out = tmp_path / "dry"
    code = main(
        [
            "run",
            "emittance-lcls-machine",
            "-n",
            "3",
            "--out",
            str(out),
            "--config",
            str(run_yaml),
            "-o",
            f"config={machine_yaml}",
            "--quiet",
        ]
    )
    assert code == 0  # a dry run that went through: nothing measured, as asked
    assert "dry run: 3 points checked, nothing written" in capsys.readouterr().out
    assert len(lcls_ioc.puts()) == n_puts  # not a single put reached the IOC
    rows = [json.loads(line) for line in (out / "measurements.jsonl").read_text().splitlines()]
    assert len(rows) == 3 and all(r["reason"].startswith("dry-run") for r in rows)
    events = [json.loads(line) for line in (out / "machine-events.jsonl").read_text().splitlines()]
    assert events and all(e["op"] == "get" or e.get("skipped") == "dry-run" for e in events)


def test_a_real_run_measures_restores_and_logs_every_put(lcls_ioc, tmp_path, one_thread):
    cfg, machine_yaml, run_yaml = write_inputs(tmp_path)
    n_puts = len(lcls_ioc.puts())
    out = tmp_path / "live"
    code = main(
        [
            "run",
            "emittance-lcls-machine",
            "-n",
            "6",
            "--out",
            str(out),
            "--config",
            str(run_yaml),
            "-o",
            f"config={machine_yaml}",
            "-o",
            "dry_run=false",
            "--quiet",
        ]
    )
    # finished (3: the tiny test model may give no usable spread; the IOC's noise depends on its uptime)
    assert code in (0, 3)
    rows = [json.loads(line) for line in (out / "measurements.jsonl").read_text().splitlines()]
    assert len(rows) == 6 and all(r["reason"] is None for r in rows)
    (end,) = [json.loads(line) for line in (out / "exits.jsonl").read_text().splitlines()]
    assert end["exit_code"] == code and end["restored"] is True and end["not_restored"] == {}
    # every put the IOC received is in the run's event log, in order
    received = [(p["pv"], p["value"]) for p in lcls_ioc.puts()[n_puts:]]
    events = [json.loads(line) for line in (out / "machine-events.jsonl").read_text().splitlines()]
    logged = [(e["pv"], e["value"]) for e in events if e["op"] == "put" and not e.get("skipped")]
    assert logged == received and received
    # the magnets are back where they started, and nothing outside the bounds was ever put
    for m in cfg.magnets:
        assert caget(m.setpoint_pv) == cfg.simulation.initial[m.name]
        values = [v for pv, v in received if pv == m.setpoint_pv]
        assert all(m.bounds[0] <= v <= m.bounds[1] for v in values)


def test_the_readmes_dry_run_example_runs_to_its_end_and_writes_nothing(lcls_ioc, tmp_path, monkeypatch, capsys):
    """The README's console line, as written (the bundled LCLS configuration, 60 measurements): every point
    checked, none counted as a failure (it stopped at the 10th before), exit 0, not a put."""
    import re
    import shlex
    from pathlib import Path

    readme = (Path(__file__).resolve().parents[2] / "README.md").read_text()
    (line,) = re.findall(r"^(multipoint run emittance-lcls-machine -n \d+)\s+at the console: a dry run", readme, re.M)
    monkeypatch.chdir(tmp_path)  # the default run directory, runs/..., goes here
    n_puts = len(lcls_ioc.puts())
    assert main([*shlex.split(line)[1:], "--quiet"]) == 0
    (out,) = (tmp_path / "runs").iterdir()
    rows = [json.loads(x) for x in (out / "measurements.jsonl").read_text().splitlines()]
    n = int(line.split()[-1])
    assert (
        n > 10 and len(rows) == n and all(r["reason"].startswith("dry-run: nothing written (would set") for r in rows)
    )
    assert f"dry run: {n} points checked, nothing written" in capsys.readouterr().out
    assert len(lcls_ioc.puts()) == n_puts


def test_bad_machine_options_are_named(tmp_path):
    assert main(["run", "emittance-lcls-machine", "-o", "dry_run=maybe", "--out", str(tmp_path / "x")]) == 2


def _live_run_past_three_rows(out, n: int, machine_yaml, run_yaml):
    """``multipoint run`` of n live measurements in its own process, once it has recorded three of them."""
    args = [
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
    ]
    run = subprocess.Popen(
        [sys.executable, "-m", "multipoint.cli.main", *args],
        env={**os.environ, "OMP_NUM_THREADS": "1"},
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    record = out / "measurements.jsonl"
    deadline = time.monotonic() + 300
    while not (record.exists() and len(record.read_text().splitlines()) >= 3):
        assert run.poll() is None and time.monotonic() < deadline, run.stderr.read() if run.poll() else "no rows"
        time.sleep(0.02)
    return run, record


def test_beam_lost_midway_stops_the_run_restores_the_magnets_keeps_the_record_and_resumes(
    own_lcls_ioc, tmp_path, one_thread
):
    cfg, machine_yaml, run_yaml = write_inputs(tmp_path, safety={"max_consecutive_failures": 2})
    out, n = tmp_path / "live", 8
    run, record = _live_run_past_three_rows(out, n, machine_yaml, run_yaml)
    caput("SIM:LCLS:FAULT:NO_BEAM", 1)  # the beam is lost
    try:
        _, err = run.communicate(timeout=300)
    finally:
        caput("SIM:LCLS:FAULT:NO_BEAM", 0)
    assert run.returncode == 1, err
    assert "MachineUnsafe: 2 measurements failed in a row; last: no beam" in err, err
    assert f"continue with: multipoint resume {out}" in err
    rows = [json.loads(line) for line in record.read_text().splitlines()]
    assert 3 <= len(rows) < n and all(r["reason"] is None for r in rows[:3])
    (stop,) = [json.loads(line) for line in (out / "stops.jsonl").read_text().splitlines()]
    assert stop["n_measured"] == len(rows) and "2 measurements failed in a row" in stop["reason"]
    for m in cfg.magnets:  # the adapter put every magnet back before the run ended
        assert caget(m.setpoint_pv) == cfg.simulation.initial[m.name]

    # the beam is back: the run goes on from its record (3: the tiny test model may give no usable spread)
    assert main(["resume", str(out), "--quiet"]) in (0, 3)
    after = [json.loads(line) for line in record.read_text().splitlines()]
    assert after[: len(rows)] == rows and [r["step"] for r in after] == list(range(n))
    assert all(r["reason"] is None for r in after[len(rows) :])
    for m in cfg.magnets:
        assert caget(m.setpoint_pv) == cfg.simulation.initial[m.name]


@pytest.mark.parametrize("signame", ["SIGTERM", "SIGHUP"])
def test_kill_or_a_closed_terminal_stops_the_run_as_ctrl_c_does(own_lcls_ioc, tmp_path, one_thread, signame):
    cfg, machine_yaml, run_yaml = write_inputs(tmp_path)
    out, n = tmp_path / "live", 12
    run, record = _live_run_past_three_rows(out, n, machine_yaml, run_yaml)
    run.send_signal(getattr(signal, signame))
    _, err = run.communicate(timeout=300)
    assert run.returncode == 128 + getattr(signal, signame), err
    rows = [json.loads(line) for line in record.read_text().splitlines()]
    assert f"stopped after {len(rows)} of {n} measurements: terminated ({signame})" in err, err
    (stop,) = [json.loads(line) for line in (out / "stops.jsonl").read_text().splitlines()]
    assert stop["reason"] == f"terminated ({signame})" and stop["interrupted"] is True
    assert not (out / "error.log").exists()
    for m in cfg.magnets:  # restored on the way out, as after Ctrl-C
        assert caget(m.setpoint_pv) == cfg.simulation.initial[m.name]


def test_a_verified_run_measures_a_whole_quad_scan_at_the_estimate_and_still_restores(
    lcls_ioc, tmp_path, one_thread, capsys
):
    cfg, machine_yaml, run_yaml = write_inputs(tmp_path)
    n_puts = len(lcls_ioc.puts())
    out = tmp_path / "verified"
    code = main(
        [
            "run",
            "emittance-lcls-machine",
            "-n",
            "6",
            "--out",
            str(out),
            "--config",
            str(run_yaml),
            "-o",
            f"config={machine_yaml}",
            "-o",
            "dry_run=false",
            "--quiet",
            "--verify",
        ]
    )
    assert code in (0, 3)
    (row,) = [json.loads(line) for line in (out / "verification.jsonl").read_text().splitlines()]
    final = [json.loads(line) for line in (out / "estimates.jsonl").read_text().splitlines()][-1]
    assert row["controls"] == final["controls"]
    # a whole adaptive scan went over the wire: its points were put to the IOC and are in the record
    assert row["n_measurements"] == len(row["points"]) == len(row["values"]) >= 5
    if row["reason"] is None:
        lo, hi = row["interval"]
        assert lo < row["value"] < hi
        assert "verification at the estimate: measured emittance" in capsys.readouterr().out
    (end,) = [json.loads(line) for line in (out / "exits.jsonl").read_text().splitlines()]
    assert end["restored"] is True and end["not_restored"] == {}
    received = [(p["pv"], p["value"]) for p in lcls_ioc.puts()[n_puts:]]
    events = [json.loads(line) for line in (out / "machine-events.jsonl").read_text().splitlines()]
    assert [(e["pv"], e["value"]) for e in events if e["op"] == "put" and not e.get("skipped")] == received
    for m in cfg.magnets:  # back where they started, never outside their bounds, the verification's puts included
        assert caget(m.setpoint_pv) == cfg.simulation.initial[m.name]
        assert all(m.bounds[0] <= v <= m.bounds[1] for pv, v in received if pv == m.setpoint_pv)
