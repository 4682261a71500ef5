"""``multipoint report RUN_DIR``: figures and a short markdown summary from a run record alone.

Reads the record through :func:`multipoint.record.store.read_record` (``run.json``, ``measurements.jsonl``,
``estimates.jsonl``, ``steps.jsonl`` and, when present, ``diagnostics.jsonl``, ``stops.jsonl``,
``verification.jsonl``), checked as a resume checks it: a damaged record is refused, not drawn. It needs neither
the problem nor the optimiser, so a run recorded from Python with a problem that is not registered is reported
as well. Writes into ``RUN_DIR/report`` (or ``out``):

- ``convergence.png``: the estimated objective with its spread over posterior samples (and the true objective
  for benchmarks), and the model's prediction error on each new measurement, the paper's convergence monitor;
- ``posterior_scans.png``: the posterior along the measurement variable at the estimated optimum, early in
  the run and at the end (sample curves, posterior mean, nearby measurements; the paper's figures 9 and 10);
- ``controls.png``: the control trajectory (measured controls and the estimate, per control);
- ``feasibility.png`` (only if a measurement failed): where measurements failed over the first control and the
  first measurement variable, over the feasibility model's belief at the end of the run (its classifier refitted
  from the record: the fit depends on the data alone, :mod:`multipoint.model.feasibility`), and the P(success) the
  model gave each chosen point against whether it failed;
- ``summary.md``: the final estimate, convergence, timings and failures, linking the figures.
"""

from __future__ import annotations

import math
import statistics
from collections import Counter
from pathlib import Path

from multipoint.contract.problem import ObjectiveDisplay
from multipoint.record.store import RecordedRun, read_record

FIGURES = ("convergence.png", "posterior_scans.png", "controls.png")
FEASIBILITY_FIGURE = "feasibility.png"


class ReportError(ValueError):
    """The directory is not a usable run record."""


def verification_text(show: ObjectiveDisplay, row: dict) -> str:
    """One ``verification.jsonl`` row (``multipoint run --verify``) in words, for the console and the report:
    ``"measured emittance 0.44 µm, interval [0.415, 0.466] µm from 21 measurements"``, or why it failed."""
    if row.get("reason"):
        return f"failed after {row['n_measurements']} measurements: {row['reason']}"
    interval = row.get("interval")
    within = (
        f", interval {show.format_interval((_num(interval[0]), _num(interval[1])))}"
        if interval
        else " (the problem reports no interval)"
    )
    return (
        f"measured {show.name} {show.format(_num(row['value']), digits=6)}{within} from {row['n_measurements']} "
        "measurements"
    )


def _num(v) -> float:
    return float("nan") if v is None else float(v)


