"""Recorded BAX runs judged by what their procedure measures, next to the benchmark's truth.

The virtual objective of an emittance problem (the adaptive quad scan and its fit) run on the problem's
noise-free beam sizes is the value the optimiser can learn at best: its **procedure truth**. On
``emittance-lcls-sim`` it is the benchmark's truth (the simulator's emittance and that fit agree to 0.1%: the
test's oracle); on
``emittance-lcls-nn`` the benchmark's truth is another procedure on the surrogate (a fixed dense scan and its
fit), and the two differ by 1-3% near the optimum. For each recorded BAX run (``bench/paper.py`` outputs), this
script evaluates the procedure truth at every recommended controls, divides by the procedure's own optimum, and
counts what the paper tables count by both truths: the measurements from which the recommendation stays within
``--tol``, the seeds that never do, and the seeds within it at ``--at``.

The procedure's optimum: the virtual objective's own minimiser on the noise-free sizes (``execute``, as on a
posterior sample), then the best of a 7^3 grid spanning +-8% of the box around it. (A LUME network's problem
defines its truth by the machine-side adaptive scan on noise-free sizes, ``nn_truth.adaptive_truth_minimum``;
this is the optimiser's own imitation of that scan, the one its posterior samples run.)

    python bench/procedure_truth.py --record FILE.json [FILE2.json ...] [--tol 0.05] [--at 150 200] [--out F.md]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from estimate_calibration import noise_free  # noqa: E402
from paper import RunSpec, make_benchmark_problem  # noqa: E402
from paper_outputs import measurements_to, on_grid, print_and_save, quartiles  # noqa: E402


def procedure_optimum(problem) -> tuple[torch.Tensor, float]:
    """The controls ``(dc,)`` and value of the virtual objective's minimum on the noise-free observables."""
    exact, vo = noise_free(problem), problem.virtual_objective
    if exact is None:
        raise ValueError(f"problem {problem.name!r}: no noise-free observables known (an emittance simulator has them)")
    ex = vo.execute(exact, problem.domain, seed=0)
    best, value = ex.best_controls[0], float(ex.best_values[0])
    axis = torch.linspace(-1.0, 1.0, 7, dtype=torch.float64)
    grid = torch.cartesian_prod(*[axis] * problem.domain.dc).reshape(-1, problem.domain.dc)
    lo, hi = problem.domain.control_bounds
    around = torch.minimum(torch.maximum(best + 0.08 * grid * (hi - lo), lo), hi)
    with torch.no_grad():
        vals = vo.evaluate(exact, around[None])[0]
    vals = torch.where(torch.isfinite(vals), vals, torch.full_like(vals, math.inf))
    i = int(vals.argmin())
    if float(vals[i]) < value:
        best, value = around[i], float(vals[i])
    return best, value


def procedure_ratios(problem, controls: torch.Tensor, optimum: float) -> list[float]:
    """The procedure truth at controls ``(T, dc)`` over ``optimum`` (NaN where the procedure fails)."""
    with torch.no_grad():
        vals = problem.virtual_objective.evaluate(noise_free(problem), controls.reshape(1, -1, problem.domain.dc))[0]
    return (vals / optimum).tolist()


def judge(runs: list[dict], tol: float, at: list[int]) -> list[dict]:
    """Per problem of the BAX ``runs``: both truths' counts, and each run's procedure curve."""
    out = []
    for name in sorted({r["spec"]["problem"] for r in runs}):
        mine = [r for r in runs if r["spec"]["problem"] == name]
        problem = make_benchmark_problem(RunSpec(**mine[0]["spec"]))
        try:
            controls, value = procedure_optimum(problem)
            rows = []
            for r in mine:
                ratio = procedure_ratios(problem, torch.tensor(r["estimate_controls"], dtype=torch.float64), value)
                rows.append((r, {**r, "ratio": ratio}))
            true_opt = float(problem.optimum.value)
            out.append(
                dict(
                    problem=name,
                    seeds=[int(r["spec"]["seed"]) for r in mine],
                    procedure_optimum=dict(
                        controls=controls.tolist(), value=value, over_truth_optimum=value / true_opt
                    ),
                    truth=_counts([a for a, _ in rows], tol, at),
                    procedure=_counts([b for _, b in rows], tol, at),
                    procedure_ratio=[b["ratio"] for _, b in rows],
                )
            )
        finally:
            problem.close()
    return out


def _counts(runs: list[dict], tol: float, at: list[int]) -> dict:
    stays = [measurements_to(r, tol)["stay"] for r in runs]
    budget = max(int(r["spec"]["budget"]) for r in runs)
    within = {str(n): int(sum(on_grid(r, budget)[n - 1] <= 1 + tol for r in runs)) for n in at}
    return dict(stay=quartiles(stays), never=int(sum(math.isinf(s) for s in stays)), within_at=within, n=len(runs))


def markdown(rows: list[dict], tol: float, at: list[int]) -> str:
    pct = int(round(100 * tol))
    head = f"| problem | truth | seeds | stays within {pct}%: median [q25, q75] | never |"
    head += "".join(f" within at {n} |" for n in at)
    lines = [head, "|" + "---|" * (5 + len(at))]
    for row in rows:
        for which in ("truth", "procedure"):
            c = row[which]
            q25, q50, q75 = ("never" if math.isinf(v) else f"{v:g}" for v in c["stay"])
            label = "benchmark's" if which == "truth" else "procedure's"
            cells = "".join(f" {c['within_at'][str(n)]}/{c['n']} |" for n in at)
            lines.append(f"| {row['problem']} | {label} | {c['n']} | {q50} [{q25}, {q75}] | {c['never']} |{cells}")
    for row in rows:
        po = row["procedure_optimum"]
        lines.append("")
        lines.append(
            f"{row['problem']}: the procedure's optimum at {np.round(po['controls'], 4).tolist()}, "
            f"{po['over_truth_optimum']:.4f} x the benchmark's optimum value"
        )
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--record", nargs="+", required=True, help="bench/paper.py output files")
    p.add_argument("--tol", type=float, default=0.05)
    p.add_argument("--at", type=int, nargs="+", default=[150, 200])
    p.add_argument("--out", default=None, help="write the table here (and the numbers to the same name .json)")
    args = p.parse_args(argv)
    runs = []
    for f in args.record:
        with open(f) as fh:
            runs += [r for r in json.load(fh)["runs"] if r["spec"]["algorithm"] == "bax"]
    if not runs:
        p.error(f"--record {args.record}: no BAX runs in these files")
    rows = judge(runs, args.tol, args.at)
    text = markdown(rows, args.tol, args.at)
    print_and_save(text, args.out, vars(args), rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
