"""The outputs of the paper benchmark (``bench/paper.py``): per-cell summaries, the markdown table, the
figure-6/7 style plots and the JSON that holds every run.

A run is a dict (see ``paper.run_record``): its ``spec`` (algorithm, problem, noise, seed, budget,
observable, variant, problem_options), ``measurements`` (beam-size measurements spent, increasing) and
``ratio`` (the true objective at the algorithm's best controls over the true optimum, held between updates).
A problem with extra truths (``Capabilities.extra_truths``, e.g. a network's own emittance) adds ``truths``:
per truth name its ``optimum`` and its ``ratio`` at the same controls; the tables then report by each truth
too (:func:`truth_runs`, :func:`truths_table`). Everything here is a function of those records alone, so
outputs can be recomputed, merged and relabelled without a run.
"""

from __future__ import annotations

import json
import math
import os
import warnings

import numpy as np

TOLERANCES = (0.10, 0.05)
CHECKPOINTS = (50, 100, 200)  # measurements at which the mean curve (the paper's figures) is tabulated
LABELS = {
    "bax": "Multipoint-BAX",
    "bo": "BO (GP-UCB)",
    "bo-package": "BO (the paper's package GP)",
    "nm": "Nelder-Mead",
    "xopt-bax": "Xopt BaxGenerator + bax-algorithms (peer)",
}
COLOURS = {"bax": "tab:blue", "bo": "tab:orange", "bo-package": "tab:red", "nm": "tab:green", "xopt-bax": "tab:purple"}
# the BO baselines BAX is compared with, and the prefix of their keys in a summary row
BO_BASELINES = {"bo": "bo", "bo-package": "bo_package"}


def variant_label(spec: dict) -> str | None:
    """What tells runs of one algorithm apart in tables and figures: the observable and the variant name."""
    parts = [p for p in (spec.get("observable"), spec.get("variant")) if p]
    return "+".join(parts) or None


def problem_label(spec: dict) -> str:
    """The problem's name, with its ``problem_options`` when the run set any: ``name[key=value,...]``."""
    options = spec.get("problem_options")
    if not options:
        return spec["problem"]
    return (
        spec["problem"]
        + "["
        + ",".join(f"{k}={json.dumps(options[k], separators=(',', ':'))}" for k in sorted(options))
        + "]"
    )


#: the label of the problem's own truth (its ``true_objective``) next to the extra truths' names
OWN_TRUTH = "problem"


def truth_names(runs: list[dict]) -> list[str]:
    """The extra truths some run reports (``run["truths"]``), sorted."""
    return sorted({name for r in runs for name in r.get("truths", {})})


def truth_runs(runs: list[dict], name: str) -> list[dict]:
    """The runs that report truth ``name``, each with its curve (``ratio``, ``optimum``) by that truth."""
    return [
        {**r, "ratio": r["truths"][name]["ratio"], "optimum": r["truths"][name]["optimum"]}
        for r in runs
        if name in r.get("truths", {})
    ]