class RunData:
    """The run record of ``run_dir`` as plain Python lists and dicts (``None`` for missing values): each file's
    lines as :mod:`multipoint.record.record_format` defines them (``model_dump``), every field present.

    Raises:
        ReportError: no ``run.json``, or no measurement recorded yet.
        multipoint.record.store.RecordError: a damaged record (the file, the line and the field).
    """

    def __init__(self, run_dir: str | Path):
        self.dir = Path(run_dir)
        if not (self.dir / "run.json").exists():
            raise ReportError(f"{str(self.dir)!r} is not a run directory: no run.json")
        self.record: RecordedRun = read_record(self.dir)
        lines = {name: [r.model_dump() for r in rows] for name, rows in self.record.lines.items()}
        self.meta = self.record.header.model_dump()
        self.problem = self.meta["problem"]
        self.name = self.meta["problem_name"] or self.problem["name"]  # a problem that is not registered: its own
        self.variables = self.problem["domain"]
        self.controls = [v["name"] for v in self.variables if v["role"] == "control"]
        self.settings = [v["name"] for v in self.variables if v["role"] == "measurement"]
        self.observables = list(self.problem["observables"])
        self.measurements = lines["measurements.jsonl"]
        if not self.measurements:
            raise ReportError(f"{str(self.dir)!r}: no measurements recorded yet")
        self.steps = {r["step"]: r for r in lines["steps.jsonl"]}
        est = lines["estimates.jsonl"]
        self.estimates = [r for r in est if not r["final"]]
        finals = [r for r in est if r["final"]]
        self.final = finals[-1] if finals else (est[-1] if est else None)
        # an estimate at step s is based on s measurements: plot it at s, with the final one at the end
        self.trajectory = self.estimates + ([finals[-1]] if finals else [])
        self.diagnostics = lines["diagnostics.jsonl"]
        self.stops = lines["stops.jsonl"]  # each time the run ended early, and why
        self.verifications = lines["verification.jsonl"]  # `multipoint run --verify`
        self.unit = {v["name"]: v.get("unit", "") for v in self.variables}
        self.display = ObjectiveDisplay.from_description(self.problem.get("objective_display"))
        self.optimum = self.meta.get("known_optimum")

    def label(self, name: str) -> str:
        u = self.unit.get(name, "")
        return f"{name} [{u}]" if u else name

    def prediction_errors(self) -> dict[str, list[tuple[int, float, float]]]:
        """Per observable: (measurement count, measured - predicted, predictive std) per model-based step."""
        out: dict[str, list] = {o: [] for o in self.observables}
        for m in self.measurements:
            s = self.steps.get(m["step"])
            if not s or s.get("predicted_mean") is None:
                continue
            for k, o in enumerate(self.observables):
                y = _num(m["values"].get(o))
                mu, sd = _num(s["predicted_mean"][k]), _num(s["predicted_std"][k])
                if math.isfinite(y) and math.isfinite(mu):
                    out[o].append((m["step"] + 1, y - mu, sd))
        return out

    def true_objectives(self) -> list[tuple[int, float]]:
        return [(d["step"], d["true_objective"]) for d in self.diagnostics if d.get("true_objective") is not None]

    def scans(self) -> list[dict]:
        """Diagnostics rows that carry a posterior scan, in step order (the final one last)."""
        return [d for d in self.diagnostics if d.get("scan")]


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")  # files only; never a window
    import matplotlib.pyplot as plt

    return plt


