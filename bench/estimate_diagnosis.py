"""Why did a BAX run's estimate miss the optimum? The model's view at the true optimum and at its estimate.

For each recorded BAX run (``bench/paper.py`` output, whose records keep their measurements) the model is
fitted to the run's first ``--at`` measurements (default: all; one cold fit, not the run's chain of
warm-started fits) and the virtual objective is run on a large posterior draw at two control settings: the
problem's known optimum and the run's last estimate made with at most that many measurements. Printed per
run (one JSON line), objective values divided by the true optimum:

- ``model_at_optimum`` / ``model_at_estimate``: the mean over the samples (``*_se``: its standard error;
  ``*_valid``: samples on which the virtual objective succeeded there);
- ``p_optimum_better``: the fraction of samples, among those valid at both, on which the optimum is lower;
- ``true_at_estimate``: the true objective at the estimate (the benchmark curve's value there).

- ``lengthscales``: the fitted lengthscales per observable (unit cube, joint variables in order);
- ``argmins``: what the acquisition step aims at, the virtual objective minimised on the step's own draw
  (the BAX config's ``n_samples``): how many samples found a valid minimum, per control the fraction of
  them at a bound (within 1% of its range), and the median true objective at them. A long lengthscale
  makes the samples nearly linear in that control, so their minima sit at its bounds and the measurements
  go there.

``--model JSON`` refits with other model settings (``ModelConfig`` fields, e.g. ``'{"max_lengthscale": 2}'``)
on the same measurements, to see how they change the two views.

``--renoise N`` asks whether the points or the noise let the estimate down: the simulator is measured again
at the run's first ``--at`` points, without noise (``clean``) and with ``N`` fresh noise draws
(``renoise``), and the model refitted to each set gives its estimate (true objective / optimum, controls).
A good ``clean`` estimate with scattered ``renoise`` ones says the points would do and the noise misleads.
``--estimate JSON`` makes those estimates with other estimate settings (``BAXConfig`` fields, e.g.
``'{"estimate_risk": 1}'``); the draws are seeded, so two settings meet the same noise.

Reading it: ``model_at_estimate`` close to ``true_at_estimate`` with a small ``p_optimum_better`` means the
model is right where it measured and confidently wrong about the optimum's region: too few measurements
went there, or their noise misled the model (``--renoise`` tells which; on the lcls-nn misses, the
noise). A ``p_optimum_better`` near 0.5 or above means the model does not tell the two apart: the miss is
the noise of the argmin (a larger estimate draw, ``estimate_samples``, can help).

    python bench/estimate_diagnosis.py bench/results/archive/lcls-nn_noise0.1_bax200_seeds6-9.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from paper import RunSpec, bax_config, make_benchmark_problem, recorded_measurements  # noqa: E402


def diagnose(run: dict, at: int | None = None, n_samples: int = 256, seed: int = 11, model: dict | None = None) -> dict:
    """The figures above for one recorded BAX run, using its first ``at`` measurements (``None``: all).

    ``model``: ``ModelConfig`` fields replacing the run's (``None``: the run's own model).
    """
    from multipoint.model.samples import PathwiseSamples

    X, Y = recorded_measurements(run)
    n = X.shape[0] if at is None else int(at)
    if not 1 <= n <= X.shape[0]:
        raise ValueError(f"at={at}: expected 1 to {X.shape[0]} (the run's measurements)")
    made = [i for i, m in enumerate(run["measurements"]) if m <= n]
    if not made:
        raise ValueError(
            f"at={at}: run {run['key']} made its first estimate after {run['measurements'][0]} measurements"
        )
    i = made[-1]
    spec = RunSpec(**run["spec"])
    problem = make_benchmark_problem(spec)
    try:
        if problem.optimum is None:
            raise ValueError(f"problem {spec.problem!r} has no known optimum to diagnose against")
        bax = _fitted(problem, spec, X[:n], Y[:n], model)
        optimum = float(problem.optimum.value)
        controls = torch.stack(
            [
                torch.as_tensor(problem.optimum.controls, dtype=torch.float64).reshape(-1),
                torch.tensor(run["estimate_controls"][i], dtype=torch.float64),
            ]
        )  # (2, dc)
        with torch.no_grad():
            draw = PathwiseSamples(
                bax.model, n_samples, bax.config.n_features, seed=seed, grid_precision=bax.config.grid_precision
            )
            values = problem.virtual_objective.evaluate(draw, controls[None]) / optimum  # (S, 2)
        argmins = sample_argmins(problem, bax, optimum)
    finally:
        problem.close()
    ok = torch.isfinite(values)
    both = ok.all(-1)
    out = dict(key=run["key"], measurements=n, estimate_made_at=run["measurements"][i])
    for j, name in enumerate(("optimum", "estimate")):
        v = values[ok[:, j], j]
        out[f"model_at_{name}"] = round(float(v.mean()), 4) if v.numel() else None
        out[f"model_at_{name}_se"] = round(float(v.std() / v.numel() ** 0.5), 4) if v.numel() > 1 else None
        out[f"model_at_{name}_valid"] = int(v.numel())
    better = (values[both, 0] < values[both, 1]).double()
    out["p_optimum_better"] = round(float(better.mean()), 3) if better.numel() else None
    out["true_at_estimate"] = round(run["ratio"][i], 4)
    out["lengthscales"] = [rounded(h["lengthscale"]) for h in bax.model.hyperparameters()]
    out["argmins"] = argmins
    return out


def _fitted(problem, spec: RunSpec, X, Y, model: dict | None, estimate: dict | None = None):
    """A :class:`MultipointBAX` of the run's settings (``model``: other ``ModelConfig`` fields; ``estimate``: other
    ``BAXConfig`` fields of the estimate, e.g. ``estimate_risk``) fitted to ``X, Y``."""
    from multipoint.optimiser.bax import MultipointBAX

    config = bax_config(spec)
    if estimate:
        config = config.model_validate({**config.model_dump(), **estimate})
    if model:
        fields = {**config.model.model_dump(), **model}
        config = config.model_copy(update={"model": config.model.model_validate(fields)})
    bax = MultipointBAX.for_problem(problem, config)
    bax.observe(X, Y)
    bax.fit()
    return bax


def noise_sensitivity(
    run: dict, at: int | None, draws: int, model: dict | None = None, estimate: dict | None = None
) -> dict:
    """The estimate from the run's first ``at`` points measured again: without noise, and with ``draws`` fresh
    noise draws (seeds 90000 + i); per set the true objective at the estimate / optimum and its controls."""
    X, _ = recorded_measurements(run)
    X = X[: X.shape[0] if at is None else int(at)]
    spec = RunSpec(**run["spec"])
    problem = make_benchmark_problem(spec)  # the run's own model settings (its assumed noise)
    try:
        if problem.optimum is None:
            raise ValueError(f"problem {spec.problem!r} has no known optimum to diagnose against")
        optimum = float(problem.optimum.value)

        def estimate_from(remeasure: RunSpec) -> dict:
            source = make_benchmark_problem(remeasure)
            try:
                Y = source.measure(X).values
            finally:
                source.close()
            controls = _fitted(problem, spec, X, Y, model, estimate).estimate().controls
            true = float(problem.true_objective(controls.reshape(1, -1))[0]) / optimum
            return dict(true=round(true, 4), controls=[round(float(c), 5) for c in controls])

        clean = estimate_from(dataclasses.replace(spec, noise=0.0))
        renoise = [estimate_from(dataclasses.replace(spec, seed=90_000 + i)) for i in range(draws)]
    finally:
        problem.close()
    return dict(clean=clean, renoise=renoise)


def sample_argmins(problem, bax, optimum: float) -> dict:
    """Where the virtual objective's minima lie on the step's own draw (see the module docstring)."""
    ex = problem.virtual_objective.execute(bax.samples, bax.domain, seed=bax.config.seed)
    ok = torch.isfinite(ex.best_values)
    best = ex.best_controls[ok]  # (S_ok, dc)
    lo, hi = bax.domain.control_bounds  # (dc,) each
    margin = 0.01 * (hi - lo)
    at_bound = ((best <= lo + margin) | (best >= hi - margin)).double()  # (S_ok, dc)
    out = dict(valid=int(ok.sum()), samples=int(ok.numel()))
    if best.shape[0]:
        out["at_bound"] = {name: round(float(f), 3) for name, f in zip(bax.domain.control_names, at_bound.mean(0))}
        out["true_median"] = round(float((problem.true_objective(best) / optimum).median()), 4)
    return out


def rounded(x, digits: int = 3):
    """``x`` (a number or nested lists of them, e.g. a structure's ``(d,)`` or per-feature ``(F, dc)``
    lengthscales) with every number rounded to ``digits``."""
    return [rounded(v, digits) for v in x] if isinstance(x, list) else round(x, digits)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("files", nargs="+", metavar="JSON", help="bench/paper.py output files")
    p.add_argument("--at", type=int, default=None, help="use the first AT measurements (default: all)")
    p.add_argument("--samples", type=int, default=256, help="posterior samples of the draw")
    p.add_argument(
        "--seeds",
        type=lambda v: {int(x) for x in v.split(",")},
        default=None,
        metavar="S,S,...",
        help="only the runs of these seeds (default: every BAX run in the files)",
    )
    p.add_argument(
        "--model",
        type=json.loads,
        default=None,
        metavar="JSON",
        help="ModelConfig fields to refit with, e.g. '{\"max_lengthscale\": 2}' (default: the run's)",
    )
    p.add_argument(
        "--estimate",
        type=json.loads,
        default=None,
        metavar="JSON",
        help="BAXConfig fields of the estimate for the --renoise refits, e.g. '{\"estimate_risk\": 1}'",
    )
    p.add_argument(
        "--renoise",
        type=int,
        default=0,
        metavar="N",
        help="also re-measure the run's points without noise and with N fresh noise draws, and refit",
    )
    args = p.parse_args(argv)
    if args.renoise < 0:
        p.error(f"--renoise {args.renoise}: expected a number of noise draws, 0 or more")
    torch.set_num_threads(1)
    runs = [
        r
        for f in args.files
        for r in json.load(open(f))["runs"]
        if r["spec"]["algorithm"] == "bax" and (args.seeds is None or r["spec"]["seed"] in args.seeds)
    ]
    if not runs:
        p.error(
            "no Multipoint-BAX runs"
            + (f" of seeds {sorted(args.seeds)}" if args.seeds else "")
            + " in "
            + ", ".join(args.files)
        )
    for run in runs:
        out = diagnose(run, args.at, args.samples, model=args.model)
        if args.renoise:
            out["noise_sensitivity"] = noise_sensitivity(run, args.at, args.renoise, args.model, args.estimate)
        print(json.dumps(out), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