def on_grid(run: dict, n_max: int) -> np.ndarray:
    """The run's ratio held constant between updates, on measurements ``1..n_max`` (NaN before the first)."""
    out = np.full(n_max, np.nan)
    m = np.asarray(run["measurements"], dtype=int)
    r = np.asarray(run["ratio"], dtype=float)
    for i, (n, v) in enumerate(zip(m, r)):
        end = m[i + 1] if i + 1 < len(m) else n_max + 1
        out[max(n, 1) - 1 : max(min(end, n_max + 1) - 1, 0)] = v
    # a run that stopped early (Nelder-Mead converged) keeps its last value to the end of its budget
    last = min(int(run["spec"]["budget"]), n_max)
    if len(m) and m[-1] < last:
        out[m[-1] - 1 : last] = r[-1]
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
        groups.setdefault((problem_label(s), s["noise"], s["algorithm"], variant_label(s)), []).append(r)
    rows, mean_curves = [], {}
    for (prob, noise, algo, obs), rs in sorted(groups.items(), key=lambda kv: tuple(str(k) for k in kv[0])):
        budget = max(int(r["spec"]["budget"]) for r in rs)
        grid = np.stack([on_grid(r, budget) for r in rs])
        with np.errstate(all="ignore"):
            median = np.where(np.isnan(grid).all(0), np.nan, np.nanmedian(np.where(np.isnan(grid), np.inf, grid), 0))
            with warnings.catch_warnings():  # columns before a run's first estimate are all NaN
                warnings.simplefilter("ignore", RuntimeWarning)
                mean = np.nanmean(grid, 0)
        row = dict(
            problem=prob,
            noise=noise,
            algorithm=algo,
            observable=obs,
            n_seeds=len(rs),
            budget=budget,
            final_ratio_median=float(np.median([r["ratio"][-1] for r in rs if r["ratio"]] or [np.nan])),
            wall_time_median_s=float(np.median([r["wall_time"] for r in rs])),
        )
        for n in CHECKPOINTS:  # the paper's figures: mean and standard error over seeds of the held curve
            at = grid[:, n - 1] if n <= budget else np.full(len(rs), np.nan)
            at = at[np.isfinite(at)]
            row[f"mean_at_{n}"] = (
                [float(at.mean()), float(at.std(ddof=1) / math.sqrt(len(at))) if len(at) > 1 else math.nan]
                if len(at)
                else [math.nan, math.nan]
            )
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
        for algo, key in BO_BASELINES.items():
            bo = mean_curves.get((row["problem"], row["noise"], algo, None))
            if row["algorithm"] == "bax" and bo is not None and np.isfinite(bo[-1]):
                level = float(bo[-1]) * (1 + 1e-12)  # the end of BO's curve counts as reaching it
                row[f"{key}_final_mean"] = float(bo[-1])
                row[f"{key}_final_mean_from"] = stays_below(bo, level)
                row[f"bax_to_{key}_final_mean"] = stays_below(
                    mean_curves[(row["problem"], row["noise"], "bax", row["observable"])], level
                )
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
    # a rename repeated by a later merge (a re-run completed in two steps) is named once
    distinct = dict.fromkeys(tuple(r) for r in _relabels(settings))
    renames = "".join(f"; variant `{old}` relabelled `{new}`" for old, new in distinct)
    return (
        f"Merged from {len(files)} output files (each one's settings are in the JSON's `settings`): "
        + ", ".join(f"`{f}`" for f in files)
        + renames
    )


def running_best(run: dict) -> dict:
    """``run`` with its curve replaced by the running minimum of the true objective.

    The paper's figures 6 and 7 plot "the best emittance up to that point" of the ground truth: an oracle
    view (an operator sees no true objective during a run, and a minimum over many noisy recommendations
    rewards their scatter). Shown next to this benchmark's own metric, the true objective at the current
    recommendation, so the paper's figures can be compared like for like.
    """
    return {**run, "ratio": np.fmin.accumulate(np.asarray(run["ratio"], dtype=float)).tolist()}


