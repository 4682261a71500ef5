"""The ``ioc`` command line: bad values give clear errors before anything is served; start-up fault flags work."""

from __future__ import annotations

import argparse

import pytest
from ioc_helpers import caget, fast_config, start_ioc, stop_ioc
from multipoint_emittance.machine.ioc_cli import add_ioc_command, main, run


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--bind", "10.1.2.3"], "--bind='10.1.2.3': expected a loopback address (127.0.0.1); pass --allow-remote"),
        (["--machine", "lhc"], "machine='lhc': expected one of ['facet2', 'lcls']"),
        (["--fault-stuck", "QX9"], "--fault-stuck='QX9': expected one of ['SOL1', 'CQ1', 'SQ1', 'Q5']"),
        (["--fault-corrupt-images", "-4"], "--fault-corrupt-images=-4: expected -1 (all) or a count >= 0"),
        (["--frame-period", "0"], "simulation.frame_period_s: got 0.0: Input should be greater than 0"),
    ],
)
def test_bad_values_are_refused_with_a_clear_message(argv, message, capsys):
    assert main(argv) == 2
    assert message in capsys.readouterr().err


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--port", "80"], "--port='80': expected 1024..65535"),
        (["--port", "abc"], "--port='abc': expected an integer port"),
        (["--ramp-delay", "-1"], "--ramp-delay='-1': expected a value >= 0"),
        (["--backend", "nn"], "invalid choice: 'nn'"),
    ],
)
def test_bad_option_syntax_exits_with_usage(argv, message, capsys):
    with pytest.raises(SystemExit) as exit_:
        main(argv)
    assert exit_.value.code == 2 and message in capsys.readouterr().err


def test_the_command_plugs_into_a_subcommand_group():
    parser = argparse.ArgumentParser(prog="multipoint emittance")
    add_ioc_command(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["ioc", "--machine", "facet2", "--port", "7000", "--fault-no-beam"])
    assert args.func is run and args.machine == "facet2" and args.port == 7000 and args.fault_no_beam
    assert args.bind == "127.0.0.1" and not args.allow_remote


def test_the_wire_fault_flags_reach_the_simulated_injector():
    from multipoint_emittance.machine.ioc_cli import build, configure_parser

    args = configure_parser(argparse.ArgumentParser()).parse_args(
        ["--backend", "analytic", "--fault-wire-no-start", "--fault-wire-delay", "2.5"]
    )
    faults = build(args).faults
    assert (faults.wire_no_start, faults.wire_delay) == (1, 2.5)


def test_served_on_every_interface_the_client_hint_names_an_address_a_client_can_use():
    """With --allow-remote --bind 0.0.0.0 the hint must not say EPICS_CA_ADDR_LIST=0.0.0.0 (no client can search
    there): it names this host's own address, one a server here can listen on and a client connect to."""
    import re
    import socket

    from multipoint_emittance.machine.ioc_cli import client_hint

    hint = client_hint(6064, 6065, "0.0.0.0", "lcls")
    address = re.search(r"EPICS_CA_ADDR_LIST=(\S+) ", hint).group(1)
    assert address != "0.0.0.0"
    with socket.socket() as server:
        server.bind((address, 0))
        server.listen()
        with socket.create_connection((address, server.getsockname()[1]), timeout=2):
            pass
    assert "EPICS_CA_ADDR_LIST=127.0.0.1 " in client_hint(6064, 6065, "127.0.0.1", "lcls")


def test_start_up_faults_a_pv_never_served_stops_the_adapter_before_any_write(tmp_path):
    from multipoint_emittance.machine.adapter import MachineAdapter
    from multipoint_emittance.machine.errors import MachineUnsafe

    ioc = start_ioc("lcls", tmp_path, "--fault-disconnect", "QUAD:IN20:525:BACT", "--fault-no-beam")
    try:
        assert caget("IOC:BSY0:MP01:PC_RATE") == 1 and caget("SIM:LCLS:FAULT:NO_BEAM") == 1  # index of "0 Hz"
        with pytest.raises(MachineUnsafe, match=r"PVs did not connect: \['QUAD:IN20:525:BACT'\]; nothing written"):
            with MachineAdapter(fast_config("lcls")):
                pass
        assert ioc.puts() == []
    finally:
        stop_ioc(ioc)


def test_the_printed_client_line_reaches_the_ioc_and_undelivered_beacons_are_one_note(tmp_path):
    """What a user at the console sees: the IOC says how to reach it, and no traceback per beacon when no CA
    repeater runs (none does here: nothing listens on the repeater port)."""
    import os
    import subprocess
    import sys
    import time

    from multipoint_emittance.machine import ca_env

    port, repeater = ca_env.free_port(), ca_env.free_port()
    err_path = tmp_path / "ioc.err"
    with err_path.open("w") as err:
        ioc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "multipoint.cli.main",
                "emittance",
                "ioc",
                "--machine",
                "lcls",
                "--port",
                str(port),
                "--repeater-port",
                str(repeater),
                "--backend",
                "analytic",
            ],
            stdout=subprocess.PIPE,
            stderr=err,
            text=True,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )
    try:
        assert ioc.stdout.readline() == f"READY {port}\n"
        deadline = time.monotonic() + 60
        while "note: no CA repeater" not in err_path.read_text():
            assert time.monotonic() < deadline and ioc.poll() is None, err_path.read_text()
            time.sleep(0.1)
        (hint,) = [line for line in err_path.read_text().splitlines() if line.startswith("clients: ")]
        assert hint.endswith(" multipoint run emittance-lcls-machine ...")
        client_env = dict(kv.split("=", 1) for kv in hint.removeprefix("clients: ").split() if "=" in kv)
        assert client_env["EPICS_CA_SERVER_PORT"] == str(port) and client_env["EPICS_CA_ADDR_LIST"] == "127.0.0.1"
        # a fresh client with only those variables (none of this test's CA settings) reads the solenoid
        sol = fast_config("lcls").magnets[0]
        env = {k: v for k, v in os.environ.items() if not k.startswith("EPICS_")} | client_env
        read = subprocess.run(
            [sys.executable, "-c", f"import epics; print(epics.caget({sol.readback_pv!r}, timeout=10))"],
            capture_output=True,
            text=True,
            env=env,
            timeout=120,
        )
        assert float(read.stdout.split()[-1]) == fast_config("lcls").simulation.initial[sol.name], read.stderr
        time.sleep(1.0)  # let more beacons go undelivered
        text = err_path.read_text()
        assert text.count("note: no CA repeater") == 1 and "Traceback" not in text, text
    finally:
        ioc.terminate()
        ioc.wait(timeout=30)
        ioc.stdout.close()
