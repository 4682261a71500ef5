"""The ``multipoint`` command line.

    multipoint problems                              list installed problems
    multipoint run PROBLEM [--measurements N] [--seed S] [--out DIR] [--config FILE] [--option KEY=VALUE]
                           [--rerun FILE.rrd] [--rerun-serve PORT [--rerun-bind ADDR]]
    multipoint resume RUN_DIR [--measurements N] [--rerun FILE.rrd] [--rerun-serve PORT]
                                                     continue a run from its durable record
    multipoint report RUN_DIR [--out DIR]            figures and a summary from a run record

A run that ends early (the problem gave up, e.g. a machine that became unsafe, or Ctrl-C) prints why and
how to continue, keeps every measurement made, says why in ``stops.jsonl`` (and the traceback in
``error.log``) and exits with 1 (128 + the signal's number for Ctrl-C, SIGTERM or SIGHUP, which stop it as
cleanly as Ctrl-C does); a problem that cannot be set up exits with 2.

``--rerun`` writes a rerun recording of the run, ``--rerun-serve`` serves it live to a viewer (on 127.0.0.1
unless ``--rerun-bind`` says otherwise); see :mod:`multipoint.monitor`.

Plugins add subcommands through the entry-point group ``multipoint.commands`` (a function that receives the
argparse subparsers, e.g. ``multipoint emittance fit``).
"""

from __future__ import annotations

import argparse
import ipaddress
import json
import signal
import socket
import sys
import time
import traceback
from pathlib import Path
from typing import Sequence

from . import registry


class UsageError(Exception):
    """Bad command-line input found after parsing; ``main`` prints it as ``error: ...`` and exits with 2."""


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
            raise UsageError(f"--option {p!r}: expected KEY=VALUE")
        k, v = p.split("=", 1)
        out[k.strip()] = _parse_value(v)
    return out


