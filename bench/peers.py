"""The peer, side by side: Xopt's ``BaxGenerator`` with bax-algorithms' emittance algorithm on the benchmark's
problems, with the same noise and seeds as ``bench/paper.py``, and its rows next to Multipoint-BAX's.

The peer runs in a virtual environment of its own (bax-algorithms pulls JupyterLab and Xopt pulls pandas and
more), made by this script on first use (default ``bench/.venv-peers``; ``--venv``): torch 2.13.0 first (the
pinned CPU build, as ``scripts/setup.sh`` installs it), then ``xopt==3.2.2 bax-algorithms==0.1.4`` and this
project, editable and without extras. A stamp file in the environment names what was installed, so a second
call installs nothing; the script then runs itself again with that environment's Python.

**The same machine.** Each (problem, noise, seed) is built by ``paper.make_benchmark_problem``, as the paper
benchmark builds it (relative beam-size noise ``--noise``, noise seed ``10000 + seed``), and measurement ``k``
of a run (0-based, the random initial ones included) draws its noise from
``MeasurementContext.for_measurement(noise_seed, k)``, the context the project's own loop gives measurement
``k``. The peer sees the same noise streams as Multipoint-BAX, at its own points.

**The peer, as its sources say.** Followed from the packages' sources on the package index (the installed modules,
and the source distribution's examples and tests; bax-algorithms 0.1.4: files
``bax_algorithms/emittance.py``, ``bax_algorithms/pathwise/{base,optimize,sampling}.py``,
``bax_algorithms/utils.py``, ``examples/emittance.ipynb``, ``tests/test_emittance.py``; Xopt 3.2.2:
``xopt/generators/bayesian/bax_generator.py``, ``xopt/generators/bayesian/bax/algorithms.py``,
``xopt/generators/bayesian/models/standard.py``):

- VOCS: the problem's controls and its scan quad as variables, bounds as the problem's domain; the observables
  ``xrms_sq``, ``yrms_sq``: the measured squared rms sizes in mm^2 (the problem measures m^2: times 1e6), the
  unit ``compute_emit_bmag`` documents;
- ``PathwiseMinimizeEmittance``: ``energy`` and ``q_len`` (m) from the beamline, ``rmat_x``/``rmat_y`` its
  quad-exit-to-screen matrices, ``meas_dim`` the quad's VOCS column, ``use_bmag=False`` (the problems' objective
  is the emittance alone), ``twiss0`` the beamline's design Twiss (used for bmag only). Its ``bdes_to_kmod``
  takes the quad setting in kG and the rigidity as ``energy / c``, so ``energy`` is given the momentum ``p c =
  beta E`` in eV (at 135 MeV 7e-6 below E); every run checks that its transport equals the problem's
  (``optics_mismatch`` in the record: the largest relative difference of the matrices over the quad's range,
  refused above 1e-5; ``build_quad_rmat`` adds 1e-6 to sqrt(|k|));
- the GP as the package's emittance example builds it: per observable ``ScaleKernel(Matern(tuning dims) x
  Polynomial(power 2, the quad))`` (the algorithm's sampler requires that product, ``sampling.py``), but with
  Xopt's default noise prior instead of the example's ``use_low_noise_prior=True`` (its test function is
  noiseless, these measurements are not); the acquisition optimiser the example's ``LBFGSOptimizer(n_restarts=10,
  max_time=2)``;
- the loop is Xopt's: ``random_evaluate(n_initial, seed)`` then ``step()`` until the budget; torch, numpy and
  Python's ``random`` are seeded with the run's seed first, as the example does.

**The recommendation.** ``BaxGenerator`` keeps no estimate of its own; each step's ``algorithm_results`` hold
the sample-wise minimisers (``best_inputs``) and their mean (``solution_center``), and bax-algorithms offers
``utils.get_bax_mean_prediction``: the algorithm's virtual objective minimised on the posterior mean (used so in
the example and in its tests). The peer's main curve (algorithm ``xopt-bax``) is that mean prediction, made
every ``--estimate-every`` measurements (Multipoint-BAX's runs estimated every 5) with a ``DifferentialEvolution``
of ``--estimate-popsize`` and ``--estimate-maxiter``; the curve of ``solution_center`` (``xopt-bax/center``) is
recorded too, at every measurement, where each step's algorithm execution made it. Either is judged by the
problem's truth (``problem.true_objective``, and each of ``Capabilities.extra_truths``) over its optimum: the
paper benchmark's metric, so the tables of ``paper_outputs.py`` read these records as they read its own.

**Outputs** (written after every finished run, so a crash loses only the runs under way; ``--resume`` skips the
runs already there): ``<out>/peers_<problem>_noise<noise>.json`` (settings, package versions, every run's curve,
step times, measurements) and ``<out>/peers_table.md``: per problem the peer's rows next to Multipoint-BAX's
from ``paper.json`` (measurements to stay within 5%, seeds within 5%, final ratio, seconds per step), on the
same seeds, whole and cut at the peer's budget (``paper_outputs.side_by_side_table``). ``--table-only`` remakes
the table from the files without running anything (no environment needed).

**Checks** (no runs): ``--noise-free-check`` minimises the peer's virtual objective on each problem's
noise-free sizes (a perfect model) and judges the minimiser by the problem's truth: where the peer's own
definition of the objective points (``<out>/peer_noise_free_check.json``); ``--mean-check SEED`` rebuilds the
mean prediction on recorded run SEED's measurements with the run's optimiser and with the example's 100 x 100
(``<out>/peer_mean_check.json``).

**Defaults.** 3 posterior samples, 5 generations of the algorithm's DifferentialEvolution, 5-point virtual
scans and a 20 x 20 mean-prediction optimiser: what a step affords on two shared cores (the package's example:
3 samples, 10 generations, 11 points, 100 x 100); the budget's default is the paper benchmark's 200. Not
reproducible bit for bit: the acquisition optimiser (the example's ``LBFGSOptimizer(n_restarts=10,
max_time=2)``) stops on a time limit.

Examples::

    OMP_NUM_THREADS=1 python bench/peers.py --seeds 10 --noise 0.1 --workers 2
    python bench/peers.py --seeds 1 --budget 20 --problems emittance-lcls-sim --out /tmp/p   # a short look
    python bench/peers.py --table-only
    python bench/peers.py --noise-free-check && python bench/peers.py --mean-check 0
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import time
import warnings

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, HERE)  # paper.py and paper_outputs.py, also when loaded by path
from paper_outputs import side_by_side_table  # noqa: E402

PEER_REQUIREMENTS = ("xopt==3.2.2", "bax-algorithms==0.1.4")
TORCH = "torch==2.13.0"
STAMP = ".multipoint-peers-installed"
WORKER_ENV = "MULTIPOINT_PEERS_WORKER"  # set when the script runs itself inside the peer's environment
PEER = "xopt-bax"
OBSERVABLES = ("xrms_sq", "yrms_sq")
M2_TO_MM2 = 1e6
MAX_OPTICS_MISMATCH = 1e-5  # build_quad_rmat adds 1e-6 to sqrt(|k|) "for numerical stability"


# -- the environment ---------------------------------------------------------------------------------------
def stamp_text() -> str:
    """What the peer's environment holds: torch, the peer's packages and this project (editable)."""
    return "\n".join((TORCH, *PEER_REQUIREMENTS, f"-e {ROOT}")) + "\n"


def ensure_venv(venv: str, python: str = "python3") -> str:
    """Make (or complete) the peer's environment at ``venv``; returns its Python. Idempotent: a stamp file
    naming what was installed (newer than ``pyproject.toml``) skips every install."""
    py = os.path.join(venv, "bin", "python")
    stamp = os.path.join(venv, STAMP)
    fresh = (
        os.path.exists(stamp)
        and open(stamp).read() == stamp_text()
        and os.path.getmtime(stamp) >= os.path.getmtime(os.path.join(ROOT, "pyproject.toml"))
    )
    if fresh:
        return py
    if not (os.path.exists(py) and os.path.exists(os.path.join(venv, "bin", "pip"))):
        subprocess.run([python, "-m", "venv", venv], check=True)
    pip = [py, "-m", "pip", "install", "--quiet", "--disable-pip-version-check"]
    print(f"peers: installing {TORCH}, {' '.join(PEER_REQUIREMENTS)} and this project into {venv}", flush=True)
    # torch first and pinned: an unpinned one would pull a CUDA build
    subprocess.run([*pip, TORCH], check=True)
    subprocess.run([*pip, *PEER_REQUIREMENTS, "-e", ROOT], check=True)
    with open(stamp, "w") as fh:
        fh.write(stamp_text())
    return py


# -- one run (inside the peer's environment) ---------------------------------------------------------------
def peer_versions() -> dict:
    """The versions of the packages a peer run depends on."""
    from importlib.metadata import version

    return {p: version(p) for p in ("xopt", "bax-algorithms", "botorch", "gpytorch", "torch", "multipoint-bax")}


def optics_arguments(problem) -> dict:
    """``PathwiseMinimizeEmittance`` fields of ``problem``'s beamline: energy (eV), quad length (m), the
    quad-exit-to-screen matrices, the design Twiss (beta, alpha), thin lens or not."""
    import torch
    from multipoint_emittance.optics import relativistic_beta_gamma

    optics = problem.optics
    if optics.polarity != 1.0:
        raise ValueError(
            f"{problem.name}: scan-quad polarity {optics.polarity}; bax-algorithms' emittance "
            "algorithm assumes a positive setting focuses in x (expected polarity +1)"
        )
    twiss = optics.design_twiss or {"x": (1.0, 0.0), "y": (1.0, 0.0)}
    beta, _ = relativistic_beta_gamma(optics.energy_ev)  # bdes_to_kmod's rigidity is energy / c: give it p c
    return dict(
        energy=float(beta * optics.energy_ev),
        q_len=float(optics.quad_length),
        thin_lens=bool(optics.thin),
        rmat_x=torch.tensor(optics.downstream["x"], dtype=torch.float64),
        rmat_y=torch.tensor(optics.downstream["y"], dtype=torch.float64),
        twiss0_x=torch.tensor(twiss["x"], dtype=torch.float64)[:2],
        twiss0_y=torch.tensor(twiss["y"], dtype=torch.float64)[:2],
    )


def optics_mismatch(problem, args: dict) -> float:
    """Largest relative difference between the problem's quad-entrance-to-screen matrices and the ones
    bax-algorithms builds from ``args`` (``bdes_to_kmod``, ``build_quad_rmat``), over the quad's range."""
    import numpy as np
    import torch
    from bax_algorithms.emittance import bdes_to_kmod, build_quad_rmat

    lo, hi = problem.domain.measurement_bounds[:, 0].tolist()
    q = np.linspace(lo, hi, 41)
    worst = 0.0
    for plane, sign in (("x", 1.0), ("y", -1.0)):
        k = sign * bdes_to_kmod(args["energy"], args["q_len"], q)
        theirs = args[f"rmat_{plane}"].numpy() @ build_quad_rmat(k, args["q_len"], thin_lens=args["thin_lens"])
        ours = problem.optics.matrices(torch.as_tensor(q), plane).numpy()
        worst = max(worst, float(np.abs(theirs - ours).max() / np.abs(ours).max()))
    return worst


