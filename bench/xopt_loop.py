"""An Xopt user's loop against the project's own: a bundled problem, 60 measurements, 5 seeds.

For each seed, the same problem and optimiser settings run twice: once as an Xopt user runs it (a VOCS,
``Xopt(generator=MultipointXoptGenerator(...), evaluator=Evaluator(function=evaluator_function(problem)))``,
``X.step()`` until the budget), once through the project's loop (``MultipointBAX.run``, i.e.
:func:`multipoint.optimiser.loop.run_loop`). Scored: the true objective at the recommended controls after the last
measurement, as the relative gap to the known optimum (``(f(c) - f*) / |f*|``), and whether both loops measured
the same points (the Xopt loop is the same optimiser fed the same measurements, so it should).

Run (one torch thread per process):

    OMP_NUM_THREADS=1 python bench/xopt_loop.py --problem toy-parabola --seeds 5 --measurements 60

Writes ``bench/results/xopt_loop.json`` (every run, the settings, the median gaps) and prints a table.
Needs the ``xopt`` extra.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import subprocess
import time
from pathlib import Path

import torch

from multipoint.contract.registry import make_problem
from multipoint.optimiser.bax import BAXConfig, MultipointBAX

RESULTS = Path(__file__).resolve().parent / "results"


def gap(problem, controls) -> float:
    """Relative gap of the true objective at ``controls`` to the known optimum."""
    f = float(problem.true_objective(torch.tensor([controls], dtype=torch.float64))[0])
    best = float(problem.capabilities.optimum.value)
    return (f - best) / abs(best)


def xopt_run(name: str, options: dict, seed: int, n: int) -> dict:
    from xopt import Evaluator, Xopt

    from multipoint.interop.xopt import MultipointXoptGenerator, evaluator_function, xopt_vocs

    problem = make_problem(name, **options)
    gen = MultipointXoptGenerator(vocs=xopt_vocs(problem), problem=name, problem_options=options, seed=seed)
    X = Xopt(generator=gen, evaluator=Evaluator(function=evaluator_function(problem)), strict=False)
    t0 = time.perf_counter()
    while X.n_data < n:
        X.step()
    est = X.generator.estimate()
    return dict(
        seconds=time.perf_counter() - t0,
        controls=list(est["controls"].values()),
        objective=est["objective"],
        interval=list(est["interval"]),
        gap=gap(problem, list(est["controls"].values())),
        X=X.generator.multipoint.bax.X.tolist(),
    )


def loop_run(name: str, options: dict, seed: int, n: int) -> dict:
    problem = make_problem(name, **options)
    t0 = time.perf_counter()
    res = MultipointBAX.for_problem(problem, BAXConfig(seed=seed)).run(problem, n)
    controls = res.estimate.controls.tolist()
    return dict(
        seconds=time.perf_counter() - t0,
        controls=controls,
        objective=res.estimate.objective_mean,
        gap=gap(problem, controls),
        X=res.X.tolist(),
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--problem", default="toy-parabola")
    ap.add_argument("--options", default="{}", help="the problem's options, JSON")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--measurements", type=int, default=60)
    ap.add_argument("--out", default=str(RESULTS / "xopt_loop.json"))
    args = ap.parse_args()
    options = json.loads(args.options)
    runs = []
    for seed in range(args.seeds):
        x = xopt_run(args.problem, options, seed, args.measurements)
        p = loop_run(args.problem, options, seed, args.measurements)
        same = x.pop("X") == p.pop("X")
        runs.append(dict(seed=seed, xopt=x, loop=p, same_points=same))
        print(
            f"seed {seed}: xopt gap {x['gap']:.4f} ({x['seconds']:.0f} s), loop gap {p['gap']:.4f} "
            f"({p['seconds']:.0f} s), same points: {same}",
            flush=True,
        )
    med_x = statistics.median(r["xopt"]["gap"] for r in runs)
    med_p = statistics.median(r["loop"]["gap"] for r in runs)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    out = dict(
        settings=dict(
            problem=args.problem,
            options=options,
            seeds=args.seeds,
            measurements=args.measurements,
            config="BAXConfig defaults",
            commit=commit,
            python=platform.python_version(),
            date=time.strftime("%Y-%m-%d"),
        ),
        runs=runs,
        median_gap=dict(xopt=med_x, loop=med_p),
        within_5pct=dict(xopt=med_x <= 0.05, loop=med_p <= 0.05),
    )
    Path(args.out).write_text(json.dumps(out, indent=1) + "\n")
    print("\n| loop | median gap to the optimum | within 5% | seeds with the same points |")
    print("|---|---|---|---|")
    same = sum(r["same_points"] for r in runs)
    print(f"| Xopt (`X.step()`) | {med_x:.2%} | {med_x <= 0.05} | {same} of {len(runs)} |")
    print(f"| the project's loop | {med_p:.2%} | {med_p <= 0.05} | |")


if __name__ == "__main__":
    main()
