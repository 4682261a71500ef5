"""``multipoint emittance ...``: command-line tools of the emittance plugin.

``multipoint emittance fit SCAN.csv --beamline lcls-ws02 [--plot scan.png]`` fits a measured quad scan and
prints the emittance, Twiss and bmag with errors. The CSV has a header row with the columns ``q_kg,
sigma_x, sigma_y, sigma_x_err, sigma_y_err`` (any order, extra columns ignored); sizes in metres unless
``--size-unit`` says otherwise. An empty cell or ``nan`` marks a failed measurement.

Other commands register themselves through :data:`COMMAND_HOOKS` (for example the machine's ``ioc`` command,
added from :mod:`multipoint_emittance.machine.ioc_cli` when that module is importable).
"""

from __future__ import annotations

import argparse
import csv
import importlib
import math
import sys
from pathlib import Path
from typing import Callable

import numpy as np

from .beamline import BeamlineConfigError, available_beamlines, load_beamline
from .fit import PLANES, EmittanceFit, fit_emittance

COLUMNS = ("q_kg", "sigma_x", "sigma_y", "sigma_x_err", "sigma_y_err")
UNITS = {"m": 1.0, "mm": 1e-3, "um": 1e-6}


class ScanFileError(ValueError):
    """A scan CSV is missing, malformed or has bad values; the message names the file, line and column."""


