"""Ground truth of an NN surrogate, defined as a procedure (an NN's sigma^2(Q5) is not an exact parabola).

The procedure, fixed here and stored with its result in ``data/lcls_sim_surrogate_optimum.json``:

1. scan: Q5 at ``N_SCAN`` evenly spaced settings over the scan range of the LCLS preset;
2. fit: unweighted least squares of sigma^2 in both planes with the thick-quad model of the WS02 line
   (:func:`multipoint_emittance.batched_fit.fit_batched`);
3. validity: both planes' fits positive definite with the waist inside the scanned range, and every
   scanned size inside the wire's range; otherwise the emittance is NaN;
4. minimum: brute force over a ``GRID``-per-axis grid of the control box; the smallest valid
   geometric-mean normalised emittance and its controls.

Regenerate with ``python -m multipoint_emittance.simulator.nn_truth --write`` after retraining.
"""

from __future__ import annotations

import argparse
import json
from importlib import resources

import torch
from torch import Tensor

from ..batched_fit import fit_batched
from ..optics import ScanOptics
from .injector import CONTROL_NAMES
from .machines import LCLS
from .optimum import control_box
from .surrogate import Surrogate

N_SCAN = 41
GRID = 21
TRUTH_FILE = "lcls_sim_surrogate_optimum.json"


def scan_optics() -> ScanOptics:
    """The WS02 scan line of the LCLS preset, as the fit sees it."""
    d = LCLS.screen_drift_m
    drift = ((1.0, d), (0.0, 1.0))
    return ScanOptics(energy_ev=LCLS.quad_energy_ev, quad_length=LCLS.quad_length_m,
                      downstream={"x": drift, "y": drift},
                      quad_bounds_kg=(LCLS.scan_bounds.lower, LCLS.scan_bounds.upper))


def procedural_beam_matrices(sizes_fn, controls: Tensor, chunk: int = 2048) -> Tensor:
    """Steps 1-3 for controls ``(C, 3)``: fitted (s11, s12, s22) per plane ``(C, 2, 3)``, NaN rows if invalid.

    ``sizes_fn(controls (n, 3), quad_kg (n,)) -> (n, 2)`` metres is the network (noise-free).
    """
    q = torch.linspace(LCLS.scan_bounds.lower, LCLS.scan_bounds.upper, N_SCAN, dtype=torch.float64)
    optics, diag = scan_optics(), LCLS.diagnostic
    out = []
    for part in controls.split(chunk):  # bounded memory; each chunk is one batched call
        n = part.shape[0]
        with torch.no_grad():
            s = sizes_fn(part.repeat_interleave(N_SCAN, 0), q.repeat(n)).reshape(n, N_SCAN, 2)
        fit = fit_batched(q.expand(n, N_SCAN), s**2, optics, require_waist=True)
        ok = ((s >= diag.min_sigma_m) & (s <= diag.max_sigma_m)).all(-1).all(-1) & fit.ok.all(-1)
        out.append(torch.where(ok[:, None, None], fit.beam_matrix, torch.full_like(fit.beam_matrix, float("nan"))))
    return torch.cat(out)


def procedural_objective(sizes_fn, controls: Tensor) -> Tensor:
    """Steps 1-3: geometric-mean normalised emittance ``(C,)`` (m rad), NaN where invalid."""
    s = procedural_beam_matrices(sizes_fn, controls)
    eps = torch.sqrt(s[..., 0] * s[..., 2] - s[..., 1] ** 2) * scan_optics().beta_gamma
    return torch.sqrt(eps[..., 0] * eps[..., 1])


def brute_force_minimum(sizes_fn) -> dict:
    """Step 4: the grid minimum over the LCLS control box, with the procedure's parameters."""
    from .injector import InjectorOptics

    box = control_box(InjectorOptics(LCLS))
    axes = [torch.linspace(float(box[0, j]), float(box[1, j]), GRID, dtype=torch.float64) for j in range(3)]
    grid = torch.cartesian_prod(*axes)
    values = procedural_objective(sizes_fn, grid)
    valid = torch.isfinite(values)
    best = int(torch.where(valid, values, torch.full_like(values, float("inf"))).argmin())
    return dict(
        controls=dict(zip(CONTROL_NAMES, grid[best].tolist())),
        value=float(values[best]),
        valid_fraction=float(valid.double().mean()),
        procedure=dict(n_scan=N_SCAN, scan_kg=[LCLS.scan_bounds.lower, LCLS.scan_bounds.upper], grid_per_axis=GRID,
                       fit="unweighted thick-quad least squares, waist inside the scan",
                       sigma_range_m=[LCLS.diagnostic.min_sigma_m, LCLS.diagnostic.max_sigma_m]),
    )


def stored_truth() -> dict:
    """The stored result of :func:`brute_force_minimum` on the bundled surrogate."""
    return json.loads(resources.files("multipoint_emittance").joinpath("data", TRUTH_FILE).read_text())


def _main() -> None:
    parser = argparse.ArgumentParser(description="Procedural ground truth of the bundled surrogate.")
    parser.add_argument("--write", action="store_true")
    args = parser.parse_args()
    truth = brute_force_minimum(Surrogate().sizes)
    print(json.dumps(truth, indent=2))
    if args.write:
        path = resources.files("multipoint_emittance").joinpath("data", TRUTH_FILE)
        with open(str(path), "w") as fh:
            json.dump(truth, fh, indent=2)
            fh.write("\n")


if __name__ == "__main__":
    _main()
