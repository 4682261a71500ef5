"""The ``multipoint`` command line.

    multipoint problems [NAME]                       list installed problems, or NAME's options
    multipoint run PROBLEM [--measurements N] [--seed S] [--out DIR] [--config FILE] [--option KEY=VALUE]
                           [--rerun FILE.rrd] [--rerun-serve PORT [--rerun-bind ADDR [--allow-remote]]]
    multipoint resume RUN_DIR [--measurements N] [--rerun FILE.rrd] [--rerun-serve PORT]
                                                     continue a run from its durable record
    multipoint report RUN_DIR [--out DIR]            figures and a summary from a run record

Exit codes (:mod:`multipoint.cli.exits` is their one definition): 0 finished, 1 stopped early, 2 refused, 3 finished
with warnings, 4 the problem could not put its system back as it found it, 128 + N stopped by signal N. A run that
ends early
(the problem gave up, e.g. a machine that became unsafe, or Ctrl-C) prints why and how to continue, keeps
every measurement made, says why in ``stops.jsonl`` (and the traceback in ``error.log``); Ctrl-C, SIGTERM
and SIGHUP stop it as cleanly as each other. Every run and resume ends with a line in ``exits.jsonl``.

What the command line asks of a problem beyond :class:`multipoint.contract.problem.MultipointProblem`: ``close()`` may
return what it could not put back as it found it, ``{name: why}`` (``{}``: everything put back; ``None``:
nothing to put back); a ``dry_run`` attribute that is true says it measures nothing, so its NaN measurements
are the expected outcome, not failures. ``bind_run_dir`` may refuse a run directory (a ``ValueError``: e.g. a
resumed record made with another configuration).

``multipoint resume`` checks the record first and refuses a damaged one with the file, the line and the field
(exit 2; a torn last line, left by a crash while it was written, is the one repair), a record that cannot
rebuild its problem (recorded from Python with a problem not built by the registry: resume it with
``multipoint.resume(RUN_DIR, problem=...)``), and a problem whose domain or observables differ from the recorded
ones. ``run`` and ``resume`` write the same record as a run from Python (:class:`multipoint.record.store.RunRecord`),
plus the ``exits.jsonl`` line of the process.

``--rerun`` writes a rerun recording of the run, ``--rerun-serve`` serves it live to a viewer (on 127.0.0.1
unless ``--rerun-bind`` says otherwise; an address other hosts can reach needs ``--allow-remote``); see
:mod:`multipoint.views.monitor`.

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
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

from multipoint.cli.exits import ExitCode, outcome, run_warnings
from multipoint.contract import registry
from multipoint.views.addresses import client_address, host_port, is_loopback, is_wildcard

if TYPE_CHECKING:  # pragma: no cover
    from multipoint.optimiser.steps import RunResult


class UsageError(Exception):
    """Bad command-line input found after parsing; ``main`` prints it as ``error: ...`` and exits with 2."""


def _parse_value(text: str):
    """``KEY=VALUE`` values: JSON if it parses (numbers, booleans, lists), else the plain string."""
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def _parse_options(pairs: Sequence[str]) -> dict:
    """``KEY=VALUE`` pairs as options; a dotted key sets a nested one (``minimiser.n_candidates=64``)."""
    out: dict = {}
    for p in pairs:
        if "=" not in p:
            raise UsageError(f"--option {p!r}: expected KEY=VALUE")
        k, v = p.split("=", 1)
        *parents, last = [part.strip() for part in k.split(".")]
        if not all(parents) or not last:
            raise UsageError(f"--option {p!r}: expected KEY=VALUE with KEY a name or dotted names (a.b)")
        _merge(out, _nest(parents, {last: _parse_value(v)}))
    return out


def _nest(parents: list[str], leaf: dict) -> dict:
    for name in reversed(parents):
        leaf = {name: leaf}
    return leaf


def _merge(into: dict, update: dict) -> dict:
    """``update`` merged into ``into`` (nested mappings merged key by key, other values replaced)."""
    for k, v in update.items():
        if isinstance(v, dict) and isinstance(into.get(k), dict):
            _merge(into[k], v)
        else:
            into[k] = v
    return into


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
        raise UsageError(
            f"--config {path!r}: expected a mapping with keys 'bax' and/or 'problem', got "
            f"{sorted(data) if isinstance(data, dict) else type(data).__name__}"
        )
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
    from multipoint.views.monitor import RerunMonitor

    mon = RerunMonitor(bax, path=args.rerun, serve_port=args.rerun_serve, bind=args.rerun_bind, diagnostics=diagnostics)
    if args.rerun is not None:
        print(f"rerun recording: {args.rerun}", file=sys.stderr)
    if mon.url is not None:
        where = host_port(args.rerun_bind, args.rerun_serve)
        if is_wildcard(args.rerun_bind):
            where += " (every interface)"
        print(f"rerun: serving on {where}; view it with: rerun {mon.url}", file=sys.stderr)
        if not is_loopback(args.rerun_bind):
            remote = host_port(client_address(args.rerun_bind), args.rerun_serve)
            print(f"rerun: from another host: rerun rerun+http://{remote}/proxy", file=sys.stderr)
    return [mon]


def _check_monitor_args(args) -> str | None:
    if args.rerun_bind is not None and args.rerun_serve is None:
        return f"--rerun-bind {args.rerun_bind}: only used with --rerun-serve PORT, which was not given"
    args.rerun_bind = args.rerun_bind or "127.0.0.1"
    if args.allow_remote and is_loopback(args.rerun_bind):
        return "--allow-remote: only used with --rerun-bind ADDR for an address other hosts can reach"
    if not is_loopback(args.rerun_bind) and not args.allow_remote:
        return (
            f"--rerun-bind {args.rerun_bind}: not a loopback address, so every host that can reach it could "
            "watch the run; expected 127.0.0.1 or ::1, or pass --allow-remote to serve there anyway"
        )
    if args.rerun_serve is not None:
        return _check_port_free(args.rerun_bind, args.rerun_serve)
    return None


def cmd_problems(args) -> int:
    if args.name is not None:
        return _show_problem(args.name)
    problems = registry.available_problems()
    if not problems:
        print("no problems installed")
        return 1
    width = max(len(n) for n in problems)
    for name, ep in sorted(problems.items()):
        dist = ep.dist.name if ep.dist is not None else "?"
        print(f"{name:<{width}}  {ep.value}  ({dist})")
    return 0


def _show_problem(name: str) -> int:
    """``multipoint problems NAME``: where the problem comes from, what it is, and its options."""
    import inspect

    from multipoint.contract.options import describe_options

    try:
        ep = registry.problem_entry_point(name)
        factory = ep.load()
    except registry.UnknownProblemError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    dist = ep.dist.name if ep.dist is not None else "?"
    print(f"{name}  {ep.value}  ({dist})")
    doc = inspect.cleandoc(factory.__doc__ or "").split("\n\n")[0].replace("``", "")
    if doc:
        print(doc)
    model = registry.problem_options(name)
    if model is None:
        print("options: not declared (the factory takes **options; see its documentation)")
        return 0
    docs = describe_options(model)
    if not docs:
        print("options: none")
        return 0
    print("options (-o KEY=VALUE, a dotted KEY for a nested one, or the 'problem' section of --config):")
    widths = [max(len(getattr(d, f)) for d in docs) for f in ("name", "type", "default")]
    for d in docs:
        print(f"  {d.name:<{widths[0]}}  {d.type:<{widths[1]}}  {d.default:<{widths[2]}}  {d.description}".rstrip())
    return 0


def _close(problem) -> tuple[dict[str, str] | None, int | None]:
    """Close the problem with stop signals held (its clean-up, e.g. a restore, is never cut short).

    Returns what it could not put back (``None``: nothing to put back; see the module docstring) and the first
    stop signal that arrived meanwhile, if any.
    """
    from multipoint.common.runtime import hold_stop_signals

    with hold_stop_signals(redeliver=False) as hold:
        try:
            left = problem.close()
        except Exception as exc:  # noqa: BLE001 - a close that fails has not put things back
            left = {"close": f"{type(exc).__name__}: {exc}"}
    if left is not None and not isinstance(left, dict):
        left = {"close": f"returned {left!r}, expected a mapping of what was not put back"} if left else {}
    return left, (hold.held[0] if hold.held else None)


@dataclass
class _Ending:
    """How a run ended.

    Attributes:
        stopped: the exit code of a run that stopped early (``None``: it finished); why: the reason.
        result: the run's result (``None`` if it stopped); verification: the ``--verify`` row, if measured.
        left: what the problem could not put back (``None``: nothing to put back); signum: a stop signal that
            arrived while the problem closed.
    """

    stopped: int | None
    why: str | None
    result: RunResult | None
    verification: dict | None
    left: dict[str, str] | None
    signum: int | None


def _execute(problem, bax, n_measurements: int, out: Path, args) -> int:
    """Run ``bax`` on ``problem`` for ``n_measurements`` into the record ``out``, and return the exit code: bind
    the record, say what the run will do, build its sinks, run it until it ends, conclude, record the exit."""
    from multipoint.common.runtime import keep_freed_memory

    keep_freed_memory()  # a long run: reuse freed tensor memory instead of faulting fresh pages in each step
    refused = _bind_record(problem, out)
    if refused is not None:
        return refused
    _announce(problem, bax, n_measurements)
    sinks, monitors = _run_sinks(problem, bax, n_measurements, out, args)
    ending = _run_until_done(problem, bax, n_measurements, out, args, sinks, monitors)
    code, why, warnings = _conclude(problem, bax, n_measurements, out, ending)
    _record_exit(problem, bax, n_measurements, out, code, why, warnings, ending.left)
    return int(code)


def _bind_record(problem, out: Path) -> int | None:
    """Create the run directory and hand it to the problem; the exit code if the problem refuses it."""
    out.mkdir(parents=True, exist_ok=True)
    try:
        problem.bind_run_dir(out)  # e.g. a machine records where it started, or refuses a record made otherwise
    except (ValueError, OSError) as exc:
        print(f"error: {out}: {exc}", file=sys.stderr)
        left, _ = _close(problem)
        return _report_left(left) or ExitCode.REFUSED
    return None


def _announce(problem, bax, n_measurements: int) -> None:
    """Say what a dry run does, or that the run ends within the initial design (on standard error)."""
    if problem.dry_run:
        print(
            f"dry run: {problem.name} writes nothing; each of the {n_measurements} points is checked, not "
            "measured (without measurements there is no model: every point is drawn at random over the domain, "
            "as in the initial design)",
            file=sys.stderr,
        )
    elif n_measurements <= bax.config.n_initial:  # allowed (a short look at the machine), but say what it means
        print(
            f"note: --measurements {n_measurements} is within the initial design of {bax.config.n_initial} random "
            "points (bax.n_initial): no model-based step and no estimate",
            file=sys.stderr,
        )


def _run_sinks(problem, bax, n_measurements: int, out: Path, args) -> tuple[list, list]:
    """The run's sinks (the record, its diagnostics, the monitors asked for, progress unless quiet) and, among
    them, the monitors (closed however the run ends)."""
    from multipoint.optimiser.diagnostics import Diagnostics
    from multipoint.record.store import RunRecord
    from multipoint.views.progress import ProgressPrinter

    diagnostics = Diagnostics(bax, problem, run_dir=out)
    sinks = [RunRecord(out), diagnostics]  # run.json as a run from Python writes it (multipoint.record.store)
    monitors = _monitor_sinks(args, bax, diagnostics)
    sinks.extend(monitors)
    if not args.quiet:
        sinks.append(ProgressPrinter(n_measurements, problem.domain.control_names, dry_run=problem.dry_run))
    return sinks, monitors


def _run_until_done(problem, bax, n_measurements: int, out: Path, args, sinks: list, monitors: list) -> _Ending:
    """Run (and verify, if asked) with stop signals turned into a clean stop; close the problem and the monitors
    however it ends."""
    from multipoint.common.runtime import stop_on_signals, stop_reason

    stopped, why, result, verification = None, None, None, None
    try:
        with stop_on_signals():
            result = bax.run(problem, n_measurements, sinks=sinks)
            if args.verify and result.estimate is not None and not problem.dry_run:
                verification = _verify(problem, result.estimate, out)  # measured while the problem is open
    except KeyboardInterrupt as exc:  # Ctrl-C, kill, a closed terminal: 128 + the signal's number, as a shell says
        stopped, why = 128 + getattr(signal, getattr(exc, "signame", "SIGINT")), stop_reason(exc)
    except Exception as exc:  # the problem gave up (e.g. the machine was unsafe): say why, keep the traceback
        (out / "error.log").write_text(traceback.format_exc())
        stopped, why = ExitCode.STOPPED, stop_reason(exc)
    finally:
        left, signum = _close(problem)
        for m in monitors:  # also on error or Ctrl-C: flush what was recorded, stop serving
            m.close()
    return _Ending(stopped, why, result, verification, left, signum)


def _conclude(problem, bax, n_measurements: int, out: Path, ending: _Ending) -> tuple[int, str | None, list[str]]:
    """Print how the run ended (the record, the estimate, the verification, the warnings); the exit code, why
    the run ended early (if it did) and the warnings."""
    warnings: list[str] = []
    why = ending.why
    if ending.stopped is not None:
        print(f"stopped after {bax.n_observations} of {n_measurements} measurements: {why}", file=sys.stderr)
        print(
            f"record: {out} (every measurement made is in it; why it stopped: stops.jsonl"
            + (", traceback: error.log)" if ending.stopped == 1 else ")"),
            file=sys.stderr,
        )
        print(f"continue with: multipoint resume {out}", file=sys.stderr)
        code = ending.stopped
    else:
        assert ending.result is not None  # a run that did not stop has a result
        est = ending.result.estimate
        print(f"record: {out}")
        if problem.dry_run:
            print(
                f"dry run: {bax.n_observations} points checked, nothing written (each one's outcome: "
                f"{out / 'measurements.jsonl'})"
            )
        else:
            warnings = run_warnings(bax.reasons, est)
        if est is not None:
            _print_estimate(problem, est)
        if ending.verification is not None:
            _print_verification(problem, ending.verification)
            if ending.verification["reason"]:
                warnings.append(f"the verification query at the estimate failed: {ending.verification['reason']}")
        for w in warnings:
            print(f"warning: {w}", file=sys.stderr)
        code = ExitCode.WARNINGS if warnings else ExitCode.OK
        if ending.signum is not None:  # a stop signal while the problem closed: the run is done, say it was asked
            code, why = 128 + ending.signum, f"stop signal {signal.Signals(ending.signum).name} while closing"
    return _report_left(ending.left) or code, why, warnings


def _record_exit(
    problem,
    bax,
    n_measurements: int,
    out: Path,
    code: int,
    why: str | None,
    warnings: list[str],
    left: dict[str, str] | None,
) -> None:
    """Append how the process ended to the record's ``exits.jsonl``."""
    from multipoint.record.store import append_exit

    append_exit(
        out,
        dict(
            exit_code=int(code),
            outcome=outcome(code),
            reason=why,
            n_measured=bax.n_observations,
            n_measurements=n_measurements,
            dry_run=problem.dry_run,
            warnings=warnings,
            restored=None if left is None else not left,
            not_restored={str(k): str(v) for k, v in (left or {}).items()},
        ),
    )


