"""The ``multipoint`` command line.

    multipoint problems                              list installed problems
    multipoint run PROBLEM [--measurements N] [--seed S] [--out DIR] [--config FILE] [--option KEY=VALUE]
    multipoint resume RUN_DIR [--measurements N]     continue a run from its durable record

Plugins add subcommands through the entry-point group ``multipoint.commands`` (a function that receives the
argparse subparsers, e.g. ``multipoint emittance fit``).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Sequence

from . import registry


def _parse_value(text: str):
    """``KEY=VALUE`` values: JSON if it parses (numbers, booleans, lists), else the plain string."""
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def _parse_options(pairs: Sequence[str]) -> dict:
    out = {}
    for p in pairs:
        if "=" not in p:
            raise SystemExit(f"--option {p!r}: expected KEY=VALUE")
        k, v = p.split("=", 1)
        out[k.strip()] = _parse_value(v)
    return out


def _load_config(path: str | None) -> dict:
    """A YAML or JSON file with optional sections ``bax`` (BAXConfig) and ``problem`` (factory options)."""
    if not path:
        return {}
    p = Path(path)
    if not p.exists():
        raise SystemExit(f"--config {path!r}: no such file")
    text = p.read_text()
    try:
        import yaml

        data = yaml.safe_load(text) or {}
    except Exception as exc:  # noqa: BLE001
        raise SystemExit(f"--config {path!r}: not valid YAML/JSON ({exc})")
    if not isinstance(data, dict) or set(data) - {"bax", "problem"}:
        raise SystemExit(f"--config {path!r}: expected a mapping with keys 'bax' and/or 'problem', got "
                         f"{sorted(data) if isinstance(data, dict) else type(data).__name__}")
    return data


def _positive(name: str):
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name}={text!r}: expected a positive integer")
        if v < 1:
            raise argparse.ArgumentTypeError(f"{name}={text!r}: expected a positive integer")
        return v
    return parse


def cmd_problems(args) -> int:
    problems = registry.available_problems()
    if not problems:
        print("no problems installed")
        return 1
    width = max(len(n) for n in problems)
    for name, ep in sorted(problems.items()):
        dist = ep.dist.name if ep.dist is not None else "?"
        print(f"{name:<{width}}  {ep.value}  ({dist})")
    return 0


def _execute(problem, bax, n_measurements: int, out: Path, metadata: dict, quiet: bool) -> int:
    from .progress import ProgressPrinter
    from .store import RunRecord

    sinks = [RunRecord(out, metadata)]
    if not quiet:
        sinks.append(ProgressPrinter(n_measurements, problem.domain.control_names))
    sinks.extend(metadata.pop("_extra_sinks", []))
    try:
        result = bax.run(problem, n_measurements, sinks=sinks)
    finally:
        problem.close()
    est = result.estimate
    print(f"record: {out}")
    if est is None:
        print("no estimate: too few valid measurements to fit the model")
        return 1
    ctl = ", ".join(f"{n}={v:.6g}" for n, v in zip(problem.domain.control_names, est.controls.tolist()))
    print(f"estimate: {ctl}")
    print(f"objective: {est.objective_mean:.6g} ± {est.objective_std:.3g} over {est.n_valid} posterior samples "
          f"(posterior mean: {est.objective_at_mean:.6g})")
    if problem.optimum is not None:
        true = float(problem.true_objective(est.controls.unsqueeze(0))[0])
        print(f"true objective there: {true:.6g} = {true / problem.optimum.value:.4f} x the known optimum "
              f"{problem.optimum.value:.6g}")
    return 0


def cmd_run(args) -> int:
    from .bax import BAXConfig, MultipointBAX

    cfg = _load_config(args.config)
    options = {**(cfg.get("problem") or {}), **_parse_options(args.option)}
    try:
        problem = registry.make_problem(args.problem, **options)
    except registry.UnknownProblemError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except TypeError as exc:
        print(f"error: problem {args.problem!r} options {options}: {exc}", file=sys.stderr)
        return 2
    bax_cfg = dict(cfg.get("bax") or {})
    if args.seed is not None:
        bax_cfg["seed"] = args.seed
    try:
        config = BAXConfig(**bax_cfg)
    except Exception as exc:  # pydantic ValidationError names field, value and expectation
        print(f"error: bax configuration: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out or f"runs/{args.problem}-{time.strftime('%Y%m%d-%H%M%S')}")
    if (out / "measurements.jsonl").exists():
        print(f"error: --out {str(out)!r} already holds a run; use 'multipoint resume {out}'", file=sys.stderr)
        return 2
    bax = MultipointBAX.for_problem(problem, config)
    meta = dict(problem_name=args.problem, problem_options=options, n_measurements=args.measurements)
    return _execute(problem, bax, args.measurements, out, meta, args.quiet)


def cmd_resume(args) -> int:
    from .bax import BAXConfig, MultipointBAX
    from .store import load_measurements, read_jsonl

    run_dir = Path(args.run_dir)
    meta_path = run_dir / "run.json"
    if not meta_path.exists():
        print(f"error: {str(run_dir)!r} is not a run directory (no run.json)", file=sys.stderr)
        return 2
    meta = json.loads(meta_path.read_text())
    problem = registry.make_problem(meta["problem_name"], **meta.get("problem_options", {}))
    config = BAXConfig(**meta["config"])
    bax = MultipointBAX.for_problem(problem, config)
    names = [v["name"] for v in meta["problem"]["domain"]]
    X, Y, reasons = load_measurements(run_dir, names, meta["problem"]["observables"])
    if X.shape[0]:
        bax.observe(X, Y, reasons)
    n = args.measurements or meta["n_measurements"]
    keep = dict(problem_name=meta["problem_name"], problem_options=meta.get("problem_options", {}),
                n_measurements=n)
    return _execute(problem, bax, n, run_dir, keep, args.quiet)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="multipoint", description="Multipoint-BAX optimisation")
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("problems", help="list installed problems")
    p.set_defaults(func=cmd_problems)
    p = sub.add_parser("run", help="run Multipoint-BAX on a problem")
    p.add_argument("problem")
    p.add_argument("--measurements", "-n", type=_positive("--measurements"), default=60)
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--out", help="run directory (default runs/PROBLEM-TIMESTAMP)")
    p.add_argument("--config", help="YAML/JSON with 'bax' and 'problem' sections")
    p.add_argument("--option", "-o", action="append", default=[], metavar="KEY=VALUE", help="problem option")
    p.add_argument("--quiet", "-q", action="store_true")
    p.set_defaults(func=cmd_run)
    p = sub.add_parser("resume", help="continue a run from its record")
    p.add_argument("run_dir")
    p.add_argument("--measurements", "-n", type=_positive("--measurements"), default=None)
    p.add_argument("--quiet", "-q", action="store_true")
    p.set_defaults(func=cmd_resume)
    for ep in registry.plugin_commands():
        try:
            ep.load()(sub)
        except Exception as exc:  # noqa: BLE001 - a broken plugin must not take the core CLI down
            print(f"warning: plugin command {ep.name!r} ({ep.value}) failed to load: {exc}", file=sys.stderr)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