def peer_generator(problem, s: dict):
    """The peer for ``problem`` with the settings of run spec ``s``: its VOCS, its ``BaxGenerator`` (with
    ``PathwiseMinimizeEmittance`` and the example's GP) and the optics mismatch (refused above the limit)."""
    from bax_algorithms.emittance import PathwiseMinimizeEmittance
    from bax_algorithms.pathwise.optimize import DifferentialEvolution
    from gpytorch.kernels import MaternKernel, PolynomialKernel, ScaleKernel
    from xopt.generators.bayesian.bax_generator import BaxGenerator
    from xopt.generators.bayesian.models.standard import StandardModelConstructor
    from xopt.numerical_optimizer import LBFGSOptimizer
    from xopt.vocs import VOCS

    if problem.observable != "sigma2":
        raise ValueError(f"{problem.name}: observable {problem.observable!r}; the peer needs the squared sizes")
    dom = problem.domain
    quad = dom.measurement_names[0]
    vocs = VOCS(variables={v.name: [v.lower, v.upper] for v in dom.variables}, observables=list(OBSERVABLES))
    names = list(vocs.variable_names)
    meas_dim = names.index(quad)
    optics = optics_arguments(problem)
    mismatch = optics_mismatch(problem, optics)
    if mismatch > MAX_OPTICS_MISMATCH:
        raise ValueError(
            f"{problem.name}: bax-algorithms' transport differs from the problem's by {mismatch:.2e} "
            f"(relative); expected at most {MAX_OPTICS_MISMATCH:g}"
        )
    algorithm = PathwiseMinimizeEmittance(
        x_key=OBSERVABLES[0],
        y_key=OBSERVABLES[1],
        **optics,
        n_samples=s["n_samples"],
        meas_dim=meas_dim,
        n_steps_measurement_param=s["scan_steps"],
        use_bmag=False,
        observable_names_ordered=list(OBSERVABLES),
        optimizer=DifferentialEvolution(minimize=True, popsize=s["de_popsize"], maxiter=s["de_maxiter"]),
    )

    def kernel():
        dims = [i for i in range(len(names)) if i != meas_dim]
        return ScaleKernel(
            MaternKernel(ard_num_dims=len(dims), active_dims=dims, lengthscale_prior=None)
            * PolynomialKernel(power=2, active_dims=[meas_dim])
        )

    generator = BaxGenerator(
        vocs=vocs,
        algorithm=algorithm,
        use_cuda=False,
        gp_constructor=StandardModelConstructor(covar_modules={o: kernel() for o in OBSERVABLES}),
        numerical_optimizer=LBFGSOptimizer(n_restarts=10, max_time=2),
    )
    return vocs, generator, mismatch