def _report_left(left: dict[str, str] | None) -> int | None:
    """Print what the problem could not put back as it found it; the exit code that says so, if anything."""
    if not left:
        return None
    print(f"error: not put back as found ({len(left)}); check before going on:", file=sys.stderr)
    for name, why in left.items():
        print(f"  {name}: {why}", file=sys.stderr)
    return ExitCode.NOT_RESTORED


def _verify(problem, est, out: Path) -> dict:
    """Measure the objective at the recommended controls by one full query (``--verify``) and append it, with
    every point measured, to ``verification.jsonl`` in the run directory. A query that raises is recorded with
    its reason (the run's own record is complete either way)."""
    from multipoint.record.record_format import VerificationLine
    from multipoint.record.store import JsonLines

    names = problem.domain.control_names
    row = dict(
        controls=dict(zip(names, est.controls.tolist())),
        model_mean=est.objective_mean,
        model_std=est.objective_std,
        time=time.time(),
    )
    try:
        q = problem.query_objective(est.controls)
        row.update(
            value=q.value,
            interval=None if q.interval is None else list(q.interval),
            reason=q.reason,
            n_measurements=q.n_measurements,
            points=q.points.tolist(),
            values=q.values.tolist(),
        )
    except Exception as exc:  # noqa: BLE001 - e.g. the machine refused: say so, keep the run's result
        row.update(
            value=float("nan"),
            interval=None,
            reason=f"{type(exc).__name__}: {exc}",
            n_measurements=0,
            points=[],
            values=[],
        )
    record = JsonLines(out / "verification.jsonl", VerificationLine)
    record.append(row)
    record.close()
    return row