def read_scan_csv(path: str | Path, size_unit: str = "m") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Read a quad scan: settings ``(n,)`` kG, sizes ``(n, 2)`` and errors ``(n, 2)`` in metres."""
    path = Path(path)
    if not path.is_file():
        raise ScanFileError(f"{path}: no such file")
    with path.open(newline="") as fh:
        rows = [r for r in csv.reader(fh) if r and not r[0].lstrip().startswith("#")]
    if not rows:
        raise ScanFileError(f"{path}: empty file; expected a header row with columns {', '.join(COLUMNS)}")
    header = [h.strip() for h in rows[0]]
    missing = [c for c in COLUMNS if c not in header]
    if missing:
        raise ScanFileError(f"{path}: header {header}: missing column(s) {missing}; expected {list(COLUMNS)}")
    idx = [header.index(c) for c in COLUMNS]
    data = []
    for lineno, row in enumerate(rows[1:], start=2):
        if len(row) != len(header):
            raise ScanFileError(f"{path}, line {lineno}: {len(row)} fields, expected {len(header)} as in the header")
        vals = []
        for c, i in zip(COLUMNS, idx):
            cell = row[i].strip()
            try:
                vals.append(float(cell) if cell else math.nan)
            except ValueError:
                raise ScanFileError(f"{path}, line {lineno}, column {c}: {cell!r} is not a number") from None
        if not math.isfinite(vals[0]):
            raise ScanFileError(f"{path}, line {lineno}, column q_kg: {row[idx[0]]!r}, expected a finite setting")
        for c, v in zip(COLUMNS[1:], vals[1:]):
            if v < 0 or (c.endswith("_err") and v == 0):
                raise ScanFileError(f"{path}, line {lineno}, column {c}: {v!r}, expected a positive value (or empty)")
        data.append(vals)
    if not data:
        raise ScanFileError(f"{path}: header only, no measurements")
    a = np.array(data)
    scale = UNITS[size_unit]
    return a[:, 0], a[:, 1:3] * scale, a[:, 3:5] * scale


def format_fit(fit: EmittanceFit) -> str:
    """A human-readable report (emittances in mm mrad = um)."""
    lines = []
    for p in PLANES:
        f = fit.plane(p)
        if not f.ok:
            lines.append(f"{p}: fit failed: {f.reason} ({f.n_points} points)")
            continue
        lines.append(
            f"{p}: eps_n = {f.norm_emittance * 1e6:.4f} +- {f.norm_emittance_err * 1e6:.4f} mm mrad   "
            f"beta = {f.beta:.4g} +- {f.beta_err:.2g} m   alpha = {f.alpha:.4g} +- {f.alpha_err:.2g}   "
            f"bmag = {f.bmag:.4f} +- {f.bmag_err:.4f} (at {f.bmag_quad_kg:.3g} kG)   [{f.n_points} points]"
        )
    if fit.ok:
        lines.append(f"geometric mean eps_n = {fit.geometric_mean * 1e6:.4f} +- {fit.geometric_mean_err * 1e6:.4f} mm mrad")
    else:
        lines.append(f"geometric mean: not available ({fit.reason})")
    lines += [f"note: {n}" for n in fit.notes]
    return "\n".join(lines)


def plot_scan(path: str | Path, q, sigma, sigma_err, fit: EmittanceFit, optics) -> None:
    """Save a plot of the data, the fitted curves and each plane's fine-scan window."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .adaptive_scan import fine_window
    from .fit import fitted_sizes

    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharex=True)
    grid = np.linspace(min(q.min(), optics.quad_bounds_kg[0]), max(q.max(), optics.quad_bounds_kg[1]), 300)
    for j, (p, ax) in enumerate(zip(PLANES, axes)):
        lo, hi = fine_window(q, sigma[:, j] ** 2, optics.quad_bounds_kg)
        ax.axvspan(lo, hi, color="0.9", label="fine-scan window")
        ax.errorbar(q, sigma[:, j] * 1e6, yerr=sigma_err[:, j] * 1e6, fmt="o", label="measured")
        f = fit.plane(p)
        if f.ok:
            ax.plot(grid, fitted_sizes(f, grid, optics) * 1e6,
                    label=f"fit: eps_n = {f.norm_emittance * 1e6:.3f} mm mrad")
        else:
            ax.set_title(f"{p}: fit failed: {f.reason}", fontsize=8)
        ax.set_xlabel("scan quad (kG)")
        ax.set_ylabel(f"sigma_{p} (um)")
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _run_fit(args: argparse.Namespace) -> int:
    try:
        beamline = load_beamline(args.beamline)
        q, sigma, err = read_scan_csv(args.scan, args.size_unit)
    except (BeamlineConfigError, ScanFileError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    optics = beamline.optics(thin=args.thin)
    fit = fit_emittance(q, sigma, err, optics)
    print(f"beamline {beamline.name}: {len(q)} settings from {args.scan}")
    print(format_fit(fit))
    if args.plot:
        plot_scan(args.plot, q, sigma, err, fit, optics)
        print(f"plot written to {args.plot}")
    return 0 if fit.ok else 1


def add_fit_command(sub: argparse._SubParsersAction) -> None:
    """``emittance fit``."""
    p = sub.add_parser("fit", help="fit a measured quad scan (CSV) and print emittance, Twiss, bmag")
    p.add_argument("scan", help=f"CSV with columns {', '.join(COLUMNS)}")
    p.add_argument("--beamline", required=True,
                   help=f"configuration name ({', '.join(available_beamlines())}) or a YAML file")
    p.add_argument("--plot", help="write a PNG of the data, fits and fine-scan windows here")
    p.add_argument("--size-unit", choices=sorted(UNITS), default="m", help="unit of sizes and errors in the CSV")
    p.add_argument("--thin", action="store_true", help="thin-lens scan quad")
    p.set_defaults(func=_run_fit)


def _add_ioc_command(sub: argparse._SubParsersAction) -> None:
    """The machine's ``ioc`` command, if that module is installed."""
    try:
        mod = importlib.import_module("multipoint_emittance.machine.ioc_cli")
    except ImportError:
        return
    add = getattr(mod, "add_ioc_command", None)
    if add is not None:
        add(sub)


COMMAND_HOOKS: list[Callable[[argparse._SubParsersAction], None]] = [add_fit_command, _add_ioc_command]
"""Functions that add a subcommand to ``multipoint emittance``; append to add more."""


def register(subparsers: argparse._SubParsersAction) -> None:
    """Entry point (group ``multipoint.commands``): add the ``emittance`` command and its subcommands."""
    parser = subparsers.add_parser("emittance", help="quad-scan emittance tools")
    sub = parser.add_subparsers(dest="emittance_command", required=True)
    for hook in COMMAND_HOOKS:
        hook(sub)


def main(argv: list[str] | None = None) -> int:
    """Run ``emittance ...`` without the core's command (``python -m multipoint_emittance.cli fit ...``)."""
    parser = argparse.ArgumentParser(prog="multipoint")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["emittance", *(sys.argv[1:] if argv is None else argv)])
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
