"""Bad command-line input: a clear error naming the flag, the value and what was expected; nothing runs."""

from __future__ import annotations

import socket

import pytest

from multipoint.cli.main import main


def _fails(capsys, argv, *expected):
    with pytest.raises(SystemExit) as exc:
        rc = main(argv)
        raise SystemExit(rc)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    for text in expected:
        assert text in err, err
    return err


@pytest.mark.parametrize(
    "argv, expected",
    [
        (["run", "toy-parabola", "--measurements", "0"], ["--measurements", "'0'", "expected a positive integer"]),
        (["run", "toy-parabola", "--seed", "one"], ["--seed", "'one'", "expected an integer"]),
        (
            ["run", "toy-parabola", "--rerun", "run.txt"],
            ["--rerun", "'run.txt'", "expected a file name ending in .rrd"],
        ),
        (["run", "toy-parabola", "--rerun-serve", "70000"], ["--rerun-serve", "'70000'", "from 1 to 65535"]),
        (["run", "toy-parabola", "--rerun-serve", "p"], ["--rerun-serve", "'p'", "expected a TCP port"]),
        (
            ["run", "toy-parabola", "--rerun-serve", "9", "--rerun-bind", "localhost:9"],
            ["--rerun-bind", "'localhost:9'", "expected an IP address"],
        ),
        (
            ["run", "toy-parabola", "--rerun-bind", "127.0.0.1"],
            ["--rerun-bind 127.0.0.1", "only used with --rerun-serve"],
        ),
        # every interface: the viewer stream is exposed to every host that can reach this one, so it needs saying so
        (
            ["run", "toy-parabola", "--rerun-serve", "9", "--rerun-bind", "0.0.0.0"],
            ["--rerun-bind 0.0.0.0: not a loopback address", "pass --allow-remote"],
        ),
        (
            ["run", "toy-parabola", "--rerun-serve", "9", "--rerun-bind", "::"],
            ["--rerun-bind ::: not a loopback", "--allow-remote"],
        ),
        (["resume", "/nonexistent/run", "--rerun-serve", "9", "--rerun-bind", "0.0.0.0"], ["--allow-remote"]),
        (
            ["run", "toy-parabola", "--rerun-serve", "9", "--allow-remote"],
            ["--allow-remote: only used with --rerun-bind"],
        ),
        (["run", "no-such-problem"], ["'no-such-problem'", "installed problems: ", "toy-parabola"]),
        (
            ["run", "emittance-lcls-nn-files", "-o", "directory=/nonexistent/nn"],
            ["'emittance-lcls-nn-files'", "'/nonexistent/nn'", "missing", "model_config.yaml"],
        ),
        (["run", "toy-parabola", "--config", "/nonexistent.yaml"], ["--config", "'/nonexistent.yaml'", "no such file"]),
        (["report", "/nonexistent/run"], ["'/nonexistent/run'", "not a run directory", "run.json"]),
        (["resume", "/nonexistent/run"], ["'/nonexistent/run'", "not a run directory"]),
    ],
)
def test_bad_input_is_named(capsys, argv, expected):
    _fails(capsys, argv, *expected)


def test_existing_recording_is_not_overwritten(capsys, tmp_path):
    f = tmp_path / "old.rrd"
    f.write_bytes(b"x")
    _fails(capsys, ["run", "toy-parabola", "--rerun", str(f)], "--rerun", str(f), "the file exists")
    assert f.read_bytes() == b"x"


def test_busy_port_is_refused_before_the_run(capsys, tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        _fails(
            capsys,
            ["run", "toy-parabola", "--rerun-serve", str(port), "--out", str(tmp_path / "r")],
            f"--rerun-serve {port}",
            f"127.0.0.1:{port}",
            "expected a free port",
        )
    assert not (tmp_path / "r").exists()


def test_problems_lists_the_toys(capsys):
    assert main(["problems"]) == 0
    out = capsys.readouterr().out
    assert "toy-parabola" in out and "toy-resonance" in out


def test_addresses_are_written_as_a_client_uses_them():
    from multipoint.views.addresses import client_address, host_port, local_address

    assert host_port("::", 9876) == "[::]:9876" and host_port("0.0.0.0", 9876) == "0.0.0.0:9876"
    assert local_address("::") == "::1" and local_address("0.0.0.0") == "127.0.0.1"
    assert client_address("192.168.3.4") == "192.168.3.4" and client_address("0.0.0.0") != "0.0.0.0"


def test_an_ipv6_viewer_address_is_printed_with_brackets_and_served(capsys, tmp_path):
    try:
        with socket.socket(socket.AF_INET6) as s:
            s.bind(("::1", 0))
            port = s.getsockname()[1]
    except OSError:
        pytest.skip("no IPv6 loopback here")
    code = main(
        [
            "run",
            "toy-parabola",
            "-n",
            "1",
            "--out",
            str(tmp_path / "r"),
            "--rerun-serve",
            str(port),
            "--rerun-bind",
            "::1",
            "--quiet",
        ]
    )
    err = capsys.readouterr().err
    assert code == 3, err  # finished (one measurement gives no estimate: a warning), served on ::1
    assert f"rerun: serving on [::1]:{port}; view it with: rerun rerun+http://[::1]:{port}/proxy" in err