def _rows_table(rows: list[dict]) -> list[str]:
    lines = [
        "| problem | noise | algorithm | seeds | budget | within 10%: median [q25, q75] | seeds in | "
        "median curve | within 5%: median [q25, q75] | seeds in | median curve | final ratio (median) | "
        + " | ".join(f"mean at {n}" for n in CHECKPOINTS)
        + " |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|" + "---|" * len(CHECKPOINTS),
    ]
    for r in rows:
        name = LABELS.get(r["algorithm"], r["algorithm"]) + (f" ({r['observable']})" if r["observable"] else "")
        cells = [r["problem"], f"{r['noise']:g}", name, str(r["n_seeds"]), str(r["budget"])]
        for pct in (10, 5):
            q1, med, q3 = r[f"stay_{pct}"]
            cells += [
                f"{_fmt(med)} [{_fmt(q1)}, {_fmt(q3)}]",
                f"{r[f'reached_{pct}']}/{r['n_seeds']}",
                _fmt(r[f"median_curve_{pct}"]),
            ]
        cells.append(f"{r['final_ratio_median']:.4f}")
        cells += [_fmt_mean(*r[f"mean_at_{n}"]) for n in CHECKPOINTS]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def table_markdown(rows: list[dict], settings: dict, best_rows: list[dict] | None = None) -> str:
    """The markdown table of measurements needed to get within 10% / 5% of the optimum; with ``best_rows``
    (the summary of the :func:`running_best` curves) the same for the paper's plotting convention."""
    lines = [
        "# Measurements to get within 10% / 5% of the true optimum",
        "",
        "Per-seed 'stays within': the measurement count from which the true objective at the algorithm's",
        "best controls stays within the tolerance until the end of its budget; shown as median [25%, 75%]",
        "over seeds ('never' if the seed did not; quantiles by the inverted CDF, so with an even number of",
        "seeds the median is the lower middle value). 'median curve': first measurement where the",
        "median-over-seeds curve is within the tolerance. 'mean at N': the mean over seeds and its standard",
        "error at N measurements (what the paper's figures 6 and 7 plot); the mean curve's own 'stays within'",
        "is in the sentences below the table.",
        "",
        _settings_line(settings),
        "",
        *_rows_table(rows),
        "",
        *comparisons(rows),
    ]
    if best_rows:
        lines += [
            "",
            "## The paper's plotting convention: the best true objective so far",
            "",
            "The paper's figures plot the running minimum of the ground truth at the best controls found",
            "so far. That is an oracle (no true objective is seen during a run) and it rewards scatter",
            "between recommendations; the table above, the true objective at the current best controls,",
            "is this benchmark's metric. The same runs, by the paper's convention:",
            "",
            *_rows_table(best_rows),
            "",
            *comparisons(best_rows),
        ]
    return "\n".join(lines) + "\n"


def truths_table(rows: list[dict], by_truth: dict[str, list[dict]], notes: dict | None = None) -> list[str]:
    """Markdown lines: per cell (problem, noise, algorithm), the measurements to stay within 5% and the final
    ratio by the problem's own truth and by each extra truth (``by_truth``: name -> :func:`summarise` of
    :func:`truth_runs`), then each truth's definition and optimum from ``notes`` (``paper.check_problems``)."""
    if not by_truth:
        return []
    lines = [
        "## By each truth",
        "",
        f"The same runs, their recommended controls judged by each truth: `{OWN_TRUTH}` is the problem's own",
        "(the table above), the others are the problem's extra truths (their definitions below). A ratio is",
        "the truth's value at the controls over that truth's own optimum.",
        "",
        "| problem | noise | algorithm | seeds | truth | within 5%: median [q25, q75] | seeds in | "
        "final ratio (median) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    keyed = {
        name: {(r["problem"], r["noise"], r["algorithm"], r["observable"]): r for r in rs}
        for name, rs in by_truth.items()
    }
    for r in rows:
        key = (r["problem"], r["noise"], r["algorithm"], r["observable"])
        if not any(key in k for k in keyed.values()):
            continue
        name = LABELS.get(r["algorithm"], r["algorithm"]) + (f" ({r['observable']})" if r["observable"] else "")
        for truth, row in ((OWN_TRUTH, r), *((t, keyed[t].get(key)) for t in sorted(keyed))):
            if row is None:
                continue
            q1, med, q3 = row["stay_5"]
            lines.append(
                f"| {r['problem']} | {r['noise']:g} | {name} | {row['n_seeds']} | {truth} | "
                f"{_fmt(med)} [{_fmt(q1)}, {_fmt(q3)}] | {row['reached_5']}/{row['n_seeds']} | "
                f"{row['final_ratio_median']:.4f} |"
            )
    defined = [
        f"- {problem}, truth `{t['name']}`: optimum {t['optimum_value']:.6g} at "
        f"{json.dumps(t['optimum_controls'])}; {t['definition']}"
        for problem, note in sorted((notes or {}).items())
        for t in note.get("extra_truths", [])
    ]
    return lines + ([""] + defined if defined else [])


def notes_lines(notes: dict | None) -> list[str]:
    """Markdown lines naming every model input a problem uses outside its ``value_range`` (never silent)."""
    out = [
        f"- {problem}: {line}"
        for problem, note in sorted((notes or {}).items())
        for line in note.get("outside_value_range", [])
    ]
    return ["## Inputs outside their training range", "", *out] if out else []


