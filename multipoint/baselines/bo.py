"""Bayesian optimisation on the full multipoint objective (the paper's BO baseline, appendix G).

Each BO step pays for one whole multipoint query (``problem.query_objective``: a machine-side scan of many
observable measurements) and keeps only the final number. The model is a botorch ``SingleTaskGP`` on the
controls scaled to the unit cube, with an ARD RBF kernel (scaled), standardised outcome and a learned
Gaussian noise. The acquisition is the upper confidence bound for minimisation.

Exploration weight. The paper used the ``BayesianOptimization`` package, whose UCB is
``mu + kappa * sigma`` with ``kappa = 2.0``. botorch's ``UpperConfidenceBound`` is
``mu + sqrt(beta) * sigma``, so ``beta = kappa ** 2 = 4.0``. With ``maximize=False`` botorch scores
``-mu + sqrt(beta) * sigma``: the same bound, for minimising.

Two surrogates (``BOConfig.surrogate``):

- ``"fitted"`` (default): the model above, every hyperparameter fitted, noise included. This is a strong,
  modern GP-UCB and the baseline the benchmark's ratios are quoted against.
- ``"package"``: the GP the paper's package builds (scikit-learn's ``GaussianProcessRegressor`` as
  ``BayesianOptimization`` configures it), with the RBF kernel the paper names: outcomes normalised to
  zero mean and unit variance, a unit-amplitude kernel with one isotropic lengthscale over the controls in
  their physical units, a fixed diagonal ``alpha = 1e-6`` (in normalised units: practically noiseless) and
  the lengthscale fitted by L-BFGS-B on its log from 1.0 and five log-uniform restarts in ``[1e-5, 1e5]``.
  It interpolates the noisy objective values instead of smoothing them, which is what made the paper's
  BO slow. The acquisition is searched as that package does: the best of 10000 uniform points, and
  L-BFGS-B from 10 uniform starts. (``"fitted"`` uses botorch's ``optimize_acqf``.)

Failed queries (NaN objective) and, if the query reports an ``uncertainty``, values more than 70% uncertain
are not given to the GP (their cost still counts); the next point is then the best acquisition candidate
that is not at a refused point, as the paper's "move to the next optimal point".
"""

from __future__ import annotations

import math
import warnings
from typing import Literal

import torch
from pydantic import Field
from torch import Tensor

from multipoint.baselines.curve import BaselineCurve, CurveRecorder, accept_query
from multipoint.common.config import StrictConfig
from multipoint.contract.problem import MultipointProblem


class BOConfig(StrictConfig):
    """Settings of :func:`run_bo` (validated; unknown keys refused).

    n_initial: uniform random queries before the GP (the paper: 3). kappa: UCB exploration weight in the
    ``BayesianOptimization`` convention (botorch ``beta = kappa**2``). num_restarts, raw_samples: botorch
    ``optimize_acqf`` settings (the fitted surrogate's acquisition search). max_relative_uncertainty:
    refuse values reported as more uncertain than this fraction. refused_radius: unit-cube distance within which a
    candidate counts as a refused point.
    surrogate: ``"fitted"`` (a botorch GP with every hyperparameter and the noise fitted) or ``"package"``
    (the paper's package's near-noiseless GP; see the module docstring).
    """

    n_initial: int = Field(3, ge=1)
    kappa: float = Field(2.0, ge=0)
    num_restarts: int = Field(8, ge=1)
    raw_samples: int = Field(256, ge=1)
    max_relative_uncertainty: float | None = 0.7
    refused_radius: float = Field(1e-3, ge=0)
    surrogate: Literal["fitted", "package"] = "fitted"
    seed: int = 0


# the scikit-learn GP as the BayesianOptimization package sets it up (its defaults, kept here by name)
PACKAGE_ALPHA = 1e-6  # diagonal added to the kernel matrix, in normalised outcome units
PACKAGE_LENGTHSCALE_BOUNDS = (1e-5, 1e5)  # scikit-learn's default bounds, physical control units
PACKAGE_RESTARTS = 5  # n_restarts_optimizer: log-uniform starts after the first, from lengthscale 1.0
PACKAGE_WARMUP = 10_000  # the package's acquisition search: uniform points scored first ...
PACKAGE_ACQ_STARTS = 10  # ... then L-BFGS-B from this many uniform starts
STEP_SEED_STRIDE = 100_003  # step k of a run with seed s draws its candidates with seed s * stride + k (a prime
# above any budget, so runs of different seeds never share a step's stream)
LENGTHSCALE_RESTART_STREAM = 1  # the package GP's lengthscale restarts draw with seed + 1: apart from the design's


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


