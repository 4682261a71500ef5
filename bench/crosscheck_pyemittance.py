"""PyEmittance's EmitCalc against this package's fit on the same simulated scans (the table of docs/emittance.md).

Per LCLS geometry (OTR2, WS02, OTR3: Q525, 135 MeV, drifts 2.26, 2.11, 4.17 m) and noise level, ``--scans``
scans of 15 settings from -7 to 1.5 kG of the tests' known beam (x: eps_n 1.057 um, beta 12 m, alpha 6; y:
0.793 um, 9 m, -3 at the quad entrance), sizes sigma_i = mu_i (1 + r z_i) around the exact thick-quad sizes,
errors quoted as r x the measured size, seeds 0 ... scans-1. Both fits see the same sizes and the same thick
quad. Per plane: bias (mean / truth - 1, %), one-sigma coverage of the truth, and the two fits' difference
in units of their combined error (95th percentile and maximum). Also, once per geometry: the thin-lens fit's
error on exact thick-quad sizes, and how far EmitCalc's eps_n moves when the same sizes are given in um.

    python bench/crosscheck_pyemittance.py              # 400 scans a cell, about 30 s
    python bench/crosscheck_pyemittance.py --scans 2000
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "plugins" / "emittance"))

from multipoint_emittance.beamline import load_beamline  # noqa: E402
from multipoint_emittance.crosscheck import pyemittance_fit  # noqa: E402
from multipoint_emittance.fit import fit_emittance  # noqa: E402

Q = np.linspace(-7.0, 1.5, 15)
BEAMS = {"x": (4e-9, 12.0, 6.0), "y": (3e-9, 9.0, -3.0)}  # geometric eps (m rad), beta (m), alpha


def exact_sizes(optics) -> np.ndarray:
    """``(15, 2)`` rms sizes (m) of the known beam: M Sigma0 M^T, element (0, 0)."""
    out = []
    for p, (eps, beta, alpha) in BEAMS.items():
        S = eps * np.array([[beta, -alpha], [-alpha, (1 + alpha**2) / beta]])
        M = optics.matrices(torch.as_tensor(Q), p).numpy()
        out.append(np.sqrt((M @ S @ np.swapaxes(M, -1, -2))[:, 0, 0]))
    return np.stack(out, -1)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scans", type=int, default=400)
    ap.add_argument("--noise", type=float, nargs="+", default=[0.05, 0.1])
    args = ap.parse_args(argv)
    print(
        "| geometry | noise | plane | bias here | bias EmitCalc | coverage here | coverage EmitCalc "
        "| diff/combined err q95 | max | EmitCalc in um: median shift |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    notes = []
    for name in ("lcls-otr2", "lcls-ws02", "lcls-otr3"):
        optics = load_beamline(name).optics()
        mu = exact_sizes(optics)
        truth = {p: BEAMS[p][0] * optics.beta_gamma for p in BEAMS}
        thin = fit_emittance(Q, mu, 0.02 * mu, load_beamline(name).optics(thin=True), errors="linear")
        rel = {p: thin.plane(p).norm_emittance / truth[p] - 1 for p in BEAMS}
        notes.append(
            f"{name}: thin-lens fit of exact thick-quad sizes: eps_n x {rel['x']:+.2%}, y {rel['y']:+.2%}; "
            f"beta x {thin.x.beta / BEAMS['x'][1] - 1:+.2%}"
        )
        for r in args.noise:
            rows = {p: {"a": [], "b": [], "za": [], "zb": [], "d": [], "um": []} for p in BEAMS}
            for seed in range(args.scans):
                sig = mu * (1 + r * np.random.default_rng(seed).standard_normal(mu.shape))
                err = r * sig
                a, b = fit_emittance(Q, sig, err, optics), pyemittance_fit(Q, sig, err, optics)
                um = pyemittance_fit(Q, sig * 1e6, err * 1e6, optics)
                for p in BEAMS:
                    fa, fb = a.plane(p), b.plane(p)
                    if not (fa.ok and fb.ok):
                        continue
                    t = truth[p]
                    row = rows[p]
                    row["a"].append(fa.norm_emittance / t - 1)
                    row["b"].append(fb.norm_emittance / t - 1)
                    row["za"].append(abs(fa.norm_emittance - t) < fa.norm_emittance_err)
                    row["zb"].append(abs(fb.norm_emittance - t) < fb.norm_emittance_err)
                    row["d"].append(
                        abs(fa.norm_emittance - fb.norm_emittance)
                        / np.hypot(fa.norm_emittance_err, fb.norm_emittance_err)
                    )
                    if um.plane(p).ok:
                        row["um"].append(abs(um.plane(p).norm_emittance * 1e-12 / fb.norm_emittance - 1))
            for p, row in rows.items():
                print(
                    f"| {name} | {r:.0%} | {p} | {np.mean(row['a']):+.2%} | {np.mean(row['b']):+.2%} | "
                    f"{np.mean(row['za']):.3f} | {np.mean(row['zb']):.3f} | {np.quantile(row['d'], 0.95):.2f} | "
                    f"{np.max(row['d']):.2f} | {np.median(row['um']):.1%} |"
                )
    print()
    for n in notes:
        print(f"- {n}")


if __name__ == "__main__":
    main()
