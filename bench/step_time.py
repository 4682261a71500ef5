"""Wall time of one Multipoint-BAX step, and of its parts, against the number of observations.

    python bench/step_time.py [--n 50 200 500] [--samples 32] [--repeats 5] [--threads T] [--out FILE]

Problem: toy-parabola with 3 controls and 1 measurement variable (the size of the paper's emittance problem),
``n`` random measurements, ``K`` posterior samples, then ``--repeats`` steps that each add one measurement,
refit (warm-started, as in a run), draw samples, run the virtual objective and optimise the EIG. Prints JSON:
the median and max seconds of the whole ``suggest()`` and of each part (fit, sampling, virtual_objective,
acquisition), plus the estimate of the optimum that a run loop also computes each step.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time

import torch

from multipoint.bax import BAXConfig, MultipointBAX
from multipoint.runtime import keep_freed_memory
from multipoint_toys.parabola import ToyParabola


def time_steps(n: int, samples: int, repeats: int, seed: int = 0) -> dict:
    """Median (and max) seconds of ``repeats`` consecutive steps starting from ``n`` random measurements.

    Each step adds one measurement and refits, as in a run: the fit is warm-started from the previous one,
    and every ``restart_every``-th step (10 by default) also refits from the prior mode; the max shows that.
    """
    problem = ToyParabola(n_controls=3, seed=seed)
    bax = MultipointBAX.for_problem(problem, BAXConfig(n_samples=samples, seed=seed))
    gen = torch.Generator().manual_seed(seed)
    X = problem.domain.random(n, generator=gen)
    bax.observe(X, problem.measure(X).values)
    bax.suggest()  # warm-up: first-call allocations, imports, and the first (cold) fit
    parts: dict[str, list[float]] = {}
    for _ in range(repeats):
        x = problem.domain.random(1, generator=gen)
        bax.observe(x, problem.measure(x).values)
        bax.suggest()
        t0 = time.perf_counter()
        bax.estimate()
        for k, v in {**bax.last_step.timings, "estimate": time.perf_counter() - t0}.items():
            parts.setdefault(k, []).append(v)
    return {"n": n, "samples": samples, "steps": repeats,
            "median_seconds": {k: statistics.median(v) for k, v in parts.items()},
            "max_seconds": {k: max(v) for k, v in parts.items()}}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, nargs="+", default=[50, 200, 500])
    ap.add_argument("--samples", type=int, default=32)
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    ap.add_argument("--out", help="also write the JSON here")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    keep_freed_memory()  # as `multipoint run` does
    result = {"torch_threads": torch.get_num_threads(), "problem": "toy-parabola, 3 controls + 1 measurement",
              "results": [time_steps(n, args.samples, args.repeats) for n in args.n]}
    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        with open(args.out, "w") as fh:
            fh.write(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
