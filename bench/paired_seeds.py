"""Did a change move the benchmark? Paired per-seed comparison of two bench/paper.py outputs.

A re-run of a benchmark cell on changed code (the same problems, noise and seeds; the same seed draws the same
initial design and noise) is compared with the recorded runs seed by seed: for each cell, the measurements
until the true objective at the recommended controls stays within ``--tol`` of the optimum (``stay``, as the
paper tables count it; ``inf`` for a run that never does), their medians and quartiles on both sides (by the
inverted CDF, as the paper tables: with an even number of seeds the median is the lower middle value), how
many seeds got sooner, later or equal, and the two-sided Wilcoxon signed-rank test of the paired differences
(scipy; ``inf`` counted as one more than the budget). A p-value well above 0.05 says the change is within the
benchmark's seed-to-seed noise; it does not say the two are equal.

A second table pairs the ratio itself (true objective at the recommended controls / optimum, held between
estimates) at the measurement counts ``--at``: its medians on both sides, the median of the paired
differences, on how many seeds the new run is worse, and the same Wilcoxon test. The threshold count above
turns a small drift of the ratio across 1 + tol into tens of measurements; the ratio shows the drift's size.

    python bench/paired_seeds.py --recorded bench/results/paper.json --new RUN.json [RUN2.json ...]
        [--noise 0.1] [--tol 0.05] [--at 50 100 200] [--out FILE.md]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from paper_outputs import measurements_to, on_grid, quartiles  # noqa: E402


def bax_runs(paths: list[str], noise: float, variant: str | None = None) -> dict[tuple[str, int], dict]:
    """The BAX runs of ``variant`` (``None``: the default) at ``noise`` of the files, by (problem, seed); a later
    file wins."""
    out = {}
    for p in paths:
        with open(p) as fh:
            for r in json.load(fh)["runs"]:
                s = r["spec"]
                if s["algorithm"] == "bax" and s.get("variant") == variant and math.isclose(s["noise"], noise):
                    out[(s["problem"], int(s["seed"]))] = r
    return out


def _cells(recorded: dict, new: dict):
    """``(problem, seeds, budget)`` per problem of ``new``: the seeds both hold (problems with none skipped)."""
    for problem in sorted({p for p, _ in new}):
        seeds = sorted(s for p, s in new if p == problem and (p, s) in recorded)
        if seeds:
            yield problem, seeds, int(new[(problem, seeds[0])]["spec"]["budget"])


def compare(recorded: dict, new: dict, tol: float) -> list[dict]:
    """One row per problem: the paired ``stay`` counts of the seeds both hold."""
    rows = []
    for problem, seeds, budget in _cells(recorded, new):
        a = [measurements_to(recorded[(problem, s)], tol)["stay"] for s in seeds]
        b = [measurements_to(new[(problem, s)], tol)["stay"] for s in seeds]
        finite = lambda x: [budget + 1 if math.isinf(v) else v for v in x]  # noqa: E731
        diff = [y - x for x, y in zip(finite(a), finite(b))]
        p = _wilcoxon_p(diff)
        qa, qb = quartiles(a), quartiles(b)  # as the paper tables: inverted CDF, 'never' ordered last
        rows.append(
            dict(
                problem=problem,
                seeds=seeds,
                recorded=a,
                new=b,
                recorded_median=qa[1],
                recorded_quartiles=[qa[0], qa[2]],
                new_median=qb[1],
                new_quartiles=[qb[0], qb[2]],
                sooner=sum(d < 0 for d in diff),
                later=sum(d > 0 for d in diff),
                equal=sum(d == 0 for d in diff),
                median_difference=statistics.median(diff),
                wilcoxon_p=p,
                never_recorded=sum(map(math.isinf, a)),
                never_new=sum(map(math.isinf, b)),
            )
        )
    return rows


def _wilcoxon_p(diff: list[float]) -> float:
    """Two-sided Wilcoxon signed-rank p of paired differences (NaN when every difference is 0)."""
    if not any(d != 0 for d in diff):
        return float("nan")
    from scipy.stats import wilcoxon

    return float(wilcoxon(diff, zero_method="wilcox").pvalue)


def compare_ratios(recorded: dict, new: dict, at: list[int]) -> list[dict]:
    """One row per problem and count in ``at`` (up to the budget): the paired ratios at that many measurements."""
    rows = []
    for problem, seeds, budget in _cells(recorded, new):
        for n in (n for n in at if n <= budget):
            a = [float(on_grid(recorded[(problem, s)], n)[n - 1]) for s in seeds]
            b = [float(on_grid(new[(problem, s)], n)[n - 1]) for s in seeds]
            keep = [i for i in range(len(seeds)) if math.isfinite(a[i]) and math.isfinite(b[i])]
            if not keep:
                continue
            a, b = [a[i] for i in keep], [b[i] for i in keep]
            diff = [y - x for x, y in zip(a, b)]
            rows.append(
                dict(
                    problem=problem,
                    at=n,
                    seeds=[seeds[i] for i in keep],
                    recorded=a,
                    new=b,
                    recorded_median=statistics.median(a),
                    new_median=statistics.median(b),
                    median_difference=statistics.median(diff),
                    new_worse=sum(d > 0 for d in diff),
                    wilcoxon_p=_wilcoxon_p(diff),
                )
            )
    return rows


def ratio_table(rows: list[dict]) -> str:
    lines = [
        "| problem | at N | seeds | ratio, recorded: median | new: median | median paired difference "
        "| new worse on | Wilcoxon p |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['problem']} | {r['at']} | {len(r['seeds'])} | {r['recorded_median']:.4f} | "
            f"{r['new_median']:.4f} | {r['median_difference']:+.4f} | {r['new_worse']} | "
            f"{r['wilcoxon_p']:.2f} |"
        )
    return "\n".join(lines)


def _count(v: float) -> str:
    return "never" if math.isinf(v) else f"{v:g}"


def table(rows: list[dict], tol: float) -> str:
    pct = f"{100 * tol:g}%"
    lines = [
        f"| problem | seeds | recorded: to {pct} median [q25, q75] | new: median [q25, q75] | sooner / later / equal "
        "| median difference | Wilcoxon p | never (recorded, new) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        rq, nq = r["recorded_quartiles"], r["new_quartiles"]
        lines.append(
            f"| {r['problem']} | {len(r['seeds'])} | {_count(r['recorded_median'])} [{_count(rq[0])}, "
            f"{_count(rq[1])}] | {_count(r['new_median'])} [{_count(nq[0])}, {_count(nq[1])}] | "
            f"{r['sooner']} / {r['later']} / {r['equal']} | "
            f"{r['median_difference']:+g} | {r['wilcoxon_p']:.2f} | {r['never_recorded']}, {r['never_new']} |"
        )
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--recorded", nargs="+", required=True, help="bench/paper.py outputs of the reference code")
    p.add_argument("--new", nargs="+", required=True, help="bench/paper.py outputs of the changed code")
    p.add_argument("--noise", type=float, default=0.1)
    p.add_argument("--tol", type=float, default=0.05)
    p.add_argument(
        "--at", nargs="+", type=int, default=[50, 100, 200], help="measurement counts at which the ratios are paired"
    )
    p.add_argument("--recorded-variant", default=None, help="the variant of --recorded's runs (default: none)")
    p.add_argument(
        "--new-variant", default=None, help="the variant of --new's runs (default: none), e.g. a --reaverage's"
    )
    p.add_argument("--out", default=None, help="also write the table (and FILE.json with the per-seed counts)")
    args = p.parse_args(argv)
    if any(n < 1 for n in args.at):
        p.error(f"--at: {args.at} has a count below 1; expected measurement counts >= 1")
    recorded = bax_runs(args.recorded, args.noise, args.recorded_variant)
    new = bax_runs(args.new, args.noise, args.new_variant)
    rows, ratio_rows = compare(recorded, new, args.tol), compare_ratios(recorded, new, args.at)
    md = table(rows, args.tol) + "\n\n" + ratio_table(ratio_rows)
    print(md)
    if args.out:
        with open(args.out, "w") as fh:
            fh.write(md + "\n")
        with open(os.path.splitext(args.out)[0] + ".json", "w") as fh:
            clean = [
                {k: [None if math.isinf(x) else x for x in v] if k in ("recorded", "new") else v for k, v in r.items()}
                for r in rows
            ]  # never: null (JSON has no infinity)
            json.dump(
                dict(
                    recorded=args.recorded,
                    new=args.new,
                    noise=args.noise,
                    tol=args.tol,
                    rows=clean,
                    ratio_rows=ratio_rows,
                ),
                fh,
                indent=1,
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
