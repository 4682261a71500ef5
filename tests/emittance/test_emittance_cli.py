"""The `emittance fit` command: registration, output against the library fit, malformed and implausible files."""

import argparse
import subprocess
import sys
import warnings

import numpy as np
import pytest
import torch
from multipoint_emittance import cli
from multipoint_emittance.analytic import AnalyticBeam
from multipoint_emittance.fit import fit_emittance


def _scan_csv(tmp_path, optics, rows=None):
    src = AnalyticBeam(optics, noise=0.03, seed=3)
    q = np.linspace(-6, 1, 12)
    r = src.beam_sizes(torch.zeros(12, 2), torch.tensor(q))
    sig, err = r.sigma.numpy() * 1e6, r.sigma_err.numpy() * 1e6
    lines = ["q_kg,sigma_x,sigma_y,sigma_x_err,sigma_y_err"]
    lines += [f"{q[i]},{sig[i, 0]},{sig[i, 1]},{err[i, 0]},{err[i, 1]}" for i in range(12)]
    p = tmp_path / "scan.csv"
    p.write_text("\n".join(rows if rows is not None else lines) + "\n")
    return p, q, sig * 1e-6, err * 1e-6


def _parse(argv):
    parser = argparse.ArgumentParser()
    cli.register(parser.add_subparsers(dest="command"))
    return parser.parse_args(argv)


def test_fit_prints_library_result_and_plots(tmp_path, optics, capsys):
    path, q, sig, err = _scan_csv(tmp_path, optics)
    png = tmp_path / "scan.png"
    args = _parse(["emittance", "fit", str(path), "--beamline", "lcls-ws02", "--size-unit", "um", "--plot", str(png)])
    assert args.func(args) == 0
    out = capsys.readouterr().out
    ref = fit_emittance(q, sig, err, optics)
    assert f"{ref.geometric_mean * 1e6:.4f} +- {ref.geometric_mean_err * 1e6:.4f}" in out
    assert f"bmag = {ref.x.bmag:.4f}" in out and "alpha" in out and "beta" in out
    assert png.stat().st_size > 10_000 and png.read_bytes()[:4] == b"\x89PNG"


@pytest.mark.parametrize(
    "rows, message",
    [
        ([], "empty file"),
        (["q_kg,sigma_x,sigma_y"], "missing column(s) ['sigma_x_err', 'sigma_y_err']"),
        (["q_kg,sigma_x,sigma_y,sigma_x_err,sigma_y_err", "-1,1e-4,x,1e-6,1e-6"], "line 2, column sigma_y: 'x'"),
        (["q_kg,sigma_x,sigma_y,sigma_x_err,sigma_y_err", "-1,1e-4,1e-4"], "line 2: 3 fields, expected 5"),
        (["q_kg,sigma_x,sigma_y,sigma_x_err,sigma_y_err", "-1,-1e-4,1e-4,1e-6,1e-6"], "column sigma_x: -0.0001"),
    ],
)
def test_malformed_files(tmp_path, optics, capsys, rows, message):
    path, *_ = _scan_csv(tmp_path, optics, rows)
    args = _parse(["emittance", "fit", str(path), "--beamline", "lcls-ws02"])
    assert args.func(args) == 2
    assert message in capsys.readouterr().err


def test_module_entry_point(tmp_path, optics):
    path, *_ = _scan_csv(tmp_path, optics)
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "multipoint_emittance.cli",
            "fit",
            str(path),
            "--beamline",
            "lcls-ws02",
            "--size-unit",
            "um",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    assert "geometric mean eps_n" in r.stdout


HEADER = "q_kg,sigma_x,sigma_y,sigma_x_err,sigma_y_err"


def _run_fit(tmp_path, content: bytes | str, *extra):
    path = tmp_path / "scan.csv"
    path.write_bytes(content if isinstance(content, bytes) else content.encode())
    args = _parse(["emittance", "fit", str(path), "--beamline", "lcls-ws02", *extra])
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a bad file is refused, not fitted with RuntimeWarnings
        return args.func(args)


def _lines(tmp_path, optics, scale=1.0):
    _, q, sig, err = _scan_csv(tmp_path, optics)
    return [HEADER] + [
        f"{q[i]},{sig[i, 0] * scale},{sig[i, 1] * scale},{err[i, 0] * scale},{err[i, 1] * scale}" for i in range(len(q))
    ]