def _package_lengthscale(Z: Tensor, y: Tensor, generator: torch.Generator) -> float:
    """The isotropic RBF lengthscale that maximises the package GP's log marginal likelihood.

    ``Z (n, dc)``: controls in physical units; ``y (n,)``: normalised outcomes. As scikit-learn does it:
    L-BFGS-B on the log lengthscale within :data:`PACKAGE_LENGTHSCALE_BOUNDS`, from 1.0 and from
    :data:`PACKAGE_RESTARTS` log-uniform draws, keeping the best.
    """
    from scipy.optimize import minimize

    sq = torch.cdist(Z, Z).square()
    eye = PACKAGE_ALPHA * torch.eye(Z.shape[0], dtype=Z.dtype)

    def neg_lml(theta):
        t = torch.tensor(theta[0], dtype=Z.dtype, requires_grad=True)
        K = torch.exp(-0.5 * sq * torch.exp(-2 * t)) + eye
        L, info = torch.linalg.cholesky_ex(K)
        if int(info) != 0:
            return 1e25, [0.0]  # scikit-learn scores a failed factorisation as -inf likelihood
        a = torch.cholesky_solve(y[:, None], L)[:, 0]
        val = 0.5 * (y @ a) + torch.log(torch.diagonal(L)).sum() + 0.5 * Z.shape[0] * math.log(2 * math.pi)
        (grad,) = torch.autograd.grad(val, t)  # d val / d t, as val.backward() would leave in t.grad
        return float(val.detach()), [float(grad)]

    lo, hi = (math.log(b) for b in PACKAGE_LENGTHSCALE_BOUNDS)
    starts = [0.0] + (lo + (hi - lo) * torch.rand(PACKAGE_RESTARTS, generator=generator, dtype=Z.dtype)).tolist()
    best = min(
        (minimize(neg_lml, [s], jac=True, method="L-BFGS-B", bounds=[(lo, hi)]) for s in starts), key=lambda r: r.fun
    )
    return math.exp(float(best.x[0]))


def _package_gp(U: Tensor, y: Tensor, ranges: Tensor, generator: torch.Generator):
    """The package's GP on unit-cube controls ``U (n, dc)`` (``ranges (dc,)``: their physical widths), ``y (n,)``.

    UCB's argmax does not change under the outcome normalisation (a positive affine map), so the model is
    left in normalised units. The isotropic physical lengthscale ``l`` is the unit-cube ARD ``l / ranges``.
    """
    from botorch.models import SingleTaskGP
    from gpytorch.kernels import RBFKernel
    from gpytorch.means import ZeroMean

    sd = y.std(correction=0)  # scikit-learn's normalize_y: population std, 1 for constant values
    y_n = (y - y.mean()) / (sd if sd > 0 else 1.0)
    length = _package_lengthscale(U * ranges, y_n, generator)
    kernel = RBFKernel(ard_num_dims=U.shape[-1])
    kernel.lengthscale = (length / ranges).to(U)
    model = SingleTaskGP(
        U,
        y_n.unsqueeze(-1),
        train_Yvar=torch.full_like(y_n, PACKAGE_ALPHA).unsqueeze(-1),
        covar_module=kernel,
        mean_module=ZeroMean(),
        outcome_transform=None,
    )
    return model.eval()


def _package_candidates(acq, dc: int, generator: torch.Generator) -> tuple[Tensor, Tensor]:
    """The package's acquisition search: candidates ``(1 + PACKAGE_ACQ_STARTS, dc)`` and their values.

    The best of :data:`PACKAGE_WARMUP` uniform points, and L-BFGS-B (botorch's scipy wrapper) from
    :data:`PACKAGE_ACQ_STARTS` uniform starts in the unit cube.
    """
    from botorch.generation.gen import gen_candidates_scipy

    X = torch.rand(PACKAGE_WARMUP, 1, dc, generator=generator, dtype=torch.float64)
    with torch.no_grad():
        v = acq(X)
    starts = torch.rand(PACKAGE_ACQ_STARTS, 1, dc, generator=generator, dtype=torch.float64)
    cand, vals = gen_candidates_scipy(starts, acq, lower_bounds=0.0, upper_bounds=1.0)
    best = int(v.argmax())
    return torch.cat([X[best], cand.reshape(-1, dc)]), torch.cat([v[best : best + 1], vals.reshape(-1)])


def _next_point(model, dc: int, config: BOConfig, refused: Tensor, seed: int) -> Tensor | None:
    """The best UCB candidate ``(dc,)`` in the unit cube away from ``refused (r, dc)``, or None."""
    from botorch.acquisition import UpperConfidenceBound
    from botorch.optim import optimize_acqf

    acq = UpperConfidenceBound(model, beta=config.kappa**2, maximize=False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        if config.surrogate == "package":
            cand, vals = _package_candidates(acq, dc, torch.Generator().manual_seed(seed))
        else:
            bounds = torch.stack([torch.zeros(dc), torch.ones(dc)]).to(torch.float64)
            cand, acq_values = optimize_acqf(
                acq,
                bounds,
                q=1,
                num_restarts=config.num_restarts,
                raw_samples=config.raw_samples,
                return_best_only=False,
                options={"seed": seed},
            )
            if acq_values is None:  # botorch returns None only for return_acq_values=False
                raise RuntimeError("optimize_acqf returned no acquisition values")
            vals = acq_values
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
    fit_gen = torch.Generator().manual_seed(config.seed + LENGTHSCALE_RESTART_STREAM)
    ranges = (dom.control_bounds[1] - dom.control_bounds[0]).to(torch.float64)
    U_ok: list[Tensor] = []
    y_ok: list[float] = []
    refused: list[Tensor] = []
    step = 0
    with torch.random.fork_rng():  # botorch draws from the global RNG; keep runs seeded and isolated
        torch.manual_seed(config.seed)
        while rec.used < budget:
            u = None
            if len(y_ok) >= max(config.n_initial, 2) and step >= config.n_initial:
                U_fit, y_fit = torch.stack(U_ok), torch.tensor(y_ok, dtype=torch.float64)
                model = (
                    _fit_gp(U_fit, y_fit)
                    if config.surrogate == "fitted"
                    else _package_gp(U_fit, y_fit, ranges, fit_gen)
                )
                R = torch.stack(refused) if refused else torch.empty(0, dc, dtype=torch.float64)
                u = _next_point(model, dc, config, R, seed=config.seed * STEP_SEED_STRIDE + step)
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
