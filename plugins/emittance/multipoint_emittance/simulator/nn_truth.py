"""Ground truth of an NN surrogate, defined as a procedure (an NN's sigma^2(Q5) is not an exact parabola).

Three procedures live here: the bundled surrogate's (a dense scan, below), a user's LUME network's
(:func:`adaptive_truth_minimum`, after it) and, where the LUME map names the network's own emittance outputs,
the network's own emittance (:func:`network_truth`, last: a second truth, next to the procedure's). The
bundled surrogate's, fixed here and stored with its result in ``data/lcls_sim_surrogate_optimum.json``:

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
import os
from importlib import resources
from pathlib import Path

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
    return ScanOptics(
        energy_ev=LCLS.quad_energy_ev,
        quad_length=LCLS.quad_length_m,
        downstream={"x": drift, "y": drift},
        quad_bounds_kg=(LCLS.scan_bounds.lower, LCLS.scan_bounds.upper),
    )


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
        procedure=dict(
            n_scan=N_SCAN,
            scan_kg=[LCLS.scan_bounds.lower, LCLS.scan_bounds.upper],
            grid_per_axis=GRID,
            fit="unweighted thick-quad least squares, waist inside the scan",
            sigma_range_m=[LCLS.diagnostic.min_sigma_m, LCLS.diagnostic.max_sigma_m],
        ),
    )


def stored_truth() -> dict:
    """The stored result of :func:`brute_force_minimum` on the bundled surrogate."""
    return json.loads(resources.files("multipoint_emittance").joinpath("data", TRUTH_FILE).read_text())


# -- a user's network: the machine-side adaptive scan, noise-free --------------------------------------------

#: version of :func:`adaptive_truth`; part of the cache key, so a changed procedure is never read from a cache
ADAPTIVE_TRUTH_VERSION = 2
ADAPTIVE_GRID = 11
#: the largest relative error of the noise-free fit accepted as a true emittance: on noise-free sizes that error
#: is the network's departure from the fit's model in the chosen window. Without this cut the grid minimum of a
#: trained network sat where the fit was 26% off (its neighbour failed), 14% below the emittance of the
#: simulator the network was trained on there.
TRUTH_MAX_RELATIVE_ERROR = 0.1
CACHE_ENV = "MULTIPOINT_CACHE_DIR"


def adaptive_truth_doc() -> str:
    """What "the true emittance" of a user's network means (also stored with every cached result)."""
    return (
        "the geometric-mean normalised emittance that the machine-side adaptive scan (the problem's own "
        "adaptive_scan_at: rough scan, fine window, symmetry, convex region, fill, thick-quad fit, the same "
        "validity rules as a baseline's query) reports on the network's noise-free sizes; undefined (NaN) "
        "where that scan fails (no waist in range, a size outside the screen's range, a fit error above "
        "max_relative_error, or a relative error of the noise-free fit above TRUTH_MAX_RELATIVE_ERROR = 10%, "
        "i.e. a window where the network is far from the fit's model). The network's sigma^2(Q) is not a "
        "parabola, so a fitted emittance depends on "
        "the scan window: the truth is the window the procedure itself chooses, which is what an operator "
        "would measure and what the virtual objective imitates. Minimum: brute force over a grid of the "
        "control box (ADAPTIVE_GRID per axis)."
    )


def adaptive_truth_matrices(problem, controls: Tensor) -> Tensor:
    """Fitted (s11, s12, s22) per plane ``(C, 2, 3)`` of the noise-free adaptive scan at each control row
    ``(C, dc)``; NaN rows where the scan fails or its fit's relative error exceeds
    :data:`TRUTH_MAX_RELATIVE_ERROR`. ``problem.source`` must offer ``noise_free_scan``."""
    from ..adaptive_scan import adaptive_scan

    C = torch.as_tensor(controls, dtype=torch.float64).reshape(-1, problem.domain.dc)
    out = torch.full((C.shape[0], 2, 3), float("nan"), dtype=torch.float64)
    limit = min(problem.adaptive.max_relative_error or float("inf"), TRUTH_MAX_RELATIVE_ERROR)
    config = problem.adaptive.model_copy(update={"max_relative_error": limit})
    for i in range(C.shape[0]):  # each scan is sequential by nature (its next settings depend on the last)
        fit = adaptive_scan(problem.source.noise_free_scan(C[i]), problem.optics, config).fit
        if fit.ok:
            for p, plane in enumerate((fit.x, fit.y)):
                m = plane.beam_matrix
                out[i, p] = torch.tensor([m[0, 0], m[0, 1], m[1, 1]], dtype=torch.float64)
    return out


