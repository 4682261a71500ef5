"""A recorded run's model, refitted, along one control through its recommendation: what it believes and the truth.

For each chosen BAX run of a ``bench/paper.py`` file, the model is refitted to the run's first ``--at``
measurements as ``bench/estimate_calibration.py`` replays them (``replay_fits``: the last restart of the run's
chain of warm starts, then a warm fit), and the virtual objective is evaluated along control ``--control``
through the controls the run recommended there, at ``--points`` settings spanning ``--span`` of the box:

- the benchmark's truth and the procedure truth (the virtual objective on the noise-free observables, what the
  optimiser can learn at best; ``bench/procedure_truth.py``), both over the problem's optimum;
- the mean and standard deviation of the objective over ``--samples`` posterior samples of the refitted model,
  and the objective of its posterior mean;
- how many of the run's measurements lie within half a step of each setting along that control.

It shows where the model is wrong and how sure it is there: a model that is wrong by more than its samples'
spread where it has few measurements, and right where it has many, holds its recommendation where it measured.

    python bench/objective_profile.py --record FILE.json --seeds 31 0 --at 150 --control SOL1 \
        [--observable log_sigma] [--model '{"measurement_kernel": "features"}'] [--out F.md]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from estimate_calibration import noise_free, replay_fits, with_model  # noqa: E402
from paper import RunSpec, bax_config, make_benchmark_problem, recorded_measurements  # noqa: E402
from paper_outputs import print_and_save  # noqa: E402
from procedure_truth import procedure_ratios  # noqa: E402


def as_observable(Y: torch.Tensor, recorded: str, observable: str | None) -> torch.Tensor:
    """Recorded emittance observables ``Y (n, 2)`` as ``observable`` (``None``: as recorded). From squared sizes
    (``sigma2``, m^2) to ``sigma`` (m) or ``log_sigma`` (``log(sigma / 1 m)``): the same noisy measurements."""
    if observable is None or observable == recorded:
        return Y
    if recorded != "sigma2" or observable not in ("sigma", "log_sigma"):
        raise ValueError(f"--observable {observable!r}: from a {recorded!r} record, expected 'sigma' or 'log_sigma'")
    return Y.sqrt() if observable == "sigma" else 0.5 * Y.log()


def profile(
    run: dict,
    at: int,
    control: str,
    points: int,
    span: float,
    n_samples: int,
    observable: str | None = None,
    model: dict | None = None,
) -> dict:
    """The profile of one recorded run (see the module); values over the problem's optimum. ``observable``:
    refit the model of another emittance observable to the same measurements (:func:`as_observable`);
    ``model``: other ``ModelConfig`` fields for the refit."""
    from multipoint.model.samples import PathwiseSamples, PosteriorMean
    from multipoint.optimiser.bax import MultipointBAX

    X, Y = recorded_measurements(run)
    Y = as_observable(Y, run["spec"].get("observable") or "sigma2", observable)
    if at not in run["measurements"] or at > X.shape[0]:
        raise ValueError(f"--at {at}: expected one of run {run['key']}'s estimate counts, up to {X.shape[0]}")
    spec = with_model(RunSpec(**dict(run["spec"], observable=observable or run["spec"].get("observable"))), model)
    problem = make_benchmark_problem(spec)
    try:
        names = list(problem.domain.control_names)
        if control not in names:
            raise ValueError(f"--control {control!r}: expected one of the problem's controls {names}")
        j = names.index(control)
        bax = MultipointBAX.for_problem(problem, bax_config(spec))
        replay_fits(bax, X[:at], Y[:at])
        bax.fit()
        centre = torch.tensor(run["estimate_controls"][run["measurements"].index(at)], dtype=torch.float64)
        lo, hi = (b[j].item() for b in problem.domain.control_bounds)
        half = 0.5 * span * (hi - lo)
        axis = torch.linspace(
            max(lo, centre[j].item() - half), min(hi, centre[j].item() + half), points, dtype=torch.float64
        )
        C = centre.repeat(points, 1)
        C[:, j] = axis
        optimum = float(problem.optimum.value)
        vo = bax.virtual_objective
        with torch.no_grad():
            truth = problem.true_objective(C) / optimum
            procedure = (
                procedure_ratios(problem, C, optimum) if noise_free(problem) is not None else [math.nan] * points
            )
            samples = PathwiseSamples(bax.model, n_samples, bax.config.n_features, seed=1)
            vals = vo.evaluate(samples, C[None]) / optimum  # (S, P)
            at_mean = vo.evaluate(PosteriorMean(bax.model), C[None])[0] / optimum
        ok = torch.isfinite(vals)
        mean = torch.where(ok, vals, 0).sum(0) / ok.sum(0).clamp_min(1)
        std = (torch.where(ok, vals - mean, 0) ** 2).sum(0).div((ok.sum(0) - 1).clamp_min(1)).sqrt()
        step = float(axis[1] - axis[0]) if points > 1 else hi - lo
        near = [int(((X[:at, j] - a).abs() <= 0.5 * step).sum()) for a in axis.tolist()]
        return dict(
            key=run["key"],
            seed=spec.seed,
            problem=spec.problem,
            observable=spec.observable or "sigma2",
            model=model or {},
            at=at,
            control=control,
            recommended=centre.tolist(),
            settings=axis.tolist(),
            truth=truth.tolist(),
            procedure=procedure,
            sample_mean=mean.tolist(),
            sample_std=std.tolist(),
            at_posterior_mean=at_mean.tolist(),
            measurements_near=near,
            hyperparameters=bax.model.hyperparameters(),
        )
    finally:
        problem.close()


def markdown(rows: list[dict]) -> str:
    lines = []
    for r in rows:
        rec = ", ".join(f"{x:.4f}" for x in r["recommended"])
        model = " " + json.dumps(r["model"]) if r["model"] else ""
        lines += [
            f"**{r['problem']} seed {r['seed']}, {r['at']} measurements, model of {r['observable']}{model}**, "
            f"along {r['control']} through ({rec}); values over the optimum",
            "",
            f"| {r['control']} | truth | procedure truth | samples: mean ± std | posterior mean's "
            "| measurements near |",
            "|---|---|---|---|---|---|",
        ]
        for i, a in enumerate(r["settings"]):
            lines.append(
                f"| {a:.4f} | {r['truth'][i]:.3f} | {r['procedure'][i]:.3f} | {r['sample_mean'][i]:.3f} ± "
                f"{r['sample_std'][i]:.3f} | {r['at_posterior_mean'][i]:.3f} | {r['measurements_near'][i]} |"
            )
        lines.append("")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--record", nargs="+", required=True, help="bench/paper.py output files (with points)")
    p.add_argument("--seeds", type=int, nargs="+", required=True)
    p.add_argument("--at", type=int, default=150, help="measurements: one of the runs' estimate counts")
    p.add_argument("--control", required=True, help="a control's name, e.g. SOL1")
    p.add_argument("--points", type=int, default=9)
    p.add_argument("--span", type=float, default=0.64, help="the profile's width, as a share of the box")
    p.add_argument("--samples", type=int, default=64)
    p.add_argument("--observable", default=None, help="refit as 'sigma' or 'log_sigma' (from a sigma2 record)")
    p.add_argument("--model", default=None, help="other ModelConfig fields for the refit, JSON")
    p.add_argument("--out", default=None, help="write the table here (and the numbers to the same name .json)")
    args = p.parse_args(argv)
    runs = {}
    for f in args.record:
        with open(f) as fh:
            for r in json.load(fh)["runs"]:
                if r["spec"]["algorithm"] == "bax":
                    runs.setdefault(r["spec"]["seed"], r)
    missing = [s for s in args.seeds if s not in runs]
    if missing:
        p.error(f"--seeds {missing}: not among the BAX runs of {args.record} (seeds {sorted(runs)})")
    model = json.loads(args.model) if args.model else None
    rows = [
        profile(runs[s], args.at, args.control, args.points, args.span, args.samples, args.observable, model)
        for s in args.seeds
    ]
    text = markdown(rows)
    print_and_save(text, args.out, vars(args), rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