def mean_prediction_check(path: str, seed: int, sizes: list[tuple[int, int]]) -> list[dict]:
    """The mean prediction on a recorded peer run's measurements (``path``, ``seed``; the whole budget) with
    DifferentialEvolution ``(popsize, maxiter)`` each of ``sizes``: whether the estimate's optimiser limits it.
    Returns per size the controls and the problem's truth there over its optimum."""
    import pandas as pd
    import torch
    from bax_algorithms.pathwise.optimize import DifferentialEvolution
    from bax_algorithms.utils import get_bax_mean_prediction
    from paper import RunSpec, make_benchmark_problem

    torch.set_num_threads(1)
    warnings.filterwarnings("ignore", message=".*vectorized.*keyword.*")
    run = next(r for r in load_runs(path) if r["spec"]["seed"] == seed and r["spec"]["variant"] is None)
    sp = {**run["spec"]["bax"], **{k: run["spec"][k] for k in ("problem", "noise", "seed", "budget")}}
    problem = make_benchmark_problem(RunSpec(PEER, sp["problem"], sp["noise"], seed, sp["budget"]))
    dom = problem.domain
    vocs, generator, _ = peer_generator(problem, sp)
    points, values = torch.tensor(run["points"]), torch.tensor(run["values"]) * M2_TO_MM2
    generator.add_data(
        pd.DataFrame(
            {
                **{n: points[:, dom.names.index(n)].numpy() for n in vocs.variable_names},
                **{o: values[:, i].numpy() for i, o in enumerate(OBSERVABLES)},
            }
        )
    )
    tuning = [n for n in vocs.variable_names if n != dom.measurement_names[0]]
    out = []
    for popsize, maxiter in sizes:
        best = (
            get_bax_mean_prediction(generator, DifferentialEvolution(minimize=True, popsize=popsize, maxiter=maxiter))
            .reshape(-1)
            .tolist()
        )
        row = dict(zip(tuning, best))
        controls = torch.tensor([[row[n] for n in dom.control_names]], dtype=torch.float64)
        out.append(
            dict(
                problem=sp["problem"],
                seed=seed,
                measurements=len(run["points"]),
                popsize=popsize,
                maxiter=maxiter,
                controls=controls[0].tolist(),
                true_ratio=float(problem.true_objective(controls)[0] / problem.optimum.value),
                recorded_ratio=run["ratio"][-1],
            )
        )
    problem.close()
    return out


