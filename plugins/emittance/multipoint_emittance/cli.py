"""``multipoint emittance ...``: command-line tools of the emittance plugin.

``multipoint emittance fit SCAN.csv --beamline lcls-ws02 [--plot scan.png]`` fits a measured quad scan and
prints the emittance, Twiss and bmag with errors. The CSV has a header row with the columns ``q_kg,
sigma_x, sigma_y, sigma_x_err, sigma_y_err`` (any order, each once, extra columns ignored); sizes in metres
unless ``--size-unit`` says otherwise. An empty cell or ``nan`` marks a failed measurement. A file that is not
UTF-8 text, a setting outside the beamline's scan-quad range, a size or error <= 0 and a size no beam has
(a wrong unit) are refused with the line and column (exit 2); see :func:`read_scan_csv`.

Other commands register themselves through :data:`COMMAND_HOOKS` (for example the machine's ``ioc`` command,
added from :mod:`multipoint_emittance.machine.ioc_cli`, and ``restore RUN_DIR [--write]``, which puts the
magnets back to a run's recorded starting setpoints, from :mod:`multipoint_emittance.machine.restore`, when
those modules are importable).
"""

from __future__ import annotations

import argparse
import csv
import importlib
import io
import itertools
import sys
from pathlib import Path
from typing import Callable

import numpy as np

from .beamline import BeamlineConfigError, available_beamlines, load_beamline
from .fit import PLANES, EmittanceFit, fit_emittance

COLUMNS = ("q_kg", "sigma_x", "sigma_y", "sigma_x_err", "sigma_y_err")
UNITS = {"m": 1.0, "mm": 1e-3, "um": 1e-6}
PLAUSIBLE_SIZE_M = (1e-7, 1e-2)
"""rms sizes (m) a beam at a wire scanner or screen can have (LCLS and FACET-II injectors: tens of um to a
few mm); a size outside is a wrong ``--size-unit``, and is refused with the unit that would fit."""
_CHUNK_ROWS = 100_000  # rows converted at once by the csv module (bounds the memory of a large file)
_CHUNK_CHARS = 4_000_000  # characters parsed at once by numpy


class ScanFileError(ValueError):
    """A scan CSV is missing, malformed or has bad values; the message names the file, line and column."""


def _decode(path: Path) -> str:
    """The file's text (UTF-8, with or without a byte-order mark); a clear error for anything else."""
    raw = path.read_bytes()
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = raw[: exc.start].count(b"\n") + 1
        raise ScanFileError(
            f"{path}, line {line}: byte 0x{raw[exc.start]:02x} at offset {exc.start} is not UTF-8; "
            "expected a UTF-8 (or ASCII) text CSV: save it as UTF-8"
        ) from None


def _header(path: Path, header: list[str]) -> list[int]:
    """Column indices of :data:`COLUMNS` in ``header``; refuses missing and repeated columns."""
    header = [h.strip() for h in header]
    missing = [c for c in COLUMNS if c not in header]
    if missing:
        raise ScanFileError(f"{path}: header {header}: missing column(s) {missing}; expected {list(COLUMNS)}")
    for c in COLUMNS:
        at = [i + 1 for i, h in enumerate(header) if h == c]
        if len(at) > 1:
            raise ScanFileError(
                f"{path}: header: column {c!r} appears {len(at)} times (columns {at}); expected "
                "each column once (which one holds the data?)"
            )
    return [header.index(c) for c in COLUMNS]


def _floats(cells) -> np.ndarray | None:
    """Cells as floats (empty: NaN) at C speed, or ``None`` if one is not a number."""
    try:
        return np.fromiter(map(float, (c if c.strip() else "nan" for c in cells)), np.float64, len(cells))
    except ValueError:
        return None


def _is_data(row: list[str]) -> bool:
    return bool(row) and not row[0].lstrip().startswith("#")


def _header_row(path: Path, text: str) -> tuple[list[str], int]:
    """The header row (the first that is neither blank nor a comment) and the text offset after its line."""
    offset = 0
    while offset < len(text):  # line by line without copying the text (io.StringIO would hold 4 bytes a character)
        end = text.find("\n", offset)
        end = len(text) if end < 0 else end + 1
        row = next(csv.reader([text[offset:end]]), [])
        offset = end
        if _is_data(row):
            return row, offset
    raise ScanFileError(f"{path}: empty file; expected a header row with columns {', '.join(COLUMNS)}")


