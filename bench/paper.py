"""The paper's simulation benchmark (section 4, figures 6-7): Multipoint-BAX vs BO vs Nelder-Mead.

For every (problem, noise level, seed, algorithm) one run is made; the metric is the paper's: the
ground-truth objective at the algorithm's current best controls divided by the true optimum, against the
number of observable (beam-size) measurements spent. Multipoint-BAX's best controls are its estimate's
recommended controls (:meth:`MultipointBAX.estimate`, refreshed every ``--bax-estimate-every``
measurements: a recency-weighted mean of the argmins found so far, ``estimate_halflife``); the
baselines' are the best *measured* so far (:mod:`multipoint.baselines`).

Runs are independent and go through Dask: a local cluster on 127.0.0.1 by default, or an existing one with
``--scheduler ADDRESS`` (``dask scheduler`` and ``dask worker ADDRESS --nthreads 1`` started in an environment
with this project installed, as ``scripts/setup.sh`` makes; ``bench/`` itself is sent with the tasks). Each run
records the host and worker it ran on (``ran_on``). Results are written as they arrive, so an interrupted
benchmark keeps what it has, and ``--resume`` (the same command again) runs only what is missing. A run that
raises (or whose worker dies) is listed under ``failed`` while the others go on, and the exit status is 1; the
problems are built once before any worker starts, so a bad one is refused at once. An output that already holds
runs is never replaced unless ``--overwrite`` says so:

- ``<out>/<name>.json``: settings, every run's curve, and the summary;
- ``<out>/<name>_table.md``: measurements needed to get within 10% and 5% of the optimum (median, quartiles),
  and the same by the paper's plotting convention (the running best of the true objective, an oracle);
- ``<out>/<name>_fig6_<problem>_noise<level>.png``: mean and 2-sigma standard error of all algorithms, and a
  magnified view of Multipoint-BAX (the paper's figure 6, without its beam-size-error axis);
- ``<out>/<name>_fig7_<problem>.png``: the same curves per noise level (the paper's figure 7).

Those outputs are made by ``paper_outputs.py`` from the run records alone; this file runs, replays and merges.

``emittance-lcls-nn-files`` runs on the user's own LUME model (the published LCLS injector network, or one made by
``bench/build_lume_model.py``) from ``MULTIPOINT_LCLS_NN_DIR``; without the files it stops with one line saying
what is missing. Its ground truth is computed on first use (before any worker starts) and cached by the files'
hash (``nn_truth.adaptive_truth_minimum``: the noise-free machine-side adaptive scan, its grid minimum).

**Two truths.** Where the problem declares extra truths (``Capabilities.extra_truths``; on
``emittance-lcls-nn-files`` the network's own emittance, ``"network"``, when the LUME map names its emittance
outputs, as the bundled one does: ``nn_truth.network_truth``), each run also records its curve by each
(``truths``: per name the optimum and the ratio at the same controls), the JSON adds ``summary_by_truth``
(name -> rows as ``summary``) and ``problem_notes`` (each truth's definition and optimum), and the table adds
a section "By each truth": per cell the measurements to stay within 5% and the final ratio by the problem's own
truth (``problem``) and by each extra one. ``--problem-options JSON`` passes further options to every problem
(shown in keys and tables as ``name[key=value,...]``); every model input a problem uses outside its training
range is printed before the runs and listed in the table ("Inputs outside their training range").

On a network with the published one's traits (its x waist beyond QE04's value_range, so the procedure needs the
paper's scan range, -6 ... 0 kG, explicitly allowed past that range)::

    python bench/build_lume_model.py /tmp/lume_traits --kind traits
    MULTIPOINT_LCLS_NN_DIR=/tmp/lume_traits python bench/paper.py --problems emittance-lcls-nn-files \
        --problem-options '{"scan_range_kg": [-6, 0], "allow_outside_value_range": true}' --noise 0.1 \
        --seeds 10 --algorithms bax bo --name lume-traits

``--compare-observable`` runs Multipoint-BAX with the model of sigma and of sigma^2 instead (both
emittance observables) and reports which reached the optimum sooner.

Examples::

    python bench/paper.py --quick --out /tmp/q           # CI smoke test: a toy problem, seconds
    python bench/paper.py --problems emittance-lcls-sim --noise 0.1 --seeds 8
    MULTIPOINT_LCLS_NN_DIR=~/lcls_cu_inj_model/resources python bench/paper.py --problems emittance-lcls-nn-files
    python bench/paper.py --seeds 40 --noise 0.05 0.1 0.3 --scheduler tcp://10.0.0.5:8786
    python bench/paper.py --reestimate bench/results/archive/lcls-sim_noise0.1_bax200_seeds6-9.json \
        --bax-config '{"estimate_samples": 128}' --variant est128 --name est128  # same measurements
    python bench/paper.py --reaverage bench/results/paper.json --halflife 0 --variant argmin --name argmin
    python bench/paper.py --merge bench/results/paper.json redo.json --relabel redo=default --name paper
        # a re-run made with --variant redo takes the place of the default runs with the same seeds
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import asdict, dataclass, field

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # its outputs module, also when loaded by path
from paper_outputs import problem_label, variant_label, write_outputs  # noqa: E402

# problems whose noise option is an absolute std rather than the emittance problems' relative beam-size noise
ABSOLUTE_NOISE_OPTION = {"toy-parabola": "noise_std", "toy-resonance": "noise_std", "toy-peak": "noise_std"}
# problems whose known optimum is computed on first use (and cached) only when asked: the user's LUME model
GROUND_TRUTH_OPTION = {"emittance-lcls-nn-files": "ground_truth"}
# "bo-package": BO with the near-noiseless GP of the package the paper used (BOConfig.surrogate="package")
ALGORITHMS = ("bax", "bo", "bo-package", "nm")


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
    problem_options: dict | None = None  # more options of the problem (--problem-options), kept apart in tables

    @property
    def key(self) -> str:
        spec = asdict(self)
        label = variant_label(spec)
        return (
            f"{self.algorithm}{'/' + label if label else ''}/{problem_label(spec)}/noise={self.noise:g}/"
            f"seed={self.seed}"
        )


def make_benchmark_problem(spec: RunSpec):
    """The problem of ``spec``; its noise stream is seeded by the run seed (each seed sees other noise)."""
    from multipoint.contract.registry import make_problem

    options = {
        **(spec.problem_options or {}),
        ABSOLUTE_NOISE_OPTION.get(spec.problem, "relative_noise"): spec.noise,
        "seed": 10_000 + spec.seed,
    }
    if spec.problem in GROUND_TRUTH_OPTION:  # files from MULTIPOINT_LCLS_NN_DIR; truth cached by their hash
        options[GROUND_TRUTH_OPTION[spec.problem]] = True
    if spec.observable is not None:
        options["observable"] = spec.observable
    if spec.algorithm == "bax" and spec.bax.get("minimiser"):
        options["minimiser"] = spec.bax["minimiser"]  # a dict: the problem's options model validates it
    return make_problem(spec.problem, **options)


def check_problems(specs: list[RunSpec]) -> dict:
    """Build each problem of ``specs`` once per set of options, here, before any worker starts: an unknown
    problem, a bad option (the problem's options model names it) or one without a known optimum (the metric
    divides by it) is a ``ValueError`` naming it, not a failure per run.

    Returns, per problem label (:func:`paper_outputs.problem_label`) that has any, its notes for the outputs:
    ``extra_truths`` (name, definition, optimum) and ``outside_value_range`` (one line per model input used
    outside its training range), both from the problem's ``describe()``; each is also printed here.
    """

    def options_of(s: RunSpec) -> tuple:  # what make_benchmark_problem's options depend on, but the seed
        return (
            s.problem,
            s.observable,
            json.dumps(s.bax.get("minimiser") if s.algorithm == "bax" else None),
            json.dumps(s.problem_options, sort_keys=True),
        )

    notes: dict = {}
    for spec in {options_of(s): s for s in specs}.values():
        try:
            problem = make_benchmark_problem(spec)
        except Exception as e:  # noqa: BLE001 - whatever the factory raises, said in one line
            raise ValueError(f"--problems {spec.problem}: could not be built ({type(e).__name__}: {e})") from None
        try:
            if problem.optimum is None:
                raise ValueError(
                    f"--problems {spec.problem}: no known optimum; the benchmark's metric (true "
                    "objective over the optimum) needs one, as the simulated and toy problems have"
                )
            lume = problem.describe().get("lume", {})
            note = {k: lume[k] for k in ("extra_truths", "outside_value_range") if lume.get(k)}
            if note:
                notes[problem_label(asdict(spec))] = note
                for line in note.get("outside_value_range", []):
                    print(f"{spec.problem}: {line}", flush=True)
        finally:
            problem.close()
    return notes


def bax_config(spec: RunSpec):
    """The :class:`BAXConfig` of a BAX run spec."""
    from multipoint.optimiser.bax import BAXConfig

    return BAXConfig.model_validate(
        {
            **spec.bax.get("config", {}),
            "seed": spec.seed,
            "n_initial": spec.bax.get("n_initial", 10),
            "n_samples": spec.bax.get("n_samples", 32),
        }
    )


def truth_curves(problem, controls) -> dict:
    """The curves by the problem's extra truths (``Capabilities.extra_truths``) at controls ``(T, dc)``: per
    truth name its ``optimum`` and ``ratio`` ``(T,)`` (its value over its optimum; NaN rows of ``controls``,
    a baseline's before its first accepted query, stay NaN). ``{}`` for a problem without extra truths."""
    import torch

    controls = torch.as_tensor(controls, dtype=torch.float64).reshape(-1, problem.domain.dc)
    finite = torch.isfinite(controls).all(-1)
    out = {}
    for truth in problem.capabilities.extra_truths:
        values = torch.full((controls.shape[0],), float("nan"), dtype=torch.float64)
        if finite.any():
            values[finite] = torch.as_tensor(truth.objective(controls[finite]), dtype=torch.float64).reshape(-1)
        opt = float(truth.optimum.value)
        out[truth.name] = dict(optimum=opt, ratio=(values / opt).tolist())
    return out


def bax_curve(problem, estimates: list, X, Y) -> tuple[list, list, dict]:
    """A BAX run's curve from its estimates ``[(measurements, Estimate)]``, and what else its record keeps."""
    import torch

    opt = float(problem.optimum.value)
    steps = [s for s, _ in estimates]
    controls = torch.stack([e.controls for _, e in estimates]) if steps else torch.empty(0, problem.domain.dc)
    true = problem.true_objective(controls).tolist() if steps else []
    argmins = [e.argmin.tolist() for _, e in estimates]
    truths = truth_curves(problem, controls)
    extra = dict(
        **({"truths": truths} if truths else {}),
        n_failed_measurements=int((~torch.isfinite(Y).all(-1)).sum()),
        estimate_controls=controls.tolist(),
        estimate_argmin=argmins,  # each estimate's own minimiser: what the recommendations average
        estimate_objective_mean=[e.objective_mean / opt for _, e in estimates],
        # every measurement, so estimates can be studied again offline on the same data (NaN: failed)
        points=X.tolist(),
        values=Y.tolist(),
    )
    return steps, true, extra


# BAX settings that change only the estimate, never the next suggestion: what a replay may vary
ESTIMATE_ONLY = ("estimate_samples", "estimate_risk", "estimate_halflife")


def recorded_measurements(run: dict):
    """A BAX record's measurements: joint points ``X (n, d)`` and observables ``Y (n, m)`` (NaN: failed).

    float64, as measured: float32 would move a setting at a bound just outside it.
    """
    import torch

    if "points" not in run:
        where = (
            f"derived from run {run['reaverage_of']}: use the file that holds that one"
            if "reaverage_of" in run
            else "recorded before they were kept"
        )
        raise ValueError(f"run {run['key']}: no recorded measurements ({where})")
    return torch.tensor(run["points"], dtype=torch.float64), torch.tensor(run["values"], dtype=torch.float64)


def check_replay_update(update: dict) -> None:
    """Refuse replay settings beyond the estimate's (:data:`ESTIMATE_ONLY`): they would change the measurements."""
    bad = sorted(set(update) - set(ESTIMATE_ONLY))
    if bad:
        raise ValueError(
            f"--bax-config {bad}: a replay can only change {list(ESTIMATE_ONLY)} (the rest changes "
            "the measurements: run the benchmark instead)"
        )


def replay_spec(run: dict, update: dict, variant: str | None) -> RunSpec:
    """The spec of a replay of recorded ``run`` with estimate settings ``update``, named ``variant``."""
    spec = RunSpec(**run["spec"])
    spec.bax = {**spec.bax, "config": {**spec.bax.get("config", {}), **update}}
    spec.variant = variant
    return spec


def replay_one(run: dict, update: dict, variant: str | None) -> dict:
    """A recorded BAX run's curve with other estimate settings ``update``, on the run's own measurements.

    The estimate never feeds the next suggestion, so the run would have measured exactly the same points
    with these settings; replaying the measurements through the same sequence of fits (same seeds, same warm
    starts) and estimating where the run did gives the curve it would have had. With ``update = {}`` this
    reproduces the recorded curve.
    """
    import torch

    from multipoint.common.runtime import keep_freed_memory
    from multipoint.optimiser.bax import MultipointBAX

    torch.set_num_threads(1)
    keep_freed_memory()
    t0 = time.perf_counter()
    check_replay_update(update)
    X, Y = recorded_measurements(run)
    spec = replay_spec(run, update, variant)
    problem = make_benchmark_problem(spec)
    bax = MultipointBAX.for_problem(problem, bax_config(spec))
    every, estimates = spec.bax.get("estimate_every", 1), []
    for step in range(X.shape[0]):  # as the run loop: a fit per step once ready, estimates where it made them
        if bax.model_ready:
            if step % every == 0:
                estimates.append((step, bax.estimate()))
            else:
                bax.fit()
        bax.observe(X[step : step + 1], Y[step : step + 1])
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

    from multipoint.optimiser.bax import recency_weighted_mean

    t0 = time.perf_counter()
    spec = RunSpec(**run["spec"])
    spec.bax = {**spec.bax, "config": {**spec.bax.get("config", {}), "estimate_halflife": halflife}}
    spec.variant = variant
    problem = make_benchmark_problem(spec)
    argmins = torch.tensor(run.get("estimate_argmin") or run["estimate_controls"], dtype=torch.float64)
    history = list(zip(run["measurements"], argmins))
    controls = (
        torch.stack([recency_weighted_mean(history, n, halflife)[0] for n in run["measurements"]])
        if history
        else argmins
    )
    values = problem.true_objective(controls).tolist() if history else []
    truths = truth_curves(problem, controls)
    opt = float(problem.optimum.value)
    problem.close()
    kept = {k: run[k] for k in ("n_failed_measurements",) if k in run}
    kept.update({"truths": truths} if truths else {})
    return run_record(
        spec,
        opt,
        run["measurements"],
        values,
        t0,
        reaverage_of=run["key"],
        estimate_controls=controls.tolist(),
        estimate_argmin=argmins.tolist(),
        **kept,
    )


def run_record(spec: RunSpec, optimum: float, measurements, values, t0: float, /, **extra) -> dict:
    """The JSON record of one run: its spec, curve (true objective / optimum per measurement count), time.

    Positional-only: a BAX run's ``extra`` has ``values`` of its own (the measured observables).
    """
    return dict(
        key=spec.key,
        spec=asdict(spec),
        optimum=optimum,
        measurements=list(measurements),
        ratio=[v / optimum for v in values],
        wall_time=time.perf_counter() - t0,
        ran_on=ran_on(),
        **extra,
    )


def ran_on() -> dict:
    """Where this run ran: the host name and the Dask worker's address (None outside a worker).

    Merged files may hold runs from several machines or clusters; this says which made each.
    """
    import socket

    from distributed import get_worker

    try:
        worker = get_worker().address
    except ValueError:  # not in a worker (a test calling run_one directly)
        worker = None
    return dict(host=socket.gethostname(), worker=worker)


def run_one(spec: RunSpec) -> dict:
    """Run ``spec`` (in a Dask worker) and return its curve: measurements ``(T,)`` and true/optimum ``(T,)``."""
    import torch

    from multipoint.common.runtime import keep_freed_memory

    torch.set_num_threads(1)  # one run per worker process; the workers already fill the cores
    keep_freed_memory()  # Dask's workers trim the heap eagerly: a BAX step then runs about 1.8x slower
    t0 = time.perf_counter()
    problem = make_benchmark_problem(spec)
    opt = float(problem.optimum.value)
    extra: dict = {}
    if spec.algorithm == "bax":
        from multipoint.optimiser.bax import MultipointBAX

        bax = MultipointBAX.for_problem(problem, bax_config(spec))
        res = bax.run(problem, spec.budget, estimate_every=spec.bax.get("estimate_every", 1))
        measurements, values, extra = bax_curve(problem, res.estimates, res.X, res.Y)
    elif spec.algorithm in ("bo", "bo-package", "nm"):
        from multipoint.baselines import BOConfig, NelderMeadConfig, run_bo, run_nelder_mead

        if spec.algorithm in ("bo", "bo-package"):
            surrogate = "package" if spec.algorithm == "bo-package" else "fitted"
            curve = run_bo(problem, spec.budget, BOConfig(seed=spec.seed, surrogate=surrogate))
        else:
            curve = run_nelder_mead(problem, spec.budget, NelderMeadConfig(seed=spec.seed))
        measurements, values = curve.measurements.int().tolist(), curve.best_true.tolist()
        truths = truth_curves(problem, curve.best_controls)
        # the controls each ratio is at (NaN before the first accepted query), as a BAX run keeps its estimates'
        extra.update(
            **({"truths": truths} if truths else {}),
            best_controls=curve.best_controls.tolist(),
            best_measured=[v / opt for v in curve.best_measured.tolist()],
            n_queries=len(curve.queries),
            n_failed_queries=sum(not q.accepted for q in curve.queries),
        )
    else:
        raise ValueError(f"algorithm={spec.algorithm!r}: expected one of {ALGORITHMS}")
    problem.close()
    return run_record(spec, opt, measurements, values, t0, **extra)


# -- driver ------------------------------------------------------------------------------------------------
# BAXConfig fields that the run spec sets from their own flags: in --bax-config they would be overridden
FLAG_OF_BAX_FIELD = {"n_samples": "--bax-samples", "n_initial": "--bax-initial", "seed": "--seeds/--seed-offset"}


def parse_bax_config(text: str) -> dict:
    """The ``--bax-config`` JSON object, checked against :class:`BAXConfig` before any run starts."""
    from multipoint.optimiser.bax import BAXConfig

    try:
        config = json.loads(text)
    except json.JSONDecodeError as e:
        raise SystemExit(f"--bax-config={text!r}: not JSON ({e})") from None
    if not isinstance(config, dict):
        raise SystemExit(f"--bax-config={text!r}: expected a JSON object of BAXConfig fields")
    for key, flag in FLAG_OF_BAX_FIELD.items():
        if key in config:
            raise SystemExit(
                f"--bax-config sets {key}={config[key]!r}, which the benchmark takes from {flag}; use {flag} instead"
            )
    try:
        BAXConfig.model_validate(config)
    except ValueError as e:
        raise SystemExit(f"--bax-config={text!r}: {e}") from None
    return config


# problem options the benchmark sets itself: in --problem-options they would be overridden
BENCHMARK_OPTIONS = ("relative_noise", "noise_std", "seed", "ground_truth", "observable", "minimiser")


def parse_problem_options(text: str) -> dict:
    """The ``--problem-options`` JSON object (the problems' own options model checks its fields when
    ``check_problems`` builds them); the options the benchmark sets itself are refused here."""
    try:
        options = json.loads(text)
    except json.JSONDecodeError as e:
        raise SystemExit(f"--problem-options={text!r}: not JSON ({e})") from None
    if not isinstance(options, dict) or not options:
        raise SystemExit(f"--problem-options={text!r}: expected a non-empty JSON object of problem options")
    taken = sorted(set(options) & set(BENCHMARK_OPTIONS))
    if taken:
        raise SystemExit(
            f"--problem-options sets {taken}, which the benchmark sets itself (--noise, --seeds, "
            "--observable, --bax-minimiser, the ground truth); expected other problem options"
        )
    return options


def build_specs(args) -> list[RunSpec]:
    """Every run of the requested grid, cheapest first within each seed so early results cover all algorithms."""
    bax = dict(n_samples=args.bax_samples, n_initial=args.bax_initial, estimate_every=args.bax_estimate_every)
    if args.bax_config:
        bax["config"] = parse_bax_config(args.bax_config)
    if args.bax_minimiser:
        c, s, st = (int(v) for v in args.bax_minimiser.split(","))
        bax["minimiser"] = dict(n_candidates=c, n_starts=s, steps=st)
    if args.bax_minimiser_config:
        bax["minimiser"] = {**bax.get("minimiser", {}), **json.loads(args.bax_minimiser_config)}
    problem_options = parse_problem_options(args.problem_options) if args.problem_options else None
    specs = []
    for seed in range(args.seed_offset, args.seed_offset + args.seeds):
        for prob in args.problems:
            for noise in args.noise:
                if args.compare_observable:
                    for obs in ("sigma", "sigma2"):
                        specs.append(
                            RunSpec("bax", prob, noise, seed, args.bax_budget, obs, bax, args.variant, problem_options)
                        )
                    continue
                for algo in args.algorithms:
                    budget = args.bax_budget if algo == "bax" else args.baseline_budget
                    obs = args.observable if algo == "bax" else None
                    specs.append(
                        RunSpec(
                            algo,
                            prob,
                            noise,
                            seed,
                            budget,
                            obs,
                            bax if algo == "bax" else {},
                            args.variant if algo == "bax" else None,
                            problem_options,
                        )
                    )
    return specs


def parse(argv=None):
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--quick", action="store_true", help="smoke test: toy-parabola, 2 seeds, tiny budgets")
    p.add_argument("--problems", nargs="+", default=["emittance-lcls-sim", "emittance-lcls-nn"])
    p.add_argument(
        "--noise",
        nargs="+",
        type=float,
        default=[0.05, 0.1, 0.3],
        help="relative beam-size noise (absolute noise_std for the toy problems)",
    )
    p.add_argument("--seeds", type=int, default=40)
    p.add_argument("--seed-offset", type=int, default=0)
    p.add_argument("--algorithms", nargs="+", choices=ALGORITHMS, default=list(ALGORITHMS))
    p.add_argument("--bax-budget", type=int, default=200)
    p.add_argument("--baseline-budget", type=int, default=3000)
    p.add_argument("--bax-initial", type=int, default=10)
    p.add_argument("--bax-samples", type=int, default=32)
    p.add_argument("--bax-estimate-every", type=int, default=1)
    p.add_argument(
        "--bax-minimiser",
        default=None,
        metavar="CANDIDATES,STARTS,STEPS",
        help="cheaper virtual-objective minimiser, e.g. 128,2,10 (default: the problem's)",
    )
    p.add_argument(
        "--bax-minimiser-config",
        default=None,
        metavar="JSON",
        help="MinimiserConfig fields of the virtual objective's minimiser, over --bax-minimiser's, e.g. "
        '\'{"method": "adam"}\' or \'{"max_step": 0.05}\' (default: the problem\'s)',
    )
    p.add_argument(
        "--bax-config",
        default=None,
        metavar="JSON",
        help='further BAXConfig fields, e.g. \'{"estimate_risk": 2, "model": {"noise": "relative"}}\' '
        "(not n_samples, n_initial or seed: --bax-samples, --bax-initial and --seeds set those)",
    )
    p.add_argument("--variant", default=None, help="name of the --bax-config settings in keys, tables, figures")
    p.add_argument(
        "--problem-options",
        default=None,
        metavar="JSON",
        help='more options of every problem in --problems, e.g. \'{"scan_range_kg": [-6, 0], '
        '"allow_outside_value_range": true}\' for emittance-lcls-nn-files (not the noise, seed, '
        "observable, minimiser or ground truth: the benchmark sets those); shown in keys and tables",
    )
    p.add_argument("--compare-observable", action="store_true", help="BAX with sigma vs sigma^2 observables")
    p.add_argument(
        "--observable",
        choices=("sigma", "sigma2", "log_sigma"),
        default=None,
        help="observable of the emittance problems for every BAX run (default: the problem's, sigma2)",
    )
    p.add_argument("--scheduler", default=None, help="address of an existing Dask scheduler")
    p.add_argument("--scheduler-timeout", type=float, default=30.0, help="seconds to wait for it to answer")
    p.add_argument("--workers", type=int, default=2, help="local cluster worker processes")
    p.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "results"))
    p.add_argument("--name", default=None, help="file name stem (default: 'quick' or 'paper')")
    p.add_argument("--no-figures", action="store_true")
    p.add_argument(
        "--resume",
        action="store_true",
        help="keep the runs already in <out>/<name>.json and run only the missing ones (an interrupted "
        "benchmark, the same command)",
    )
    p.add_argument("--overwrite", action="store_true", help="replace an existing <out>/<name>.json")
    p.add_argument(
        "--reestimate",
        nargs="+",
        default=None,
        metavar="JSON",
        help="replay the BAX runs of earlier output files with other estimate settings (--bax-config "
        f"with only {', '.join(ESTIMATE_ONLY)}; name them with --variant): same measurements",
    )
    p.add_argument(
        "--reaverage",
        nargs="+",
        default=None,
        metavar="JSON",
        help="run nothing: the BAX runs of earlier output files as they would have recommended with "
        "--halflife (their recorded minimisers averaged; name them with --variant)",
    )
    p.add_argument(
        "--halflife",
        type=float,
        default=None,
        help="estimate_halflife for --reaverage (measurements; 0: the latest minimiser)",
    )
    p.add_argument(
        "--merge",
        nargs="+",
        default=None,
        metavar="JSON",
        help="run nothing: combine the runs of earlier output files into one set of outputs",
    )
    p.add_argument(
        "--relabel",
        nargs="+",
        default=[],
        metavar="OLD=NEW",
        help="with --merge: rename variants ('default' for none), e.g. a re-run's name to default so its "
        "runs replace the ones of earlier files with the same keys",
    )
    args = p.parse_args(argv)
    if (args.reaverage is None) != (args.halflife is None):
        p.error(
            f"--reaverage and --halflife go together (got --reaverage {args.reaverage}, --halflife {args.halflife})"
        )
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


