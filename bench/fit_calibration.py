"""Monte Carlo calibration of the quad-scan emittance fit: bias and one-sigma coverage of every reported figure.

For each beam, noise level, number of scan points and error convention, ``--scans`` scans are simulated on
the LCLS WS02 line (Q525, 135 MeV, drift 2.11 m; settings evenly from -7 to 1.5 kG), with sizes
sigma_i = mu_i (1 + r z_i) around the exact thick-quad sizes mu_i of a known beam (M Sigma0 M^T multiplied
out with explicit 2x2 matrices), and fitted by each method:

- ``measured-linear``: weights 1/(2 sigma_i e_i) from the measured sizes, first-order errors (the fit before
  2026-12-18);
- ``fitted-linear``: weights from the fitted sizes, iterated; first-order errors;
- ``fitted-bootstrap``: the same fit with the parametric bootstrap's bias correction and 68.3% half-widths
  (the default of :func:`multipoint_emittance.fit.fit_emittance`).

Beams (Twiss at the quad entrance; eps_n in um): A (x 0.54, 12 m, 6; y 0.40, 9 m, -3) and B (x 1.0, 5 m, 2;
y 0.7, 20 m, -6) have their waists inside the scan (A x at -0.2, A y at -3.6, B x at +0.25, B y at -3.45 kG);
C (x 0.6, 8 m, 2; y 0.5, 5 m, -5) has them near its ends (+0.95 and -6.5 kG; one or two settings beyond).
Error conventions: ``measured`` (the error handed to the fit is r x the measured size, as a diagnostic
quotes it) and ``true`` (r x the true size, as the analytic test beam quotes it).

Per cell: ``failed`` (fraction of fits that returned NaN with a reason), and for eps_n, beta, alpha, bmag and
the geometric mean sqrt(eps_nx eps_ny) over the successful fits: ``bias`` (mean / truth - 1), ``bias_se`` (its
Monte Carlo standard error), ``median_bias``, ``coverage`` (fraction with |estimate - truth| < reported error;
0.683 is calibrated) and ``spread`` (std of the estimates / median reported error). bmag's truth is the best match over
the quad range, computed from the
true beam on a 2001-point grid through explicit 2x2 transport.
``bmag_interval``: the same for bmag's 68.3% interval ``[bmag_lo, bmag_hi]`` (coverage = fraction with
bmag_lo <= truth <= bmag_hi; ``above`` / ``below``: the interval lies above / below the truth). bmag >= 1 is
one-sided: an interval that always included 1 would cover a matched beam every time, so coverage there means
what it means elsewhere, P(truth in interval) = 0.683, which the unified interval keeps by sometimes lying above
1 (the summary's "cov bmag" column is the symmetric bmag +- bmag_err, kept for comparison).

    python bench/fit_calibration.py                  # all cells, 2000 scans each (about 40 min on one core)
    python bench/fit_calibration.py --scans 500 --points 15 --noise 0.1
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
from multipoint_emittance.beamline import load_beamline
from multipoint_emittance.fit import combine_arrays, fit_plane_arrays
from multipoint_emittance.optics import ScanOptics

BEAMS = {
    "A": {"x": (0.54e-6, 12.0, 6.0), "y": (0.40e-6, 9.0, -3.0)},
    "B": {"x": (1.0e-6, 5.0, 2.0), "y": (0.7e-6, 20.0, -6.0)},
    "C": {"x": (0.6e-6, 8.0, 2.0), "y": (0.5e-6, 5.0, -5.0)},
}
"""Per beam and plane: (eps_n (m rad), beta (m), alpha) at the scan-quad entrance."""
METHODS = {
    "measured-linear": dict(weights="measured", errors="linear"),
    "fitted-linear": dict(weights="fitted", errors="linear"),
    "fitted-bootstrap": dict(weights="fitted", errors="bootstrap"),
}
QUANTITIES = ("norm_emittance", "beta", "alpha", "bmag")
SCAN_KG = (-7.0, 1.5)


def beam_matrix(optics: ScanOptics, eps_n: float, beta: float, alpha: float) -> np.ndarray:
    """(s11, s12, s22) of a beam of normalised emittance eps_n (m rad) and Twiss beta (m), alpha."""
    eps = eps_n / optics.beta_gamma
    return np.array([beta * eps, -alpha * eps, (1 + alpha**2) / beta * eps])


def _transport(optics: ScanOptics, s: np.ndarray, q: np.ndarray, plane: str) -> np.ndarray:
    """M Sigma0 M^T ``(..., 2, 2)`` at the screen for settings ``q``, multiplied out explicitly."""
    M = optics.matrices(torch.as_tensor(q, dtype=torch.float64), plane).numpy()
    S = np.array([[s[0], s[1]], [s[1], s[2]]])
    return M @ S @ np.swapaxes(M, -1, -2)


def exact_sizes(optics: ScanOptics, s: np.ndarray, q: np.ndarray, plane: str) -> np.ndarray:
    """The true rms sizes (m) of beam matrix ``s`` at settings ``q (N,)``."""
    return np.sqrt(_transport(optics, s, q, plane)[..., 0, 0])


def true_bmag(optics: ScanOptics, s: np.ndarray, plane: str) -> float:
    """The best bmag over the quad range: Twiss at the screen from the transported matrix, 2001 settings."""
    grid = np.linspace(*optics.quad_bounds_kg, 2001)
    S = _transport(optics, s, grid, plane)
    eps = np.sqrt(np.linalg.det(S))
    beta, alpha, gamma = S[:, 0, 0] / eps, -S[:, 0, 1] / eps, S[:, 1, 1] / eps
    b0, a0 = optics.design_twiss[plane]
    return float((0.5 * (beta * (1 + a0**2) / b0 - 2 * alpha * a0 + gamma * b0)).min())


def _summary(est: np.ndarray, err: np.ndarray, truth: float) -> dict:
    ok = np.isfinite(est) & np.isfinite(err)
    e, s = est[ok], err[ok]
    return dict(
        bias=round(float(e.mean() / truth - 1), 5),
        bias_se=round(float(e.std() / np.sqrt(e.size) / truth), 5),
        median_bias=round(float(np.median(e) / truth - 1), 5),
        coverage=round(float((np.abs(e - truth) < s).mean()), 4),
        spread=round(float(e.std() / np.median(s)), 3),
    )


def _interval_summary(lo: np.ndarray, hi: np.ndarray, truth: float) -> dict:
    """Coverage of an interval ``[lo, hi]`` over the successful fits, and how often it lies above / below the truth."""
    ok = np.isfinite(lo) & np.isfinite(hi)
    lo, hi = lo[ok], hi[ok]
    return dict(
        coverage=round(float(((lo <= truth) & (truth <= hi)).mean()), 4),
        above=round(float((lo > truth).mean()), 4),
        below=round(float((hi < truth).mean()), 4),
    )


def run_cell(
    optics: ScanOptics,
    beam: str,
    noise: float,
    n_points: int,
    errors_from: str,
    n_scans: int,
    seed: int,
    n_bootstrap: int,
    methods=tuple(METHODS),
) -> list[dict]:
    """Every method on the same simulated scans of one beam; one row per method and plane (and 'gm')."""
    q = np.linspace(*SCAN_KG, n_points)
    rng = np.random.default_rng(seed)
    data = {}
    for p in ("x", "y"):
        s = beam_matrix(optics, *BEAMS[beam][p])
        mu = exact_sizes(optics, s, q, p)
        sig = mu * (1 + noise * rng.standard_normal((n_scans, n_points)))
        err = noise * (sig if errors_from == "measured" else mu * np.ones_like(sig))
        truth = dict(
            norm_emittance=BEAMS[beam][p][0],
            beta=BEAMS[beam][p][1],
            alpha=BEAMS[beam][p][2],
            bmag=true_bmag(optics, s, p),
        )
        data[p] = (np.where(sig > 0, sig, np.nan), err, truth)
    rows = []
    for m in methods:
        t0 = time.perf_counter()
        out = {
            p: fit_plane_arrays(
                q, data[p][0], data[p][1], optics, p, n_bootstrap=n_bootstrap, seed=seed + j, **METHODS[m]
            )
            for j, p in enumerate(("x", "y"))
        }
        seconds = time.perf_counter() - t0
        base = dict(beam=beam, noise=noise, n_points=n_points, errors_from=errors_from, method=m, n_scans=n_scans)
        for p in ("x", "y"):
            o, truth = out[p], data[p][2]
            failed = np.array([r is not None for r in o["reason"]])
            row = base | dict(plane=p, failed=round(float(failed.mean()), 4), seconds=round(seconds, 1))
            row |= {k: _summary(o[k], o[k + "_err"], truth[k]) for k in QUANTITIES}
            row["bmag_interval"] = _interval_summary(o["bmag_lo"], o["bmag_hi"], truth["bmag"])
            row["truth"] = truth
            rows.append(row)
        g, g_err = combine_arrays(out["x"], out["y"])
        gm_true = float(np.sqrt(data["x"][2]["norm_emittance"] * data["y"][2]["norm_emittance"]))
        rows.append(
            base
            | dict(
                plane="gm", failed=round(float((~np.isfinite(g)).mean()), 4), geometric_mean=_summary(g, g_err, gm_true)
            )
        )
    return rows


def table(rows: list[dict]) -> str:
    """A markdown table: per cell and method, eps_n bias and the coverage of each figure."""
    lines = [
        "| method | noise | points | errors | beam-plane | failed | eps_n bias | cov eps_n | cov beta | "
        "cov alpha | cov bmag | cov bmag interval | spread eps_n |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        cell = f"| {r['method']} | {r['noise']:.0%} | {r['n_points']} | {r['errors_from']} | {r['beam']}{r['plane']} "
        if r["plane"] == "gm":
            g = r["geometric_mean"]
            lines.append(cell + f"| {r['failed']:.3f} | {g['bias']:+.2%} | {g['coverage']:.3f} | | | | {g['spread']} |")
        else:
            e = r["norm_emittance"]
            lines.append(
                cell + f"| {r['failed']:.3f} | {e['bias']:+.2%} | {e['coverage']:.3f} | "
                f"{r['beta']['coverage']:.3f} | {r['alpha']['coverage']:.3f} | {r['bmag']['coverage']:.3f} "
                f"| {r['bmag_interval']['coverage']:.3f} | {e['spread']} |"
            )
    return "\n".join(lines) + "\n"


def summary(rows: list[dict]) -> str:
    """A markdown table: per method, noise and point count, the range over beams, planes and error conventions
    of the eps_n bias and of each figure's coverage (the calibrated value is 0.683), the worst failed
    fraction and the largest Monte Carlo standard error of an eps_n bias."""
    cells: dict[tuple, list[dict]] = {}
    for r in rows:
        cells.setdefault((r["method"], r["noise"], r["n_points"]), []).append(r)

    def span(values, fmt):
        return f"{fmt.format(min(values))} to {fmt.format(max(values))}"

    lines = [
        "| method | noise | points | eps_n bias | gm bias | cov eps_n | cov beta | cov alpha | cov bmag "
        "| cov bmag interval | cov gm | failed | bias s.e. |",
        "|" + "---|" * 13,
    ]
    for (m, noise, n), rs in cells.items():
        planes = [r for r in rs if r["plane"] != "gm"]
        gm = [r["geometric_mean"] for r in rs if r["plane"] == "gm"]
        cov = [span([r[k]["coverage"] for r in planes], "{:.2f}") for k in (*QUANTITIES, "bmag_interval")]
        lines.append(
            f"| {m} | {noise:.0%} | {n} | {span([r['norm_emittance']['bias'] for r in planes], '{:+.1%}')} "
            f"| {span([g['bias'] for g in gm], '{:+.1%}')} | "
            + " | ".join(cov)
            + f" | {span([g['coverage'] for g in gm], '{:.2f}')} | {max(r['failed'] for r in planes):.3f} "
            f"| {max(r['norm_emittance']['bias_se'] for r in planes):.1%} |"
        )
    return "\n".join(lines) + "\n"


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scans", type=int, default=2000, help="simulated scans per cell")
    p.add_argument("--noise", default="0.05,0.1,0.2", help="relative size noise levels, comma-separated")
    p.add_argument("--points", default="10,15", help="scan points, comma-separated")
    p.add_argument("--beams", default="ABC")
    p.add_argument("--errors-from", default="measured,true", help="error conventions (measured, true)")
    p.add_argument("--methods", default=",".join(METHODS))
    p.add_argument("--n-bootstrap", type=int, default=200)
    p.add_argument("--seed", type=int, default=2026)
    p.add_argument("--out", default="bench/results/fit_calibration.json")
    p.add_argument("--summarise", metavar="JSON", help="only write the summary table of a recorded run")
    args = p.parse_args(argv)
    if args.summarise:
        recorded = Path(args.summarise)
        recorded.with_name(recorded.stem + "_summary.md").write_text(summary(json.loads(recorded.read_text())["rows"]))
        return
    torch.set_num_threads(1)
    optics = load_beamline("lcls-ws02").optics()
    rows = []
    for n_points in (int(v) for v in args.points.split(",")):
        for noise in (float(v) for v in args.noise.split(",")):
            for errors_from in args.errors_from.split(","):
                for k, beam in enumerate(args.beams):
                    seed = args.seed + 1000 * k + n_points + int(round(noise * 100)) * 10
                    new = run_cell(
                        optics,
                        beam,
                        noise,
                        n_points,
                        errors_from,
                        args.scans,
                        seed,
                        args.n_bootstrap,
                        tuple(args.methods.split(",")),
                    )
                    rows += new
                    print("\n".join(table(new).splitlines()[2:]), flush=True)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    meta = dict(
        command=" ".join(["python bench/fit_calibration.py", *(sys.argv[1:] if argv is None else argv)]),
        scans=args.scans,
        n_bootstrap=args.n_bootstrap,
        seed=args.seed,
        scan_kg=SCAN_KG,
        beams=BEAMS,
        beamline="lcls-ws02",
    )
    out.write_text(json.dumps(dict(meta=meta, rows=rows), indent=1) + "\n")
    out.with_name(out.stem + "_table.md").write_text(table(rows))
    out.with_name(out.stem + "_summary.md").write_text(summary(rows))
    print(f"written {out}, {out.stem}_table.md and {out.stem}_summary.md")


if __name__ == "__main__":
    main()