def _print_verification(problem, row: dict) -> None:
    from multipoint.views.report import verification_text

    print(f"verification at the estimate: {verification_text(problem.objective_display, row)}")


def _print_estimate(problem, est) -> None:
    ctl = ", ".join(f"{n}={v:.6g}" for n, v in zip(problem.domain.control_names, est.controls.tolist()))
    print(f"estimate: {ctl}")
    show, caps = problem.objective_display, problem.capabilities
    print(
        f"{show.name}: {show.format(est.objective_mean, est.objective_std, 6, 3)} over {est.n_valid} posterior "
        f"samples (posterior mean: {show.format(est.objective_at_mean, digits=6)})"
    )
    if est.interval is not None:
        pooled = [m["kind"] for m in est.interval_members or [] if m["pooled"]]
        also = " and its fit's runner-up mode" if "runner-up" in pooled else ""
        print(f"interval: {show.format_interval(est.interval)} (the model pooled with its rougher alternatives{also})")
    if caps.true_objective and caps.optimum is not None:
        true = float(problem.true_objective(est.controls.unsqueeze(0))[0])
        print(
            f"true {show.name} there: {show.format(true, digits=6)} = {true / problem.optimum.value:.4f} x the "
            f"known optimum {show.format(problem.optimum.value, digits=6)}"
        )


