"""Wall time and peak memory of one Multipoint-BAX step, and of its phases, against the number of observations.

    python bench/step_time.py [--quick] [--problems P ...] [--n 50 100 200 500] [--samples 32] [--threads 1 2]
        [--repeats 4] [--cold 1] [--controls 3] [--device cpu] [--out FILE]

Each configuration (problem, control count, ``n``, threads) runs in a fresh child process, so that its
peak memory is its own and its thread count is set before torch does any work. A child measures ``n``
uniform random joint points of the problem (the emittance problems at 10% beam-size noise), fitted as a run's
chain of warm starts ends (``estimate_calibration.replay_fits``: a cold fit, the last restart from the priors,
then the rest), makes one model-based step (not counted), then ``--repeats`` *warm* steps that each add one
measurement, refit from the previous fit (as in a run), draw the samples, run the virtual objective and
optimise the EIG, followed by the estimate a run loop computes after each step; then ``--cold`` *cold*
steps whose fit starts from the priors' modes (what a resumed run without a warm start, or a restart, pays).

Prints (and with ``--out`` writes) JSON: for every configuration the median and max seconds of each phase
(``fit``, ``sampling``, ``virtual_objective``, ``acquisition``, ``total`` = the ``suggest()``, and
``estimate``) over the warm and over the cold steps, with the process CPU seconds of the ``suggest()`` and of
the estimate (``cpu_total``, ``cpu_estimate``: less inflated than wall time on a shared machine), the peak resident
memory of the child (MB; includes
torch and the imports, ``rss_after_setup_mb`` is the part before the first step), and the load average
of the machine before and after (the machine may be shared: a load above the core count inflates times).

Problems: ``toy-parabola`` (``--controls k`` controls, 1 measurement variable; 3 is the size of the paper's
emittance problem), ``emittance-lcls-sim``, ``emittance-lcls-nn``. ``--quick`` is a smoke run (n = 50 and 200,
one thread, two warm steps, one cold); the full default grid takes about ten minutes on an idle 2-core machine.
``--device cuda`` runs the step on the GPU (``BAXConfig.device``) and reports its peak allocated memory too.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time

PROBLEMS = ("toy-parabola", "emittance-lcls-sim", "emittance-lcls-nn", "emittance-lcls-sim-wire", "toy-peak-cutoff")
PHASES = ("fit", "sampling", "virtual_objective", "acquisition", "total", "estimate")


def _rss_mb() -> float:
    """Peak resident memory of this process so far, MB (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def make_problem(name: str, controls: int, seed: int, minimiser: dict | None = None):
    """The benchmark's instance of ``name``: the emittance problems at 10% noise, the toy with ``controls``;
    ``minimiser``: fields of the virtual objective's ``MinimiserConfig`` (None: the problem's; the emittance
    problems take it, the toys refuse it)."""
    from multipoint.contract.registry import make_problem as make

    extra = {} if minimiser is None else {"minimiser": minimiser}
    if name == "toy-parabola":
        return make(name, n_controls=controls, seed=seed, **extra)
    if name.startswith("toy-"):
        return make(name, seed=seed, **extra)
    return make(name, relative_noise=0.1, seed=10_000 + seed, **extra)


def time_configuration(
    problem_name: str,
    controls: int,
    n: int,
    samples: int,
    repeats: int,
    cold: int,
    threads: int,
    device: str,
    seed: int = 0,
    overrides: dict | None = None,
    minimiser: dict | None = None,
) -> dict:
    """Seconds per phase of ``repeats`` warm and ``cold`` cold steps from ``n`` random measurements (one child)."""
    import torch

    from multipoint.common.runtime import keep_freed_memory
    from multipoint.optimiser.bax import BAXConfig, MultipointBAX

    torch.set_num_threads(threads)
    keep_freed_memory()  # as `multipoint run` does
    problem = make_problem(problem_name, controls, seed, minimiser)
    config = BAXConfig.model_validate(
        {**(overrides or {}), "n_samples": samples, "seed": seed, **({} if device == "cpu" else {"device": device})}
    )
    bax = MultipointBAX.for_problem(problem, config)
    gen = torch.Generator().manual_seed(seed)

    def add(k: int) -> None:
        X = problem.domain.random(k, generator=gen)
        bax.observe(X, problem.measure(X).values)

    # the fits a run makes on its way to n measurements end with the last restart from the priors, whose
    # discarded fit the estimate's interval may pool (its runner-up mode): the warm steps below carry it as a run's do
    from estimate_calibration import replay_fits

    X = problem.domain.random(n, generator=gen)
    replay_fits(bax, X, problem.measure(X).values)
    rss_setup = _rss_mb()
    t0 = time.perf_counter()
    bax.suggest()  # first-call allocations, imports, and the first (cold) fit
    bax.estimate()
    first = time.perf_counter() - t0
    runs: dict[str, dict[str, list[float]]] = {"warm": {}, "cold": {}}
    for kind, count in (("warm", repeats), ("cold", cold)):
        for _ in range(count):
            add(1)
            if kind == "cold":
                bax.model.warm_start = None  # the fit starts from the priors' modes
            c0 = time.process_time()
            bax.suggest()
            c1, t0 = time.process_time(), time.perf_counter()
            bax.estimate()
            # CPU seconds too: on a shared machine the wall time of a 1-thread step is inflated by the load, its
            # CPU time much less so
            parts = {
                **bax.last_step.timings,
                "estimate": time.perf_counter() - t0,
                "cpu_total": c1 - c0,
                "cpu_estimate": time.process_time() - c1,
            }
            for k, v in parts.items():
                runs[kind].setdefault(k, []).append(v)
    out = {
        "problem": problem_name,
        "controls": problem.domain.dc,
        "n": n,
        "samples": samples,
        "threads": threads,
        "device": device,
        "overrides": overrides or {},
        "feasibility_active": bax.feasibility.active,
        "first_step_seconds": first,
        "rss_after_setup_mb": rss_setup,
        "peak_rss_mb": _rss_mb(),
    }
    for kind, parts in runs.items():
        if parts:
            out[kind] = {
                "steps": len(parts["total"]),
                "median_seconds": {k: statistics.median(v) for k, v in parts.items()},
                "max_seconds": {k: max(v) for k, v in parts.items()},
            }
    if device.startswith("cuda"):
        out["cuda_peak_allocated_mb"] = torch.cuda.max_memory_allocated() / 2**20
    problem.close()
    return out


def run_child(spec: dict) -> dict:
    """Run one configuration in a fresh interpreter (its own peak memory, its own thread count)."""
    env = {**os.environ, "OMP_NUM_THREADS": str(spec["threads"]), "MKL_NUM_THREADS": str(spec["threads"])}
    proc = subprocess.run(
        [sys.executable, os.path.abspath(__file__), "--child", json.dumps(spec)],
        capture_output=True,
        text=True,
        env=env,
    )
    if proc.returncode != 0:
        return {**spec, "error": proc.stderr.strip().splitlines()[-1] if proc.stderr.strip() else "no output"}
    return json.loads(proc.stdout.strip().splitlines()[-1])


def growth(results: list[dict]) -> list[dict]:
    """Warm-step growth from the smallest to the largest ``n`` per (problem, controls, threads)."""
    out = []
    keys = sorted({(r["problem"], r["controls"], r["threads"]) for r in results if "warm" in r})
    for p, c, t in keys:
        rows = sorted(
            (r for r in results if (r["problem"], r["controls"], r["threads"]) == (p, c, t) and "warm" in r),
            key=lambda r: r["n"],
        )
        if len(rows) > 1:
            lo, hi = rows[0], rows[-1]
            out.append(
                {
                    "problem": p,
                    "controls": c,
                    "threads": t,
                    "from_n": lo["n"],
                    "to_n": hi["n"],
                    "warm_total_ratio": hi["warm"]["median_seconds"]["total"] / lo["warm"]["median_seconds"]["total"],
                }
            )
    return out


def cpu_model() -> str | None:
    """The processor as Linux reports it (``model name`` and ``cpu MHz`` of /proc/cpuinfo), None elsewhere.

    Machines of one kind can differ by 2-3x in these timings (the warm emittance step of one commit measured
    0.34-0.35 s on one 2-core machine, 0.89-1.13 s on another), so a file of timings says which processor made it.
    """
    fields = {}
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                key, _, value = line.partition(":")
                if key.strip() in ("model name", "cpu MHz") and key.strip() not in fields:
                    fields[key.strip()] = value.strip()
    except OSError:
        return None
    if "model name" not in fields:
        return None
    return fields["model name"] + (f", {fields['cpu MHz']} MHz" if "cpu MHz" in fields else "")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="smoke run: n 50 200, one thread, 2 warm + 1 cold steps")
    ap.add_argument("--problems", nargs="+", choices=PROBLEMS, default=list(PROBLEMS))
    ap.add_argument("--n", type=int, nargs="+", default=[50, 100, 200, 500])
    ap.add_argument("--samples", type=int, default=32)
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--repeats", type=int, default=4, help="warm steps per configuration")
    ap.add_argument("--cold", type=int, default=1, help="cold-fit steps per configuration")
    ap.add_argument("--controls", type=int, nargs="+", default=[3], help="controls of toy-parabola (1 to 10)")
    ap.add_argument("--device", default="cpu", help="torch device of the step (BAXConfig.device), e.g. cuda")
    ap.add_argument("--out", help="also write the JSON here")
    ap.add_argument(
        "--bax",
        default="{}",
        help="JSON BAXConfig fields of every configuration, e.g. "
        '\'{"feasibility": {"mask_virtual": false}}\' (emittance-lcls-sim-wire and toy-peak-cutoff fail '
        "in part of their domain, so their feasibility model is active)",
    )
    ap.add_argument(
        "--minimiser",
        default=None,
        metavar="JSON",
        help='MinimiserConfig fields of the emittance problems\' virtual objective, e.g. \'{"method": "adam"}\' '
        "(default: the problem's)",
    )
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        print(json.dumps(time_configuration(**json.loads(args.child))))
        return 0
    if args.quick:
        args.n, args.threads, args.repeats, args.cold = [50, 200], [1], 2, 1
    if args.device.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            raise SystemExit(f"--device {args.device}: torch sees no CUDA device on this machine")
    load_before, t0 = os.getloadavg(), time.perf_counter()
    results = []
    for problem in args.problems:
        for controls in args.controls if problem == "toy-parabola" else [None]:
            for n in args.n:
                for threads in args.threads:
                    spec = dict(
                        problem_name=problem,
                        controls=controls or 3,
                        n=n,
                        samples=args.samples,
                        repeats=args.repeats,
                        cold=args.cold,
                        threads=threads,
                        device=args.device,
                        overrides=json.loads(args.bax),
                        minimiser=json.loads(args.minimiser) if args.minimiser else None,
                    )
                    results.append(run_child(spec))
                    print(
                        json.dumps(
                            {k: results[-1].get(k) for k in ("problem", "controls", "n", "threads")}
                            | {
                                "warm_total": results[-1].get("warm", {}).get("median_seconds", {}).get("total"),
                                "error": results[-1].get("error"),
                            }
                        ),
                        file=sys.stderr,
                    )
    result = {
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "cpu_count": os.cpu_count(),
        "cpu_model": cpu_model(),
        "loadavg_before": list(load_before),
        "loadavg_after": list(os.getloadavg()),
        "wall_seconds": time.perf_counter() - t0,
        "device": args.device,
        "settings": {
            "samples": args.samples,
            "repeats": args.repeats,
            "cold": args.cold,
            "emittance_noise": 0.1,
            "bax": json.loads(args.bax),
            "minimiser": json.loads(args.minimiser) if args.minimiser else None,
        },
        "results": results,
        "growth": growth(results),
    }
    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        with open(args.out, "w") as fh:
            fh.write(text + "\n")
    return 1 if any("error" in r for r in results) else 0


if __name__ == "__main__":
    sys.exit(main())