def _against_bo(r: dict, bo: dict, name: str, key: str) -> list[str]:
    """Sentences comparing the BAX row ``r`` with the BO row ``bo`` (``name`` in the text; ``key``: the
    prefix of its final-mean fields in ``r``): per-seed medians to 5%, mean curves, BO's final mean level."""
    out = []
    a, b = r["stay_5"][1], bo["stay_5"][1]
    if a < math.inf and b < math.inf:
        txt = f"{b / a:.1f}x fewer"
    elif a < math.inf:
        txt = f"more than {bo['budget'] / a:.1f}x fewer (its median never got within 5% in {bo['budget']})"
    else:
        txt = "not measured (BAX's median did not get within 5%)"
    out.append(
        f"- {r['problem']}, noise {r['noise']:g}: BAX median {_fmt(a)} vs {name} {_fmt(b)} measurements to 5%: {txt}."
    )
    a, b = r["mean_curve_5"], bo["mean_curve_5"]
    if a < math.inf:
        out.append(
            f"  Mean curves (the paper's figures) stay within 5% from {_fmt(a)} (BAX) and {_fmt(b)} ({name})"
            + (f": {b / a:.1f}x fewer." if b < math.inf else ".")
        )
    if f"{key}_final_mean" in r:
        a, b = r[f"bax_to_{key}_final_mean"], r[f"{key}_final_mean_from"]
        bax_part = (
            f"BAX's mean curve from {_fmt(a)}: {b / a:.1f}x fewer."
            if a < math.inf
            else f"BAX's mean curve does not get there in its {r['budget']}."
        )
        out.append(
            f"  {name}'s mean curve ends at {r[f'{key}_final_mean']:.3f} ({bo['budget']}) and is there "
            f"from {_fmt(b)}; {bax_part}"
        )
    return out


def comparisons(rows: list[dict]) -> list[str]:
    """Sentences comparing BAX with BO (median measurements to 5%), each across noise levels (the mean curve
    at the largest checkpoint every run reached) and, if run, sigma with sigma^2."""
    out = []
    by = {(r["problem"], r["noise"], r["algorithm"], r["observable"]): r for r in rows}
    for (prob, noise, algo, obs), r in by.items():
        if algo != "bax" or obs is not None:
            continue
        for base, key in BO_BASELINES.items():
            bo = by.get((prob, noise, base, None))
            if bo is not None:
                out.extend(_against_bo(r, bo, LABELS[base], key))
    for prob in sorted({k[0] for k in by}):  # the paper's figure 7: the mean curve against the noise level
        for algo in ("bax", *BO_BASELINES):
            cell = sorted(
                (r for (p_, _, a, obs), r in by.items() if p_ == prob and a == algo and obs is None),
                key=lambda r: r["noise"],
            )
            n_at = max((c for c in CHECKPOINTS if all(c <= r["budget"] for r in cell)), default=None)
            if len(cell) > 1 and n_at is not None:
                vals = ", ".join(f"noise {r['noise']:g}: {_fmt_mean(*r[f'mean_at_{n_at}'])}" for r in cell)
                out.append(f"- {prob}, {LABELS[algo]}, mean ratio at {n_at} measurements by noise: {vals}.")
    for (prob, noise, algo, obs), r in by.items():
        # the emittance problems' default observable is sigma^2: a run without one counts as sigma^2
        s2 = by.get((prob, noise, "bax", "sigma2")) or by.get((prob, noise, "bax", None))
        if algo == "bax" and obs == "sigma" and s2 is not None:
            out.append(
                f"- {prob}, noise {noise:g}: observable sigma vs sigma^2, median to 10%: "
                f"{_fmt(r['stay_10'][1])} vs {_fmt(s2['stay_10'][1])}; to 5%: {_fmt(r['stay_5'][1])} vs "
                f"{_fmt(s2['stay_5'][1])}; final median ratio {r['final_ratio_median']:.4f} vs "
                f"{s2['final_ratio_median']:.4f}."
            )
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
        groups.setdefault((problem_label(s), s["noise"]), {}).setdefault(algo, []).append(r)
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
                band(
                    ax,
                    rs,
                    COLOURS.get(algo, "C4"),
                    f"{LABELS.get(algo, algo)}, noise {noise:g}",
                    styles[j % len(styles)],
                )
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


