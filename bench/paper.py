"""The paper's simulation benchmark (section 4, figures 6-7): Multipoint-BAX vs BO vs Nelder-Mead.

For every (problem, noise level, seed, algorithm) one run is made; the metric is the paper's: the
ground-truth objective at the algorithm's current best controls divided by the true optimum, against the
number of observable (beam-size) measurements spent. Multipoint-BAX's best controls are its estimate's
recommended controls (:meth:`MultipointBAX.estimate`, refreshed every ``--bax-estimate-every``
measurements: a recency-weighted mean of the argmins found so far, ``estimate_halflife``); the
baselines' are the best *measured* so far (:mod:`multipoint.baselines`).

Runs are independent and go through Dask: a local cluster on 127.0.0.1 by default, or an existing one with
``--scheduler ADDRESS``. Results are written as they arrive, so an interrupted benchmark keeps what it has:

- ``<out>/<name>.json``: settings, every run's curve, and the summary;
- ``<out>/<name>_table.md``: measurements needed to get within 10% and 5% of the optimum (median, quartiles),
  and the same by the paper's plotting convention (the running best of the true objective, an oracle);
- ``<out>/<name>_fig6_<problem>_noise<level>.png``: mean and 2-sigma standard error of all algorithms, and a
  magnified view of Multipoint-BAX (the paper's figure 6, without its beam-size-error axis);
- ``<out>/<name>_fig7_<problem>.png``: the same curves per noise level (the paper's figure 7).

``--compare-observable`` runs Multipoint-BAX with the model of sigma and of sigma^2 instead (both
emittance observables) and reports which reached the optimum sooner.

Examples::

    python bench/paper.py --quick --out /tmp/q           # CI smoke test: a toy problem, seconds
    python bench/paper.py --problems emittance-lcls-sim --noise 0.1 --seeds 8
    python bench/paper.py --seeds 40 --noise 0.05 0.1 0.3 --scheduler tcp://10.0.0.5:8786
    python bench/paper.py --reestimate bench/results/lcls-sim_noise0.1_bax200_seeds6-9.json \
        --bax-config '{"estimate_samples": 128}' --variant est128 --name est128  # same measurements
    python bench/paper.py --reaverage bench/results/paper.json --halflife 0 --variant argmin --name argmin
    python bench/paper.py --merge bench/results/paper.json redo.json --relabel redo=default --name paper
        # a re-run made with --variant redo takes the place of the default runs with the same seeds
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
import warnings
from dataclasses import dataclass, field, asdict

import numpy as np

TOLERANCES = (0.10, 0.05)
CHECKPOINTS = (50, 100, 200)  # measurements at which the mean curve (the paper's figures) is tabulated
# problems whose noise option is an absolute std rather than the emittance problems' relative beam-size noise
ABSOLUTE_NOISE_OPTION = {"toy-parabola": "noise_std", "toy-resonance": "noise_std"}
ALGORITHMS = ("bax", "bo", "nm")
LABELS = {"bax": "Multipoint-BAX", "bo": "BO (GP-UCB)", "nm": "Nelder-Mead"}
COLOURS = {"bax": "tab:blue", "bo": "tab:orange", "nm": "tab:green"}


@dataclass
class RunSpec:
    """One benchmark run: which algorithm on which problem, noise, seed and budget (in measurements)."""

    algorithm: str
    problem: str
    noise: float
    seed: int
    budget: int
    observable: str | None = None  # "sigma"/"sigma2" for emittance problems, None: the problem's default
    bax: dict = field(default_factory=dict)  # n_samples, n_initial, estimate_every, minimiser settings
    variant: str | None = None  # a name for non-default BAX settings (--bax-config), kept apart in tables

    @property
    def key(self) -> str:
        label = variant_label(asdict(self))
        return f"{self.algorithm}{'/' + label if label else ''}/{self.problem}/noise={self.noise:g}/seed={self.seed}"


def variant_label(spec: dict) -> str | None:
    """What tells runs of one algorithm apart in tables and figures: the observable and the variant name."""
    parts = [p for p in (spec.get("observable"), spec.get("variant")) if p]
    return "+".join(parts) or None


def make_benchmark_problem(spec: RunSpec):
    """The problem of ``spec``; its noise stream is seeded by the run seed (each seed sees other noise)."""
    from multipoint.registry import make_problem

    options = {ABSOLUTE_NOISE_OPTION.get(spec.problem, "relative_noise"): spec.noise, "seed": 10_000 + spec.seed}
    if spec.observable is not None:
        options["observable"] = spec.observable
    mc = spec.bax.get("minimiser")
    if spec.algorithm == "bax" and mc:
        from multipoint.virtual import MinimiserConfig

        options["minimiser"] = MinimiserConfig(**mc)
    return make_problem(spec.problem, **options)


def bax_config(spec: RunSpec):
    """The :class:`BAXConfig` of a BAX run spec."""
    from multipoint.bax import BAXConfig

    return BAXConfig.model_validate({**spec.bax.get("config", {}), "seed": spec.seed,
                                     "n_initial": spec.bax.get("n_initial", 10),
                                     "n_samples": spec.bax.get("n_samples", 32)})


def bax_curve(problem, estimates: list, X, Y) -> tuple[list, list, dict]:
    """A BAX run's curve from its estimates ``[(measurements, Estimate)]``, and what else its record keeps."""
    import torch

    opt = float(problem.optimum.value)
    steps = [s for s, _ in estimates]
    controls = torch.stack([e.controls for _, e in estimates]) if steps else torch.empty(0, problem.domain.dc)
    true = problem.true_objective(controls).tolist() if steps else []
    argmins = [e.argmin.tolist() for _, e in estimates]
    extra = dict(n_failed_measurements=int((~torch.isfinite(Y).all(-1)).sum()), estimate_controls=controls.tolist(),
                 estimate_argmin=argmins,  # each estimate's own minimiser: what the recommendations average
                 estimate_objective_mean=[e.objective_mean / opt for _, e in estimates],
                 # every measurement, so estimates can be studied again offline on the same data (NaN: failed)
                 points=X.tolist(), values=Y.tolist())
    return steps, true, extra


