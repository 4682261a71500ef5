"""How well an observable model predicts the objective landscape, offline: no optimiser, no acquisition.

For a benchmark problem with a ground truth: measure ``n`` uniformly random joint points (seeded), fit the
model with the given settings, run the virtual objective on the posterior mean at ``C`` random control
settings and compare with the true objective there. Printed per seed (one JSON line):

- ``error``: median |log(model / true)| over the controls (0.05: the model's objective is 5% off);
- ``bias``: median log(model / true) (negative: optimistic, for a minimised objective);
- ``rank``: Spearman correlation between model and truth over the controls (1: same ordering);
- ``argmin``: true objective / optimum at the control the model ranks best (what an estimate would pick);
- ``failed``: controls where the virtual objective failed on the model.

This is what chose the emittance problems' default observable and noise model (see bench/results/NOTES.md).

    python bench/model_quality.py --problem emittance-lcls-sim --observable sigma2 --n 100 --seeds 3 \\
        --model '{"noise": "relative"}'
"""

from __future__ import annotations

import argparse
import json

import torch

from multipoint.contract.registry import make_problem
from multipoint.model.observable import ModelConfig, ObservableModel
from multipoint.model.samples import PosteriorMean


def landscape_quality(problem, n: int, seed: int, model: ModelConfig, n_controls: int = 256) -> dict:
    """The figures above for one seed (data seed ``seed``, test controls seed 5)."""
    gen = torch.Generator().manual_seed(seed)
    X = problem.domain.random(n, generator=gen)
    Y = problem.measure(X).values
    fitted = ObservableModel(
        problem.domain, problem.m, model, problem.noise_std, problem.relative_noise_std, problem.measurement_features
    ).fit(X, Y, seed=seed)
    controls = problem.domain.random(n_controls, generator=torch.Generator().manual_seed(5))[
        :, problem.domain.control_index
    ]
    with torch.no_grad():
        predicted = problem.virtual_objective.evaluate(PosteriorMean(fitted), controls)[0]
    true = problem.true_objective(controls)
    ok = torch.isfinite(predicted)
    log_ratio = (predicted[ok] / true[ok]).log()
    ranks = torch.stack([predicted[ok].argsort().argsort(), true[ok].argsort().argsort()]).double()
    best = int(torch.where(ok, predicted, torch.full_like(predicted, float("inf"))).argmin())
    return dict(
        seed=seed,
        error=round(float(log_ratio.abs().median()), 4),
        bias=round(float(log_ratio.median()), 4),
        rank=round(float(torch.corrcoef(ranks)[0, 1]), 3),
        argmin=round(float(true[best] / problem.optimum.value), 4),
        failed=int((~ok).sum()),
    )


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--problem", default="emittance-lcls-sim")
    p.add_argument(
        "--observable", default=None, help="problem option 'observable' (emittance: sigma, sigma2, log_sigma)"
    )
    p.add_argument("--n", type=int, default=100, help="random measurements")
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--model", default="{}", help="ModelConfig fields as JSON")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    config = ModelConfig.model_validate(json.loads(args.model))
    for seed in range(args.seeds):
        options = {"seed": 10_000 + seed, **({"observable": args.observable} if args.observable else {})}
        problem = make_problem(args.problem, **options)
        row = landscape_quality(problem, args.n, seed, config)
        print(
            json.dumps(
                dict(problem=args.problem, observable=args.observable, n=args.n, model=json.loads(args.model), **row)
            ),
            flush=True,
        )
        problem.close()


if __name__ == "__main__":
    main()