def test_sizes_in_um_without_the_unit_are_refused_with_the_hint(tmp_path, optics, capsys):
    # before: eps_n = 4.3e11 mm mrad, exit 0
    assert _run_fit(tmp_path, "\n".join(_lines(tmp_path, optics, 1e6)) + "\n") == 2
    err = capsys.readouterr().err
    assert "line 2, column sigma_x: " in err
    assert "expected a beam size between 1e-07 and 0.01 m (read in m; the sizes fit --size-unit um)" in err
    assert _run_fit(tmp_path, "\n".join(_lines(tmp_path, optics, 1e6)) + "\n", "--size-unit", "um") == 0


def test_a_file_that_is_not_utf8_is_refused(tmp_path, optics, capsys):
    lines = _lines(tmp_path, optics)
    content = (
        ("\n".join(lines[:1]) + "\n").encode()
        + b"# sizes measured on WS02, \xb5m\n"
        + ("\n".join(lines[1:]) + "\n").encode()
    )
    assert _run_fit(tmp_path, content) == 2  # before: a UnicodeDecodeError traceback
    assert "line 2: byte 0xb5 at offset" in capsys.readouterr().err


def test_a_zero_size_is_refused_by_line_and_column(tmp_path, optics, capsys):
    lines = _lines(tmp_path, optics)
    cells = lines[4].split(",")
    lines[4] = ",".join([cells[0], "0", *cells[2:]])
    assert _run_fit(tmp_path, "\n".join(lines) + "\n") == 2  # before: three RuntimeWarnings, "degenerate scan"
    assert "line 5, column sigma_x: 0.0, expected a positive value" in capsys.readouterr().err


def test_a_setting_outside_the_beamlines_range_is_refused(tmp_path, optics, capsys):
    lines = _lines(tmp_path, optics)
    lines[3] = "-9.5," + lines[3].split(",", 1)[1]
    assert _run_fit(tmp_path, "\n".join(lines) + "\n") == 2  # before: fitted silently
    assert (
        "line 4, column q_kg: -9.5, expected a setting inside the scan quad's range [-8, 2] kG"
        in capsys.readouterr().err
    )


def test_a_repeated_column_is_refused(tmp_path, optics, capsys):
    lines = _lines(tmp_path, optics)
    lines = [lines[0] + ",sigma_x"] + [r + ",1e-3" for r in lines[1:]]
    assert _run_fit(tmp_path, "\n".join(lines) + "\n") == 2  # before: the first one used silently
    assert "column 'sigma_x' appears 2 times (columns [2, 6])" in capsys.readouterr().err


def test_fast_reader_agrees_with_the_csv_module(tmp_path):
    # numpy's C parser reads plain files; the csv module (the reference) everything else
    rows = [
        "# a scan",
        "sigma_y_err,q_kg,note,sigma_x,sigma_y,sigma_x_err",
        "",
        "# comment",
        "2e-6,-6,a,1e-4,2e-4,1e-6",
        "2e-6,-5,,1.1e-4,,1e-6",
        "2e-6,-4,b,,1.9e-4,",
        "3e-6,-3,c,1.2e-4,2.1e-4,2e-6",
    ]
    text = "\r\n".join(rows) + "\r\n"
    header, offset = cli._header_row(tmp_path, text)
    idx = cli._header(tmp_path, header)
    fast = cli._parse_fast(text, offset, len(header), idx)
    slow = cli._parse_csv(tmp_path, text, offset, len(header), idx)
    assert fast is not None and fast.shape == (4, 5)
    np.testing.assert_array_equal(fast, slow)
    np.testing.assert_array_equal(fast[:, 0], [-6, -5, -4, -3])
    assert np.isnan(fast[1, 2]) and np.isnan(fast[2, 1]) and np.isnan(fast[2, 3])
    # cases the fast path leaves to the csv module
    for body in ['1,"2",3\n', "1,2\n", "1,2,3,4\n", "1, ,3\n", "1,2,3 # note\n"]:
        assert cli._parse_fast(body, 0, 3, [0, 1, 2]) is None, body