def plot_convergence(data: RunData, path: Path) -> None:
    """Estimated objective ± spread (top) and prediction error with ±2 predictive std (bottom) per step."""
    plt = _pyplot()
    n_obs = len(data.observables)
    fig, axes = plt.subplots(1 + n_obs, 1, figsize=(8, 3 + 2.2 * n_obs), sharex=True, squeeze=False)
    ax = axes[0, 0]
    show = data.display
    if data.trajectory:
        st = [r["step"] for r in data.trajectory]
        mean = [show.value(_num(r["objective_mean"])) for r in data.trajectory]
        sd = [show.value(_num(r["objective_std"])) for r in data.trajectory]
        ax.plot(st, mean, color="C0", label="estimate: mean over posterior samples")
        ax.fill_between(
            st,
            [m - s for m, s in zip(mean, sd)],
            [m + s for m, s in zip(mean, sd)],
            color="C0",
            alpha=0.25,
            label="± 1 std over samples",
        )
        intervals = [(r["step"], r.get("interval")) for r in data.trajectory]
        intervals = [(k, iv) for k, iv in intervals if iv and None not in iv]
        if intervals:  # the reported interval: the model pooled with its rougher alternatives
            steps = [k for k, _ in intervals]
            ax.plot(steps, [show.value(iv[0]) for _, iv in intervals], color="C0", lw=0.8, ls=":")
            ax.plot(
                steps,
                [show.value(iv[1]) for _, iv in intervals],
                color="C0",
                lw=0.8,
                ls=":",
                label="reported interval",
            )
        ax.plot(
            st,
            [show.value(_num(r.get("objective_at_mean"))) for r in data.trajectory],
            color="C0",
            ls="--",
            lw=1,
            label="on the posterior mean",
        )
    true = data.true_objectives()
    if true:
        ax.plot(
            [n for n, _ in true],
            [show.value(t) for _, t in true],
            color="C2",
            marker=".",
            label=f"true {show.name} at the estimate",
        )
    if data.optimum:
        ax.axhline(show.value(data.optimum["value"]), color="k", ls=":", lw=1, label="known optimum")
    ax.set_ylabel(show.label)
    ax.set_title(f"{data.name}: estimated optimum")
    ax.legend(fontsize=7, loc="best")
    errors = data.prediction_errors()
    for k, o in enumerate(data.observables):
        ax = axes[1 + k, 0]
        rows = errors[o]
        if rows:
            at, err, psd = zip(*rows)  # tuples, not the lists st and sd above
            ax.fill_between(
                at, [-2 * s for s in psd], [2 * s for s in psd], color="C4", alpha=0.2, label="± 2 predictive std"
            )
            ax.plot(at, err, color="C4", marker=".", label="measured − predicted")
        ax.axhline(0.0, color="k", lw=0.5)
        ax.set_ylabel(f"{o} error")
        ax.legend(fontsize=7, loc="best")
    axes[-1, 0].set_xlabel("measurements so far")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_scans(data: RunData, path: Path) -> None:
    """Posterior scans at the estimate: one row per observable, columns early and final."""
    plt = _pyplot()
    scans = data.scans()
    picks = [scans[0], scans[-1]] if len(scans) > 1 else scans
    n_obs = len(data.observables)
    fig, axes = plt.subplots(n_obs, max(1, len(picks)), figsize=(5 * max(1, len(picks)), 3.2 * n_obs), squeeze=False)
    if not picks:
        for k in range(n_obs):
            axes[k, 0].text(
                0.5,
                0.5,
                "no posterior scan recorded\n(the model never became ready)",
                ha="center",
                va="center",
                transform=axes[k, 0].transAxes,
            )
    for j, d in enumerate(picks):
        sc = d["scan"]
        z = sc["settings"]
        title = ("final estimate" if d["kind"] == "final" else "estimate") + f" after {d['step']} measurements"
        ctl = ", ".join(f"{c}={v:.4g}" for c, v in (d.get("controls") or {}).items())
        for k, o in enumerate(data.observables):
            ax = axes[k, j]
            for i, curve in enumerate(sc["samples"][o]):
                ax.plot(
                    z,
                    [_num(v) for v in curve],
                    color="0.6",
                    lw=0.8,
                    alpha=0.6,
                    label="posterior samples" if i == 0 else None,
                )
            ax.plot(z, [_num(v) for v in sc["mean"][o]], color="red", lw=2, label="posterior mean")
            mz = sc["measured"]["settings"]
            mv = [_num(v) for v in sc["measured"]["values"][o]]
            if mz:
                ax.plot(mz, mv, "o", color="C0", ms=4, label=f"measured within {sc['radius']:g} of these controls")
            ax.set_xlabel(data.label(sc["variable"]))
            ax.set_ylabel(o)
            ax.set_title(f"{title}\n{ctl}", fontsize=8)
            ax.legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_controls(data: RunData, path: Path) -> None:
    """Per control: the measured controls (initial design and model-chosen), the estimate per step and each
    estimate's own minimiser (which the estimate averages with recency weights)."""
    plt = _pyplot()
    nc = len(data.controls)
    fig, axes = plt.subplots(nc, 1, figsize=(8, 2.2 * nc + 0.6), sharex=True, squeeze=False)
    bounds = {v["name"]: (v["lower"], v["upper"]) for v in data.variables}
    kinds = {s: r["kind"] for s, r in data.steps.items()}
    for k, c in enumerate(data.controls):
        ax = axes[k, 0]
        for kind, color, label in (("initial", "0.5", "measured (initial design)"), (None, "C1", "measured (chosen)")):
            rows = [
                (m["step"] + 1, m["point"][c])
                for m in data.measurements
                if (kinds.get(m["step"]) == "initial") == (kind == "initial")
            ]
            if rows:
                ax.plot(*zip(*rows), "o", color=color, ms=3, label=label)
        if data.trajectory:
            own = [(r["step"], r["argmin"][c]) for r in data.trajectory if r.get("argmin")]
            if own:  # what the recommendation averages: its scatter is the noise the average removes
                ax.plot(*zip(*own), "x", color="0.6", ms=3, label="estimate's own minimiser")
            ax.plot(
                [r["step"] for r in data.trajectory],
                [r["controls"][c] for r in data.trajectory],
                color="C0",
                lw=2,
                marker=".",
                label="estimate",
            )
        if data.optimum:
            ax.axhline(data.optimum["controls"][k], color="k", ls=":", lw=1, label="known optimum")
        ax.set_ylim(*bounds[c])
        ax.set_ylabel(data.label(c))
    axes[0, 0].legend(fontsize=7, loc="lower left", bbox_to_anchor=(0.0, 1.0), ncol=4, frameon=False)
    axes[-1, 0].set_xlabel("measurements so far")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def feasibility_belief(data: RunData, n: int = 60):
    """The feasibility classifier refitted on the record's outcomes, evaluated on an ``n x n`` grid over the first
    control and the first measurement variable (the other variables at the final estimate's controls and the
    middle of their range): ``(axes, a (n,), b (n,), P (n, n) row i at b[i])``, or ``None`` without a failure."""
    import torch

    from multipoint.contract.domain import JointDomain
    from multipoint.model.feasibility import FeasibilityConfig, FeasibilityModel

    failed = [any(v is None or v != v for v in m["values"].values()) for m in data.measurements]
    if not any(failed):
        return None
    dom = JointDomain.from_description(data.variables)
    X = torch.tensor([[m["point"][v] for v in dom.names] for m in data.measurements], dtype=torch.float64)
    Y = torch.tensor([[float("nan") if f else 1.0] for f in failed], dtype=torch.float64)
    recorded = data.meta.get("config", {}).get("feasibility") or {}  # the run's settings, learning on even if off
    feas = FeasibilityModel(dom, FeasibilityConfig.model_validate({**recorded, "enabled": True}))
    feas.fit(X, Y)
    axes = (dom.control_names[0], dom.measurement_names[0])
    ia, ib = dom.names.index(axes[0]), dom.names.index(axes[1])
    centre = (dom.bounds[0] + dom.bounds[1]) / 2
    if data.final is not None:
        for c in dom.control_names:
            centre[dom.names.index(c)] = data.final["controls"][c]
    a = torch.linspace(float(dom.bounds[0, ia]), float(dom.bounds[1, ia]), n, dtype=torch.float64)
    b = torch.linspace(float(dom.bounds[0, ib]), float(dom.bounds[1, ib]), n, dtype=torch.float64)
    G = centre.repeat(n * n, 1)
    G[:, ia], G[:, ib] = a.repeat(n), b.repeat_interleave(n)
    with torch.no_grad():
        P = feas.probability(G).reshape(n, n)
    return axes, a, b, P


