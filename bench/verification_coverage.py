"""Does a verification query's interval cover the truth? Coverage at the controls the optimiser recommended.

``multipoint run --verify`` ends a run with one full query at the recommended controls and reports the measured
objective with its interval (``ObjectiveQuery.interval``: the emittance fit's value +- 2 errors, or the basic
parametric bootstrap of a fixed scan, :mod:`multipoint.contract.query_interval`). This benchmark scores that interval
where it would be used: at every recommendation scored by ``bench/estimate_calibration.py`` (its JSON holds
each estimate's controls and the true objective there), ``--draws`` verification queries with fresh noise each
(the benchmark problem of the same noise level, noise seeds apart from the runs'). Per problem: the share of
queries whose interval holds the true objective (nominal 0.95), the share of the model's reported interval (mean
+- 2 std over the posterior samples) for comparison, the median interval widths relative to the truth, and the
measurements a query costs.

    python bench/verification_coverage.py [--record bench/results/estimate_calibration.json] [--draws 20]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import time

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from paper import RunSpec, make_benchmark_problem  # noqa: E402

NOISE_SEED_OFFSET = 50_000  # the verification queries' noise seeds: apart from every run's (10_000 + seed)


def score_problem(runs: list[dict], draws: int) -> dict:
    """Coverage of the verification interval over every recorded estimate of one problem's ``runs``."""
    name, noise = runs[0]["problem"], runs[0]["noise"]
    hits, widths, costs, model_hits, failed = [], [], [], [], 0
    for k in range(draws):
        problem = make_benchmark_problem(RunSpec("bax", name, noise, NOISE_SEED_OFFSET + k, 0))
        for run in runs:
            for e in run["estimates"]:
                truth, controls = e["true"], torch.tensor(e["controls"], dtype=torch.float64)
                if k == 0:
                    lo, hi = e["mean"] - 2 * e["std"], e["mean"] + 2 * e["std"]
                    model_hits.append(lo <= truth <= hi)
                q = problem.query_objective(controls)
                costs.append(q.n_measurements)
                if q.interval is None or not all(math.isfinite(v) for v in q.interval):
                    failed += 1
                    hits.append(False)  # a query without an interval covers nothing
                    continue
                hits.append(q.interval[0] <= truth <= q.interval[1])
                widths.append((q.interval[1] - q.interval[0]) / abs(truth))
    return dict(
        problem=name,
        noise=noise,
        seeds=len(runs),
        estimates=len(model_hits),
        queries=len(hits),
        coverage=sum(hits) / len(hits),
        without_interval=failed,
        median_rel_width=statistics.median(widths) if widths else float("nan"),
        model_coverage=sum(model_hits) / len(model_hits),
        median_measurements=statistics.median(costs),
    )


def table(rows: list[dict]) -> str:
    lines = [
        "| problem | seeds | estimates | queries | verification interval: coverage (median width) | "
        "without an interval | model's mean ± 2 std: coverage | measurements per query (median) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['problem']} | {r['seeds']} | {r['estimates']} | {r['queries']} | {r['coverage']:.3f} "
            f"({r['median_rel_width']:.3f}) | {r['without_interval']} | {r['model_coverage']:.2f} | "
            f"{r['median_measurements']:g} |"
        )
    return "\n".join(lines)


def main(argv=None) -> int:
    here = os.path.dirname(os.path.abspath(__file__))
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--record", default=os.path.join(here, "results", "estimate_calibration.json"))
    p.add_argument("--draws", type=int, default=20, help="verification queries per recorded estimate")
    p.add_argument("--problems", nargs="+", default=None, help="default: every problem of the record")
    p.add_argument("--out", default=os.path.join(here, "results"))
    p.add_argument("--name", default="verification_coverage")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    with open(args.record) as fh:
        runs = json.load(fh)["runs"]
    names = args.problems or list(dict.fromkeys(r["problem"] for r in runs))
    t0 = time.perf_counter()
    rows = [score_problem([r for r in runs if r["problem"] == n and r["estimates"]], args.draws) for n in names]
    out = dict(
        settings=dict(record=os.path.basename(args.record), draws=args.draws, noise_seed_offset=NOISE_SEED_OFFSET),
        seconds=time.perf_counter() - t0,
        rows=rows,
    )
    with open(os.path.join(args.out, f"{args.name}.json"), "w") as fh:
        json.dump(out, fh, indent=1)
    md = table(rows)
    with open(os.path.join(args.out, f"{args.name}.md"), "w") as fh:
        fh.write(md + "\n")
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
