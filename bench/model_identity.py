"""Check that a change to the model code leaves every number the same: record, then compare.

``record OUT.json`` writes, for each measurement structure (stationary, quadratic, polynomial, features) and
noise mode (learned, fixed, relative) on a seeded data set: the fitted hyperparameters and warm-start
values of three successive fits (cold, warm with a restart, warm), the posterior mean and variance and the
noise variance at fixed points, pathwise samples (pointwise, shared points, scan grids in double and single
precision) with a fixed seed, the posterior mean function, the EIG of fixed paths and the predictive
entropy. It then runs ``multipoint run`` for 15 measurements with a fixed seed on ``toy-parabola``,
``emittance-lcls-sim`` and ``emittance-lcls-sim`` with the ``"features"`` structure, and keeps each run's
measurements, estimates and steps (wall times left out).

``compare A.json B.json`` reports, for every number in both files, how far apart they are (the largest
absolute and relative difference, and how many are bit for bit equal) and fails above ``--tol`` or where
the records' structure differs. Fields that only B has (a record may gain fields) and fields that A has as
``None`` and B leaves out (``ObservableModel.hyperparameters()`` lists a structure's own entries only for
that structure) are not differences.

``--base REV`` does both: it records with the code of git revision ``REV`` (exported to a temporary
directory and put first on ``PYTHONPATH``), records with the working tree, and compares::

    .venv/bin/python bench/model_identity.py --base main
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
STRUCTURES = ("stationary", "quadratic", "polynomial", "features")
NOISES = ("learned", "fixed", "relative")
RUNS = {
    "toy-parabola": [],
    "emittance-lcls-sim": [],
    "emittance-lcls-sim-features": ["--config", "{config}"],
}


def _model_numbers(structure: str, noise: str, kernel: str) -> dict:
    import torch

    from multipoint import JointDomain, control, measurement
    from multipoint.model.observable import ModelConfig, ObservableModel
    from multipoint.model.samples import PathwiseSamples, PosteriorMean
    from multipoint.optimiser.acquisition import PathEIG, PredictiveEntropy

    dom = JointDomain([control("a", -1.0, 1.0), control("c", 0.0, 1.0), measurement("z", -2.0, 2.0)])

    def truth(X):  # positive, quadratic in z with a control-dependent waist (like a beam size squared)
        f = (X[:, 2] - 0.8 * X[:, 0]) ** 2 * (1 + X[:, 1]) + 0.3 + 0.2 * torch.sin(2 * X[:, 0])
        return torch.stack([f, 2 * f + X[:, 1]], -1)

    def features(z):  # [1, z, z^2] for both observables, (..., 2, 3)
        z = z[..., 0]
        phi = torch.stack([torch.ones_like(z), z, z * z], -1)
        return torch.stack([phi, phi], -2)

    X = dom.sobol(33, seed=0)
    gen = torch.Generator().manual_seed(1)
    Y = truth(X) * (1 + 0.05 * torch.randn(33, 2, generator=gen, dtype=torch.float64))
    Y[5, 0] = float("nan")  # a failed measurement of one observable
    config = ModelConfig(kernel=kernel, measurement_kernel=structure, noise=noise)
    model = ObservableModel(
        dom, 2, config, noise_std=[0.05, 0.1], relative_noise=[0.05, 0.05], measurement_features=features
    )
    Xt = dom.sobol(25, seed=7)
    out: dict = {}
    for n in (20, 30, 33):  # cold; warm with a restart from the prior mode (30 % 10 == 0); warm
        model.fit(X[:n], Y[:n], seed=n)
        mu, var = model.posterior(Xt)
        out[f"fit{n}"] = dict(
            hyperparameters=model.hyperparameters(),
            warm_start=model.warm_start,
            mean=mu,
            var=var,
            noise=model.noise_variance(),
            noise_at=model.noise_variance(Xt),
        )
    f = PathwiseSamples(model, n_samples=6, n_features=128, seed=5)
    single = PathwiseSamples(model, n_samples=6, n_features=128, seed=5, grid_precision="single")
    controls = dom.sobol_controls(7, seed=2)
    settings = torch.linspace(-2, 2, 5, dtype=torch.float64).unsqueeze(-1)
    per_sample = controls.expand(6, -1, -1) + 0.01 * torch.arange(6, dtype=torch.float64)[:, None, None]
    paths = dom.sobol(12, seed=3).reshape(3, 4, 3)
    Xq = dom.sobol(9, seed=4)
    out["samples"] = dict(
        shared=f(Xt.unsqueeze(0)),
        per_sample=f(Xt.expand(6, -1, -1) * 0.9),
        grid_shared=f.scan_grid(controls.unsqueeze(0), settings),
        grid_per_sample=f.scan_grid(per_sample, settings),
        grid_wide=f.scan_grid(controls.unsqueeze(0), settings[:3]),
        grid_single=single.scan_grid(controls.unsqueeze(0), settings),
        grid_single_per_sample=single.scan_grid(per_sample, settings),
        posterior_mean=PosteriorMean(model, 3)(Xt.unsqueeze(0)),
        eig=PathEIG(model, paths, jitter=1e-6)(Xq),
        entropy=PredictiveEntropy(model)(Xq),
    )
    return out


def _run_numbers(name: str, work: Path) -> dict:
    """A 15-measurement seeded ``multipoint run`` of ``name``: its record without wall times."""
    out_dir = work / name
    problem = name.removesuffix("-features")
    cfg = work / "features.json"
    cfg.write_text(json.dumps({"bax": {"model": {"measurement_kernel": "features"}}}))
    extra = [a.format(config=cfg) for a in RUNS[name]]
    code = "import sys; from multipoint.cli.main import main; sys.exit(main(sys.argv[1:]))"
    # cwd: not this checkout, whose multipoint ``-c`` would import ahead of PYTHONPATH's
    subprocess.run(
        [sys.executable, "-c", code, "run", problem, "-n", "15", "--seed", "3", "--out", str(out_dir), "-q", *extra],
        check=True,
        env=os.environ.copy(),
        cwd=work,
    )
    rows = {}
    for part in ("measurements", "estimates", "steps"):
        lines = [json.loads(s) for s in (out_dir / f"{part}.jsonl").read_text().splitlines()]
        for row in lines:
            for k in ("time", "measure_seconds", "timings"):
                row.pop(k, None)
        rows[part] = lines
    return rows


def record(path: Path) -> None:
    import torch

    import multipoint

    def plain(v):
        if isinstance(v, torch.Tensor):
            return plain(v.tolist())
        if isinstance(v, dict):
            return {k: plain(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [plain(x) for x in v]
        if isinstance(v, float) and not math.isfinite(v):
            return repr(v)
        return v

    torch.set_num_threads(1)  # the same reductions in the same order, run to run
    data = {"code": str(Path(multipoint.__file__).parent), "models": {}}
    for structure in STRUCTURES:
        for noise in NOISES:
            for kernel in ("rbf", "matern52") if structure in ("stationary", "features") else ("rbf",):
                key = f"{structure}/{noise}/{kernel}"
                print("model", key, file=sys.stderr, flush=True)
                data["models"][key] = plain(_model_numbers(structure, noise, kernel))
    with tempfile.TemporaryDirectory() as work:
        where = subprocess.run(
            [sys.executable, "-c", "import multipoint; print(multipoint.__file__)"],
            cwd=work,
            check=True,
            capture_output=True,
            text=True,
        ).stdout.strip()
        data["run_code"] = str(Path(where).parent)
        data["runs"] = {}
        for name in RUNS:
            print("run", name, file=sys.stderr, flush=True)
            data["runs"][name] = _run_numbers(name, Path(work))
    path.write_text(json.dumps(data))
    print(f"recorded {path} with the code in {data['code']}", file=sys.stderr)


def compare(a_path: Path, b_path: Path, tol: float) -> bool:
    """Compare two records leaf by leaf; ``True`` if every shared number agrees within ``tol``."""
    a, b = json.loads(a_path.read_text()), json.loads(b_path.read_text())
    stats = dict(numbers=0, identical=0, max_abs=0.0, max_rel=0.0, worst="")
    problems: list[str] = []

    def walk(x, y, where: str) -> None:
        if isinstance(x, dict) and isinstance(y, dict):
            for k in x.keys() & y.keys():
                walk(x[k], y[k], f"{where}/{k}")
            for k in x.keys() ^ y.keys():
                if where.count("/") > 1 and (k in y or x[k] is None):
                    continue  # a field the newer record adds (the fit report), or an empty one it leaves out
                problems.append(f"{where}/{k}: in one record only")
        elif isinstance(x, list) and isinstance(y, list):
            if len(x) != len(y):
                problems.append(f"{where}: {len(x)} against {len(y)} entries")
            for i, (u, v) in enumerate(zip(x, y)):
                walk(u, v, f"{where}[{i}]")
        elif isinstance(x, (int, float)) and isinstance(y, (int, float)) and not isinstance(x, bool):
            stats["numbers"] += 1
            if x == y:
                stats["identical"] += 1
                return
            d = abs(x - y)
            r = d / max(abs(x), abs(y))
            if d > stats["max_abs"]:
                stats["max_abs"], stats["worst"] = d, where
            stats["max_rel"] = max(stats["max_rel"], r)
            if d > tol * max(1.0, abs(x)):
                problems.append(f"{where}: {x!r} against {y!r}")
        elif x != y:
            problems.append(f"{where}: {x!r} against {y!r}")

    walk(a["models"], b["models"], "models")
    walk(a["runs"], b["runs"], "runs")
    print(f"{a['code']} against {b['code']} (runs: {a.get('run_code', '?')} against {b.get('run_code', '?')})")
    print(
        f"{stats['numbers']} numbers, {stats['identical']} bit for bit equal; largest difference "
        f"{stats['max_abs']:.3g} absolute ({stats['worst'] or '-'}), {stats['max_rel']:.3g} relative"
    )
    for p in problems[:20]:
        print("DIFFERS", p)
    if len(problems) > 20:
        print(f"... and {len(problems) - 20} more")
    return not problems


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="command")
    r = sub.add_parser("record")
    r.add_argument("out", type=Path)
    c = sub.add_parser("compare")
    c.add_argument("a", type=Path)
    c.add_argument("b", type=Path)
    c.add_argument("--tol", type=float, default=1e-12)
    p.add_argument("--base", help="git revision to compare the working tree with (records both)")
    p.add_argument("--keep", type=Path, help="with --base: directory for the two records (default: temporary)")
    args = p.parse_args(argv)
    if args.command == "record":
        record(args.out)
        return 0
    if args.command == "compare":
        return 0 if compare(args.a, args.b, args.tol) else 1
    if not args.base:
        p.error("give a command (record, compare) or --base REV")
    with tempfile.TemporaryDirectory() as tmp:
        keep = args.keep or Path(tmp)
        keep.mkdir(parents=True, exist_ok=True)
        tree = Path(tmp) / "base"
        tree.mkdir()
        archive = subprocess.run(["git", "-C", str(ROOT), "archive", args.base], check=True, capture_output=True)
        subprocess.run(["tar", "-x", "-C", str(tree)], input=archive.stdout, check=True)
        results = {}
        for label, top in (("base", tree), ("tree", ROOT)):
            env = dict(
                os.environ,
                OMP_NUM_THREADS="1",
                PYTHONPATH=os.pathsep.join(str(top / p_) for p_ in (".", "plugins/emittance", "plugins/toy_problems")),
            )
            results[label] = keep / f"{label}.json"
            subprocess.run([sys.executable, __file__, "record", str(results[label])], check=True, env=env)
        return 0 if compare(results["base"], results["tree"], 1e-12) else 1


if __name__ == "__main__":
    sys.exit(main())
