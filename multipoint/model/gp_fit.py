"""The hyperparameter fit of one observable's GP with botorch, its report, and the freeze into an :class:`ExactGPState`.

:func:`fit_gp` builds a botorch ``SingleTaskGP`` on unit-cube inputs and standardised targets, with the
covariance module of the observable's measurement structure, and maximises the MAP objective (marginal
likelihood plus log priors) by botorch's ``fit_gpytorch_mll`` (L-BFGS-B through ``fit_gpytorch_mll_scipy``;
on a failed attempt botorch retries from a draw of the priors, at most 5 attempts, then raises
``ModelFittingError`` and leaves the starting values in place). What happened is returned as a
:class:`FitOutcome` (converged, stopped at the iteration limit, or failed and why), so that a failed fit is
recorded rather than lost. :func:`freeze` turns the fitted model into an :class:`ExactGPState`.

A fit fails, keeping its starting values, on ``ModelFittingError`` and on the errors botorch does not retry
that an L-BFGS-B step into a numerically bad point raises: ``RuntimeError`` (linear_operator's
``NotPSDError`` and ``NanError``, torch's ``LinAlgError``) and ``ValueError`` (torch.distributions refusing
a prior's log density outside its support, e.g. an output scale that underflowed to 0). Any other
exception is a bug and propagates.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from typing import Literal

import torch
from torch import Tensor

from multipoint.model.fit_objective import map_loss_closure
from multipoint.model.gp_state import ExactGPState
from multipoint.model.model_config import ModelConfig
from multipoint.model.structures import MeasurementStructure

FitStatus = Literal["converged", "stopped", "failed"]
_SEVERITY = {"converged": 0, "stopped": 1, "failed": 2}


@dataclass
class FitOutcome:
    """One hyperparameter fit of one observable's GP.

    Attributes:
        start: where L-BFGS-B started: ``"prior"`` (the priors' modes), ``"warm"`` (the previous fit's values)
            or ``"refit"`` (relative noise: the second pass, from the first pass's values).
        status: ``"converged"`` (L-BFGS-B's tolerance met), ``"stopped"`` (at ``ModelConfig.fit_maxiter``
            iterations or L-BFGS-B's evaluation limit; the values reached are used) or ``"failed"`` (every
            attempt failed; the starting values are used).
        reason: L-BFGS-B's message of the accepted attempt, or the error; then each earlier attempt's
            outcome (``"; attempt 1: FAILURE: ABNORMAL_TERMINATION_IN_LNSRCH"``).
        attempts: botorch's attempts (the first from the start, each retry from a draw of the priors).
        iterations: L-BFGS-B iterations of the accepted attempt (``None`` if it failed).
        loss: its final negative MAP objective per data point (``None`` if it failed).
        kept: ``False`` for the one of a warm start and a restart from the priors that was discarded (the
            other had the better MAP objective).
    """

    start: str
    status: FitStatus
    reason: str
    attempts: int
    iterations: int | None = None
    loss: float | None = None
    kept: bool = True


@dataclass
class FitReport:
    """The fits of one observable's GP in one :meth:`multipoint.model.observable.ObservableModel.fit`.

    Attributes:
        observable: its index; n: the valid observations it was fitted to.
        fits: every fit made, in order (a warm start, a restart from the priors, the second pass of relative
            noise).
        status: the worst status of the fits kept (see :class:`FitOutcome`); reason: that fit's start and
            reason.
    """

    observable: int
    n: int
    fits: list[FitOutcome] = field(default_factory=list)
    status: FitStatus = field(init=False, default="converged")
    reason: str = field(init=False, default="")

    def __post_init__(self) -> None:
        kept = [f for f in self.fits if f.kept]
        if kept:
            worst = max(kept, key=lambda f: _SEVERITY[f.status])
            self.status, self.reason = worst.status, f"{worst.start} start: {worst.reason}"

    @property
    def converged(self) -> bool:
        return self.status == "converged"


def fit_gp(
    U: Tensor,
    ys: Tensor,
    structure: MeasurementStructure,
    config: ModelConfig,
    noise_var: float | Tensor | None,
    seed: int,
    init: dict[str, list] | None = None,
    start: str | None = None,
    optimise: bool = True,
):
    """Build and fit a botorch SingleTaskGP on unit-cube inputs ``U (n, d)`` and standardised targets ``ys (n,)``.

    ``noise_var``: a known noise variance (standardised), ``(n,)`` per point, or ``None`` to learn it.
    ``init`` (raw parameter values by name, from an earlier fit) replaces the prior-mode starting point: a
    step adds one measurement, so the previous optimum is a few L-BFGS iterations from the new one.
    ``start`` names the start in the outcome (default ``"warm"`` with ``init``, else ``"prior"``).
    ``optimise=False`` builds the model at its starting values without fitting (the outcome is then ``None``).
    The fit draws from torch's global generator (botorch's retries), seeded here by ``seed`` and restored.

    Returns:
        the fitted model (evaluation mode) and its :class:`FitOutcome`.
    """
    from botorch.exceptions.errors import ModelFittingError
    from botorch.exceptions.warnings import OptimizationWarning
    from botorch.fit import fit_gpytorch_mll
    from botorch.models import SingleTaskGP
    from gpytorch.constraints import GreaterThan, Interval
    from gpytorch.likelihoods import GaussianLikelihood
    from gpytorch.mlls import ExactMarginalLogLikelihood
    from gpytorch.priors import LogNormalPrior

    dims = structure.lengthscale_dims
    d = U.shape[-1] if dims is None else len(dims)
    ls_prior = LogNormalPrior(loc=math.sqrt(2.0) + 0.5 * math.log(d), scale=math.sqrt(3.0))
    if config.max_lengthscale is None:
        ls_constraint = GreaterThan(2.5e-2, transform=None, initial_value=ls_prior.mode)
    else:
        ls_constraint = Interval(
            2.5e-2,
            config.max_lengthscale,
            transform=None,
            initial_value=min(float(ls_prior.mode), 0.5 * config.max_lengthscale),
        )
    ls_kwargs = dict(ard_num_dims=d, lengthscale_prior=ls_prior, lengthscale_constraint=ls_constraint)
    if dims is not None:
        ls_kwargs["active_dims"] = dims
    covar = structure.covar_module(ls_kwargs)
    train_Y = ys.unsqueeze(-1)
    if noise_var is not None:
        train_Yvar = (
            torch.as_tensor(noise_var, dtype=train_Y.dtype, device=train_Y.device)
            .expand(train_Y.shape[0])
            .reshape(-1, 1)
        )
        model = SingleTaskGP(U, train_Y, train_Yvar=train_Yvar.clone(), covar_module=covar, outcome_transform=None)
    else:
        floor = config.min_noise_std**2
        lik = GaussianLikelihood(
            noise_prior=LogNormalPrior(-4.0, 1.0),
            noise_constraint=GreaterThan(floor, transform=None, initial_value=max(math.exp(-4.0), 2 * floor)),
        )
        model = SingleTaskGP(U, train_Y, likelihood=lik, covar_module=covar, outcome_transform=None)
    model = model.to(
        device=U.device
    )  # the kernel, the priors and the likelihood where the data are (a GPU: BAXConfig.device)
    if init:
        with torch.no_grad():
            for name, p in model.named_parameters():
                if name in init and tuple(torch.as_tensor(init[name]).shape) == tuple(p.shape):
                    p.copy_(torch.as_tensor(init[name], dtype=p.dtype))
    if not optimise:
        model.eval()
        return model, None
    mll = ExactMarginalLogLikelihood(model.likelihood, model)
    # the same loss in plain torch, half the CPU, where the structure's kernel is covered; None: gpytorch's own
    closure = map_loss_closure(mll) if structure.fast_map_loss else None
    attempts: list = []  # botorch's attempts: an OptimizationResult each, or the error it raised
    error: Exception | None = None
    with _torch_seed(seed), warnings.catch_warnings():
        # a failed attempt's OptimizationWarning is in the outcome (from its result); not printed as well
        warnings.filterwarnings("ignore", category=OptimizationWarning)
        try:
            fit_gpytorch_mll(
                mll,
                closure=closure,
                optimizer=_recording_optimizer(attempts),
                optimizer_kwargs={"options": {"maxiter": config.fit_maxiter, "ftol": config.fit_ftol}},
            )
        except (ModelFittingError, RuntimeError, ValueError) as exc:  # the starting values stay (rolled back)
            error = exc
    model.eval()
    return model, _outcome(start or ("warm" if init else "prior"), attempts, error)


def _recording_optimizer(attempts: list):
    """botorch's default optimizer (``fit_gpytorch_mll_scipy``), appending each attempt's result or error."""
    from botorch.optim.fit import fit_gpytorch_mll_scipy

    def optimizer(mll, **kwargs):
        try:
            result = fit_gpytorch_mll_scipy(mll, **kwargs)
        except Exception as exc:
            attempts.append(exc)
            raise
        attempts.append(result)
        return result

    return optimizer


def _outcome(start: str, attempts: list, error: Exception | None) -> FitOutcome:
    """The :class:`FitOutcome` of a fit from its attempts (see :func:`_recording_optimizer`) and final error."""
    from botorch.optim.core import OptimizationStatus

    def describe(a) -> str:
        text = f"{type(a).__name__}: {a}" if isinstance(a, Exception) else f"{a.status.name}: {a.message}"
        return " ".join(text.split())  # one line

    def history(earlier: list) -> str:
        return "".join(f"; attempt {i + 1}: {describe(a)}" for i, a in enumerate(earlier))

    if error is not None:
        earlier = attempts[:-1] if attempts and attempts[-1] is error else attempts  # not the error twice
        return FitOutcome(start, "failed", describe(error) + history(earlier), len(attempts))
    last = attempts[-1] if attempts else None
    if last is None or isinstance(last, Exception):  # not botorch's usual path: nothing to report on
        return FitOutcome(start, "converged", "", len(attempts))
    status: Literal["converged", "stopped"] = "converged" if last.status == OptimizationStatus.SUCCESS else "stopped"
    return FitOutcome(
        start,
        status,
        str(last.message or last.status.name) + history(attempts[:-1]),
        len(attempts),
        int(last.step),
        float(last.fval),
    )


def map_objective(gp) -> float:
    """Marginal log likelihood plus log prior of a fitted model (what the fit maximised), per data point;
    ``-inf`` where it cannot be evaluated (the numerical errors a failed fit can leave, see the module)."""
    from gpytorch.mlls import ExactMarginalLogLikelihood

    gp.train()
    try:
        with torch.no_grad():
            mll = ExactMarginalLogLikelihood(gp.likelihood, gp)
            value = float(mll(gp(*gp.train_inputs), gp.train_targets))
    except (RuntimeError, ValueError):
        value = -math.inf
    finally:
        gp.eval()
    return value if math.isfinite(value) else -math.inf


def freeze(
    gp,
    structure: MeasurementStructure,
    U: Tensor,
    ys: Tensor,
    y_mean: float,
    y_std: float,
    noise_var: float | Tensor | None,
    relative_noise: float | None = None,
    noise_floor: float = 0.0,
) -> ExactGPState:
    """The :class:`ExactGPState` of a model fitted by :func:`fit_gp` with ``structure`` (unfitted)."""
    noise = noise_var if noise_var is not None else float(gp.likelihood.noise.detach().reshape(-1)[0])
    mean = float(gp.mean_module.constant.detach().reshape(-1)[0])
    return ExactGPState.from_structure(
        structure.freeze(gp.covar_module), noise, mean, U, ys, y_mean, y_std, relative_noise, noise_floor
    )


class _torch_seed:
    """Run a block under a fixed torch global seed, restoring the previous RNG state afterwards."""

    def __init__(self, seed: int):
        self.seed = seed

    def __enter__(self):
        self.state = torch.random.get_rng_state()
        torch.manual_seed(self.seed)

    def __exit__(self, *exc):
        torch.random.set_rng_state(self.state)
        return False
