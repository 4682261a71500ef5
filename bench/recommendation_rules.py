"""How recorded BAX runs would have done had they recommended by another rule over their estimates' minimisers.

A rule maps the minimisers a run recorded (``estimate_argmin``, one per estimate, with the measurement count it
was made at) to the controls it recommends after ``n`` measurements. The minimisers do not depend on the rule
(the recommendation never feeds a suggestion), so each rule's curve is exact: the true objective at its
recommendations, no model and no refit. The half-life average is the default (``BAXConfig.estimate_halflife``);
the others are robust or adaptive alternatives:

- ``halflife``: the recency-weighted mean (``h`` measurements; :func:`multipoint.optimiser.bax.recency_weighted_mean`);
- ``proportional``: the same with a half-life of ``c`` times the measurements so far (at least 10);
- ``suffix``: the plain mean over the last fraction ``f`` of the measurements so far (suffix averaging);
- ``median``: the recency-weighted median, control by control (follows a move once half the weight has moved);
- ``mode``: mean shift from the weighted mean, Gaussian kernel of width ``b`` in the unit box: the densest
  cluster of recent minimisers rather than their blend;
- ``restart``: the half-life average restarted when the last ``m`` minimisers all lie farther than ``d`` (unit
  box) from the recommendation before them (a move that persists, not jitter).

Prints, per cell and rule, the measurements to stay within 5% of the optimum (median), the seeds within 5% at
150 and 200 measurements and the seeds late at 150; ``--out`` keeps the same as JSON with every seed's figure.

    python bench/recommendation_rules.py bench/results/cells_20261225/lcls-nn_noise0.1_maxstep005_seeds0-39_hl40.json \
        --noise 0.1 --variant hl40
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import os
import sys
from typing import Callable

import numpy as np
import torch
from torch import Tensor

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from multipoint.optimiser.bax import recency_weighted_mean  # noqa: E402
from multipoint.optimiser.bax import recency_weights as _weights  # noqa: E402

# (argmins (E, dc) in the unit box, made at steps (E,), n, params) -> recommended unit-box controls (dc,)
Rule = Callable[[Tensor, Tensor, float], Tensor]


def halflife_rule(h: float) -> Rule:
    return lambda U, steps, n: recency_weighted_mean(list(zip(steps.tolist(), U)), int(n), h)[0]


def proportional_rule(c: float) -> Rule:
    return lambda U, steps, n: halflife_rule(max(10.0, c * n))(U, steps, n)


def suffix_rule(f: float) -> Rule:
    def rule(U, steps, n):
        w = ((steps <= n) & (steps >= n * (1 - f))).double()
        return (w[:, None] * U).sum(0) / w.sum()

    return rule


def median_rule(h: float) -> Rule:
    def rule(U, steps, n):
        w = _weights(steps, n, h)
        v, order = U.sort(0)  # (E, dc) each column sorted
        cum = w[order].cumsum(0)  # (E, dc)
        k = (cum >= cum[-1] / 2).double().argmax(0)  # first index at half the weight, per column
        return v.gather(0, k[None])[0]

    return rule


def mode_rule(h: float, b: float) -> Rule:
    def rule(U, steps, n):
        w = _weights(steps, n, h)
        x = (w[:, None] * U).sum(0) / w.sum()
        for _ in range(30):
            k = w * torch.exp(-0.5 * ((U - x) ** 2).sum(1) / b**2)
            if float(k.sum()) < 1e-300:
                break
            x = (k[:, None] * U).sum(0) / k.sum()
        return x

    return rule


def restart_rule(h: float, d: float, m: int) -> Rule:
    def rule(U, steps, n):
        idx = (steps <= n).nonzero().flatten().tolist()
        start = 0
        for t in range(m, len(idx)):
            seg = idx[start : t - m + 1]
            if not seg:
                continue
            w = _weights(steps[seg], float(steps[idx[t - m]]), h)
            before = (w[:, None] * U[seg]).sum(0) / w.sum()
            if all(float((U[idx[s]] - before).norm()) > d for s in range(t - m + 1, t + 1)):
                start = t - m + 1
        seg = idx[start:]
        w = _weights(steps[seg], n, h)
        return (w[:, None] * U[seg]).sum(0) / w.sum()

    return rule


def default_rules() -> dict[str, Rule]:
    """The rules compared in bench/results (the first is the default)."""
    rules = {f"halflife h={h:g}": halflife_rule(h) for h in (40, 20, 60, 80)}
    rules.update({f"proportional c={c:g}": proportional_rule(c) for c in (0.2, 0.3, 0.4)})
    rules.update({f"suffix f={f:g}": suffix_rule(f) for f in (0.3, 0.5, 0.7)})
    rules.update({f"median h={h:g}": median_rule(h) for h in (20, 40)})
    rules.update(
        {f"mode h={h:g} b={b:g}": mode_rule(h, b) for h, b in itertools.product((20, 40, 80), (0.05, 0.1, 0.2))}
    )
    rules.update(
        {f"restart d={d:g} m={m}": restart_rule(40, d, m) for d, m in itertools.product((0.1, 0.2), (2, 3, 4))}
    )
    return rules


def curve(run: dict, rule: Rule, problem) -> list[float]:
    """True objective over the optimum at the rule's recommendation after each of ``run``'s estimates."""
    lo, hi = problem.domain.control_bounds
    argmins = torch.tensor(run["estimate_argmin"], dtype=torch.float64)
    if argmins.ndim != 2 or argmins.shape[1] != lo.shape[0]:
        raise ValueError(
            f"run {run['key']}: estimate_argmin has shape {tuple(argmins.shape)}, expected (estimates, {lo.shape[0]})"
        )
    U = (argmins - lo) / (hi - lo)
    steps = torch.tensor(run["measurements"], dtype=torch.float64)
    rec = torch.stack([rule(U, steps, float(n)) for n in run["measurements"]])
    return (problem.true_objective(lo + (hi - lo) * rec) / float(problem.optimum.value)).tolist()


def compare(runs: dict, rules: dict[str, Rule], tol: float = 0.05, at: tuple[int, ...] = (150, 200)) -> list[dict]:
    """Per rule: the seeds' measurements to stay within ``tol`` (``inf``: never), the median and the seeds within
    ``tol`` at each count of ``at``. ``runs``: the BAX runs of one problem, by seed."""
    from paper import RunSpec, make_benchmark_problem
    from paper_outputs import measurements_to

    first = next(iter(runs.values()))
    problem = make_benchmark_problem(RunSpec(**first["spec"]))
    rows = []
    try:
        for name, rule in rules.items():
            stay, within = {}, {n: [] for n in at}
            for seed, run in sorted(runs.items()):
                ratio = curve(run, rule, problem)
                stay[seed] = measurements_to(dict(measurements=run["measurements"], ratio=ratio), tol)["stay"]
                for n in at:
                    i = int(np.searchsorted(run["measurements"], n, side="right")) - 1
                    if i >= 0 and ratio[i] <= 1 + tol:
                        within[n].append(seed)
            median = float(np.quantile(list(stay.values()), 0.5, method="inverted_cdf"))
            late = sorted(s for s, v in stay.items() if v > min(at))
            rows.append(
                dict(rule=name, median=median, within={n: len(v) for n, v in within.items()}, late=late, stay=stay)
            )
    finally:
        problem.close()
    return rows


def table(rows: list[dict], n_seeds: int) -> str:
    at = list(rows[0]["within"])
    head = (
        "| rule | to stay within 5%: median | "
        + " | ".join(f"within 5% at {n}" for n in at)
        + " | stay within 5% only after {} (or never) |".format(at[0])
    )
    lines = [head, "|" + "---|" * (3 + len(at))]
    for r in rows:
        med = "never" if math.isinf(r["median"]) else f"{r['median']:g}"
        counts = " | ".join(f"{r['within'][n]}/{n_seeds}" for n in at)
        late = ", ".join(f"{s} ({'never' if math.isinf(r['stay'][s]) else int(r['stay'][s])})" for s in r["late"])
        lines.append(f"| {r['rule']} | {med} | {counts} | {late} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    from paired_seeds import bax_runs

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("records", nargs="+", help="output files of bench/paper.py with the runs' estimate_argmin")
    p.add_argument("--noise", type=float, required=True, help="the cell's relative noise")
    p.add_argument("--variant", default=None, help="the runs' variant (default: none)")
    p.add_argument("--out", default=None, help="JSON file for every rule's per-seed figures")
    args = p.parse_args(argv)
    runs = bax_runs(args.records, args.noise, args.variant)
    if not runs:
        p.error(f"no BAX runs of variant {args.variant!r} at noise {args.noise} in {args.records}")
    problems = sorted({k[0] for k in runs})
    out = {}
    for problem in problems:
        cell = {seed: r for (prob, seed), r in runs.items() if prob == problem}
        missing = [s for s, r in cell.items() if not r.get("estimate_argmin")]
        if missing:
            p.error(f"{problem}: runs of seeds {missing} have no estimate_argmin (recorded before it was kept)")
        rows = compare(cell, default_rules())
        print(f"\n{problem}, noise {args.noise:g}, {len(cell)} seeds\n\n{table(rows, len(cell))}")
        out[problem] = rows
    if args.out:
        with open(args.out, "w") as fh:
            json.dump(dict(records=args.records, noise=args.noise, variant=args.variant, cells=out), fh, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