def merge(files: list[str], out: str, name: str, figures: bool, relabel: dict[str, str | None] | None = None) -> dict:
    """Combine the runs of several output JSONs (e.g. runs made on different machines) into one output.

    A run in several files counts once, the one in the latest file; ``relabel`` renames variants first
    (see ``relabelled``), so a re-run can take the place of the runs it re-did.
    """
    runs, settings, notes = {}, [], {}
    for f in files:
        with open(f) as fh:
            data = json.load(fh)
        settings.append(dict(file=os.path.basename(f), **data["settings"]))
        notes.update(data.get("problem_notes", {}))
        for r in data["runs"]:
            r = relabelled(r, relabel or {})
            runs[r["key"]] = r
    renames = [[old or "default", new or "default"] for old, new in (relabel or {}).items()]
    merged = dict(merged=settings, **({"relabel": renames} if renames else {}))
    return write_outputs(list(runs.values()), merged, out, name, figures, notes=notes or None)


def runs_to_keep(path: str, specs: list[RunSpec], resume: bool, overwrite: bool) -> list[dict]:
    """The runs of an earlier output at ``path`` that this benchmark keeps: all of them with ``resume``.

    Hours of runs are never replaced by accident: an output that holds runs is refused unless ``resume`` (run
    only the specs it lacks) or ``overwrite`` says what to do. A resumed spec whose recorded run was made with
    other settings is refused too, since the two could not be told apart by their keys.
    """
    if not os.path.exists(path) or overwrite:
        return []
    with open(path) as fh:
        earlier = json.load(fh)["runs"]
    if not earlier:
        return []
    if not resume:
        raise ValueError(
            f"{path} already holds {len(earlier)} runs: pass --resume to run only the missing ones, "
            "--overwrite to replace the file, or another --name"
        )
    recorded = {r["key"]: r["spec"] for r in earlier}
    for spec in specs:
        wanted = json.loads(json.dumps(asdict(spec)))
        if spec.key in recorded and recorded[spec.key] != wanted:
            differ = sorted(k for k in wanted if recorded[spec.key].get(k) != wanted[k])
            raise ValueError(
                f"--resume: run {spec.key} in {path} was made with other settings ({', '.join(differ)}: "
                f"{[recorded[spec.key].get(k) for k in differ]} there, {[wanted[k] for k in differ]} "
                "now); expected the same command as the interrupted benchmark"
            )
    return earlier


