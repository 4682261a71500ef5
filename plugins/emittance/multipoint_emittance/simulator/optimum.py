"""The true optimum of a simulated injector: dense search plus local refinement, and its stored copy.

The stored optima (``multipoint_emittance/data/injector_optima.json``) ship with the package so a benchmark
can report regret without re-searching; a test checks that a fresh search reproduces them. Regenerate with
``python -m multipoint_emittance.simulator.optimum --write`` after changing a machine preset.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict, dataclass
from importlib import resources

import numpy as np
import torch
from scipy.optimize import minimize

from .injector import CONTROL_NAMES, InjectorOptics
from .machines import PRESETS

OPTIMA_FILE = "injector_optima.json"


@dataclass(frozen=True)
class InjectorOptimum:
    """Minimiser of ``sqrt(eps_nx eps_ny)`` over the control box.

    Attributes:
        controls: (SOL1 kG m, CQ1 kG, SQ1 kG).
        value: the geometric-mean normalised emittance there (m rad).
        emittance: (eps_nx, eps_ny) there (m rad).
        lower_bound: the slice-emittance bound of the configuration (m rad).
    """

    controls: tuple[float, float, float]
    value: float
    emittance: tuple[float, float]
    lower_bound: float


def control_box(optics: InjectorOptics) -> torch.Tensor:
    """Bounds ``(2, 3)`` of (SOL1, CQ1, SQ1) from the configuration."""
    cfg = optics.config
    lo = [cfg.sol1_bounds.lower, cfg.corrector_bounds.lower, cfg.corrector_bounds.lower]
    hi = [cfg.sol1_bounds.upper, cfg.corrector_bounds.upper, cfg.corrector_bounds.upper]
    return torch.tensor([lo, hi], dtype=torch.float64)


def search_optimum(optics: InjectorOptics, points_per_dim: int = 25, n_starts: int = 4) -> InjectorOptimum:
    """Dense grid over the box, then bounded L-BFGS-B from the best grid points (exact torch gradients)."""
    box = control_box(optics)
    span = box[1] - box[0]
    axes = [torch.linspace(0.0, 1.0, points_per_dim, dtype=torch.float64)] * 3
    grid = torch.cartesian_prod(*axes)
    values = optics.true_objective(box[0] + grid * span)
    starts = grid[torch.argsort(values)[:n_starts]]

    def fun(u: np.ndarray) -> tuple[float, np.ndarray]:
        x = torch.tensor(u, dtype=torch.float64, requires_grad=True)
        # Objective in um so that L-BFGS-B's tolerances are meaningful.
        v = 1e6 * optics.true_objective((box[0] + x * span)[None])[0]
        v.backward()
        return v.item(), x.grad.numpy()

    best = None
    for u0 in starts.numpy():
        res = minimize(
            fun,
            u0,
            jac=True,
            method="L-BFGS-B",
            bounds=[(0.0, 1.0)] * 3,
            options=dict(ftol=1e-15, gtol=1e-12, maxiter=500),
        )
        if best is None or res.fun < best.fun:
            best = res
    controls = box[0] + torch.tensor(best.x, dtype=torch.float64) * span
    emit = optics.true_emittance(controls[None])[0]
    return InjectorOptimum(
        controls=tuple(controls.tolist()),
        value=float(emit.prod().sqrt()),
        emittance=tuple(emit.tolist()),
        lower_bound=optics.lower_bound,
    )


def stored_optimum(machine: str) -> InjectorOptimum:
    """The optimum stored with the package for a machine preset (``"lcls"`` or ``"facet2"``)."""
    text = resources.files("multipoint_emittance").joinpath("data", OPTIMA_FILE).read_text()
    table = json.loads(text)
    if machine not in table:
        raise KeyError(f"machine={machine!r}: no stored optimum, expected one of {sorted(table)}")
    entry = table[machine]
    return InjectorOptimum(
        controls=tuple(entry["controls"][n] for n in CONTROL_NAMES),
        value=entry["value"],
        emittance=tuple(entry["emittance"]),
        lower_bound=entry["lower_bound"],
    )


def _main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--write", action="store_true", help="write the package's stored optima file")
    args = parser.parse_args()
    table = {}
    for name, cfg in PRESETS.items():
        opt = search_optimum(InjectorOptics(cfg))
        entry = asdict(opt)
        entry["controls"] = dict(zip(CONTROL_NAMES, opt.controls))
        table[name] = entry
        print(name, json.dumps(entry))
    if args.write:
        path = resources.files("multipoint_emittance").joinpath("data", OPTIMA_FILE)
        with open(str(path), "w") as fh:
            json.dump(table, fh, indent=2)
            fh.write("\n")
        print("wrote", path)


if __name__ == "__main__":
    _main()