def _parse_fast(text: str, offset: int, n_fields: int, idx: list[int]) -> np.ndarray | None:
    """The columns ``idx`` of the data rows ``(rows, len(idx))`` after ``text[offset]`` by numpy's C parser, in
    chunks of about :data:`_CHUNK_CHARS` characters, or ``None`` where the csv module must decide (quotes,
    blank or malformed cells, a field count off, a '#' inside a row, ...)."""
    if text.find('"', offset) >= 0:
        return None
    parts, start = [], offset
    while start < len(text):
        end = text.find("\n", start + _CHUNK_CHARS)
        end = len(text) if end < 0 else end + 1
        part = _parse_fast_chunk(text[start:end], n_fields, idx)
        if part is None:
            return None
        parts.append(part)
        start = end
    return np.concatenate(parts) if parts else np.zeros((0, len(idx)))


def _parse_fast_chunk(body: str, n_fields: int, idx: list[int]) -> np.ndarray | None:
    body = body.replace("\r\n", "\n")
    while ",," in body:  # an empty cell is a failed measurement
        body = body.replace(",,", ",nan,")
    body = body.replace(",\n", ",nan\n").replace("\n,", "\nnan,")
    body = ("nan" if body.startswith(",") else "") + body + ("nan" if body.endswith(",") else "")
    try:
        b = np.frombuffer(body.encode("ascii"), np.uint8)
    except UnicodeEncodeError:
        return None
    ends = np.append(np.flatnonzero(b == ord("\n")), b.size)
    starts = np.concatenate([[0], ends[:-1] + 1])
    filled = ends > starts
    first = b[np.minimum(starts, b.size - 1)] if b.size else np.zeros(starts.size, np.uint8)
    comment = filled & (first == ord("#"))
    if (b == ord("#")).sum() != comment.sum():
        return None
    data = filled & ~comment
    if not data.any():
        return np.zeros((0, len(idx)))
    commas = np.flatnonzero(b == ord(","))
    counts = np.searchsorted(commas, ends) - np.searchsorted(commas, starts)
    if (counts[data] != n_fields - 1).any():
        return None
    try:
        return np.loadtxt(io.StringIO(body), delimiter=",", comments="#", usecols=idx, ndmin=2, dtype=np.float64)
    except ValueError:
        return None


def _parse_csv(path: Path, text: str, offset: int, n_fields: int, idx: list[int]) -> np.ndarray:
    """The columns ``idx`` of the data rows by the csv module, in chunks; refuses a bad row or cell by line."""
    reader = csv.reader(io.StringIO(text[offset:], newline=""))
    parts, first = [], 0
    while chunk := list(itertools.islice(reader, _CHUNK_ROWS)):
        rows = [r for r in chunk if _is_data(r)]
        bad = [k for k, r in enumerate(rows) if len(r) != n_fields]
        if bad:
            raise ScanFileError(
                f"{path}, line {_line_of(text, first + bad[0])}: {len(rows[bad[0]])} fields, expected "
                f"{n_fields} as in the header"
            )
        columns = list(zip(*rows)) or [()] * n_fields
        v = []
        for c, i in zip(COLUMNS, idx):
            x = _floats(columns[i])
            if x is None:
                k = next(k for k, cell in enumerate(columns[i]) if _floats((cell,)) is None)
                raise ScanFileError(
                    f"{path}, line {_line_of(text, first + k)}, column {c}: {columns[i][k]!r} is not a number"
                )
            v.append(x)
        parts.append(np.stack(v, -1))
        first += len(rows)
    return np.concatenate(parts) if parts else np.zeros((0, len(idx)))


def _line_of(text: str, k: int) -> int:
    """The file line of data row ``k`` (0-based, after the header), for an error message only."""
    reader = csv.reader(io.StringIO(text, newline=""))
    seen = -1  # the header is row -1
    for row in reader:
        if _is_data(row):
            if seen == k:
                return reader.line_num
            seen += 1
    return reader.line_num