def write_outputs(
    runs: list[dict],
    settings: dict,
    out: str,
    name: str,
    figures: bool = True,
    failed: list[dict] | None = None,
    notes: dict | None = None,
) -> dict:
    """Write the JSON (runs and summary), the table and (optionally) the figures; returns the file paths.

    ``failed``: runs that raised, ``{"key", "error"}`` each, listed in the JSON and the table (not in the summary).
    ``notes``: per problem label, its ``extra_truths`` (name, definition, optimum) and ``outside_value_range``
    lines (``paper.check_problems``), kept in the JSON (``problem_notes``) and shown in the table. Runs with extra
    truths add ``summary_by_truth`` (truth name -> rows as ``summary``) to the JSON and a table by each truth.
    """
    os.makedirs(out, exist_ok=True)
    rows = summarise(runs) if runs else []
    best_rows = summarise([running_best(r) for r in runs]) if runs else []
    by_truth = {t: summarise(truth_runs(runs, t)) for t in truth_names(runs)}
    paths = dict(json=os.path.join(out, f"{name}.json"), table=os.path.join(out, f"{name}_table.md"))
    table = table_markdown(rows, settings, best_rows)
    for section in (notes_lines(notes), truths_table(rows, by_truth, notes)):
        if section:
            table += "\n" + "\n".join(section) + "\n"
    if failed:
        table += f"\n{len(failed)} runs failed and are not in the tables:\n\n" + "".join(
            f"- `{f['key']}`: {f['error']}\n" for f in failed
        )
    with open(paths["table"], "w") as fh:
        fh.write(table)
    paths["figures"] = plot(runs, out, name) if (figures and runs) else []
    with open(paths["json"], "w") as fh:
        json.dump(
            dict(
                settings=settings,
                summary=rows,
                summary_running_best=best_rows,
                **({"summary_by_truth": by_truth} if by_truth else {}),
                **({"problem_notes": notes} if notes else {}),
                runs=sorted(runs, key=lambda r: r["key"]),
                **({"failed": failed} if failed else {}),
                files=paths,
            ),
            fh,
            allow_nan=True,
        )
    return paths


# -- the peer side by side (bench/peers.py) ----------------------------------------------------------------
#: what each recommendation rule of a peer run is called in the side-by-side table
PEER_RULES = {None: "mean prediction", "center": "solution centre"}


def print_and_save(text: str, out: str | None, settings: dict, rows: list) -> None:
    """Print a script's markdown ``text``; with ``out``, write it there and ``{settings, rows}`` as JSON beside it
    (the same name, ``.json``)."""
    print(text, end="")
    if out:
        with open(out, "w") as fh:
            fh.write(text)
        with open(os.path.splitext(out)[0] + ".json", "w") as fh:
            json.dump(dict(settings=settings, rows=rows), fh)


def truncated(run: dict, n: int) -> dict:
    """``run`` as if its budget had been ``n`` measurements: its curve up to ``n`` (its budget ``n``)."""
    keep = [i for i, m in enumerate(run["measurements"]) if m <= n]
    return {
        **run,
        "measurements": [run["measurements"][i] for i in keep],
        "ratio": [run["ratio"][i] for i in keep],
        "spec": {**run["spec"], "budget": min(int(run["spec"]["budget"]), n)},
        "seconds_per_step": seconds_per_step(run),
    }  # the whole run's: its wall time is the whole run's


def seconds_per_step(run: dict) -> float:
    """A run's wall time over its model-based measurements (the budget less the random initial ones): the
    same definition for Multipoint-BAX and the peer, estimates included in both (a :func:`truncated` run
    keeps the whole run's)."""
    if "seconds_per_step" in run:
        return float(run["seconds_per_step"])
    n_initial = run.get("n_initial", run["spec"].get("bax", {}).get("n_initial", 10))
    return float(run["wall_time"]) / max(int(run["spec"]["budget"]) - int(n_initial), 1)