def plot_feasibility(data: RunData, path: Path) -> bool:
    """``feasibility.png``: failures over the model's belief, and P(success) per chosen point; ``False`` (nothing
    written) if no measurement failed."""
    belief = feasibility_belief(data)
    if belief is None:
        return False
    (xa, xb), a, b, P = belief
    plt = _pyplot()
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(11, 4.2))
    im = ax.pcolormesh(a.numpy(), b.numpy(), P.numpy(), vmin=0, vmax=1, cmap="viridis", shading="auto")
    fig.colorbar(im, ax=ax, label="P(success), the model at the end")
    ok = [m for m in data.measurements if not m.get("reason")]
    bad = [m for m in data.measurements if m.get("reason")]
    ax.plot(
        [m["point"][xa] for m in ok], [m["point"][xb] for m in ok], "o", mfc="none", mec="w", ms=4, label="succeeded"
    )
    ax.plot([m["point"][xa] for m in bad], [m["point"][xb] for m in bad], "x", color="C3", ms=5, label="failed")
    ax.set_xlabel(data.label(xa))
    ax.set_ylabel(data.label(xb))
    ax.set_title("where measurements failed (other controls at the estimate)", fontsize=9)
    ax.legend(fontsize=7, loc="lower left")
    chosen = [
        (s, r.get("p_success"), data.measurements[s].get("reason") is not None)
        for s, r in data.steps.items()
        if r.get("kind") != "initial" and r.get("p_success") is not None and s < len(data.measurements)
    ]
    for failed, color, label in ((False, "C0", "succeeded"), (True, "C3", "failed")):
        rows = [(s + 1, p) for s, p, f in chosen if f == failed]
        if rows:
            ax2.plot(*zip(*rows), "x" if failed else "o", color=color, ms=4, label=label)
    ax2.set_ylim(-0.02, 1.02)
    ax2.set_xlabel("measurement")
    ax2.set_ylabel("P(success) when chosen")
    ax2.set_title("the model's belief at each chosen point", fontsize=9)
    ax2.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def summary_markdown(data: RunData, feasibility_figure: bool = False) -> str:
    """The short markdown summary of the run."""
    n = len(data.measurements)
    reasons = Counter(m["reason"] for m in data.measurements if m.get("reason"))
    cfg = data.meta.get("config", {})
    name = data.name
    lines = [
        f"# Run report: {name}",
        "",
        f"- record: `{data.dir}`",
        f"- measurements: {n} of {data.meta.get('n_measurements', n)} ({sum(reasons.values())} failed)",
        f"- optimiser: {cfg.get('n_initial', '?')} initial points, {cfg.get('n_samples', '?')} posterior "
        f"samples, seed {cfg.get('seed', '?')}",
    ]
    lines += [
        f"- stopped early after {st['n_measured']} of {st['n_measurements']} measurements: {st['reason']}"
        for st in data.stops
    ]
    lines += [""]
    fin = data.final
    lines += ["## Estimated optimum", ""]
    if fin is None:
        lines += ["No estimate: too few valid measurements to fit the model.", ""]
    else:
        own = fin.get("argmin")  # the last estimate's own minimiser, which the recommendation averages
        head = (
            "| control | estimate |"
            + (" its latest argmin |" if own else "")
            + (" known optimum |" if data.optimum else "")
        )
        lines += [head, "|---|---|" + ("---|" if own else "") + ("---|" if data.optimum else "")]
        for k, c in enumerate(data.controls):
            row = f"| {data.label(c)} | {fin['controls'][c]:.6g} |" + (f" {own[c]:.6g} |" if own else "")
            if data.optimum:
                row += f" {data.optimum['controls'][k]:.6g} |"
            lines.append(row)
        show = data.display
        name = show.name[:1].upper() + show.name[1:]
        spread = show.format(_num(fin["objective_mean"]), _num(fin["objective_std"]), 6, 3)
        at_mean = show.format(_num(fin.get("objective_at_mean")), digits=6)
        lines += [
            "",
            f"{name} at the estimate: {spread} over {fin['n_valid']} posterior samples (on the posterior "
            f"mean: {at_mean}) after {fin['step']} measurements.",
        ]
        interval = fin.get("interval")
        if interval:
            lines += [
                "",
                f"Reported interval: {show.format_interval((_num(interval[0]), _num(interval[1])), 6)}, mean ± 2 "
                "std of the model pooled with its rougher alternatives and, while the data allow it, its fit's "
                'runner-up mode (docs/concepts.md, "What the reported '
                'interval means").',
            ]
        true = data.true_objectives()
        if true:
            t = true[-1][1]
            line = f"True {show.name} there: {show.format(t, digits=6)}"
            if data.optimum:
                opt = data.optimum["value"]
                line += f", {t / opt:.4f} × the known optimum {show.format(opt, digits=6)}"
            lines += ["", line + "."]
        for v in data.verifications:  # `multipoint run --verify`: measured at the estimate after the run
            lines += ["", f"Verified at the estimate: {verification_text(show, v)}."]
        lines.append("")
    errors = data.prediction_errors()
    if any(errors.values()):
        lines += [
            "## Convergence",
            "",
            "Prediction error of the model on each new measurement, last 10 model-based steps:",
            "",
            "| observable | median abs. error | median abs. error / predictive std |",
            "|---|---|---|",
        ]
        for o in data.observables:
            rows = errors[o][-10:]
            if rows:
                ae = statistics.median(abs(e) for _, e, _ in rows)
                z = (
                    statistics.median(abs(e) / s for _, e, s in rows if s > 0)
                    if any(s > 0 for *_, s in rows)
                    else float("nan")
                )
                lines.append(f"| {o} | {ae:.4g} | {z:.3g} |")
        lines.append("")
    timed = [r["timings"] for r in data.steps.values() if r.get("timings")]
    if timed:
        parts = sorted({k for t in timed for k in t})
        meas = [m.get("measure_seconds") or 0.0 for m in data.measurements]
        lines += [
            "## Time",
            "",
            f"Mean seconds per model-based step ({len(timed)} steps):",
            "",
            "| part | seconds |",
            "|---|---|",
        ]
        lines += [f"| {p} | {statistics.fmean(t.get(p, 0.0) for t in timed):.3g} |" for p in parts]
        lines += [f"| measure (all steps) | {statistics.fmean(meas):.3g} |", ""]
    if reasons:
        lines += ["## Failed measurements", "", "| reason | count |", "|---|---|"]
        lines += [f"| {r} | {c} |" for r, c in reasons.most_common()]
        chosen = [
            (r.get("p_success"), data.measurements[s].get("reason") is not None)
            for s, r in data.steps.items()
            if r.get("kind") != "initial" and s < len(data.measurements)
        ]
        if chosen:
            n_bad = sum(f for _, f in chosen)
            ps = [p for p, _ in chosen if p is not None]
            lines += [
                "",
                f"Of the {len(chosen)} model-based measurements {n_bad} failed "
                f"({100 * n_bad / len(chosen):.0f}%)"
                + (
                    f"; the feasibility model gave the chosen points P(success) {statistics.fmean(ps):.2f} on average"
                    if ps
                    else ""
                )
                + ".",
            ]
        if feasibility_figure:
            lines += ["", f"Where they failed, over the model's belief: [{FEASIBILITY_FIGURE}]({FEASIBILITY_FIGURE})."]
        lines.append("")
    lines += _sample_failure_lines(data)
    figures = FIGURES + ((FEASIBILITY_FIGURE,) if feasibility_figure else ())
    lines += ["## Figures", ""] + [f"![{f[:-4]}]({f})" for f in figures] + [""]
    return "\n".join(lines)