def read_scan_csv(
    path: str | Path, size_unit: str = "m", bounds_kg: tuple[float, float] | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Read a quad scan: settings ``(n,)`` kG, sizes ``(n, 2)`` and errors ``(n, 2)`` in metres.

    Refused, naming the file, line and column: a file that is not UTF-8 text, a missing or repeated column,
    a row with the wrong number of fields, a cell that is not a number, a setting that is not finite or lies
    outside ``bounds_kg`` (the beamline's scan-quad range), a size or error <= 0, and sizes outside
    :data:`PLAUSIBLE_SIZE_M` once converted from ``size_unit`` (with the unit that fits). An empty cell or
    ``nan`` is a failed measurement. Plain files are parsed by numpy's C reader; anything it cannot decide
    (quotes, blank cells, a bad row) by the csv module, which names the line.
    """
    path = Path(path)
    if not path.is_file():
        raise ScanFileError(f"{path}: no such file")
    if size_unit not in UNITS:
        raise ScanFileError(f"size_unit={size_unit!r}: expected one of {sorted(UNITS)}")
    text = _decode(path)
    header, offset = _header_row(path, text)
    idx = _header(path, header)
    a = _parse_fast(text, offset, len(header), idx)
    if a is None:
        a = _parse_csv(path, text, offset, len(header), idx)
    if a.shape[0] == 0:
        raise ScanFileError(f"{path}: header only, no measurements")
    q = a[:, 0]
    checks = [(0, ~np.isfinite(q), "a finite setting in kG")]
    if bounds_kg is not None:
        lo, hi = bounds_kg
        checks.append(
            (0, (q < lo) | (q > hi), f"a setting inside the scan quad's range [{lo:g}, {hi:g}] kG of the beamline")
        )
    # NaN compares False: a failed measurement passes
    checks += [(j, a[:, j] <= 0, "a positive value (or empty for a failed measurement)") for j in range(1, 5)]
    scale = UNITS[size_unit]
    lo, hi = PLAUSIBLE_SIZE_M
    fits = [u for u, f in UNITS.items() if lo <= float(np.nanmedian(a[:, 1:3])) * f <= hi]
    hint = f"; the sizes fit --size-unit {fits[0]}" if fits and fits[0] != size_unit else ""
    for j in (1, 2):
        checks.append(
            (
                j,
                (a[:, j] * scale < lo) | (a[:, j] * scale > hi),
                f"a beam size between {lo:g} and {hi:g} m (read in {size_unit}{hint})",
            )
        )
    for j, bad, expected in checks:
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            raise ScanFileError(
                f"{path}, line {_line_of(text, k)}, column {COLUMNS[j]}: {float(a[k, j])!r}, expected {expected}"
            )
    return q, a[:, 1:3] * scale, a[:, 3:5] * scale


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
            f"bmag = {f.bmag:.4f} (68% interval {f.bmag_lo:.4f} to {f.bmag_hi:.4f}, at {f.bmag_quad_kg:.3g} kG)   "
            f"[{f.n_points} points]"
        )
    if fit.ok:
        lines.append(
            f"geometric mean eps_n = {fit.geometric_mean * 1e6:.4f} +- {fit.geometric_mean_err * 1e6:.4f} mm mrad"
        )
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
            ax.plot(
                grid, fitted_sizes(f, grid, optics) * 1e6, label=f"fit: eps_n = {f.norm_emittance * 1e6:.3f} mm mrad"
            )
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
        q, sigma, err = read_scan_csv(args.scan, args.size_unit, tuple(beamline.scan_quad.bounds_kg))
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
    p.add_argument(
        "--beamline", required=True, help=f"configuration name ({', '.join(available_beamlines())}) or a YAML file"
    )
    p.add_argument("--plot", help="write a PNG of the data, fits and fine-scan windows here")
    p.add_argument("--size-unit", choices=sorted(UNITS), default="m", help="unit of sizes and errors in the CSV")
    p.add_argument("--thin", action="store_true", help="thin-lens scan quad")
    p.set_defaults(func=_run_fit)


def _machine_command(module: str, adder: str) -> Callable[[argparse._SubParsersAction], None]:
    """A hook adding a machine command (``adder`` of ``multipoint_emittance.machine.<module>``), if installed."""

    def add_command(sub: argparse._SubParsersAction) -> None:
        try:
            mod = importlib.import_module(f"multipoint_emittance.machine.{module}")
        except ImportError:
            return
        add = getattr(mod, adder, None)
        if add is not None:
            add(sub)

    return add_command


COMMAND_HOOKS: list[Callable[[argparse._SubParsersAction], None]] = [
    add_fit_command,
    _machine_command("ioc_cli", "add_ioc_command"),
    _machine_command("restore", "add_restore_command"),
]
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