def _problem_options(name: str, options: dict) -> dict | None:
    """``options`` validated for problem ``name`` (what the record keeps), or ``None`` after printing why not.

    Done before anything is built, so that a bad option never connects to a machine."""
    from multipoint.contract.options import OptionsError

    try:
        return registry.validate_problem_options(name, options)
    except (registry.UnknownProblemError, OptionsError) as exc:
        print(f"error: {exc}", file=sys.stderr)
    return None


def _build_problem(name: str, options: dict):
    """The registered problem, or ``None`` after printing why it could not be built."""
    from multipoint.contract.options import OptionsError

    try:
        return registry.make_problem(name, **options)
    except (registry.UnknownProblemError, OptionsError) as exc:  # the message names the problem and option
        print(f"error: {exc}", file=sys.stderr)
    except (TypeError, ValueError, OSError) as exc:  # bad options or missing files: the message names them
        print(f"error: problem {name!r} options {options}: {exc}", file=sys.stderr)
    except Exception as exc:  # noqa: BLE001 - e.g. a machine that does not answer: a line, not a traceback
        print(f"error: problem {name!r} could not be set up: {type(exc).__name__}: {exc}", file=sys.stderr)
    return None


def cmd_run(args) -> int:
    from multipoint.optimiser.bax import BAXConfig, MultipointBAX

    problem_msg = _check_monitor_args(args)
    if problem_msg:
        print(f"error: {problem_msg}", file=sys.stderr)
        return 2
    cfg = _load_config(args.config)
    section = cfg.get("problem") or {}
    if not isinstance(section, dict):
        raise UsageError(f"--config {args.config!r}: 'problem' is {section!r}, expected a mapping of options")
    bax_cfg = dict(cfg.get("bax") or {})
    if args.seed is not None:
        bax_cfg["seed"] = args.seed
    try:  # everything is validated before the problem is built (which may connect to a machine)
        config = BAXConfig(**bax_cfg)
    except Exception as exc:  # pydantic ValidationError names field, value and expectation
        print(f"error: bax configuration: {exc}", file=sys.stderr)
        return 2
    options = _problem_options(args.problem, _merge(dict(section), _parse_options(args.option)))
    if options is None:
        return 2
    out = Path(args.out or f"runs/{args.problem}-{time.strftime('%Y%m%d-%H%M%S')}")
    if (out / "measurements.jsonl").exists():
        print(f"error: --out {str(out)!r} already holds a run; use 'multipoint resume {out}'", file=sys.stderr)
        return 2
    problem = _build_problem(args.problem, options)
    if problem is None:
        return 2
    bax = MultipointBAX.for_problem(problem, config)
    return _execute(problem, bax, args.measurements, out, args)