def _sample_failure_lines(data: RunData) -> list[str]:
    """The summary's section on posterior samples the procedure failed on, by reason (none if it never did)."""
    model_steps = [r for r in data.steps.values() if r.get("samples")]
    failures: Counter = Counter()
    for r in model_steps:
        failures.update(r.get("sample_failures") or {})
    if not failures:
        return []
    total = sum(r["samples"] for r in model_steps)
    hit = sum(1 for r in model_steps if r.get("sample_failures"))
    lines = [
        "## Posterior samples the procedure failed on",
        "",
        f"On {hit} of {len(model_steps)} model-based steps the objective's procedure found no valid setting on "
        f"some posterior samples: {sum(failures.values())} of {total} sample runs "
        f"({100 * sum(failures.values()) / total:.0f}%). Such a sample does not steer the next measurement.",
        "",
        "| reason | sample runs |",
        "|---|---|",
    ]
    return lines + [f"| {r} | {c} |" for r, c in failures.most_common()] + [""]


def write_report(run_dir: str | Path, out: str | Path | None = None) -> list[Path]:
    """Write the figures and ``summary.md`` of ``run_dir`` into ``out`` (default ``RUN_DIR/report``).

    Returns the paths written. Raises :class:`ReportError` if ``run_dir`` is not a run record.
    """
    data = RunData(run_dir)
    out = Path(out) if out is not None else data.dir / "report"
    out.mkdir(parents=True, exist_ok=True)
    plot_convergence(data, out / FIGURES[0])
    plot_scans(data, out / FIGURES[1])
    plot_controls(data, out / FIGURES[2])
    feasibility = plot_feasibility(data, out / FEASIBILITY_FIGURE)
    summary = out / "summary.md"
    summary.write_text(summary_markdown(data, feasibility), encoding="utf-8")
    return [out / f for f in FIGURES] + ([out / FEASIBILITY_FIGURE] if feasibility else []) + [summary]