# BAX settings that change only the estimate, never the next suggestion: what a replay may vary
ESTIMATE_ONLY = ("estimate_samples", "estimate_risk", "estimate_halflife")


def recorded_measurements(run: dict):
    """A BAX record's measurements: joint points ``X (n, d)`` and observables ``Y (n, m)`` (NaN: failed).

    float64, as measured: float32 would move a setting at a bound just outside it.
    """
    import torch

    if "points" not in run:
        where = (f"derived from run {run['reaverage_of']}: use the file that holds that one" if "reaverage_of" in run
                 else "recorded before they were kept")
        raise ValueError(f"run {run['key']}: no recorded measurements ({where})")
    return torch.tensor(run["points"], dtype=torch.float64), torch.tensor(run["values"], dtype=torch.float64)


def replay_one(run: dict, update: dict, variant: str | None) -> dict:
    """A recorded BAX run's curve with other estimate settings ``update``, on the run's own measurements.

    The estimate never feeds the next suggestion, so the run would have measured exactly the same points
    with these settings; replaying the measurements through the same sequence of fits (same seeds, same warm
    starts) and estimating where the run did gives the curve it would have had. With ``update = {}`` this
    reproduces the recorded curve.
    """
    import torch

    from multipoint.bax import MultipointBAX
    from multipoint.runtime import keep_freed_memory

    torch.set_num_threads(1)
    keep_freed_memory()
    t0 = time.perf_counter()
    bad = sorted(set(update) - set(ESTIMATE_ONLY))
    if bad:
        raise ValueError(f"--bax-config {bad}: a replay can only change {list(ESTIMATE_ONLY)} (the rest changes "
                         "the measurements: run the benchmark instead)")
    X, Y = recorded_measurements(run)
    spec = RunSpec(**run["spec"])
    spec.bax = {**spec.bax, "config": {**spec.bax.get("config", {}), **update}}
    spec.variant = variant
    problem = make_benchmark_problem(spec)
    bax = MultipointBAX.for_problem(problem, bax_config(spec))
    every, estimates = spec.bax.get("estimate_every", 1), []
    for step in range(X.shape[0]):  # as the run loop: a fit per step once ready, estimates where it made them
        if bax.model_ready:
            if step % every == 0:
                estimates.append((step, bax.estimate()))
            else:
                bax.fit()
        bax.observe(X[step:step + 1], Y[step:step + 1])
    estimates.append((X.shape[0], bax.estimate()))
    measurements, values, extra = bax_curve(problem, estimates, X, Y)
    opt = float(problem.optimum.value)
    problem.close()
    return run_record(spec, opt, measurements, values, t0, replay_of=run["key"], **extra)


def reaverage_one(run: dict, halflife: float, variant: str | None) -> dict:
    """A recorded BAX run's curve had it recommended the recency-weighted mean of its estimates' minimisers
    with ``halflife`` (``BAXConfig.estimate_halflife``), derived from the minimisers it recorded.

    Exact and cheap: the weights change neither the measurements nor any estimate's own minimiser, only how
    the recommendation averages them, so this needs the true objective alone (no model, no refit). Records
    made before the minimisers were kept recommended the minimiser itself: their ``estimate_controls``.
    The model's objective at the new recommendations is not known without a replay, so it is left out, and
    so are the measurements (``points``, ``values``): they are the recorded run's, ``reaverage_of``.
    """
    import torch

    from multipoint.bax import recency_weighted_mean

    t0 = time.perf_counter()
    spec = RunSpec(**run["spec"])
    spec.bax = {**spec.bax, "config": {**spec.bax.get("config", {}), "estimate_halflife": halflife}}
    spec.variant = variant
    problem = make_benchmark_problem(spec)
    argmins = torch.tensor(run.get("estimate_argmin") or run["estimate_controls"], dtype=torch.float64)
    history = list(zip(run["measurements"], argmins))
    controls = (torch.stack([recency_weighted_mean(history, n, halflife)[0] for n in run["measurements"]])
                if history else argmins)
    values = problem.true_objective(controls).tolist() if history else []
    opt = float(problem.optimum.value)
    problem.close()
    kept = {k: run[k] for k in ("n_failed_measurements",) if k in run}
    return run_record(spec, opt, run["measurements"], values, t0, reaverage_of=run["key"],
                      estimate_controls=controls.tolist(), estimate_argmin=argmins.tolist(), **kept)