def run_peer(spec: dict) -> list[dict]:
    """One peer run of ``spec`` (problem, noise, seed, budget, the peer's settings); returns two records in
    ``paper.run_record``'s form: the mean-prediction curve (``xopt-bax``) and the solution-centre curve
    (``xopt-bax/center``), with step times, the measurements and the recommendations."""
    import random
    import socket

    import numpy as np
    import torch
    from bax_algorithms.pathwise.optimize import DifferentialEvolution
    from bax_algorithms.utils import get_bax_mean_prediction, get_bax_model_and_bounds
    from paper import RunSpec, make_benchmark_problem, truth_curves
    from xopt import Xopt
    from xopt.evaluator import Evaluator

    from multipoint.common.seeding import MeasurementContext, measure_with_context

    torch.set_num_threads(1)
    # the packages' own deprecation notes, once per call otherwise (scipy's DE on vectorized=True, and
    # torch.cholesky in bax_algorithms/pathwise/sampling.py)
    warnings.filterwarnings("ignore", message=".*vectorized.*keyword.*")
    warnings.filterwarnings("ignore", message=".*torch.cholesky is deprecated.*")
    t_start = time.perf_counter()
    s = spec
    problem = make_benchmark_problem(RunSpec(PEER, s["problem"], s["noise"], s["seed"], s["budget"]))
    dom = problem.domain
    vocs, generator, mismatch = peer_generator(problem, s)
    names = list(vocs.variable_names)
    tuning = [n for n in names if n != dom.measurement_names[0]]  # best_inputs' columns, in VOCS order

    noise_seed = problem.capabilities.noise_seed
    points: list[list[float]] = []
    values: list[list[float]] = []

    def evaluate(inputs: dict) -> dict:
        """One beam-size measurement at a VOCS point, with measurement ``len(points)``'s noise context."""
        x = torch.tensor([[float(inputs[n]) for n in dom.names]], dtype=torch.float64)
        context = MeasurementContext.for_measurement(noise_seed, len(points))
        res = measure_with_context(problem, x, context)
        y = res.values[0].tolist()
        points.append(x[0].tolist())
        values.append(y)
        return {o: v * M2_TO_MM2 for o, v in zip(OBSERVABLES, y)}

    torch.manual_seed(s["seed"])
    np.random.seed(s["seed"])
    random.seed(s["seed"])
    X = Xopt(evaluator=Evaluator(function=evaluate), generator=generator, vocs=vocs)
    X.random_evaluate(s["n_initial"], seed=s["seed"])
    generator = X.generator  # Xopt validates (copies) the generator it is given: its own holds the data
    mean_optimizer = DifferentialEvolution(minimize=True, popsize=s["estimate_popsize"], maxiter=s["estimate_maxiter"])

    def to_controls(x_tuning) -> list[float]:
        row = dict(zip(tuning, torch.as_tensor(x_tuning, dtype=torch.float64).reshape(-1).tolist()))
        return [row[n] for n in dom.control_names]

    def mean_prediction() -> tuple[list[float], float]:
        t = time.perf_counter()
        best = get_bax_mean_prediction(generator, mean_optimizer)
        return to_controls(best), time.perf_counter() - t

    estimates, centers, step_seconds, estimate_seconds = [], [], [], []
    while len(points) < s["budget"]:
        n = len(points)
        if n % s["estimate_every"] == 0:
            c, dt = mean_prediction()
            estimates.append((n, c))
            estimate_seconds.append(dt)
        t = time.perf_counter()
        X.step()
        step_seconds.append(time.perf_counter() - t)
        centers.append((n, to_controls(generator.algorithm_results["solution_center"])))
    n = len(points)
    c, dt = mean_prediction()
    estimates.append((n, c))
    estimate_seconds.append(dt)
    model, bounds = get_bax_model_and_bounds(generator)  # the solution centre at the full budget
    centers.append((n, to_controls(generator.algorithm.execute(model, bounds).solution_center)))

    opt = float(problem.optimum.value)
    wall = time.perf_counter() - t_start
    Y = torch.tensor(values, dtype=torch.float64)
    common = dict(
        optimum=opt,
        wall_time=wall,
        ran_on=dict(host=socket.gethostname(), worker=None),
        step_seconds=step_seconds,
        estimate_seconds=estimate_seconds,
        n_initial=s["n_initial"],
        n_failed_measurements=int((~torch.isfinite(Y).all(-1)).sum()),
        optics_mismatch=mismatch,
        versions=peer_versions(),
        vocs_variables=names,
        points=points,
        values=values,
    )
    records = []
    for variant, curve in ((None, estimates), ("center", centers)):
        controls = torch.tensor([c for _, c in curve], dtype=torch.float64)
        true = problem.true_objective(controls)
        truths = truth_curves(problem, controls)
        rspec = dict(
            algorithm=PEER,
            problem=s["problem"],
            noise=s["noise"],
            seed=s["seed"],
            budget=s["budget"],
            observable=None,
            bax=peer_settings(s),
            variant=variant,
            problem_options=None,
        )
        records.append(
            dict(
                key=run_key(rspec),
                spec=rspec,
                measurements=[m for m, _ in curve],
                ratio=(true / opt).tolist(),
                estimate_controls=controls.tolist(),
                **({"truths": truths} if truths else {}),
                **common,
            )
        )
    problem.close()
    return records


