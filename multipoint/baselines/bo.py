"""Bayesian optimisation on the full multipoint objective (the paper's BO baseline, appendix G).

Each BO step pays for one whole multipoint query (``problem.query_objective``: a machine-side scan of many
observable measurements) and keeps only the final number. The model is a botorch ``SingleTaskGP`` on the
controls scaled to the unit cube, with an ARD RBF kernel (scaled), standardised outcome and a learned
Gaussian noise. The acquisition is the upper confidence bound for minimisation.

Exploration weight. The paper used the ``BayesianOptimization`` package, whose UCB is
``mu + kappa * sigma`` with ``kappa = 2.0``. botorch's ``UpperConfidenceBound`` is
``mu + sqrt(beta) * sigma``, so ``beta = kappa ** 2 = 4.0``. With ``maximize=False`` botorch scores
``-mu + sqrt(beta) * sigma``: the same bound, for minimising.

Failed queries (NaN objective) and, if the query reports an ``uncertainty``, values more than 70% uncertain
are not given to the GP (their cost still counts); the next point is then the best acquisition candidate
that is not at a refused point, as the paper's "move to the next optimal point".
"""

from __future__ import annotations

import warnings

import torch
from pydantic import BaseModel, ConfigDict, Field
from torch import Tensor

from ..problem import MultipointProblem
from .curve import BaselineCurve, CurveRecorder, accept_query


class BOConfig(BaseModel):
    """Settings of :func:`run_bo` (validated; unknown keys refused).

    n_initial: uniform random queries before the GP (the paper: 3). kappa: UCB exploration weight in the
    ``BayesianOptimization`` convention (botorch ``beta = kappa**2``). num_restarts, raw_samples: botorch
    ``optimize_acqf`` settings. max_relative_uncertainty: refuse values reported as more uncertain than
    this fraction. refused_radius: unit-cube distance within which a candidate counts as a refused point.
    """

    model_config = ConfigDict(extra="forbid")

    n_initial: int = Field(3, ge=1)
    kappa: float = Field(2.0, ge=0)
    num_restarts: int = Field(8, ge=1)
    raw_samples: int = Field(256, ge=1)
    max_relative_uncertainty: float | None = 0.7
    refused_radius: float = Field(1e-3, ge=0)
    seed: int = 0


def _fit_gp(U: Tensor, y: Tensor):
    """A fitted SingleTaskGP (ARD RBF, standardised outcome) on unit-cube controls ``U (n, dc)``, ``y (n,)``."""
    from botorch.fit import fit_gpytorch_mll
    from botorch.models import SingleTaskGP
    from botorch.models.transforms.outcome import Standardize
    from gpytorch.kernels import RBFKernel, ScaleKernel
    from gpytorch.mlls import ExactMarginalLogLikelihood

    kernel = ScaleKernel(RBFKernel(ard_num_dims=U.shape[-1]))
    model = SingleTaskGP(U, y.unsqueeze(-1), covar_module=kernel, outcome_transform=Standardize(m=1))
    mll = ExactMarginalLogLikelihood(model.likelihood, model)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # botorch warns on ill-conditioned early fits; it retries itself
        try:
            fit_gpytorch_mll(mll)
        except Exception:  # noqa: BLE001 - a failed fit keeps the prior hyperparameters; BO goes on
            pass
    return model


def _next_point(model, dc: int, config: BOConfig, refused: Tensor, seed: int) -> Tensor | None:
    """The best UCB candidate ``(dc,)`` in the unit cube away from ``refused (r, dc)``, or None."""
    from botorch.acquisition import UpperConfidenceBound
    from botorch.optim import optimize_acqf

    acq = UpperConfidenceBound(model, beta=config.kappa**2, maximize=False)
    bounds = torch.stack([torch.zeros(dc), torch.ones(dc)]).to(torch.float64)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        cand, vals = optimize_acqf(acq, bounds, q=1, num_restarts=config.num_restarts,
                                   raw_samples=config.raw_samples, return_best_only=False,
                                   options={"seed": seed})
    cand = cand.reshape(-1, dc).detach()
    order = torch.argsort(vals.reshape(-1).detach(), descending=True)
    for i in order.tolist():
        c = cand[i].clamp(0.0, 1.0)
        if refused.shape[0] == 0 or torch.cdist(c[None], refused).min() > config.refused_radius:
            return c
    return None


def run_bo(problem: MultipointProblem, budget: int, config: BOConfig | None = None) -> BaselineCurve:
    """Minimise ``problem``'s objective by GP-UCB on full multipoint queries until ``budget`` measurements.

    Args:
        problem: any multipoint problem; ``query_objective(controls (dc,))`` is called once per step.
        budget: observable measurements to spend; queries start while fewer have been spent, so the last
            one may overshoot by one query's cost.
        config: :class:`BOConfig` (seeded: the same seed and problem replay the same run).

    Returns:
        the :class:`BaselineCurve` (best = lowest measured objective among accepted queries).
    """
    config = config or BOConfig()
    dom = problem.domain
    dc = dom.dc
    rec = CurveRecorder(problem)
    gen = torch.Generator().manual_seed(config.seed)
    U_ok: list[Tensor] = []
    y_ok: list[float] = []
    refused: list[Tensor] = []
    step = 0
    with torch.random.fork_rng():  # botorch draws from the global RNG; keep runs seeded and isolated
        torch.manual_seed(config.seed)
        while rec.used < budget:
            u = None
            if len(y_ok) >= max(config.n_initial, 2) and step >= config.n_initial:
                model = _fit_gp(torch.stack(U_ok), torch.tensor(y_ok, dtype=torch.float64))
                R = torch.stack(refused) if refused else torch.empty(0, dc, dtype=torch.float64)
                u = _next_point(model, dc, config, R, seed=config.seed * 100_003 + step)
            if u is None:  # initial design, too few accepted values, or every candidate refused
                u = torch.rand(dc, generator=gen, dtype=torch.float64)
            controls = dom.controls_from_unit(u.reshape(1, dc))[0]
            query = problem.query_objective(controls)
            ok, reason = accept_query(query, config.max_relative_uncertainty)
            if ok:
                U_ok.append(u)
                y_ok.append(float(query.value))
            else:
                refused.append(u)
            rec.add(controls, query, ok, reason)
            step += 1
    return rec.curve()