def _load_config(path: str | None) -> dict:
    """A YAML or JSON file with optional sections ``bax`` (BAXConfig) and ``problem`` (factory options)."""
    if not path:
        return {}
    p = Path(path)
    if not p.exists():
        raise UsageError(f"--config {path!r}: no such file")
    text = p.read_text()
    try:
        import yaml

        data = yaml.safe_load(text) or {}
    except Exception as exc:  # noqa: BLE001
        raise UsageError(f"--config {path!r}: not valid YAML/JSON ({exc})")
    if not isinstance(data, dict) or set(data) - {"bax", "problem"}:
        raise UsageError(f"--config {path!r}: expected a mapping with keys 'bax' and/or 'problem', got "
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


def _integer(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected an integer")


def _rrd_path(text: str) -> Path:
    p = Path(text)
    if p.suffix != ".rrd":
        raise argparse.ArgumentTypeError(f"{text!r}: expected a file name ending in .rrd")
    if p.exists():
        raise argparse.ArgumentTypeError(f"{text!r}: the file exists; expected a new recording path")
    return p


def _port(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        v = -1
    if not 1 <= v <= 65535:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a TCP port number from 1 to 65535")
    return v


def _address(text: str) -> str:
    try:
        return str(ipaddress.ip_address(text))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected an IP address such as 127.0.0.1")


def _check_port_free(bind: str, port: int) -> str | None:
    """An error message if ``bind:port`` cannot be listened on, else None (checked before the run starts)."""
    family = socket.AF_INET6 if ":" in bind else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        try:
            s.bind((bind, port))
        except OSError as exc:
            return f"--rerun-serve {port}: cannot listen on {bind}:{port} ({exc.strerror}); expected a free port"
    return None


def _monitor_sinks(args, bax, diagnostics) -> list:
    """The rerun monitor if ``--rerun`` or ``--rerun-serve`` was given (rerun is imported only then)."""
    if args.rerun is None and args.rerun_serve is None:
        return []
    from .monitor import RerunMonitor

    mon = RerunMonitor(bax, path=args.rerun, serve_port=args.rerun_serve, bind=args.rerun_bind,
                       diagnostics=diagnostics)
    if args.rerun is not None:
        print(f"rerun recording: {args.rerun}", file=sys.stderr)
    if mon.url is not None:
        print(f"rerun: serving on {args.rerun_bind}:{args.rerun_serve}; view it with: rerun {mon.url}", file=sys.stderr)
    return [mon]


def _check_monitor_args(args) -> str | None:
    if args.rerun_bind is not None and args.rerun_serve is None:
        return f"--rerun-bind {args.rerun_bind}: only used with --rerun-serve PORT, which was not given"
    args.rerun_bind = args.rerun_bind or "127.0.0.1"
    if args.rerun_serve is not None:
        return _check_port_free(args.rerun_bind, args.rerun_serve)
    return None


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


def _execute(problem, bax, n_measurements: int, out: Path, metadata: dict, args) -> int:
    from .diagnostics import Diagnostics
    from .loop import stop_reason
    from .progress import ProgressPrinter
    from .runtime import keep_freed_memory, stop_on_signals
    from .store import RunRecord

    keep_freed_memory()  # a long run: reuse freed tensor memory instead of faulting fresh pages in each step
    out.mkdir(parents=True, exist_ok=True)
    problem.bind_run_dir(out)
    diagnostics = Diagnostics(bax, problem, run_dir=out)
    sinks = [RunRecord(out, metadata), diagnostics]
    monitors = _monitor_sinks(args, bax, diagnostics)
    sinks.extend(monitors)
    if not args.quiet:
        sinks.append(ProgressPrinter(n_measurements, problem.domain.control_names))
    stopped = None  # the exit code of a run that ended early
    try:
        with stop_on_signals():
            result = bax.run(problem, n_measurements, sinks=sinks)
    except KeyboardInterrupt as exc:  # Ctrl-C, kill, a closed terminal: 128 + the signal's number, as a shell says
        stopped, why = 128 + getattr(signal, getattr(exc, "signame", "SIGINT")), stop_reason(exc)
    except Exception as exc:  # the problem gave up (e.g. the machine was unsafe): say why, keep the traceback
        (out / "error.log").write_text(traceback.format_exc())
        stopped, why = 1, stop_reason(exc)
    finally:
        problem.close()
        for m in monitors:  # also on error or Ctrl-C: flush what was recorded, stop serving
            m.close()
    if stopped is not None:
        print(f"stopped after {bax.n_observations} of {n_measurements} measurements: {why}", file=sys.stderr)
        print(f"record: {out} (every measurement made is in it; why it stopped: stops.jsonl"
              + (", traceback: error.log)" if stopped == 1 else ")"), file=sys.stderr)
        print(f"continue with: multipoint resume {out}", file=sys.stderr)
        return stopped
    est = result.estimate
    print(f"record: {out}")
    if est is None:
        print("no estimate: too few valid measurements to fit the model")
        return 1
    ctl = ", ".join(f"{n}={v:.6g}" for n, v in zip(problem.domain.control_names, est.controls.tolist()))
    print(f"estimate: {ctl}")
    show = problem.objective_display
    print(f"{show.name}: {show.format(est.objective_mean, est.objective_std, 6, 3)} over {est.n_valid} posterior "
          f"samples (posterior mean: {show.format(est.objective_at_mean, digits=6)})")
    if problem.optimum is not None:
        true = float(problem.true_objective(est.controls.unsqueeze(0))[0])
        print(f"true {show.name} there: {show.format(true, digits=6)} = {true / problem.optimum.value:.4f} x the "
              f"known optimum {show.format(problem.optimum.value, digits=6)}")
    return 0


def _build_problem(name: str, options: dict):
    """The registered problem, or ``None`` after printing why it could not be built."""
    try:
        return registry.make_problem(name, **options)
    except registry.UnknownProblemError as exc:
        print(f"error: {exc}", file=sys.stderr)
    except (TypeError, ValueError, OSError) as exc:  # bad options or missing files: the message names them
        print(f"error: problem {name!r} options {options}: {exc}", file=sys.stderr)
    except Exception as exc:  # noqa: BLE001 - e.g. a machine that does not answer: a line, not a traceback
        print(f"error: problem {name!r} could not be set up: {type(exc).__name__}: {exc}", file=sys.stderr)
    return None


def cmd_run(args) -> int:
    from .bax import BAXConfig, MultipointBAX

    problem_msg = _check_monitor_args(args)
    if problem_msg:
        print(f"error: {problem_msg}", file=sys.stderr)
        return 2
    cfg = _load_config(args.config)
    options = {**(cfg.get("problem") or {}), **_parse_options(args.option)}
    problem = _build_problem(args.problem, options)
    if problem is None:
        return 2
    bax_cfg = dict(cfg.get("bax") or {})
    if args.seed is not None:
        bax_cfg["seed"] = args.seed
    try:
        config = BAXConfig(**bax_cfg)
    except Exception as exc:  # pydantic ValidationError names field, value and expectation
        print(f"error: bax configuration: {exc}", file=sys.stderr)
        return 2
    if args.measurements <= config.n_initial:  # allowed (a short look at the machine), but say what it means
        print(f"note: --measurements {args.measurements} is within the initial design of {config.n_initial} random "
              "points (bax.n_initial): no model-based step and no estimate", file=sys.stderr)
    out = Path(args.out or f"runs/{args.problem}-{time.strftime('%Y%m%d-%H%M%S')}")
    if (out / "measurements.jsonl").exists():
        print(f"error: --out {str(out)!r} already holds a run; use 'multipoint resume {out}'", file=sys.stderr)
        return 2
    bax = MultipointBAX.for_problem(problem, config)
    meta = dict(problem_name=args.problem, problem_options=options, n_measurements=args.measurements)
    if problem.optimum is not None:  # benchmarks: lets the report compare with the truth from the record alone
        meta["known_optimum"] = dict(controls=problem.optimum.controls.tolist(), value=problem.optimum.value)
    return _execute(problem, bax, args.measurements, out, meta, args)


def cmd_resume(args) -> int:
    from .bax import BAXConfig, MultipointBAX
    from .store import last_model_state, load_argmins, load_measurements

    problem_msg = _check_monitor_args(args)
    if problem_msg:
        print(f"error: {problem_msg}", file=sys.stderr)
        return 2
    run_dir = Path(args.run_dir)
    meta_path = run_dir / "run.json"
    if not meta_path.exists():
        print(f"error: {str(run_dir)!r} is not a run directory (no run.json)", file=sys.stderr)
        return 2
    meta = json.loads(meta_path.read_text())
    problem = _build_problem(meta["problem_name"], meta.get("problem_options", {}))
    if problem is None:
        return 2
    config = BAXConfig(**meta["config"])
    bax = MultipointBAX.for_problem(problem, config)
    names = [v["name"] for v in meta["problem"]["domain"]]
    X, Y, reasons = load_measurements(run_dir, names, meta["problem"]["observables"])
    if X.shape[0]:
        bax.observe(X, Y, reasons)
        bax.model.warm_start = last_model_state(run_dir)  # fit exactly as the uninterrupted run would
        bax.restore_argmins(load_argmins(run_dir, list(problem.domain.control_names)))  # and recommend so
    n = args.measurements or meta["n_measurements"]
    keep = dict(problem_name=meta["problem_name"], problem_options=meta.get("problem_options", {}),
                n_measurements=n)
    return _execute(problem, bax, n, run_dir, keep, args)


def cmd_report(args) -> int:
    from .report import ReportError, write_report

    try:
        files = write_report(args.run_dir, args.out)
    except ReportError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for f in files:
        print(f)
    return 0


def _add_monitor_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--rerun", type=_rrd_path, metavar="FILE.rrd", help="write a rerun recording of the run")
    p.add_argument("--rerun-serve", type=_port, metavar="PORT", help="serve the recording live on this port")
    p.add_argument("--rerun-bind", type=_address, metavar="ADDR",
                   help="address to serve on (default 127.0.0.1: this machine only)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="multipoint", description="Multipoint-BAX optimisation")
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("problems", help="list installed problems")
    p.set_defaults(func=cmd_problems)
    p = sub.add_parser("run", help="run Multipoint-BAX on a problem")
    p.add_argument("problem")
    p.add_argument("--measurements", "-n", type=_positive("--measurements"), default=60)
    p.add_argument("--seed", type=_integer, default=None)
    p.add_argument("--out", help="run directory (default runs/PROBLEM-TIMESTAMP)")
    p.add_argument("--config", help="YAML/JSON with 'bax' and 'problem' sections")
    p.add_argument("--option", "-o", action="append", default=[], metavar="KEY=VALUE", help="problem option")
    p.add_argument("--quiet", "-q", action="store_true")
    _add_monitor_args(p)
    p.set_defaults(func=cmd_run)
    p = sub.add_parser("resume", help="continue a run from its record")
    p.add_argument("run_dir")
    p.add_argument("--measurements", "-n", type=_positive("--measurements"), default=None)
    p.add_argument("--quiet", "-q", action="store_true")
    _add_monitor_args(p)
    p.set_defaults(func=cmd_resume)
    p = sub.add_parser("report", help="figures and a markdown summary from a run record")
    p.add_argument("run_dir")
    p.add_argument("--out", help="output directory (default RUN_DIR/report)")
    p.set_defaults(func=cmd_report)
    for ep in registry.plugin_commands():
        try:
            ep.load()(sub)
        except Exception as exc:  # noqa: BLE001 - a broken plugin must not take the core CLI down
            print(f"warning: plugin command {ep.name!r} ({ep.value}) failed to load: {exc}", file=sys.stderr)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except UsageError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