def noise_free_check(problem_name: str, scan_steps: int, crop: bool = False) -> dict:
    """bax-algorithms' virtual objective on the problem's noise-free beam sizes (a perfect model), minimised by
    its ``DifferentialEvolution`` (popsize 30, 60 generations): where it points and the problem's truth there.

    Tells the peer's own definition of the objective (a scan of ``scan_steps`` quad settings over the quad's whole
    range, one fit per plane, ``crop_scans`` if ``crop``) from what it learns: with a perfect model a peer that
    measures the same objective as the problem's truth recommends the optimum (ratio 1).
    """
    import torch
    from bax_algorithms.emittance import PathwiseMinimizeEmittance
    from bax_algorithms.pathwise.optimize import DifferentialEvolution

    from multipoint.contract.registry import make_problem

    torch.set_num_threads(1)
    warnings.filterwarnings("ignore", message=".*vectorized.*keyword.*")
    clean = make_problem(problem_name, relative_noise=0.0)
    dom = clean.domain
    meas_dim = list(dom.names).index(dom.measurement_names[0])
    algorithm = PathwiseMinimizeEmittance(
        x_key=OBSERVABLES[0],
        y_key=OBSERVABLES[1],
        **optics_arguments(clean),
        n_samples=1,
        meas_dim=meas_dim,
        n_steps_measurement_param=scan_steps,
        use_bmag=False,
        crop_scans=crop,
        observable_names_ordered=list(OBSERVABLES),
    )

    def sizes(i: int):
        def f(x):  # (n, d) or (1, n, d) joint points -> (1, n) squared sizes in mm^2, as a sample path returns
            flat = x.reshape(-1, x.shape[-1]).clamp(dom.bounds[0], dom.bounds[1])
            return (clean.measure(flat).values[:, i] * M2_TO_MM2).reshape(1, -1)

        return f

    tuning = torch.tensor([i for i in range(dom.d) if i != meas_dim])
    best = (
        DifferentialEvolution(minimize=True, popsize=30, maxiter=60)
        .optimize(algorithm.evaluate_virtual_objective, [sizes(0), sizes(1)], dom.bounds, 1, tuning)
        .reshape(1, -1)
    )
    names = [n for n in dom.names if n != dom.measurement_names[0]]
    controls = torch.tensor([[dict(zip(names, best[0].tolist()))[n] for n in dom.control_names]], dtype=torch.float64)
    ratio = float(clean.true_objective(controls)[0] / clean.optimum.value)
    clean.close()
    return dict(
        problem=problem_name,
        scan_steps=scan_steps,
        crop_scans=crop,
        argmin=controls[0].tolist(),
        optimum=clean.optimum.controls.tolist(),
        true_ratio_at_argmin=ratio,
    )