def ship_bench_modules_by_value() -> None:
    """Pickle this file's task functions and the outputs module they use by value, not by module name.

    An existing cluster's scheduler and workers (``--scheduler``) import only installed packages, not this
    directory, so a task referring to ``paper_outputs`` by name could not be unpickled there. ``__main__`` is
    pickled by value already; this module is named otherwise when loaded by path (the tests).
    """
    import cloudpickle

    for name in {__name__, "paper_outputs"} - {"__main__"}:
        cloudpickle.register_pickle_by_value(sys.modules[name])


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
        runs = [
            reaverage_one(r, args.halflife, args.variant)
            for f in args.reaverage
            for r in json.load(open(f))["runs"]
            if r["spec"]["algorithm"] == "bax"
        ]
        settings = dict(
            reaverage=[os.path.basename(f) for f in args.reaverage],
            halflife=args.halflife,
            variant=args.variant,
            name=args.name,
        )
        paths = write_outputs(runs, settings, args.out, args.name, figures=not args.no_figures)
        print(open(paths["table"]).read())
        return 0
    from dask.distributed import Client, LocalCluster, as_completed

    if args.reestimate:  # replays of recorded BAX runs with other estimate settings
        update = parse_bax_config(args.bax_config) if args.bax_config else {}
        try:  # before any worker starts
            check_replay_update(update)
        except ValueError as e:
            raise SystemExit(str(e)) from None
        recorded = [r for f in args.reestimate for r in json.load(open(f))["runs"] if r["spec"]["algorithm"] == "bax"]
        tasks = [
            (replay_one, (r, update, args.variant), f"replay-{r['key']}", replay_spec(r, update, args.variant))
            for r in recorded
        ]
    else:
        tasks = [(run_one, (s,), f"run-{s.key}", s) for s in build_specs(args)]
    specs = [spec for *_, spec in tasks]  # the run spec each task's record will have
    try:
        notes = check_problems(specs)
        kept = runs_to_keep(os.path.join(args.out, f"{args.name}.json"), specs, args.resume, args.overwrite)
    except ValueError as e:
        raise SystemExit(str(e)) from None
    kept_keys = {r["key"] for r in kept}
    tasks = [t for t in tasks if t[-1].key not in kept_keys]
    settings = {
        k: v for k, v in vars(args).items() if k not in ("out", "scheduler", "scheduler_timeout", "resume", "overwrite")
    }
    cluster = None
    ship_bench_modules_by_value()
    if args.scheduler:
        try:
            client = Client(args.scheduler, timeout=args.scheduler_timeout)
        except (OSError, ValueError, TypeError) as e:  # no answer, or not an address
            raise SystemExit(
                f"--scheduler {args.scheduler!r}: no Dask scheduler answered within "
                f"{args.scheduler_timeout:g} s ({e}); expected the address a running 'dask scheduler' "
                "prints, e.g. tcp://10.0.0.5:8786"
            ) from None
    else:
        cluster = LocalCluster(
            host="127.0.0.1", n_workers=args.workers, threads_per_worker=1, dashboard_address=None, processes=True
        )
        client = Client(cluster)
    print(
        f"{len(tasks)} runs on {client}" + (f" ({len(kept)} kept from the earlier output)" if kept else ""), flush=True
    )
    runs: list[dict] = list(kept)
    failed: list[dict] = []  # runs that raised: the others go on; --resume runs them again
    t0 = time.perf_counter()
    try:
        futures = {client.submit(fn, *a, pure=False, key=key): spec for fn, a, key, spec in tasks}
        for done, fut in enumerate(as_completed(futures), 1):
            progress = f"[{done}/{len(tasks)} {time.perf_counter() - t0:7.1f}s]"
            try:
                run = fut.result()
            except Exception as e:  # noqa: BLE001 - one bad run must not throw away the others' hours
                failed.append(dict(key=futures[fut].key, error=f"{type(e).__name__}: {e}"))
                print(f"{progress} {futures[fut].key}: FAILED: {failed[-1]['error']}", flush=True)
                continue
            runs.append(run)
            r = run["ratio"][-1] if run["ratio"] else float("nan")
            by = "".join(f", by {t}: {c['ratio'][-1]:.4f}" for t, c in run.get("truths", {}).items() if c["ratio"])
            print(f"{progress} {run['key']}: final ratio {r:.4f}{by}, {run['wall_time']:.1f}s", flush=True)
            write_outputs(
                runs, settings, args.out, args.name, figures=False, failed=failed, notes=notes
            )  # keep partial results
    finally:
        paths = write_outputs(
            runs, settings, args.out, args.name, figures=not args.no_figures, failed=failed, notes=notes
        )
        client.close()
        if cluster is not None:
            cluster.close()
    print(open(paths["table"]).read())
    print("wrote", paths["json"], paths["table"], *paths["figures"])
    if failed:
        print(
            f"{len(failed)} of {len(tasks)} runs failed (listed under 'failed' in {paths['json']}); the same command "
            "with --resume runs them again",
            file=sys.stderr,
        )
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
