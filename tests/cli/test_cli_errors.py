"""Bad command-line input: a clear error naming the flag, the value and what was expected; nothing runs."""

from __future__ import annotations

import socket

import pytest

from multipoint.cli import main


def _fails(capsys, argv, *expected):
    with pytest.raises(SystemExit) as exc:
        rc = main(argv)
        raise SystemExit(rc)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    for text in expected:
        assert text in err, err
    return err


@pytest.mark.parametrize("argv, expected", [
    (["run", "toy-parabola", "--measurements", "0"], ["--measurements", "'0'", "expected a positive integer"]),
    (["run", "toy-parabola", "--seed", "one"], ["--seed", "'one'", "expected an integer"]),
    (["run", "toy-parabola", "--rerun", "run.txt"], ["--rerun", "'run.txt'", "expected a file name ending in .rrd"]),
    (["run", "toy-parabola", "--rerun-serve", "70000"], ["--rerun-serve", "'70000'", "from 1 to 65535"]),
    (["run", "toy-parabola", "--rerun-serve", "p"], ["--rerun-serve", "'p'", "expected a TCP port"]),
    (["run", "toy-parabola", "--rerun-serve", "9", "--rerun-bind", "localhost:9"],
     ["--rerun-bind", "'localhost:9'", "expected an IP address"]),
    (["run", "toy-parabola", "--rerun-bind", "127.0.0.1"], ["--rerun-bind 127.0.0.1", "only used with --rerun-serve"]),
    (["run", "no-such-problem"], ["'no-such-problem'", "installed problems: ", "toy-parabola"]),
    (["run", "emittance-lcls-nn-files", "-o", "directory=/nonexistent/nn"],
     ["'emittance-lcls-nn-files'", "'/nonexistent/nn'", "missing", "model.pt"]),
    (["run", "toy-parabola", "--config", "/nonexistent.yaml"], ["--config", "'/nonexistent.yaml'", "no such file"]),
    (["report", "/nonexistent/run"], ["'/nonexistent/run'", "not a run directory", "run.json"]),
    (["resume", "/nonexistent/run"], ["'/nonexistent/run'", "not a run directory"]),
])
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
        _fails(capsys, ["run", "toy-parabola", "--rerun-serve", str(port), "--out", str(tmp_path / "r")],
               f"--rerun-serve {port}", f"127.0.0.1:{port}", "expected a free port")
    assert not (tmp_path / "r").exists()


def test_problems_lists_the_toys(capsys):
    assert main(["problems"]) == 0
    out = capsys.readouterr().out
    assert "toy-parabola" in out and "toy-resonance" in out
