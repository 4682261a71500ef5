"""Are the optimiser's estimates as sure as they say? Coverage of the reported interval, over seeds and steps.

For each problem and seed one Multipoint-BAX run is made (the paper benchmark's problems, noise and seeding:
``bench/paper.py``'s ``make_benchmark_problem`` and ``bax_config``), estimating every ``--estimate-every``
measurements. Every estimate made after the first ``--after`` model-based measurements (``n_initial +
after`` measurements or more) is scored against the problem's true objective at its recommended controls:

- ``reported``: the model's own interval, the mean +- 2 std of the virtual objective over the step's posterior
  samples (``Estimate.objective_mean``, ``objective_std``);
- ``calibrated``: the interval the optimiser reports (``Estimate.interval``): the mean +- 2 std of the model
  pooled with its rougher alternatives (``BAXConfig.interval_roughness``; earlier results,
  bench/results/NOTES.md 2026-12-21, hold in this column the leave-one-out widening tried at commit 20dbfc7 and
  reverted);

and, to find out why an interval misses, on an independent draw of ``--fresh-samples`` posterior samples at
the same controls (``fresh``: the spread of the model itself, free of the selection of the recommended controls
on the step's own samples and of the small-sample noise of ``n_samples``), the objective on the posterior mean
function, the fitted lengthscales and noise, and the standardised error of each new measurement against the
model's prediction (``z_pred``: its rms is about 1 for a model whose observable uncertainty is right).

Per problem the summary gives the coverage of each interval, the mean and rms of ``z = (true - mean) / std``
(a negative mean: the model is optimistic; an rms above 1: too sure), and the median relative width, over all
the estimates and in the budget windows (:data:`WINDOWS`: 30-40 and 180-200 measurements). ``--shorten``
adds draws of the model with scaled lengthscales (the candidates for the rougher alternatives). Outputs:
``<out>/<name>.json`` (every scored estimate and the summary) and ``<out>/<name>.md`` (the table).

    nice -n 10 python bench/estimate_calibration.py --seeds 10
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from dataclasses import dataclass

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from paper import RunSpec, bax_config, make_benchmark_problem, recorded_measurements  # noqa: E402

# problem -> (noise as bench/paper.py takes it, measurements per run): the toys at their default noise, the
# emittance simulators at the paper's 10% beam-size noise; budgets sized to keep the benchmark near 20 min
PROBLEMS = {
    "toy-parabola": (0.02, 50),
    "toy-resonance": (0.02, 50),
    "toy-peak": (0.05, 50),
    "emittance-lcls-sim": (0.1, 45),
    "emittance-lcls-nn": (0.1, 45),
}


TABLE_COUNTS = (30, 35, 40, 60, 100, 150, 200)
"""The measurement counts the by-count table shows (of those scored; every count is in the JSON)."""

WINDOWS = ((30, 40), (180, 200))
"""The budget windows of the summary, ``(first, last)`` measurement counts: estimates near 40 and near 200."""


@dataclass
class Inflated:
    """The posterior samples ``f`` moved away from the posterior mean ``m`` by ``factor``: ``m + c (f - m)``.

    A function batch (``(S, n, d) -> (S, n, m)``): the samples of the GP whose posterior covariance is
    ``factor^2`` times the fitted one (same mean).
    """

    samples: object
    mean: object
    factor: float

    @property
    def n_samples(self) -> int:
        return self.samples.n_samples

    def __call__(self, X):
        m = self.mean(X[:1])
        return m + self.factor * (self.samples(X) - m)


class Collector:
    """A run-loop sink that scores every estimate made with at least ``first`` measurements, once each."""

    def __init__(
        self,
        bax,
        problem,
        first: int,
        fresh_samples: int,
        inflate: tuple[float, ...],
        shorten: tuple[tuple[float, float], ...] = (),
    ):
        self.bax, self.problem, self.first = bax, problem, first
        self.fresh_samples, self.inflate, self.shorten = fresh_samples, inflate, shorten
        self.rows: list[dict] = []
        self.z_pred: list[list[float]] = []  # per model-based measurement: (y - predicted) / predicted std
        self._scored = None

    def on_step(self, report) -> None:
        info = report.info
        if info.predicted_mean is not None and torch.isfinite(report.values).all():
            self.z_pred.append(((report.values - info.predicted_mean) / info.predicted_std).tolist())
        # a report carries the latest estimate, made at this step only if it is new; the model still holds
        # the fit it was made with (the next suggest refits)
        if report.estimate is not None and report.estimate is not self._scored and report.step >= self.first:
            self._add(report.estimate, report.step)

    def on_end(self, result) -> None:
        if result.estimate is not None and result.X.shape[0] >= self.first:  # the final one, on all the data
            self._add(result.estimate, result.X.shape[0])

    def _add(self, est, n: int) -> None:
        self._scored = est
        self.rows.append(
            score(self.bax, self.problem, est, n, self.fresh_samples, self.inflate, self.z_pred, self.shorten)
        )


def score(
    bax,
    problem,
    est,
    n: int,
    fresh_samples: int,
    inflate: tuple[float, ...],
    z_pred,
    shorten: tuple[tuple[float, float], ...] = (),
) -> dict:
    """One estimate made with ``n`` measurements: its intervals, the truth, and the diagnostics above
    (``shorten``: also draws from the model with its control and measurement lengthscales scaled by each pair of
    factors, as fresh_ls<c>, fresh_lz<c> or fresh_ls<c>z<c'>, with their leave-one-out log densities)."""
    from multipoint.model.samples import PathwiseSamples, PosteriorMean

    vo, controls = problem.virtual_objective, est.controls.reshape(1, -1)
    true = float(problem.true_objective(controls)[0])
    draw = PathwiseSamples(
        bax.model, fresh_samples, bax.config.n_features, seed=987_000 + n, grid_precision=bax.config.grid_precision
    )
    with torch.no_grad():
        fresh = {1.0: vo.evaluate(draw, controls)[:, 0]}
        for c in inflate:
            fresh[c] = vo.evaluate(Inflated(draw, PosteriorMean(bax.model), c), controls)[:, 0]
        rough = {}  # the objective on draws of the same data through lengthscales scaled by (c, cz)
        loo = {"fresh": bax.model.loo_log_density()}
        for c, cz in shorten:
            key = f"fresh_ls{c:g}" if cz == 1.0 else (f"fresh_lz{cz:g}" if c == 1.0 else f"fresh_ls{c:g}z{cz:g}")
            rough_model = bax.model.with_scaled_lengthscales(c, cz)
            loo[key] = rough_model.loo_log_density()
            draw_c = PathwiseSamples(
                rough_model,
                fresh_samples,
                bax.config.n_features,
                seed=987_000 + n,
                grid_precision=bax.config.grid_precision,
            )
            rough[key] = vo.evaluate(draw_c, controls)[:, 0]
    row = dict(
        measurements=n,
        true=true,
        mean=est.objective_mean,
        std=est.objective_std,
        n_valid=est.n_valid,
        at_mean=est.objective_at_mean,
        samples=_clean(est.samples.tolist()),
        controls=est.controls.tolist(),
    )
    interval = getattr(est, "interval", None)
    if interval is not None:
        row["interval"] = list(interval)
        row["interval_members"] = [
            {k: (v if not isinstance(v, float) or math.isfinite(v) else None) for k, v in m.items()}
            for m in (getattr(est, "interval_members", None) or [])
        ]
    named = {("fresh" if c == 1.0 else f"fresh_x{c:g}"): v for c, v in fresh.items()} | rough
    for key, v in named.items():
        ok = v[torch.isfinite(v)]
        if key in loo:
            row[f"loo_{key}"] = loo[key]
        row[key] = dict(
            mean=float(ok.mean()) if ok.numel() else None,
            std=float(ok.std()) if ok.numel() > 1 else None,
            valid=int(ok.numel()),
            q=[float(t) for t in torch.quantile(ok, torch.tensor([0.025, 0.975], dtype=ok.dtype))]
            if ok.numel() > 1
            else None,
        )
    exact = noise_free(problem)
    if exact is not None:  # the virtual objective on the noise-free system: what a perfect model would report
        with torch.no_grad():
            row["procedure_on_exact"] = float(vo.evaluate(exact, controls)[0, 0])
    row["lengthscales"] = [[round(v, 4) for v in h["lengthscale"]] for h in bax.model.hyperparameters()]
    row["noise"] = [h["noise"] for h in bax.model.hyperparameters()]
    row["outputscale"] = [h["outputscale"] for h in bax.model.hyperparameters()]
    recent = torch.tensor(z_pred[-20:], dtype=torch.float64) if z_pred else torch.empty(0)
    row["z_pred_rms"] = recent.pow(2).mean(0).sqrt().tolist() if recent.numel() else None
    return row


class _NoiseFree:
    """An emittance problem's noise-free beam sizes as a one-member function batch, ``(1, n, d) -> (1, n, 2)``."""

    n_samples = 1

    def __init__(self, problem):
        self.problem = problem

    def __call__(self, X):
        flat = X.reshape(-1, X.shape[-1])
        controls, q = self.problem.domain.split(flat)
        sizes = self.problem.source.true_sizes(controls, q[:, 0])
        return self.problem._to_observable(sizes).reshape(*X.shape[:-1], -1)


def noise_free(problem):
    """The problem's noise-free observables as a function batch where the benchmark knows them (the emittance
    simulators: their sources' ``true_sizes``), else None. On the toys the virtual objective of the exact
    observable is the true objective (tests/core/test_toy_peak.py and the toys' docstrings)."""
    source = getattr(problem, "source", None)
    return _NoiseFree(problem) if source is not None and hasattr(source, "true_sizes") else None


def _clean(v):
    return [x if isinstance(x, float) and math.isfinite(x) else None for x in v]


def with_model(spec: RunSpec, model: dict | None) -> RunSpec:
    """``spec`` with ``ModelConfig`` fields ``model`` replacing the defaults (an ablation), or as it is."""
    if model:
        config = spec.bax.get("config", {})
        spec.bax = {**spec.bax, "config": {**config, "model": {**config.get("model", {}), **model}}}
    return spec


def run_one(
    problem_name: str,
    seed: int,
    budget: int,
    every: int,
    after: int,
    fresh_samples: int,
    inflate: tuple[float, ...],
    model: dict | None = None,
    shorten: tuple[tuple[float, float], ...] = (),
) -> dict:
    """One BAX run of ``problem_name`` with ``seed`` (``model``: other ``ModelConfig`` fields), its scored
    estimates."""
    from multipoint.optimiser.bax import MultipointBAX

    noise, _ = PROBLEMS[problem_name]
    spec = with_model(RunSpec("bax", problem_name, noise, seed, budget), model)
    problem = make_benchmark_problem(spec)
    t0 = time.perf_counter()
    try:
        bax = MultipointBAX.for_problem(problem, bax_config(spec))
        sink = Collector(bax, problem, bax.config.n_initial + after, fresh_samples, inflate, shorten)
        bax.run(problem, budget, sinks=[sink], estimate_every=every)
        optimum = float(problem.optimum.value)
    finally:
        problem.close()
    return dict(
        problem=problem_name,
        seed=seed,
        noise=noise,
        budget=budget,
        optimum=optimum,
        source="run",
        wall_time=time.perf_counter() - t0,
        estimates=sink.rows,
    )


def replay_fits(bax, X, Y) -> None:
    """Give ``bax`` the measurements ``X (n, d)``, ``Y (n, m)`` through the fits a run's chain of warm starts
    ends with: a cold fit ``restart_every`` measurements before the last restart (the largest multiple of
    ``ModelConfig.restart_every`` up to ``min(n, restart_until)``), the warm fit with that restart (which keeps
    the runner-up mode, ``ObservableModel.runner_up_model``), and observes the rest (the estimate fits them
    warm). One cold fit where no restart applies."""
    cfg, n = bax.config.model, X.shape[0]
    every = cfg.restart_every
    last = (min(n, cfg.restart_until) // every) * every if every and cfg.warm_start else 0
    if last - every >= 2:
        bax.observe(X[: last - every], Y[: last - every])
        bax.fit()
        bax.observe(X[last - every : last], Y[last - every : last])
        bax.fit()
        X, Y = X[last:], Y[last:]
    if X.shape[0]:
        bax.observe(X, Y)


def replay_one(
    run: dict,
    at: list[int],
    fresh_samples: int,
    inflate: tuple[float, ...],
    model: dict | None = None,
    shorten: tuple[tuple[float, float], ...] = (),
) -> dict:
    """A recorded ``bench/paper.py`` BAX run, its estimate remade at each measurement count in ``at``.

    The model is fitted to the run's first ``n`` measurements as :func:`replay_fits` says (the last restart of
    the run's chain of warm starts, then a warm fit) and takes over the minimisers the run's estimates found
    before ``n``, so the recommended controls average them as the run's did; the estimate is then made as the
    run would have made it there (the estimate never feeds a suggestion, so the measurements are the ones the
    run made). No prediction errors (``z_pred``).
    ``model``: other ``ModelConfig`` fields for the refits (an ablation on the same measurements).
    """
    from multipoint.optimiser.bax import MultipointBAX

    X, Y = recorded_measurements(run)
    spec = with_model(RunSpec(**run["spec"]), model)
    problem = make_benchmark_problem(spec)
    t0, rows = time.perf_counter(), []
    try:
        for n in at:
            if n > X.shape[0]:
                continue
            bax = MultipointBAX.for_problem(problem, bax_config(spec))
            replay_fits(bax, X[:n], Y[:n])
            argmins = run.get("estimate_argmin") or run["estimate_controls"]
            bax.restore_argmins([(m, torch.tensor(a)) for m, a in zip(run["measurements"], argmins) if m < n])
            rows.append(score(bax, problem, bax.estimate(), n, fresh_samples, inflate, [], shorten))
        optimum = float(problem.optimum.value)
    finally:
        problem.close()
    return dict(
        problem=spec.problem,
        seed=spec.seed,
        noise=spec.noise,
        budget=max(at),
        optimum=optimum,
        source=f"replay of {run['key']}",
        wall_time=time.perf_counter() - t0,
        estimates=rows,
    )


def interval_of(row: dict, which: str) -> tuple[float, float] | None:
    """The ``(lo, hi)`` of one scored estimate's interval ``which`` (None where it has none)."""
    if which == "reported":
        m, s = row["mean"], row["std"]
    elif which == "calibrated":
        iv = row.get("interval")
        if not iv or None in iv:
            return None
        m, s = (iv[0] + iv[1]) / 2, (iv[1] - iv[0]) / 4  # NaN (a failed interval) stays NaN: a miss
    elif which.startswith("fresh"):
        f = row.get(which)
        if not f or f["std"] is None:
            return None
        m, s = f["mean"], f["std"]
    else:
        raise ValueError(f"interval {which!r}: expected reported, calibrated or fresh*")
    if m is None or s is None or not (math.isfinite(m) and math.isfinite(s)):
        return None
    return m - 2 * s, m + 2 * s


def coverage(rows: list[dict], kind: str) -> dict | None:
    """How often interval ``kind`` of the scored estimates ``rows`` holds the truth: ``{"coverage", "n",
    "median_rel_width"}`` over the estimates that have one (``None``: none has)."""
    hits, widths = [], []
    for e in rows:
        iv = interval_of(e, kind)
        if iv is not None:
            hits.append(iv[0] <= e["true"] <= iv[1])
            widths.append((iv[1] - iv[0]) / abs(e["true"]))
    if not hits:
        return None
    return dict(coverage=sum(hits) / len(hits), n=len(hits), median_rel_width=float(torch.tensor(widths).median()))


def summarise(runs: list[dict]) -> dict:
    """Per problem and interval: coverage, the z statistics of the reported interval, widths, counts."""
    out = {}
    kinds = ["reported", "calibrated", "fresh"] + sorted(
        {k for r in runs for e in r["estimates"] for k in e if k.startswith("fresh_x")}
    )
    for name in dict.fromkeys(r["problem"] for r in runs):
        rows = [e for r in runs if r["problem"] == name for e in r["estimates"]]
        seeds = sorted({r["seed"] for r in runs if r["problem"] == name})
        cell = dict(
            seeds=len(seeds), estimates=len(rows), budget=max(r["budget"] for r in runs if r["problem"] == name)
        )
        for kind in kinds:
            cov = coverage(rows, kind)
            if cov:
                cell[kind] = cov
        windows = {}
        for lo, hi in WINDOWS:  # the budgets: the estimates made with lo..hi measurements
            inside = [e for e in rows if lo <= e["measurements"] <= hi]
            cellw: dict = {"estimates": len(inside)}
            for kind in ("reported", "calibrated"):
                cov = coverage(inside, kind)
                if cov:
                    cellw[kind] = cov
            windows[f"{lo}-{hi}"] = cellw
        cell["windows"] = windows
        by_n = {}
        for e in rows:
            iv = interval_of(e, "reported")
            if iv is not None:
                by_n.setdefault(e["measurements"], []).append(iv[0] <= e["true"] <= iv[1])
        cell["reported_by_measurements"] = {n: sum(h) / len(h) for n, h in sorted(by_n.items())}
        # the model's posterior mean function against the truth: its bias, in units of the reported std
        bias = [
            (e["at_mean"] - e["true"]) / e["std"]
            for e in rows
            if e["std"] and e["at_mean"] is not None and math.isfinite(e["at_mean"]) and math.isfinite(e["std"])
        ]
        if bias:
            cell["posterior_mean_bias_over_std_median"] = float(torch.tensor(bias).median())
        gap = [e["procedure_on_exact"] / e["true"] - 1 for e in rows if e.get("procedure_on_exact") is not None]
        if gap:  # the virtual objective on the exact system against the truth: no model can do better
            cell["procedure_gap_median"] = float(torch.tensor(gap).median())
        z = torch.tensor(
            [
                (e["true"] - e["mean"]) / e["std"]
                for e in rows
                if e["std"] is not None and math.isfinite(e["std"]) and e["std"] > 0
            ],
            dtype=torch.float64,
        )
        if z.numel():
            cell["z_mean"], cell["z_rms"] = float(z.mean()), float(z.pow(2).mean().sqrt())
        zp = [v for e in rows if e["z_pred_rms"] for v in e["z_pred_rms"]]
        if zp:
            cell["z_pred_rms_median"] = float(torch.tensor(zp).median())
        out[name] = cell
    return out


def table(summary: dict) -> str:
    """The summary as markdown: coverage per interval, in the budget windows, then the model's own interval's by
    measurement count."""
    return "\n\n".join([coverage_table(summary), windows_table(summary), by_measurements_table(summary)])


def windows_table(summary: dict) -> str:
    """Per problem and budget window (:data:`WINDOWS`): the estimates in it, the coverage and median relative
    width of the model's mean ± 2 std and of the reported interval."""
    lines = [
        "| problem | measurements | estimates | model's mean ± 2 std: coverage (width) | reported interval: coverage "
        "(width) |",
        "|---|---|---|---|---|",
    ]
    for name, c in summary.items():
        for label, w in c.get("windows", {}).items():
            if not w["estimates"]:
                continue
            cells = [
                f"{w[k]['coverage']:.2f} ({w[k]['median_rel_width']:.3f})" if k in w else "-"
                for k in ("reported", "calibrated")
            ]
            lines.append(f"| {name} | {label} | {w['estimates']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def by_measurements_table(summary: dict) -> str:
    present = {int(n) for c in summary.values() for n in c.get("reported_by_measurements", {})}
    counts = sorted(present & set(TABLE_COUNTS)) or sorted(present)
    lines = [
        "| problem | "
        + " | ".join(f"{n} meas." for n in counts)
        + " | posterior-mean bias / std (median) | procedure on the exact system / truth - 1 (median) |",
        "|" + "---|" * (len(counts) + 3),
    ]
    for name, c in summary.items():
        by = {int(n): v for n, v in c.get("reported_by_measurements", {}).items()}
        lines.append(
            f"| {name} | "
            + " | ".join(f"{by[n]:.2f}" if n in by else "-" for n in counts)
            + f" | {c.get('posterior_mean_bias_over_std_median', float('nan')):+.2f} | "
            + (f"{c['procedure_gap_median']:+.4f} |" if "procedure_gap_median" in c else "- |")
        )
    return "\n".join(lines)


def coverage_table(summary: dict) -> str:
    kinds = [
        k
        for k in ("reported", "calibrated", "fresh", "fresh_x1.5", "fresh_x2", "fresh_x3")
        if any(k in c for c in summary.values())
    ]
    label = dict(
        reported="model's mean ± 2 std",
        calibrated="reported interval (with the rougher alternatives)",
        fresh="independent draw",
    )
    head = (
        "| problem | seeds | estimates | "
        + " | ".join(f"{label.get(k, k)}: coverage (width)" for k in kinds)
        + " | z mean | z rms | prediction z rms |"
    )
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for name, c in summary.items():
        cells = [f"{c[k]['coverage']:.2f} ({c[k]['median_rel_width']:.3f})" if k in c else "-" for k in kinds]
        lines.append(
            f"| {name} | {c['seeds']} | {c['estimates']} | "
            + " | ".join(cells)
            + f" | {c.get('z_mean', float('nan')):+.2f} | {c.get('z_rms', float('nan')):.2f} | "
            f"{c.get('z_pred_rms_median', float('nan')):.2f} |"
        )
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--problems", nargs="+", default=list(PROBLEMS), choices=list(PROBLEMS))
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--seed-offset", type=int, default=0)
    p.add_argument("--budget", type=int, default=None, help="measurements per run (default: per problem, PROBLEMS)")
    p.add_argument("--estimate-every", type=int, default=5)
    p.add_argument("--after", type=int, default=20, help="model-based measurements before estimates are scored")
    p.add_argument(
        "--record",
        default=None,
        metavar="JSON",
        help="replay the emittance problems' BAX runs of this bench/paper.py output (their 10%% noise, "
        "default variant) at --at measurement counts instead of running them (default: "
        "bench/results/paper.json if it holds them; 'none': run them)",
    )
    p.add_argument(
        "--at",
        type=int,
        nargs="+",
        default=[30, 60, 100, 150, 200],
        help="measurement counts the recorded runs are replayed at",
    )
    p.add_argument(
        "--model",
        type=json.loads,
        default=None,
        metavar="JSON",
        help="ModelConfig fields for every run and replay, e.g. '{\"max_lengthscale\": 1}' (an ablation)",
    )
    p.add_argument("--fresh-samples", type=int, default=128)
    p.add_argument(
        "--inflate",
        type=float,
        nargs="*",
        default=[],
        help="also score the fresh draw with its deviations from the mean scaled by these factors",
    )
    p.add_argument(
        "--shorten",
        type=float,
        nargs="*",
        default=[],
        help="also score draws of the model with its control lengthscales scaled by these factors (fresh_ls<c>)",
    )
    p.add_argument(
        "--shorten-measurement",
        type=float,
        nargs="*",
        default=[],
        help="the same with the measurement variables' lengthscales scaled (fresh_lz<c>)",
    )
    p.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "results"))
    p.add_argument("--name", default="estimate_calibration")
    p.add_argument(
        "--summarise",
        nargs="+",
        default=None,
        metavar="JSON",
        help="run nothing: the summary and table of earlier outputs (an interrupted benchmark's too), "
        "their runs merged into <out>/<name>.json (a run in several files: the later one)",
    )
    args = p.parse_args(argv)
    if args.summarise:
        runs, parts = {}, []
        for f in args.summarise:
            with open(f) as fh:
                data = json.load(fh)
            parts.append(dict(file=os.path.basename(f), settings=data["settings"], seconds=data["total_seconds"]))
            runs.update({(r["problem"], r["seed"]): r for r in data["runs"]})
        merged = dict(
            settings=dict(merged=parts),
            summary=summarise(list(runs.values())),
            total_seconds=sum(p["seconds"] for p in parts),
            runs=list(runs.values()),
        )
        with open(os.path.join(args.out, f"{args.name}.json"), "w") as fh:
            json.dump(merged, fh)
        md = table(merged["summary"])
        with open(os.path.join(args.out, f"{args.name}.md"), "w") as fh:
            fh.write(md + "\n")
        print(md)
        return 0
    torch.set_num_threads(1)
    from multipoint.common.runtime import keep_freed_memory

    keep_freed_memory()
    record = args.record or os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "paper.json")
    recorded = {}
    if args.record != "none" and os.path.exists(record):
        with open(record) as fh:
            for r in json.load(fh)["runs"]:
                s = r["spec"]
                if (
                    s["algorithm"] == "bax"
                    and s.get("variant") is None
                    and "points" in r
                    and s["noise"] == PROBLEMS.get(s["problem"], (None,))[0]
                ):
                    recorded[(s["problem"], s["seed"])] = r
    seeds = range(args.seed_offset, args.seed_offset + args.seeds)
    jobs = [(name, seed) for seed in seeds for name in args.problems]  # every problem early: partial results cover all
    missing = [
        f"{n} seed {s}"
        for n, s in jobs
        if n.startswith("emittance") and args.record not in (None, "none") and (n, s) not in recorded
    ]
    if missing:
        p.error(f"--record {record}: no recorded run of {', '.join(missing)}")
    runs, t0 = [], time.perf_counter()
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, f"{args.name}.json")
    inflate = tuple(args.inflate)
    shorten = tuple((c, 1.0) for c in args.shorten) + tuple((1.0, c) for c in args.shorten_measurement)
    for name, seed in jobs:
        if (name, seed) in recorded:
            run = replay_one(recorded[(name, seed)], args.at, args.fresh_samples, inflate, args.model, shorten)
        else:
            budget = args.budget or PROBLEMS[name][1]
            run = run_one(
                name,
                seed,
                budget,
                args.estimate_every,
                args.after,
                args.fresh_samples,
                inflate,
                args.model,
                shorten,
            )
        runs.append(run)
        print(
            f"[{time.perf_counter() - t0:7.1f}s] {name} seed {seed} ({run['source']}): {len(run['estimates'])} "
            f"estimates, {run['wall_time']:.1f}s",
            flush=True,
        )
        settings = {k: v for k, v in vars(args).items() if k != "out"}
        with open(path, "w") as fh:
            json.dump(
                dict(settings=settings, summary=summarise(runs), total_seconds=time.perf_counter() - t0, runs=runs), fh
            )
    md = table(summarise(runs))
    with open(os.path.join(args.out, f"{args.name}.md"), "w") as fh:
        fh.write(md + "\n")
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