def side_by_side_row(label: str, runs: list[dict]) -> dict:
    """One row of the side-by-side table: seeds, budget, measurements to stay within 5% (quartiles), seeds
    within 5% at the end, median final ratio, median seconds per step."""
    per = [measurements_to(r, 0.05)["stay"] for r in runs]
    return dict(
        label=label,
        n_seeds=len(runs),
        budget=max(int(r["spec"]["budget"]) for r in runs),
        stay_5=quartiles(per),
        reached_5=sum(p < math.inf for p in per),
        final_ratio_median=float(np.median([r["ratio"][-1] for r in runs])),
        seconds_per_step=float(np.median([seconds_per_step(r) for r in runs])),
    )


def side_by_side_rows(peer_runs: list[dict], bax_runs: list[dict]) -> list[dict]:
    """Per (problem, noise) of ``peer_runs``: the peer's rows (each recommendation rule), then Multipoint-BAX's
    on the same seeds, at its own budget and cut at the peer's, then on all its seeds."""
    rows = []
    cells = sorted({(r["spec"]["problem"], r["spec"]["noise"]) for r in peer_runs})
    for prob, noise in cells:
        peer = [r for r in peer_runs if (r["spec"]["problem"], r["spec"]["noise"]) == (prob, noise)]
        seeds = sorted({r["spec"]["seed"] for r in peer})
        budget = min(int(r["spec"]["budget"]) for r in peer)
        for variant, rule in PEER_RULES.items():
            rs = [r for r in peer if r["spec"].get("variant") == variant]
            if rs:
                rows.append(dict(problem=prob, noise=noise, **side_by_side_row(f"{LABELS['xopt-bax']}, {rule}", rs)))
        cell = [r for r in bax_runs if (r["spec"]["problem"], r["spec"]["noise"]) == (prob, noise)]
        same = [r for r in cell if r["spec"]["seed"] in seeds]
        if same:
            rows.append(dict(problem=prob, noise=noise, **side_by_side_row(f"{LABELS['bax']}, the same seeds", same)))
            if budget < max(int(r["spec"]["budget"]) for r in same):
                rows.append(
                    dict(
                        problem=prob,
                        noise=noise,
                        **side_by_side_row(
                            f"{LABELS['bax']}, the same seeds, cut at {budget}", [truncated(r, budget) for r in same]
                        ),
                    )
                )
        if len(cell) > len(same):
            rows.append(dict(problem=prob, noise=noise, **side_by_side_row(f"{LABELS['bax']}, all seeds", cell)))
    return rows


def side_by_side_table(peer_runs: list[dict], bax_runs: list[dict], source: str = "paper.json") -> str:
    """The markdown table of the peer (``bench/peers.py``) next to Multipoint-BAX (``bax_runs``, from
    ``source``): the columns of the paper table's 5% part, with the seconds per step."""
    seeds = sorted({r["spec"]["seed"] for r in peer_runs})
    lines = [
        "# The peer side by side: Xopt's BaxGenerator with bax-algorithms' emittance algorithm",
        "",
        "The same problems, noise model and noise seeds as the paper benchmark (`bench/peers.py`). 'within 5%':",
        "the measurement count from which the true objective at the recommended controls stays within 5% of the",
        "optimum to the end of the run (median [25%, 75%] over seeds, inverted CDF; 'never' if it did not);",
        "'seeds in': seeds that stayed within 5% to the end; a shorter budget makes 'stays within' easier, so",
        "Multipoint-BAX is also shown cut at the peer's budget. 'seconds per step': the run's wall time over its",
        "model-based measurements (budget less the 10 random ones), estimates included, median over seeds; the",
        "machines and their load differ between the two (see NOTES.md).",
        "",
        f"Peer seeds: {seeds if seeds else 'none yet'}; Multipoint-BAX's runs from `{source}`.",
        "",
        "| problem | noise | algorithm | seeds | budget | within 5%: median [q25, q75] | seeds in | "
        "final ratio (median) | seconds per step |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in side_by_side_rows(peer_runs, bax_runs):
        q1, med, q3 = r["stay_5"]
        lines.append(
            f"| {r['problem']} | {r['noise']:g} | {r['label']} | {r['n_seeds']} | {r['budget']} | "
            f"{_fmt(med)} [{_fmt(q1)}, {_fmt(q3)}] | {r['reached_5']}/{r['n_seeds']} | "
            f"{r['final_ratio_median']:.4f} | {r['seconds_per_step']:.2f} |"
        )
    return "\n".join(lines) + "\n"