# -- the driver ---------------------------------------------------------------------------------------------
SETTINGS = (
    "n_initial",
    "n_samples",
    "scan_steps",
    "de_popsize",
    "de_maxiter",
    "estimate_every",
    "estimate_popsize",
    "estimate_maxiter",
)


def peer_settings(spec: dict) -> dict:
    """The peer's own settings of a run spec (kept in each record's ``spec.bax``)."""
    return {k: spec[k] for k in SETTINGS}


def run_key(spec: dict) -> str:
    """A run's key, as ``paper.RunSpec.key`` forms it: ``algorithm[/variant]/problem/noise=../seed=..``."""
    variant = spec.get("variant")
    return (
        f"{spec['algorithm']}{'/' + variant if variant else ''}/{spec['problem']}/noise={spec['noise']:g}/"
        f"seed={spec['seed']}"
    )


def output_path(out: str, problem: str, noise: float) -> str:
    return os.path.join(out, f"peers_{problem}_noise{noise:g}.json")


def load_runs(path: str) -> list[dict]:
    if not os.path.exists(path):
        return []
    with open(path) as fh:
        return json.load(fh)["runs"]


def write_runs(path: str, runs: list[dict], settings: dict) -> None:
    """Write a peers output atomically (a crash mid-write keeps the previous file)."""
    tmp = path + ".tmp"
    with open(tmp, "w") as fh:
        json.dump(
            dict(
                settings=settings,
                n_seeds=len({r["spec"]["seed"] for r in runs}),
                runs=sorted(runs, key=lambda r: r["key"]),
            ),
            fh,
            allow_nan=True,
        )
    os.replace(tmp, path)


def write_table(out: str, paper_json: str) -> str:
    """``<out>/peers_table.md`` from every ``peers_*.json`` in ``out`` and the Multipoint-BAX runs of
    ``paper_json`` (if it exists); returns its path."""
    peer_runs = [
        r
        for f in sorted(os.listdir(out))
        if re.fullmatch(r"peers_.+_noise[0-9.e-]+\.json", f)
        for r in load_runs(os.path.join(out, f))
    ]
    bax_runs = []
    if os.path.exists(paper_json):
        with open(paper_json) as fh:
            bax_runs = [
                r
                for r in json.load(fh)["runs"]
                if r["spec"]["algorithm"] == "bax" and not r["spec"].get("variant") and not r["spec"].get("observable")
            ]
    path = os.path.join(out, "peers_table.md")
    with open(path, "w") as fh:
        fh.write(side_by_side_table(peer_runs, bax_runs, source=os.path.basename(paper_json)))
    return path