def _replay_warning(problem, seeds: list | None) -> str | None:
    """See :func:`multipoint.optimiser.resuming.replay_warning`."""
    from multipoint.optimiser.resuming import replay_warning

    return replay_warning(problem, seeds)


def _read_record(run_dir: Path):
    """The checked record of ``run_dir`` and its optimiser configuration: ``(recorded, config)``.

    Raises:
        RecordError: anything damaged, missing or inconsistent (the file, the line and the field).
    """
    from multipoint.optimiser.resuming import recorded_config
    from multipoint.record.store import read_record

    recorded = read_record(run_dir)
    return recorded, recorded_config(recorded)


def cmd_resume(args) -> int:
    from multipoint.optimiser.resuming import problem_changes, repair_record, restored_solver, why_not_rebuildable
    from multipoint.record.store import RecordError

    problem_msg = _check_monitor_args(args)
    if problem_msg:
        print(f"error: {problem_msg}", file=sys.stderr)
        return 2
    run_dir = Path(args.run_dir)
    if not (run_dir / "run.json").exists():
        print(f"error: {str(run_dir)!r} is not a run directory (no run.json)", file=sys.stderr)
        return 2
    try:
        recorded, _ = _read_record(run_dir)  # the configuration checked with the rest
    except RecordError as exc:
        print(f"error: {exc}", file=sys.stderr)
        print(
            f"nothing was resumed or changed: the record {run_dir} needs a look (a copy of it with the damaged "
            "line fixed or removed by hand can be resumed)",
            file=sys.stderr,
        )
        return ExitCode.REFUSED
    header = recorded.header
    why = why_not_rebuildable(recorded)  # e.g. recorded from Python with a problem that is not registered
    if why:
        print(f"error: {why}", file=sys.stderr)
        return ExitCode.REFUSED
    options = _problem_options(header.problem_name, header.problem_options or {})
    if options is None:
        return 2
    problem = _build_problem(header.problem_name, options)
    if problem is None:
        return 2
    changes = problem_changes(recorded, problem)
    if changes:
        print(
            f"error: {run_dir}: problem {header.problem_name!r} with the recorded options is not the recorded one "
            f"({'; '.join(changes)}); a resume continues only the problem it recorded: start a new run",
            file=sys.stderr,
        )
        left, _ = _close(problem)
        return _report_left(left) or ExitCode.REFUSED
    for note in repair_record(run_dir):  # the one repair: a line a crash tore while writing it (never completed)
        print(f"note: {note}", file=sys.stderr)
    if not recorded.n_measured:
        print("note: no measurement recorded yet: the run starts from its first", file=sys.stderr)
    bax = restored_solver(recorded, problem)  # fits and recommends exactly as the uninterrupted run would
    if recorded.n_measured:
        warning = _replay_warning(problem, recorded.measurement_seeds)
        if warning:
            print(f"warning: {warning}", file=sys.stderr)
    n = args.measurements or header.n_measurements
    return _execute(problem, bax, n, run_dir, args)


