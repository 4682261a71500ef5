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


def test_start_up_faults_a_pv_never_served_stops_the_adapter_before_any_write(tmp_path):
    from multipoint_emittance.machine.adapter import MachineAdapter
    from multipoint_emittance.machine.errors import MachineUnsafe

    ioc = start_ioc("lcls", tmp_path, "--fault-disconnect", "QUAD:IN20:525:BACT", "--fault-no-beam")
    try:
        assert caget("IOC:BSY0:MP01:PC_RATE") == 0.0 and caget("SIM:LCLS:FAULT:NO_BEAM") == 1
        with pytest.raises(MachineUnsafe, match=r"magnet PVs did not connect: \['QUAD:IN20:525:BACT'\]; nothing written"):
            with MachineAdapter(fast_config("lcls")):
                pass
        assert ioc.puts() == []
    finally:
        stop_ioc(ioc)