def build_specs(args) -> list[dict]:
    return [
        dict(
            problem=p,
            noise=nz,
            seed=seed,
            budget=args.budget,
            n_initial=args.n_initial,
            n_samples=args.samples,
            scan_steps=args.scan_steps,
            de_popsize=args.de_popsize,
            de_maxiter=args.de_maxiter,
            estimate_every=args.estimate_every,
            estimate_popsize=args.estimate_popsize,
            estimate_maxiter=args.estimate_maxiter,
        )
        for seed in range(args.seed_offset, args.seed_offset + args.seeds)
        for p in args.problems
        for nz in args.noise
    ]


def parse(argv=None):
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--problems", nargs="+", default=["emittance-lcls-sim", "emittance-lcls-nn"])
    p.add_argument("--noise", nargs="+", type=float, default=[0.1], help="relative beam-size noise")
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--seed-offset", type=int, default=0)
    p.add_argument("--budget", type=int, default=200, help="beam-size measurements per run (paper.py: 200)")
    p.add_argument("--n-initial", type=int, default=10, help="random initial measurements (paper.py: 10)")
    # the defaults are what a step on two shared cores affords (bench/results/NOTES.md, 2026-12-24): the
    # package's example and tests use 3 samples and 10 generations; at Xopt's 20 samples and the optimiser's
    # 100 generations one step takes most of an hour
    p.add_argument(
        "--samples",
        type=int,
        default=3,
        help="posterior samples (Algorithm.n_samples; the package's example and tests: 3, Xopt: 20)",
    )
    p.add_argument(
        "--scan-steps",
        type=int,
        default=5,
        help="quad settings of each virtual scan (n_steps_measurement_param: its default 5; the example 11)",
    )
    p.add_argument("--de-popsize", type=int, default=15, help="the algorithm's DifferentialEvolution popsize (its 15)")
    p.add_argument(
        "--de-maxiter", type=int, default=5, help="... and its generations (its default 100, the example's 10)"
    )
    p.add_argument("--estimate-every", type=int, default=5, help="measurements between mean predictions")
    p.add_argument(
        "--estimate-popsize", type=int, default=20, help="the mean prediction's DE popsize (the example's 100)"
    )
    p.add_argument("--estimate-maxiter", type=int, default=20, help="... and its generations (the example's 100)")
    p.add_argument("--workers", type=int, default=1, help="runs at once (processes, one torch thread each)")
    p.add_argument("--out", default=os.path.join(HERE, "results"))
    p.add_argument("--paper-json", default=None, help="Multipoint-BAX's runs (default: <out>/paper.json)")
    p.add_argument("--venv", default=os.path.join(HERE, ".venv-peers"))
    p.add_argument("--resume", action="store_true", help="keep the runs already written, run the others")
    p.add_argument("--overwrite", action="store_true", help="replace outputs that hold runs")
    p.add_argument("--table-only", action="store_true", help="run nothing: remake peers_table.md")
    p.add_argument(
        "--mean-check",
        type=int,
        default=None,
        metavar="SEED",
        help="no runs: the mean prediction on recorded run SEED's measurements (each --problems' file) "
        "with DE 20x20 and the example's 100x100 (<out>/peer_mean_check.json)",
    )
    p.add_argument(
        "--noise-free-check",
        action="store_true",
        help="no runs: the peer's virtual objective on the noise-free sizes of each problem (5, 11 and 21 "
        "scan steps, and 11 cropped), minimised, judged by the problem's truth "
        "(<out>/peer_noise_free_check.json)",
    )
    args = p.parse_args(argv)
    for name in (
        "seeds",
        "budget",
        "n_initial",
        "samples",
        "scan_steps",
        "de_popsize",
        "de_maxiter",
        "estimate_every",
        "estimate_popsize",
        "estimate_maxiter",
        "workers",
    ):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} {getattr(args, name)}: expected a positive integer")
    if args.budget <= args.n_initial:
        p.error(f"--budget {args.budget}: expected more than --n-initial {args.n_initial}")
    args.paper_json = args.paper_json or os.path.join(args.out, "paper.json")
    return args


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    args = parse(argv)
    if args.table_only:
        print(open(write_table(args.out, args.paper_json)).read())
        return 0
    if os.environ.get(WORKER_ENV) != "1":  # make the peer's environment, then run there
        py = ensure_venv(args.venv)
        env = dict(os.environ, **{WORKER_ENV: "1"})
        return subprocess.run([py, os.path.abspath(__file__), *argv], env=env).returncode
    os.makedirs(args.out, exist_ok=True)
    if args.mean_check is not None:
        checks = [
            c
            for p in args.problems
            for nz in args.noise
            for c in mean_prediction_check(output_path(args.out, p, nz), args.mean_check, [(20, 20), (100, 100)])
        ]
        for c in checks:
            print(
                f"{c['problem']} seed {c['seed']}, {c['measurements']} measurements, DE "
                f"{c['popsize']}x{c['maxiter']}: true ratio {c['true_ratio']:.4f} "
                f"(recorded {c['recorded_ratio']:.4f})",
                flush=True,
            )
        path = os.path.join(args.out, "peer_mean_check.json")
        earlier = json.load(open(path))["checks"] if os.path.exists(path) else []
        keys = {(c["problem"], c["seed"], c["popsize"], c["maxiter"]) for c in checks}
        earlier = [c for c in earlier if (c["problem"], c["seed"], c["popsize"], c["maxiter"]) not in keys]
        with open(path, "w") as fh:
            json.dump(dict(checks=earlier + checks, versions=peer_versions()), fh, indent=1)
        return 0
    if args.noise_free_check:
        checks = [
            noise_free_check(p, n, crop)
            for p in args.problems
            for n, crop in ((5, False), (11, False), (21, False), (11, True))
        ]
        for c in checks:
            print(
                f"{c['problem']}, {c['scan_steps']} scan steps{', cropped' if c['crop_scans'] else ''}: argmin "
                f"{[round(v, 5) for v in c['argmin']]}, optimum {[round(v, 5) for v in c['optimum']]}, "
                f"true ratio {c['true_ratio_at_argmin']:.4f}",
                flush=True,
            )
        with open(os.path.join(args.out, "peer_noise_free_check.json"), "w") as fh:
            json.dump(dict(checks=checks, versions=peer_versions()), fh, indent=1)
        return 0
    specs = build_specs(args)
    kept: dict[str, list[dict]] = {}
    for path in {output_path(args.out, s["problem"], s["noise"]) for s in specs}:
        runs = load_runs(path)
        if runs and not (args.resume or args.overwrite):
            raise SystemExit(
                f"{path} already holds {len(runs)} runs: pass --resume to run only the missing ones, "
                "--overwrite to replace it, or another --out"
            )
        kept[path] = [] if args.overwrite else runs
    done = {r["key"]: r for runs in kept.values() for r in runs}
    todo = []
    for s in specs:
        key = run_key(dict(algorithm=PEER, **s))
        if key in done:
            if done[key]["spec"]["budget"] != s["budget"] or done[key]["spec"]["bax"] != peer_settings(s):
                raise SystemExit(
                    f"--resume: run {key} was made with other settings ({done[key]['spec']['bax']}, "
                    f"budget {done[key]['spec']['budget']}); expected the same command"
                )
            continue
        todo.append(s)
    settings = {k: v for k, v in vars(args).items() if k not in ("resume", "overwrite", "table_only", "out")}
    print(f"peers: {len(todo)} runs ({len(specs) - len(todo)} kept), {args.workers} at once", flush=True)
    failed = 0

    def finished(spec: dict, records: list[dict]) -> None:
        path = output_path(args.out, spec["problem"], spec["noise"])
        kept[path] = [r for r in kept[path] if r["key"] not in {x["key"] for x in records}] + records
        write_runs(path, kept[path], settings)
        write_table(args.out, args.paper_json)
        r = records[0]
        print(
            f"{r['key']}: final ratio {r['ratio'][-1]:.4f} (center {records[1]['ratio'][-1]:.4f}), "
            f"{r['wall_time']:.0f} s, median step {sorted(r['step_seconds'])[len(r['step_seconds']) // 2]:.2f} s",
            flush=True,
        )

    if args.workers == 1:
        for s in todo:
            try:
                finished(s, run_peer(s))
            except Exception as e:  # noqa: BLE001 - one failing run must not lose the others
                failed += 1
                print(f"{s['problem']} seed {s['seed']}: FAILED: {type(e).__name__}: {e}", flush=True)
    else:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor, as_completed

        with ProcessPoolExecutor(args.workers, mp_context=multiprocessing.get_context("spawn")) as pool:
            futures = {pool.submit(run_peer, s): s for s in todo}
            for fut in as_completed(futures):
                s = futures[fut]
                try:
                    finished(s, fut.result())
                except Exception as e:  # noqa: BLE001
                    failed += 1
                    print(f"{s['problem']} seed {s['seed']}: FAILED: {type(e).__name__}: {e}", flush=True)
    print(open(write_table(args.out, args.paper_json)).read())
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