def cmd_report(args) -> int:
    from multipoint.record.store import RecordError
    from multipoint.views.report import ReportError, write_report

    try:  # a damaged record is refused as resume refuses it (RecordError), not drawn
        files = write_report(args.run_dir, args.out)
    except (ReportError, RecordError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for f in files:
        print(f)
    return 0


def _add_monitor_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--rerun", type=_rrd_path, metavar="FILE.rrd", help="write a rerun recording of the run")
    p.add_argument("--rerun-serve", type=_port, metavar="PORT", help="serve the recording live on this port")
    p.add_argument(
        "--rerun-bind", type=_address, metavar="ADDR", help="address to serve on (default 127.0.0.1: this machine only)"
    )
    p.add_argument(
        "--allow-remote",
        action="store_true",
        help="allow a --rerun-bind address other hosts can reach (e.g. 0.0.0.0: every interface)",
    )


VERIFY_HELP = (
    "after the run, measure the objective at the recommended controls by one full query (the problem's "
    "machine-side procedure, e.g. an adaptive quad scan and its fit) and report it with its interval; "
    "written to verification.jsonl. The model's own spread can be too sure where the model is "
    "misspecified; a measurement's interval comes from the noise (docs/concepts.md)"
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="multipoint", description="Multipoint-BAX optimisation")
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("problems", help="list installed problems, or one problem's options")
    p.add_argument("name", nargs="?", help="a problem: list its options with types, defaults and descriptions")
    p.set_defaults(func=cmd_problems)
    p = sub.add_parser("run", help="run Multipoint-BAX on a problem")
    p.add_argument("problem")
    p.add_argument("--measurements", "-n", type=_positive("--measurements"), default=60)
    p.add_argument(
        "--seed",
        type=_integer,
        default=None,
        help="seed of the optimiser's random choices (bax.seed); a simulated problem's noise has its own, "
        "its seed option (-o seed=S), else this one",
    )
    p.add_argument("--out", help="run directory (default runs/PROBLEM-TIMESTAMP)")
    p.add_argument("--config", help="YAML/JSON with 'bax' and 'problem' sections")
    p.add_argument("--option", "-o", action="append", default=[], metavar="KEY=VALUE", help="problem option")
    p.add_argument("--quiet", "-q", action="store_true")
    p.add_argument("--verify", action="store_true", help=VERIFY_HELP)
    _add_monitor_args(p)
    p.set_defaults(func=cmd_run)
    p = sub.add_parser("resume", help="continue a run from its record")
    p.add_argument("run_dir")
    p.add_argument("--measurements", "-n", type=_positive("--measurements"), default=None)
    p.add_argument("--quiet", "-q", action="store_true")
    p.add_argument("--verify", action="store_true", help=VERIFY_HELP)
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