def run_record(spec: RunSpec, optimum: float, measurements, values, t0: float, /, **extra) -> dict:
    """The JSON record of one run: its spec, curve (true objective / optimum per measurement count), time.

    Positional-only: a BAX run's ``extra`` has ``values`` of its own (the measured observables).
    """
    return dict(key=spec.key, spec=asdict(spec), optimum=optimum, measurements=list(measurements),
                ratio=[v / optimum for v in values], wall_time=time.perf_counter() - t0, **extra)


def run_one(spec: RunSpec) -> dict:
    """Run ``spec`` (in a Dask worker) and return its curve: measurements ``(T,)`` and true/optimum ``(T,)``."""
    import torch

    from multipoint.runtime import keep_freed_memory

    torch.set_num_threads(1)  # one run per worker process; the workers already fill the cores
    keep_freed_memory()  # Dask's workers trim the heap eagerly: a BAX step then runs about 1.8x slower
    t0 = time.perf_counter()
    problem = make_benchmark_problem(spec)
    opt = float(problem.optimum.value)
    extra: dict = {}
    if spec.algorithm == "bax":
        from multipoint.bax import MultipointBAX

        bax = MultipointBAX.for_problem(problem, bax_config(spec))
        res = bax.run(problem, spec.budget, estimate_every=spec.bax.get("estimate_every", 1))
        measurements, values, extra = bax_curve(problem, res.estimates, res.X, res.Y)
    elif spec.algorithm in ("bo", "nm"):
        from multipoint.baselines import BOConfig, NelderMeadConfig, run_bo, run_nelder_mead

        if spec.algorithm == "bo":
            curve = run_bo(problem, spec.budget, BOConfig(seed=spec.seed))
        else:
            curve = run_nelder_mead(problem, spec.budget, NelderMeadConfig(seed=spec.seed))
        measurements, values = curve.measurements.int().tolist(), curve.best_true.tolist()
        extra.update(best_measured=[v / opt for v in curve.best_measured.tolist()],
                     n_queries=len(curve.queries), n_failed_queries=sum(not q.accepted for q in curve.queries))
    else:
        raise ValueError(f"algorithm={spec.algorithm!r}: expected one of {ALGORITHMS}")
    problem.close()
    return run_record(spec, opt, measurements, values, t0, **extra)


# -- analysis ----------------------------------------------------------------------------------------------
def on_grid(run: dict, n_max: int) -> np.ndarray:
    """The run's ratio held constant between updates, on measurements ``1..n_max`` (NaN before the first)."""
    out = np.full(n_max, np.nan)
    m = np.asarray(run["measurements"], dtype=int)
    r = np.asarray(run["ratio"], dtype=float)
    for i, (n, v) in enumerate(zip(m, r)):
        end = m[i + 1] if i + 1 < len(m) else n_max + 1
        out[max(n, 1) - 1:max(min(end, n_max + 1) - 1, 0)] = v
    # a run that stopped early (Nelder-Mead converged) keeps its last value to the end of its budget
    last = min(int(run["spec"]["budget"]), n_max)
    if len(m) and m[-1] < last:
        out[m[-1] - 1:last] = r[-1]
    return out


def measurements_to(run: dict, tol: float) -> dict:
    """Measurements needed to get within ``tol`` of the optimum: ``first`` reached, and ``stay``: from when on
    the curve stays within ``tol`` to the end of the run. ``inf`` if never."""
    m = np.asarray(run["measurements"], dtype=float)
    ok = np.asarray(run["ratio"], dtype=float) <= 1 + tol
    first = float(m[ok][0]) if ok.any() else math.inf
    stay = math.inf
    if ok.any() and ok[-1]:
        bad = np.nonzero(~ok)[0]
        stay = float(m[bad[-1] + 1]) if len(bad) else float(m[0])
    return dict(first=first, stay=stay)


def quartiles(x: list[float]) -> list[float]:
    """25%, 50%, 75% quantiles (inverted CDF: ``inf`` for 'never' is ordered, not averaged)."""
    return [float(np.quantile(np.asarray(x, dtype=float), q, method="inverted_cdf")) for q in (0.25, 0.5, 0.75)]