def adaptive_truth_minimum(problem, grid: int | None = None) -> dict:
    """The grid minimum of :func:`adaptive_truth_matrices` over ``problem``'s control box (``grid`` points per
    axis, default :data:`ADAPTIVE_GRID`), with the procedure's definition."""
    grid = grid or ADAPTIVE_GRID
    lo, hi = problem.domain.control_bounds
    axes = [torch.linspace(float(a), float(b), grid, dtype=torch.float64) for a, b in zip(lo, hi)]
    points = torch.cartesian_prod(*axes).reshape(-1, problem.domain.dc)
    values = problem.true_objective(points)
    valid = torch.isfinite(values)
    if not valid.any():
        raise ValueError(
            f"ground truth of {problem.name}: the adaptive scan failed at all {points.shape[0]} grid "
            "points; the network has no measurable emittance in this control box"
        )
    best = int(torch.where(valid, values, torch.full_like(values, float("inf"))).argmin())
    return dict(
        controls=dict(zip(problem.domain.control_names, points[best].tolist())),
        value=float(values[best]),
        valid_fraction=float(valid.double().mean()),
        grid_per_axis=grid,
        version=ADAPTIVE_TRUTH_VERSION,
        definition=adaptive_truth_doc(),
    )


# -- a user's network: its own emittance outputs, a second truth ----------------------------------------------

#: version of :func:`network_minimum` (its result is recomputed on each build: cheap, never cached)
NETWORK_TRUTH_VERSION = 1
NETWORK_GRID = 21
#: how many of the best grid points the refinement starts from
NETWORK_STARTS = 3


def network_truth_doc(grid: int = NETWORK_GRID, starts: int = NETWORK_STARTS) -> str:
    """What "the network's own emittance" truth means (kept with the results)."""
    return (
        "the geometric mean sqrt(eps_nx * eps_ny) of the network's own normalised emittance outputs (the LUME "
        "map's 'emittance' outputs, converted to m rad) at the controls, the scan quad at its default_value and "
        "every other input at its operating point (default_value, or the problem's 'fixed' value); NaN where an "
        "output is not finite and positive. It needs no scan and no fit, and differs from the emittance fitted "
        f"from the same network's sizes. Minimum: brute force over a {grid}-per-axis grid of the control box, "
        f"then bounded L-BFGS-B (finite differences, in box-normalised coordinates) from the {starts} best grid "
        "points; the smallest value found. Deterministic."
    )


def network_objective(injector, controls: Tensor) -> Tensor:
    """The network's own emittance ``(C,)`` (m rad) at controls ``(C, dc)``: ``sqrt(eps_nx eps_ny)`` of
    ``injector.network_emittances`` (a :class:`~.lume_model.LumeInjector`), NaN where an output is not finite
    and positive (and at non-finite controls)."""
    C = torch.as_tensor(controls, dtype=torch.float64).reshape(-1, len(injector.control_names))
    out = torch.full((C.shape[0],), float("nan"), dtype=torch.float64)
    finite = torch.isfinite(C).all(-1)
    if finite.any():
        e = injector.network_emittances(C[finite])
        ok = torch.isfinite(e).all(-1) & (e > 0).all(-1)
        value = torch.sqrt(e[:, 0] * e[:, 1])
        out[finite] = torch.where(ok, value, torch.full_like(value, float("nan")))
    return out


