"""The `emittance fit` command: registration, output against the library fit, malformed files."""

import argparse
import subprocess
import sys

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
    r = subprocess.run([sys.executable, "-m", "multipoint_emittance.cli", "fit", str(path), "--beamline", "lcls-ws02",
                        "--size-unit", "um"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "geometric mean eps_n" in r.stdout