def summarise(runs: list[dict]) -> list[dict]:
    """One row per (problem, noise, algorithm/observable): the table numbers and the median curve's crossing."""
    groups: dict[tuple, list[dict]] = {}
    for r in runs:
        s = r["spec"]
        groups.setdefault((s["problem"], s["noise"], s["algorithm"], variant_label(s)), []).append(r)
    rows, mean_curves = [], {}
    for (prob, noise, algo, obs), rs in sorted(groups.items(), key=lambda kv: tuple(str(k) for k in kv[0])):
        budget = max(int(r["spec"]["budget"]) for r in rs)
        grid = np.stack([on_grid(r, budget) for r in rs])
        with np.errstate(all="ignore"):
            median = np.where(np.isnan(grid).all(0), np.nan, np.nanmedian(np.where(np.isnan(grid), np.inf, grid), 0))
            with warnings.catch_warnings():  # columns before a run's first estimate are all NaN
                warnings.simplefilter("ignore", RuntimeWarning)
                mean = np.nanmean(grid, 0)
        row = dict(problem=prob, noise=noise, algorithm=algo, observable=obs, n_seeds=len(rs), budget=budget,
                   final_ratio_median=float(np.median([r["ratio"][-1] for r in rs if r["ratio"]] or [np.nan])),
                   wall_time_median_s=float(np.median([r["wall_time"] for r in rs])))
        for n in CHECKPOINTS:  # the paper's figures: mean and standard error over seeds of the held curve
            at = grid[:, n - 1] if n <= budget else np.full(len(rs), np.nan)
            at = at[np.isfinite(at)]
            row[f"mean_at_{n}"] = ([float(at.mean()), float(at.std(ddof=1) / math.sqrt(len(at))) if len(at) > 1
                                    else math.nan] if len(at) else [math.nan, math.nan])
        for tol in TOLERANCES:
            per = [measurements_to(r, tol) for r in rs]
            pct = int(round(tol * 100))
            row[f"stay_{pct}"] = quartiles([p["stay"] for p in per])
            row[f"first_{pct}"] = quartiles([p["first"] for p in per])
            row[f"reached_{pct}"] = sum(p["stay"] < math.inf for p in per)
            hit = np.nonzero(median <= 1 + tol)[0]
            row[f"median_curve_{pct}"] = float(hit[0] + 1) if len(hit) else math.inf
            row[f"mean_curve_{pct}"] = stays_below(mean, 1 + tol)
        rows.append(row)
        mean_curves[(prob, noise, algo, obs)] = mean
    for row in rows:  # the paper's comparison: BAX to the level BO's mean curve ends at
        bo = mean_curves.get((row["problem"], row["noise"], "bo", None))
        if row["algorithm"] == "bax" and bo is not None and np.isfinite(bo[-1]):
            level = float(bo[-1]) * (1 + 1e-12)  # the end of BO's curve counts as reaching it
            row["bo_final_mean"] = float(bo[-1])
            row["bo_final_mean_from"] = stays_below(bo, level)
            row["bax_to_bo_final_mean"] = stays_below(mean_curves[(row["problem"], row["noise"], "bax",
                                                                   row["observable"])], level)
    return rows


def stays_below(curve: np.ndarray, level: float) -> float:
    """The measurement (1-based) from which ``curve`` stays at or below ``level`` to its end (``inf``: never)."""
    miss = np.nonzero(~(curve <= level))[0]
    if len(miss) and miss[-1] == len(curve) - 1:
        return math.inf
    return float(miss[-1] + 2) if len(miss) else 1.0


def _fmt(x: float) -> str:
    return "never" if x == math.inf else f"{x:.0f}"


def _fmt_mean(mean: float, se: float) -> str:
    if math.isnan(mean):
        return "-"
    return f"{mean:.3f}" + ("" if math.isnan(se) else f" ± {se:.3f}")


def _run_files(settings: dict) -> list[str]:
    """The output files a merged output was made from, nested merges flattened, in merge order."""
    out: list[str] = []
    for entry in settings["merged"]:
        out.extend(_run_files(entry) if "merged" in entry else [entry["file"]])
    return out


def _relabels(settings: dict) -> list[list[str]]:
    """The variant renames of a merged output and of the merges it was made from, in merge order."""
    out = [r for entry in settings.get("merged", []) for r in _relabels(entry)]
    return out + settings.get("relabel", [])


def _settings_line(settings: dict) -> str:
    if "merged" not in settings:
        return f"Settings: `{json.dumps(settings, sort_keys=True)}`"
    files = list(dict.fromkeys(_run_files(settings)))
    renames = "".join(f"; variant `{old}` relabelled `{new}`" for old, new in _relabels(settings))
    return (f"Merged from {len(files)} output files (each one's settings are in the JSON's `settings`): "
            + ", ".join(f"`{f}`" for f in files) + renames)


def running_best(run: dict) -> dict:
    """``run`` with its curve replaced by the running minimum of the true objective.

    The paper's figures 6 and 7 plot "the best emittance up to that point" of the ground truth: an oracle
    view (an operator sees no true objective during a run, and a minimum over many noisy recommendations
    rewards their scatter). Shown next to this benchmark's own metric, the true objective at the current
    recommendation, so the paper's figures can be compared like for like.
    """
    return {**run, "ratio": np.fmin.accumulate(np.asarray(run["ratio"], dtype=float)).tolist()}