def network_minimum(injector, lower, upper, grid: int = NETWORK_GRID, starts: int = NETWORK_STARTS) -> dict:
    """The minimum of :func:`network_objective` over the box ``[lower, upper]`` (each ``(dc,)``, the controls'
    units): a ``grid``-per-axis grid, then bounded L-BFGS-B from the ``starts`` best grid points.

    Returns a dict: ``controls`` (by name), ``value`` (m rad), ``grid_value`` (the grid's best, >= value),
    ``valid_fraction`` (of the grid), ``grid_per_axis``, ``starts``, ``version``, ``definition``.

    Raises:
        ValueError: the network's emittance is undefined at every grid point.
    """
    from scipy.optimize import minimize

    lo = torch.as_tensor(lower, dtype=torch.float64).reshape(-1)
    hi = torch.as_tensor(upper, dtype=torch.float64).reshape(-1)
    span = hi - lo
    axes = [torch.linspace(0.0, 1.0, grid, dtype=torch.float64)] * lo.shape[0]
    unit = torch.cartesian_prod(*axes).reshape(-1, lo.shape[0])
    values = network_objective(injector, lo + unit * span)
    valid = torch.isfinite(values)
    if not valid.any():
        raise ValueError(
            f"network truth: the network's own emittance is undefined (not finite and positive) at "
            f"all {unit.shape[0]} grid points of the control box [{lo.tolist()}, {hi.tolist()}]"
        )
    ranked = torch.where(valid, values, torch.full_like(values, float("inf"))).argsort()
    best_u, best_v = unit[ranked[0]].clone(), float(values[ranked[0]])
    grid_value = best_v
    penalty = 10.0 * 1e6 * float(values[valid].max())  # outside the defined region: worse than anything seen

    def fun(u):  # in um, so that L-BFGS-B's tolerances mean something
        v = float(network_objective(injector, (lo + torch.as_tensor(u, dtype=torch.float64) * span)[None])[0])
        return 1e6 * v if v == v else penalty

    for i in ranked[: min(starts, int(valid.sum()))].tolist():
        res = minimize(
            fun, unit[i].numpy(), method="L-BFGS-B", bounds=[(0.0, 1.0)] * lo.shape[0], options=dict(maxiter=200)
        )
        u = torch.as_tensor(res.x, dtype=torch.float64)
        v = float(network_objective(injector, (lo + u * span)[None])[0])
        if v == v and v < best_v:
            best_u, best_v = u, v
    controls = lo + best_u * span
    return dict(
        controls=dict(zip(injector.control_names, controls.tolist())),
        value=best_v,
        grid_value=grid_value,
        valid_fraction=float(valid.double().mean()),
        grid_per_axis=grid,
        starts=starts,
        version=NETWORK_TRUTH_VERSION,
        definition=network_truth_doc(grid, starts),
    )


def network_truth(problem, grid: int = NETWORK_GRID, starts: int = NETWORK_STARTS):
    """The :class:`~multipoint.contract.problem.NamedTruth` ``"network"`` of a problem over a LUME source whose map
    names emittance outputs (:func:`network_objective`, its optimum from :func:`network_minimum` over the
    problem's control box), and the minimum's dict: ``(truth, result)``."""
    from multipoint.contract.problem import KnownOptimum, NamedTruth

    injector = problem.source.injector
    lo, hi = problem.domain.control_bounds
    result = network_minimum(injector, lo, hi, grid, starts)
    optimum = KnownOptimum(
        torch.tensor([result["controls"][n] for n in problem.domain.control_names], dtype=torch.float64),
        result["value"],
    )
    return NamedTruth(
        "network", lambda controls: network_objective(injector, controls), optimum, result["definition"]
    ), result


def cache_dir() -> Path:
    """``$MULTIPOINT_CACHE_DIR``, else ``$XDG_CACHE_HOME/multipoint``, else ``~/.cache/multipoint``."""
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV])
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "multipoint"


def cached_truth(key: str, compute) -> dict:
    """The truth stored under ``key`` (``<cache_dir>/lume-truth/<key>.json``), else ``compute()`` stored there."""
    path = cache_dir() / "lume-truth" / f"{key}.json"
    if path.is_file():
        try:
            return json.loads(path.read_text())
        except json.JSONDecodeError:
            pass  # a torn write: compute again
    truth = compute()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".{os.getpid()}.tmp")
    tmp.write_text(json.dumps(truth, indent=2) + "\n")
    os.replace(tmp, path)  # atomic: a concurrent reader sees the old state or the whole file
    return truth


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
