"""Failure-aware Multipoint-BAX: the feasibility model on vs off, on problems with and without failures.

For every (problem, seed, arm) one Multipoint-BAX run of ``--measurements`` measurements, the estimate refreshed
after every measurement; ``on`` is the default (``BAXConfig.feasibility.enabled``), ``off`` the same with the
feasibility model disabled (the optimiser as it was before it: failures are left out of the model and
nothing else), ``unmasked`` the feasibility model on but the virtual objective's scans run over every setting
on the samples (``feasibility.mask_virtual=false``: the samples' values where nothing can be measured are the
model's extrapolation). Per run:

- the share of model-based measurements (every one after the initial random design) that failed;
- measurements until the true objective at the recommended controls stays within 5% of the optimum to the end
  of the run (``inf``: never), and its ratio to the optimum at the end.

The summary gives, per problem and arm, the median share failed, the median measurements-to-5% (a seed that
never got there counts as infinite) and the median final ratio. ``toy-parabola`` has no failures: there the
arms must be identical, measurement for measurement (the model stays inactive), which the summary checks.

Run (one process, one thread, niced; about 20 minutes for the defaults)::

    OMP_NUM_THREADS=1 nice -n 10 python bench/feasibility.py --problems toy-cutoff toy-parabola --seeds 10

Writes ``bench/results/feasibility.json`` (settings, every run, the summary) and ``feasibility_table.md``;
results already in the JSON are kept and not run again (``--name`` picks other files).
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from pathlib import Path

import torch

OUT = Path(__file__).resolve().parent / "results"


def stays_within(steps: list[int], ratios: list[float], tol: float) -> float:
    """The first measurement count from which every ratio to the end is within ``1 + tol`` (``inf``: never)."""
    at = math.inf
    for s, r in zip(reversed(steps), reversed(ratios)):
        if r <= 1 + tol:
            at = s
        else:
            break
    return at


def run_one(problem_name: str, seed: int, arm: str, n: int, options: dict, bax: dict) -> dict:
    from multipoint.contract.registry import make_problem
    from multipoint.optimiser.bax import BAXConfig, MultipointBAX

    problem = make_problem(problem_name, **{**options, "seed": seed})
    arm_settings = {"enabled": arm != "off", **({"mask_virtual": False} if arm == "unmasked" else {})}
    cfg = BAXConfig.model_validate({**bax, "seed": seed, "feasibility": {**bax.get("feasibility", {}), **arm_settings}})
    solver = MultipointBAX.for_problem(problem, cfg)
    kinds, p_success = [], []

    class Steps:
        def on_step(self, report):
            kinds.append(report.info.kind)
            p_success.append(report.info.p_success)

    t0 = time.perf_counter()
    res = solver.run(problem, n, [Steps()])
    seconds = time.perf_counter() - t0
    failed = (~torch.isfinite(res.Y).all(-1)).tolist()
    model_based = [f for f, k in zip(failed, kinds) if k != "initial"]
    opt = float(problem.optimum.value)
    steps = [s for s, _ in res.estimates]
    ratios = (problem.true_objective(torch.stack([e.controls for _, e in res.estimates])) / opt).tolist()
    return dict(
        problem=problem_name,
        seed=seed,
        arm=arm,
        n=n,
        feasibility=cfg.feasibility.model_dump(),
        seconds=seconds,
        kinds=kinds,
        failed=failed,
        p_success=p_success,
        n_model_based=len(model_based),
        n_model_based_failed=int(sum(model_based)),
        share_model_based_failed=sum(model_based) / max(len(model_based), 1),
        steps=steps,
        ratios=ratios,
        to_5pct=stays_within(steps, ratios, 0.05),
        final_ratio=ratios[-1],
        points=res.X.tolist(),
    )


def summarise(runs: list[dict]) -> list[dict]:
    rows = []
    for problem in sorted({r["problem"] for r in runs}):
        for arm in ("off", "unmasked", "on"):
            rs = [r for r in runs if r["problem"] == problem and r["arm"] == arm]
            if not rs:
                continue
            rows.append(
                dict(
                    problem=problem,
                    arm=arm,
                    seeds=sorted(r["seed"] for r in rs),
                    median_share_failed=statistics.median(r["share_model_based_failed"] for r in rs),
                    mean_share_failed=statistics.fmean(r["share_model_based_failed"] for r in rs),
                    median_to_5pct=statistics.median(r["to_5pct"] for r in rs),
                    seeds_within_5pct=sum(math.isfinite(r["to_5pct"]) for r in rs),
                    median_final_ratio=statistics.median(r["final_ratio"] for r in rs),
                    median_seconds=statistics.median(r["seconds"] for r in rs),
                )
            )
        on = {r["seed"]: r for r in runs if r["problem"] == problem and r["arm"] == "on"}
        off = {r["seed"]: r for r in runs if r["problem"] == problem and r["arm"] == "off"}
        both = sorted(set(on) & set(off))
        if both:
            rows[-1]["identical_to_off"] = [s for s in both if on[s]["points"] == off[s]["points"]]
    return rows


def table(rows: list[dict], settings: dict) -> str:
    lines = [
        "# Failure-aware Multipoint-BAX: feasibility model on vs off",
        "",
        f"`bench/feasibility.py`, {settings['measurements']} measurements per run, BAX settings "
        f"`{json.dumps(settings['bax'])}` (the rest default). 'failed': the share of model-based measurements "
        "(after the initial random design) that failed, median [mean] over seeds; 'to 5%': measurements "
        "until the true objective at the recommended controls stays within 5% of the optimum (median over "
        "seeds, a seed that never got there counts as never).",
        "",
        "| problem | arm | seeds | failed: median [mean] | to 5%: median | seeds within 5% | final ratio (median) "
        "| s per run |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        to5 = "never" if math.isinf(r["median_to_5pct"]) else f"{r['median_to_5pct']:g}"
        lines.append(
            f"| {r['problem']} | {r['arm']} | {len(r['seeds'])} | {100 * r['median_share_failed']:.1f}% "
            f"[{100 * r['mean_share_failed']:.1f}%] | {to5} | {r['seeds_within_5pct']} | "
            f"{r['median_final_ratio']:.4f} | {r['median_seconds']:.0f} |"
        )
        if "identical_to_off" in r:
            lines.append(f"| | | | on == off, measurement for measurement, on seeds {r['identical_to_off']} | | | | |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--problems", nargs="+", default=["toy-cutoff", "toy-parabola"])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument(
        "--arms",
        nargs="+",
        default=["off", "on"],
        choices=["off", "unmasked", "on"],
        help="off: no feasibility model; on: the default (the virtual objective sees unmeasurable "
        "settings as failed); unmasked: the feasibility model on, the samples' scans unmasked",
    )
    ap.add_argument("--measurements", type=int, default=60)
    ap.add_argument("--options", default="{}", help="JSON problem options (every problem)")
    ap.add_argument("--bax", default='{"n_samples": 16, "n_features": 512}', help="JSON BAXConfig fields, both arms")
    ap.add_argument("--name", default="feasibility")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    settings = dict(measurements=args.measurements, bax=json.loads(args.bax), options=json.loads(args.options))
    out = OUT / f"{args.name}.json"
    runs = json.loads(out.read_text())["runs"] if out.exists() else []
    done = {(r["problem"], r["seed"], r["arm"]) for r in runs}
    for seed in range(args.first_seed, args.first_seed + args.seeds):
        for problem in args.problems:
            for arm in args.arms:
                if (problem, seed, arm) in done:
                    continue
                r = run_one(problem, seed, arm, args.measurements, settings["options"], settings["bax"])
                runs.append(r)
                print(
                    f"{problem} seed {seed} {arm}: failed {r['n_model_based_failed']}/{r['n_model_based']}, "
                    f"to 5% {r['to_5pct']}, final {r['final_ratio']:.4f}, {r['seconds']:.0f} s",
                    flush=True,
                )
                rows = summarise(runs)
                OUT.mkdir(exist_ok=True)
                out.write_text(json.dumps(dict(settings=settings, runs=runs, summary=rows), indent=1))
                (OUT / f"{args.name}_table.md").write_text(table(rows, settings))
    print(table(summarise(runs), settings))
    return 0


if __name__ == "__main__":
    sys.exit(main())