def _rows_table(rows: list[dict]) -> list[str]:
    lines = ["| problem | noise | algorithm | seeds | budget | within 10%: median [q25, q75] | seeds in | "
             "median curve | within 5%: median [q25, q75] | seeds in | median curve | final ratio (median) | "
             + " | ".join(f"mean at {n}" for n in CHECKPOINTS) + " |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|" + "---|" * len(CHECKPOINTS)]
    for r in rows:
        name = LABELS.get(r["algorithm"], r["algorithm"]) + (f" ({r['observable']})" if r["observable"] else "")
        cells = [r["problem"], f"{r['noise']:g}", name, str(r["n_seeds"]), str(r["budget"])]
        for pct in (10, 5):
            q1, med, q3 = r[f"stay_{pct}"]
            cells += [f"{_fmt(med)} [{_fmt(q1)}, {_fmt(q3)}]", f"{r[f'reached_{pct}']}/{r['n_seeds']}",
                      _fmt(r[f"median_curve_{pct}"])]
        cells.append(f"{r['final_ratio_median']:.4f}")
        cells += [_fmt_mean(*r[f"mean_at_{n}"]) for n in CHECKPOINTS]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def table_markdown(rows: list[dict], settings: dict, best_rows: list[dict] | None = None) -> str:
    """The markdown table of measurements needed to get within 10% / 5% of the optimum; with ``best_rows``
    (the summary of the :func:`running_best` curves) the same for the paper's plotting convention."""
    lines = ["# Measurements to get within 10% / 5% of the true optimum", "",
             "Per-seed 'stays within': the measurement count from which the true objective at the algorithm's",
             "best controls stays within the tolerance until the end of its budget; shown as median [25%, 75%]",
             "over seeds ('never' if the seed did not; quantiles by the inverted CDF, so with an even number of",
             "seeds the median is the lower middle value). 'median curve': first measurement where the",
             "median-over-seeds curve is within the tolerance. 'mean at N': the mean over seeds and its standard",
             "error at N measurements (what the paper's figures 6 and 7 plot); the mean curve's own 'stays within'",
             "is in the sentences below the table.", "",
             _settings_line(settings), "", *_rows_table(rows), "", *comparisons(rows)]
    if best_rows:
        lines += ["", "## The paper's plotting convention: the best true objective so far", "",
                  "The paper's figures plot the running minimum of the ground truth at the best controls found",
                  "so far. That is an oracle (no true objective is seen during a run) and it rewards scatter",
                  "between recommendations; the table above, the true objective at the current best controls,",
                  "is this benchmark's metric. The same runs, by the paper's convention:", "",
                  *_rows_table(best_rows), "", *comparisons(best_rows)]
    return "\n".join(lines) + "\n"


def comparisons(rows: list[dict]) -> list[str]:
    """Sentences comparing BAX with BO (median measurements to 5%), each across noise levels (the mean curve
    at the largest checkpoint every run reached) and, if run, sigma with sigma^2."""
    out = []
    by = {(r["problem"], r["noise"], r["algorithm"], r["observable"]): r for r in rows}
    for (prob, noise, algo, obs), r in by.items():
        if algo != "bax":
            continue
        bo = by.get((prob, noise, "bo", None))
        if bo is None or obs is not None:
            continue
        a, b = r["stay_5"][1], bo["stay_5"][1]
        if a < math.inf and b < math.inf:
            txt = f"{b / a:.1f}x fewer"
        elif a < math.inf:
            txt = f"more than {bo['budget'] / a:.1f}x fewer (BO's median never got within 5% in {bo['budget']})"
        else:
            txt = "not measured (BAX's median did not get within 5%)"
        out.append(f"- {prob}, noise {noise:g}: BAX median {_fmt(a)} vs BO {_fmt(b)} measurements to 5%: {txt}.")
        a, b = r["mean_curve_5"], bo["mean_curve_5"]
        if a < math.inf:
            out.append(f"  Mean curves (the paper's figures) stay within 5% from {_fmt(a)} (BAX) and {_fmt(b)} (BO)"
                       + (f": {b / a:.1f}x fewer." if b < math.inf else "."))
        if "bo_final_mean" in r:
            a, b = r["bax_to_bo_final_mean"], r["bo_final_mean_from"]
            bax_part = (f"BAX's mean curve from {_fmt(a)}: {b / a:.1f}x fewer." if a < math.inf else
                        f"BAX's mean curve does not get there in its {r['budget']}.")
            out.append(f"  BO's mean curve ends at {r['bo_final_mean']:.3f} ({bo['budget']}) and is there from "
                       f"{_fmt(b)}; {bax_part}")
    for prob in sorted({k[0] for k in by}):  # the paper's figure 7: the mean curve against the noise level
        for algo in ("bax", "bo"):
            cell = sorted((r for (p_, _, a, obs), r in by.items() if p_ == prob and a == algo and obs is None),
                          key=lambda r: r["noise"])
            n_at = max((c for c in CHECKPOINTS if all(c <= r["budget"] for r in cell)), default=None)
            if len(cell) > 1 and n_at is not None:
                vals = ", ".join(f"noise {r['noise']:g}: {_fmt_mean(*r[f'mean_at_{n_at}'])}" for r in cell)
                out.append(f"- {prob}, {LABELS[algo]}, mean ratio at {n_at} measurements by noise: {vals}.")
    for (prob, noise, algo, obs), r in by.items():
        # the emittance problems' default observable is sigma^2: a run without one counts as sigma^2
        s2 = by.get((prob, noise, "bax", "sigma2")) or by.get((prob, noise, "bax", None))
        if algo == "bax" and obs == "sigma" and s2 is not None:
            out.append(f"- {prob}, noise {noise:g}: observable sigma vs sigma^2, median to 10%: "
                       f"{_fmt(r['stay_10'][1])} vs {_fmt(s2['stay_10'][1])}; to 5%: {_fmt(r['stay_5'][1])} vs "
                       f"{_fmt(s2['stay_5'][1])}; final median ratio {r['final_ratio_median']:.4f} vs "
                       f"{s2['final_ratio_median']:.4f}.")
    return out


