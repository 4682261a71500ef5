"""Which GP classifier the feasibility model uses: Laplace in torch vs gpytorch's variational GP.

Both are fitted on ``n`` uniform points of the toy-cutoff joint domain (3-d, unit cube; a measurement fails
above the cutoff ``z > 1.8 - 1.2 x1``, 20% of the domain) labelled 1 (success) / 0 (failure), and scored by
the log loss on 4000 held-out uniform points; fit time is wall time on one thread. Seeds 0-4 per size.

- ``laplace``: :class:`multipoint.model.feasibility.LaplaceGPClassifier` (probit, Laplace, evidence-fitted ARD RBF);
- ``variational``: gpytorch ``ApproximateGP`` with a Cholesky variational distribution whose inducing points
  are the training points (learned), a constant mean, a scaled ARD RBF kernel and ``BernoulliLikelihood``,
  200 Adam steps (lr 0.05) on the variational ELBO; priors as Laplace's.

Run: ``OMP_NUM_THREADS=1 nice -n 10 python bench/feasibility_classifier.py`` (about a minute); writes
``bench/results/feasibility_classifier.json`` and ``_classifier.md``.
"""

from __future__ import annotations

import json
import math
import statistics
import sys
import time
from pathlib import Path

import torch

from multipoint.model.feasibility import LaplaceGPClassifier

OUT = Path(__file__).resolve().parent / "results"


def labels(U: torch.Tensor) -> torch.Tensor:
    """1 where a toy-cutoff measurement at unit-cube points ``(n, 3)`` succeeds."""
    x1, z = U[:, 0] * 2 - 1, U[:, 2] * 6 - 3
    return (z <= 1.8 - 1.2 * x1).double()


def log_loss(p: torch.Tensor, y: torch.Tensor) -> float:
    p = p.clamp(1e-6, 1 - 1e-6)
    return float(-(y * p.log() + (1 - y) * (1 - p).log()).mean())


def laplace(U, y, Ut):
    c = LaplaceGPClassifier()
    c.fit(U, y)
    with torch.no_grad():
        return c.probability(Ut)


def variational(U, y, Ut, steps: int = 200):
    import gpytorch

    class Classifier(gpytorch.models.ApproximateGP):
        def __init__(self, inducing):
            dist = gpytorch.variational.CholeskyVariationalDistribution(inducing.shape[0])
            strategy = gpytorch.variational.VariationalStrategy(self, inducing, dist, learn_inducing_locations=True)
            super().__init__(strategy)
            self.mean_module = gpytorch.means.ConstantMean()
            self.covar_module = gpytorch.kernels.ScaleKernel(
                gpytorch.kernels.RBFKernel(
                    ard_num_dims=U.shape[1], lengthscale_prior=gpytorch.priors.LogNormalPrior(math.log(0.3), 0.8)
                ),
                outputscale_prior=gpytorch.priors.LogNormalPrior(math.log(4.0), 0.8),
            )

        def forward(self, x):
            return gpytorch.distributions.MultivariateNormal(self.mean_module(x), self.covar_module(x))

    model = Classifier(U.clone()).double()
    lik = gpytorch.likelihoods.BernoulliLikelihood().double()
    model.train(), lik.train()
    opt = torch.optim.Adam(list(model.parameters()) + list(lik.parameters()), lr=0.05)
    mll = gpytorch.mlls.VariationalELBO(lik, model, num_data=U.shape[0])
    for _ in range(steps):
        opt.zero_grad()
        loss = -mll(model(U), y)
        loss.backward()
        opt.step()
    model.eval(), lik.eval()
    with torch.no_grad():
        return lik(model(Ut)).mean


def main() -> int:
    torch.set_num_threads(1)
    rows = []
    for n in (20, 40, 80, 160):
        for seed in range(5):
            g = torch.Generator().manual_seed(seed)
            U = torch.rand(n, 3, generator=g, dtype=torch.float64)
            y = labels(U)
            if y.min() == y.max():
                continue
            Ut = torch.rand(4000, 3, generator=g, dtype=torch.float64)
            yt = labels(Ut)
            for name, fn in (("laplace", laplace), ("variational", variational)):
                t0 = time.perf_counter()
                p = fn(U, y, Ut)
                rows.append(
                    dict(
                        n=n,
                        seed=seed,
                        method=name,
                        seconds=time.perf_counter() - t0,
                        log_loss=log_loss(p, yt),
                        failures=int((y == 0).sum()),
                    )
                )
                print(rows[-1], flush=True)
    OUT.mkdir(exist_ok=True)
    (OUT / "feasibility_classifier.json").write_text(json.dumps(dict(rows=rows), indent=1))
    lines = [
        "# Feasibility classifier: Laplace (torch) vs gpytorch variational (BernoulliLikelihood)",
        "",
        "toy-cutoff joint domain (3-d, 20% failing), n uniform training points, 4000 held-out points; "
        "median over seeds 0-4 (`bench/feasibility_classifier.py`).",
        "",
        "| n | method | fit time [s] | held-out log loss |",
        "|---|---|---|---|",
    ]
    for n in (20, 40, 80, 160):
        for name in ("laplace", "variational"):
            r = [x for x in rows if x["n"] == n and x["method"] == name]
            if r:
                lines.append(
                    f"| {n} | {name} | {statistics.median(x['seconds'] for x in r):.3f} | "
                    f"{statistics.median(x['log_loss'] for x in r):.3f} |"
                )
    (OUT / "feasibility_classifier.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