def plot(runs: list[dict], out: str, name: str) -> list[str]:
    """The figure-6 and figure-7 style PNGs; returns their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def band(ax, rs, colour, label, ls="-"):
        budget = max(int(r["spec"]["budget"]) for r in rs)
        g = np.stack([on_grid(r, budget) for r in rs])
        n = np.arange(1, budget + 1)
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            cnt = np.sum(~np.isnan(g), 0)
            mean = np.nanmean(g, 0)
            se = np.nanstd(g, 0) / np.sqrt(np.maximum(cnt, 1))
        ax.plot(n, mean, ls, color=colour, label=f"{label} ({len(rs)} runs)")
        ax.fill_between(n, mean - 2 * se, mean + 2 * se, color=colour, alpha=0.2, lw=0)

    paths = []
    groups: dict[tuple, dict[str, list[dict]]] = {}
    for r in runs:
        s = r["spec"]
        algo = s["algorithm"] + (f"/{variant_label(s)}" if variant_label(s) else "")
        groups.setdefault((s["problem"], s["noise"]), {}).setdefault(algo, []).append(r)
    for (prob, noise), algos in sorted(groups.items()):
        fig, (top, bottom) = plt.subplots(2, 1, figsize=(7, 7.5))
        for i, (algo, rs) in enumerate(sorted(algos.items())):
            base = algo.split("/")[0]
            colour = COLOURS.get(base, f"C{i}") if "/" not in algo else f"C{i + 3}"
            label = LABELS.get(base, base) + (f" ({algo.split('/')[1]})" if "/" in algo else "")
            band(top, rs, colour, label)
            if base == "bax":
                band(bottom, rs, colour, label)
        for ax in (top, bottom):
            ax.axhline(1.0, color="k", lw=0.8, ls=":")
            ax.set_xlabel("observable (beam-size) measurements")
            ax.set_ylabel("true objective / true optimum")
            ax.legend(fontsize=8)
        top.set_xscale("log")
        top.set_title(f"{prob}, noise {noise:g}: at the current best controls (mean, 2 s.e.)")
        bottom.set_title("Multipoint-BAX, magnified")
        fig.tight_layout()
        p = os.path.join(out, f"{name}_fig6_{prob}_noise{noise:g}.png")
        fig.savefig(p, dpi=90)
        plt.close(fig)
        paths.append(p)
    for prob in sorted({k[0] for k in groups}):
        fig, ax = plt.subplots(figsize=(7, 4.5))
        noises = sorted(k[1] for k in groups if k[0] == prob)
        styles = ["-", "--", ":", "-."]
        for j, noise in enumerate(noises):
            for algo, rs in sorted(groups[(prob, noise)].items()):
                if "/" in algo:  # variants are compared in figure 6; here each algorithm's default per noise
                    continue
                band(ax, rs, COLOURS.get(algo, "C4"), f"{LABELS.get(algo, algo)}, noise {noise:g}",
                     styles[j % len(styles)])
        ax.axhline(1.0, color="k", lw=0.8, ls=":")
        ax.set_xscale("log")
        ax.set_xlabel("observable (beam-size) measurements")
        ax.set_ylabel("true objective / true optimum")
        ax.set_title(f"{prob}: robustness to noise")
        ax.legend(fontsize=7)
        fig.tight_layout()
        p = os.path.join(out, f"{name}_fig7_{prob}.png")
        fig.savefig(p, dpi=90)
        plt.close(fig)
        paths.append(p)
    return paths


def write_outputs(runs: list[dict], settings: dict, out: str, name: str, figures: bool = True) -> dict:
    """Write the JSON (runs and summary), the table and (optionally) the figures; returns the file paths."""
    os.makedirs(out, exist_ok=True)
    rows = summarise(runs) if runs else []
    best_rows = summarise([running_best(r) for r in runs]) if runs else []
    paths = dict(json=os.path.join(out, f"{name}.json"), table=os.path.join(out, f"{name}_table.md"))
    with open(paths["table"], "w") as fh:
        fh.write(table_markdown(rows, settings, best_rows))
    paths["figures"] = plot(runs, out, name) if (figures and runs) else []
    with open(paths["json"], "w") as fh:
        json.dump(dict(settings=settings, summary=rows, summary_running_best=best_rows,
                       runs=sorted(runs, key=lambda r: r["key"]),
                       files=paths), fh, allow_nan=True)
    return paths


# -- driver ------------------------------------------------------------------------------------------------
def build_specs(args) -> list[RunSpec]:
    """Every run of the requested grid, cheapest first within each seed so early results cover all algorithms."""
    bax = dict(n_samples=args.bax_samples, n_initial=args.bax_initial, estimate_every=args.bax_estimate_every)
    if args.bax_config:
        bax["config"] = json.loads(args.bax_config)
    if args.bax_minimiser:
        c, s, st = (int(v) for v in args.bax_minimiser.split(","))
        bax["minimiser"] = dict(n_candidates=c, n_starts=s, steps=st)
    specs = []
    for seed in range(args.seed_offset, args.seed_offset + args.seeds):
        for prob in args.problems:
            for noise in args.noise:
                if args.compare_observable:
                    for obs in ("sigma", "sigma2"):
                        specs.append(RunSpec("bax", prob, noise, seed, args.bax_budget, obs, bax, args.variant))
                    continue
                for algo in args.algorithms:
                    budget = args.bax_budget if algo == "bax" else args.baseline_budget
                    obs = args.observable if algo == "bax" else None
                    specs.append(RunSpec(algo, prob, noise, seed, budget, obs, bax if algo == "bax" else {},
                                         args.variant if algo == "bax" else None))
    return specs


def parse(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="smoke test: toy-parabola, 2 seeds, tiny budgets")
    p.add_argument("--problems", nargs="+", default=["emittance-lcls-sim", "emittance-lcls-nn"])
    p.add_argument("--noise", nargs="+", type=float, default=[0.05, 0.1, 0.3],
                   help="relative beam-size noise (absolute noise_std for the toy problems)")
    p.add_argument("--seeds", type=int, default=40)
    p.add_argument("--seed-offset", type=int, default=0)
    p.add_argument("--algorithms", nargs="+", choices=ALGORITHMS, default=list(ALGORITHMS))
    p.add_argument("--bax-budget", type=int, default=200)
    p.add_argument("--baseline-budget", type=int, default=3000)
    p.add_argument("--bax-initial", type=int, default=10)
    p.add_argument("--bax-samples", type=int, default=32)
    p.add_argument("--bax-estimate-every", type=int, default=1)
    p.add_argument("--bax-minimiser", default=None, metavar="CANDIDATES,STARTS,STEPS",
                   help="cheaper virtual-objective minimiser, e.g. 128,2,10 (default: the problem's)")
    p.add_argument("--bax-config", default=None, metavar="JSON",
                   help='further BAXConfig fields, e.g. \'{"estimate_risk": 2, "model": {"noise": "relative"}}\'')
    p.add_argument("--variant", default=None, help="name of the --bax-config settings in keys, tables, figures")
    p.add_argument("--compare-observable", action="store_true", help="BAX with sigma vs sigma^2 observables")
    p.add_argument("--observable", choices=("sigma", "sigma2", "log_sigma"), default=None,
                   help="observable of the emittance problems for every BAX run (default: the problem's, sigma2)")
    p.add_argument("--scheduler", default=None, help="address of an existing Dask scheduler")
    p.add_argument("--workers", type=int, default=2, help="local cluster worker processes")
    p.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "results"))
    p.add_argument("--name", default=None, help="file name stem (default: 'quick' or 'paper')")
    p.add_argument("--no-figures", action="store_true")
    p.add_argument("--reestimate", nargs="+", default=None, metavar="JSON",
                   help="replay the BAX runs of earlier output files with other estimate settings (--bax-config "
                        f"with only {', '.join(ESTIMATE_ONLY)}; name them with --variant): same measurements")
    p.add_argument("--reaverage", nargs="+", default=None, metavar="JSON",
                   help="run nothing: the BAX runs of earlier output files as they would have recommended with "
                        "--halflife (their recorded minimisers averaged; name them with --variant)")
    p.add_argument("--halflife", type=float, default=None,
                   help="estimate_halflife for --reaverage (measurements; 0: the latest minimiser)")
    p.add_argument("--merge", nargs="+", default=None, metavar="JSON",
                   help="run nothing: combine the runs of earlier output files into one set of outputs")
    p.add_argument("--relabel", nargs="+", default=[], metavar="OLD=NEW",
                   help="with --merge: rename variants ('default' for none), e.g. a re-run's name to default so its "
                        "runs replace the ones of earlier files with the same keys")
    args = p.parse_args(argv)
    if (args.reaverage is None) != (args.halflife is None):
        p.error(f"--reaverage and --halflife go together (got --reaverage {args.reaverage}, --halflife {args.halflife})")
    if args.halflife is not None and not args.halflife >= 0:
        p.error(f"--halflife {args.halflife}: expected a number of measurements >= 0")
    if args.quick:
        args.problems, args.noise, args.seeds = ["toy-parabola"], [0.05], 2
        args.bax_budget, args.baseline_budget, args.bax_samples, args.bax_initial = 12, 100, 8, 6
        args.bax_estimate_every = 2
        args.name = args.name or "quick"
    args.name = args.name or "paper"
    return args


def relabelled(run: dict, relabel: dict[str, str | None]) -> dict:
    """``run`` under another variant name when ``relabel`` maps its variant (None: the default) to one.

    This is how a re-run replaces the runs it re-does: run under a variant name, relabelled to the default
    in a merge, its keys are the old runs' keys and the later file's runs win. The old key is kept in
    ``relabelled_from``.
    """
    old = run["spec"].get("variant")
    if old not in relabel:
        return run
    spec = RunSpec(**{**run["spec"], "variant": relabel[old]})
    return {**run, "spec": asdict(spec), "key": spec.key, "relabelled_from": run["key"]}


def parse_relabel(pairs: list[str]) -> dict[str, str | None]:
    """``OLD=NEW`` pairs of variant names into a mapping; ``default`` (or nothing) names the default."""
    mapping = {}
    for pair in pairs:
        old, sep, new = pair.partition("=")
        if not sep or not old:
            raise ValueError(f"--relabel {pair!r}: expected OLD=NEW variant names ('default' for no variant)")
        mapping[_variant_name(old)] = _variant_name(new)
    return mapping


def _variant_name(name: str) -> str | None:
    return None if name in ("", "default") else name


def merge(files: list[str], out: str, name: str, figures: bool,
          relabel: dict[str, str | None] | None = None) -> dict:
    """Combine the runs of several output JSONs (e.g. runs made on different machines) into one output.

    A run in several files counts once, the one in the latest file; ``relabel`` renames variants first
    (see ``relabelled``), so a re-run can take the place of the runs it re-did.
    """
    runs, settings = {}, []
    for f in files:
        with open(f) as fh:
            data = json.load(fh)
        settings.append(dict(file=os.path.basename(f), **data["settings"]))
        for r in data["runs"]:
            r = relabelled(r, relabel or {})
            runs[r["key"]] = r
    renames = [[old or "default", new or "default"] for old, new in (relabel or {}).items()]
    merged = dict(merged=settings, **({"relabel": renames} if renames else {}))
    return write_outputs(list(runs.values()), merged, out, name, figures)


def main(argv=None) -> int:
    args = parse(argv)
    if args.merge:
        try:
            relabel = parse_relabel(args.relabel)
        except ValueError as e:
            print(e, file=sys.stderr)
            return 2
        paths = merge(args.merge, args.out, args.name, not args.no_figures, relabel)
        print(open(paths["table"]).read())
        return 0
    if args.reaverage:
        runs = [reaverage_one(r, args.halflife, args.variant) for f in args.reaverage for r in json.load(open(f))["runs"]
                if r["spec"]["algorithm"] == "bax"]
        settings = dict(reaverage=[os.path.basename(f) for f in args.reaverage], halflife=args.halflife,
                        variant=args.variant, name=args.name)
        paths = write_outputs(runs, settings, args.out, args.name, figures=not args.no_figures)
        print(open(paths["table"]).read())
        return 0
    from dask.distributed import Client, LocalCluster, as_completed

    if args.reestimate:  # replays of recorded BAX runs with other estimate settings
        update = json.loads(args.bax_config) if args.bax_config else {}
        recorded = [r for f in args.reestimate for r in json.load(open(f))["runs"] if r["spec"]["algorithm"] == "bax"]
        tasks = [(replay_one, (r, update, args.variant), f"replay-{r['key']}") for r in recorded]
    else:
        tasks = [(run_one, (s,), f"run-{s.key}") for s in build_specs(args)]
    settings = {k: v for k, v in vars(args).items() if k not in ("out", "scheduler")}
    cluster = None
    if args.scheduler:
        client = Client(args.scheduler)
    else:
        cluster = LocalCluster(host="127.0.0.1", n_workers=args.workers, threads_per_worker=1,
                               dashboard_address=None, processes=True)
        client = Client(cluster)
    print(f"{len(tasks)} runs on {client}", flush=True)
    runs: list[dict] = []
    t0 = time.perf_counter()
    try:
        futures = [client.submit(fn, *a, pure=False, key=key) for fn, a, key in tasks]
        for fut in as_completed(futures):
            run = fut.result()
            runs.append(run)
            r = run["ratio"][-1] if run["ratio"] else float("nan")
            print(f"[{len(runs)}/{len(tasks)} {time.perf_counter() - t0:7.1f}s] {run['key']}: final ratio {r:.4f}, "
                  f"{run['wall_time']:.1f}s", flush=True)
            write_outputs(runs, settings, args.out, args.name, figures=False)  # keep partial results
    finally:
        paths = write_outputs(runs, settings, args.out, args.name, figures=not args.no_figures)
        client.close()
        if cluster is not None:
            cluster.close()
    print(open(paths["table"]).read())
    print("wrote", paths["json"], paths["table"], *paths["figures"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
