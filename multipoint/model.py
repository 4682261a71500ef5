"""GP models of the direct observables over the joint domain.

One independent GP per observable (e.g. sigma_x and sigma_y), inputs scaled to the unit cube, outputs
standardised. Hyperparameters (ARD lengthscales, output scale, noise if learned) are fitted by maximising
the marginal likelihood with botorch/gpytorch. After fitting, each GP is frozen into an
:class:`ExactGPState`: the training data, the hyperparameters and the Cholesky factor of the noisy kernel
matrix. Every later computation of the step (posterior, pathwise samples, path-conditioned variances for the
information gain) reuses that one factorisation.

Observations that are NaN (failed measurements) are skipped per observable; they stay in the run record.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, Sequence

import torch
from pydantic import BaseModel, ConfigDict, Field, field_validator
from torch import Tensor

from .domain import JointDomain
from .kernels import KERNELS, kernel_matrix

JITTER = 1e-8  # relative to the output scale, added to the noisy kernel matrix before Cholesky


class ModelConfig(BaseModel):
    """How the observable GPs are built and fitted.

    kernel: ``"rbf"`` (the paper), ``"matern52"`` or ``"matern32"``, ARD over every joint variable.
    noise: ``"learned"`` (by marginal likelihood, floor ``min_noise_std``) or ``"fixed"`` (the paper: a
    noise level estimated offline, ``noise_std`` per observable in physical units, else the problem's).
    """

    model_config = ConfigDict(extra="forbid")

    kernel: Literal["rbf", "matern52", "matern32"] = "rbf"
    measurement_kernel: Literal["stationary", "quadratic"] = Field(
        "stationary", description="'stationary': the kernel above over every variable; 'quadratic': the kernel "
        "over the controls times (z z' + offset)^2 over the one measurement variable z, i.e. every function is a "
        "parabola in z whose coefficients vary smoothly with the controls (sigma^2 of a quad scan)")
    noise: Literal["learned", "fixed"] = "learned"
    noise_std: list[float] | None = None
    min_noise_std: float = Field(1e-3, gt=0, description="floor of a learned noise std, in standardised units")
    fit_maxiter: int = Field(200, ge=1)
    warm_start: bool = Field(True, description="start each fit from the previous fit's hyperparameters")
    restart_every: int = Field(10, ge=0, description="with warm starts, also fit from the prior mode when the "
                               "number of observations is a multiple of this, keeping the better fit (0: never)")
    restart_until: int = Field(100, ge=0, description="no such restarts beyond this many observations: poor "
                               "modes come from sparse early data, and a cold fit of a large data set is slow")

    @field_validator("noise_std")
    @classmethod
    def _positive(cls, v: list[float] | None) -> list[float] | None:
        if v is not None:
            for i, s in enumerate(v):
                if not (math.isfinite(s) and s > 0):
                    raise ValueError(f"noise_std[{i}]={s!r}: expected a positive finite std in physical units")
        return v


@dataclass
class ExactGPState:
    """A fitted GP of one observable, frozen for fast posterior algebra (all in standardised units).

    Attributes:
        kernel: kernel name; lengthscale ``(d,)`` in the unit cube; outputscale, noise: variances.
        mean: constant prior mean. U: ``(n, d)`` training inputs in the unit cube; y: ``(n,)`` targets.
        chol: ``(n, n)`` lower Cholesky factor of ``K + noise I``; alpha: ``(n,)`` ``(K + noise I)^-1 (y - mean)``.
        y_mean, y_std: the standardisation, physical = y_mean + y_std * standardised.
    """

    kernel: str
    lengthscale: Tensor
    outputscale: float
    noise: float
    mean: float
    U: Tensor
    y: Tensor
    chol: Tensor
    alpha: Tensor
    y_mean: float
    y_std: float
    quadratic: "QuadraticFactor | None" = None

    @classmethod
    def build(cls, kernel: str, lengthscale: Tensor, outputscale: float, noise: float, mean: float,
              U: Tensor, y: Tensor, y_mean: float, y_std: float,
              quadratic: "QuadraticFactor | None" = None) -> "ExactGPState":
        st = cls(kernel, lengthscale, float(outputscale), float(noise), float(mean), U, y, None, None,
                 float(y_mean), float(y_std), quadratic)
        K = st.k(U, U) + (noise + JITTER * outputscale) * torch.eye(U.shape[0], dtype=U.dtype)
        st.chol = torch.linalg.cholesky(K)
        st.alpha = torch.cholesky_solve((y - mean).unsqueeze(-1), st.chol).squeeze(-1)
        return st

    @property
    def n(self) -> int:
        return self.U.shape[0]

    def k(self, A: Tensor, B: Tensor) -> Tensor:
        """Prior covariance ``(..., a, b)`` between unit-cube points ``A (..., a, d)`` and ``B (..., b, d)``."""
        q = self.quadratic
        if q is None:
            return kernel_matrix(self.kernel, A, B, self.lengthscale, self.outputscale)
        kc = kernel_matrix(self.kernel, A[..., q.control_dims], B[..., q.control_dims], self.lengthscale,
                           self.outputscale)
        return kc * q.factor(A[..., q.measurement_dims], B[..., q.measurement_dims])

    def prior_variance(self, A: Tensor) -> Tensor:
        """Prior variance ``(..., a)`` at unit-cube points ``A (..., a, d)`` (the kernel's diagonal)."""
        q = self.quadratic
        if q is None:
            return torch.full(A.shape[:-1], self.outputscale, dtype=A.dtype)
        z = A[..., q.measurement_dims[0]]
        return self.outputscale * (z * z + q.offset) ** 2

    def whiten(self, A: Tensor) -> Tensor:
        """``L^-1 K(U, A)``: ``(..., n, a)`` for ``A (..., a, d)``; the building block of every posterior."""
        KDa = self.k(self.U, A)  # (..., n, a)
        chol = self.chol.expand(*KDa.shape[:-2], self.n, self.n)
        return torch.linalg.solve_triangular(chol, KDa, upper=False)

    def posterior(self, A: Tensor) -> tuple[Tensor, Tensor]:
        """Latent posterior mean and variance ``(..., a)`` at unit-cube points ``A (..., a, d)``."""
        KaD = self.k(A, self.U)
        mean = self.mean + KaD @ self.alpha
        V = self.whiten(A)
        var = (self.prior_variance(A) - (V * V).sum(-2)).clamp_min(1e-12 * self.outputscale)
        return mean, var


@dataclass
class QuadraticFactor:
    """The measurement-variable factor ``(z z' + offset)^2`` of a ``measurement_kernel="quadratic"`` GP.

    control_dims / measurement_dims: joint columns of each group (one measurement variable); the kernel's
    lengthscales then cover the control columns only.
    """

    offset: float
    control_dims: list[int]
    measurement_dims: list[int]

    def factor(self, A: Tensor, B: Tensor) -> Tensor:
        """``(a b + offset)^2`` for ``A (..., a, 1)``, ``B (..., b, 1)``: ``(..., a, b)``."""
        return (A @ B.transpose(-1, -2) + self.offset) ** 2

    def features(self, z: Tensor) -> Tensor:
        """Exact feature map ``(..., 3)`` of the factor: ``[z^2, sqrt(2 offset) z, offset]`` for ``z (..., 1)``."""
        z = z[..., 0]
        return torch.stack([z * z, (2 * self.offset) ** 0.5 * z, torch.full_like(z, self.offset)], -1)


class ObservableModel:
    """Independent GPs of the ``m`` observables over a joint domain.

    Args:
        domain: the joint domain (inputs are scaled to its unit cube).
        config: kernel and noise settings.
        noise_std: ``(m,)`` known measurement noise in physical units (used when ``config.noise == "fixed"``
            and ``config.noise_std`` is not given).
    """

    def __init__(self, domain: JointDomain, m: int, config: ModelConfig | None = None,
                 noise_std: Sequence[float] | Tensor | None = None):
        self.domain = domain
        self.m = m
        self.config = config or ModelConfig()
        self.states: list[ExactGPState] = []
        fixed = self.config.noise_std if self.config.noise_std is not None else noise_std
        if self.config.noise == "fixed":
            if fixed is None:
                raise ValueError("model noise='fixed' needs noise_std (in the config or from the problem)")
            fixed = [float(s) for s in torch.as_tensor(fixed, dtype=torch.float64).reshape(-1)]
            if len(fixed) != m:
                raise ValueError(f"noise_std: {len(fixed)} values for {m} observables")
        self.fixed_noise_std = fixed if self.config.noise == "fixed" else None
        self.gpytorch_models: list = []
        self.warm_start: list[dict[str, list]] | None = None
        """Raw hyperparameters per observable that the next fit starts from (the last fit's, by default)."""

    @property
    def fitted(self) -> bool:
        return len(self.states) == self.m

    def fit(self, X: Tensor, Y: Tensor, seed: int = 0) -> "ObservableModel":
        """Fit every observable's GP to joint points ``X (n, d)`` (physical) and values ``Y (n, m)``.

        Rows where an observable is NaN are left out of that observable's GP. Needs at least 2 valid rows per
        observable. Deterministic for a given ``seed``.
        """
        X = torch.as_tensor(X, dtype=torch.float64)
        Y = torch.as_tensor(Y, dtype=torch.float64)
        if X.ndim != 2 or X.shape[1] != self.domain.d:
            raise ValueError(f"X: shape {tuple(X.shape)}, expected (n, {self.domain.d})")
        if Y.shape != (X.shape[0], self.m):
            raise ValueError(f"Y: shape {tuple(Y.shape)}, expected ({X.shape[0]}, {self.m})")
        U_all = self.domain.to_unit(X)
        states, models = [], []
        for j in range(self.m):
            ok = torch.isfinite(Y[:, j]) & torch.isfinite(U_all).all(-1)
            if int(ok.sum()) < 2:
                raise ValueError(f"observable {j}: {int(ok.sum())} valid observations, need at least 2 to fit")
            U, y = U_all[ok], Y[ok, j]
            y_mean = float(y.mean())
            y_std = float(y.std()) if y.numel() > 1 and float(y.std()) > 0 else 1.0
            ys = (y - y_mean) / y_std
            noise_var = None
            if self.fixed_noise_std is not None:
                noise_var = (self.fixed_noise_std[j] / y_std) ** 2
            init = self.warm_start[j] if self.warm_start and len(self.warm_start) == self.m else None
            gp = _fit_gpytorch(U, ys, self.config, noise_var, seed=seed * 7919 + j, init=init, dims=self._dims())
            n = X.shape[0]
            if (init is not None and self.config.restart_every and n % self.config.restart_every == 0
                    and n <= self.config.restart_until):
                # a warm start can stay in a poor mode (e.g. "it is all noise" from the first sparse data):
                # periodically also fit from the prior's mode and keep the better posterior
                fresh = _fit_gpytorch(U, ys, self.config, noise_var, seed=seed * 7919 + j, init=None,
                                      dims=self._dims())
                if _map_objective(fresh) > _map_objective(gp):
                    gp = fresh
            models.append(gp)
            states.append(_freeze(gp, self.config.kernel, U, ys, y_mean, y_std, noise_var, self._dims()))
        self.states, self.gpytorch_models = states, models
        if self.config.warm_start:
            self.warm_start = [{n: p.detach().tolist() for n, p in gp.named_parameters()} for gp in models]
        return self

    def _dims(self) -> tuple[list[int], list[int]] | None:
        """Control and measurement columns when the measurement kernel is quadratic, else ``None``."""
        if self.config.measurement_kernel == "stationary":
            return None
        if self.domain.dm != 1:
            raise ValueError(f"measurement_kernel='quadratic': needs exactly one measurement variable, the domain "
                             f"has {self.domain.dm} ({', '.join(self.domain.measurement_names)})")
        return list(self.domain.control_index), list(self.domain.measurement_index)

    def posterior(self, X: Tensor) -> tuple[Tensor, Tensor]:
        """Latent posterior mean and variance in physical units at joint points ``X (..., n, d)``: ``(..., n, m)``."""
        self._require_fit()
        U = self.domain.to_unit(X)
        means, variances = [], []
        for s in self.states:
            mu, var = s.posterior(U)
            means.append(s.y_mean + s.y_std * mu)
            variances.append(var * s.y_std**2)
        return torch.stack(means, -1), torch.stack(variances, -1)

    def noise_variance(self) -> Tensor:
        """Observation-noise variance per observable in physical units, ``(m,)``."""
        self._require_fit()
        return torch.tensor([s.noise * s.y_std**2 for s in self.states], dtype=torch.float64)

    def hyperparameters(self) -> list[dict]:
        """JSON-ready fitted hyperparameters per observable (lengthscales in unit-cube units)."""
        return [dict(kernel=s.kernel, lengthscale=s.lengthscale.tolist(), outputscale=s.outputscale,
                     noise=s.noise, mean=s.mean, y_mean=s.y_mean, y_std=s.y_std, n=s.n,
                     quadratic_offset=None if s.quadratic is None else s.quadratic.offset) for s in self.states]

    def _require_fit(self) -> None:
        if not self.fitted:
            raise RuntimeError("ObservableModel: call fit() first")


def _fit_gpytorch(U: Tensor, ys: Tensor, config: ModelConfig, noise_var: float | None, seed: int,
                  init: dict[str, list] | None = None, dims: tuple[list[int], list[int]] | None = None):
    """Build and fit a botorch SingleTaskGP on unit-cube inputs and standardised targets.

    ``init`` (raw parameter values by name, from an earlier fit) replaces the prior-mode starting point: a
    step adds one measurement, so the previous optimum is a few L-BFGS iterations from the new one.
    """
    from botorch.fit import fit_gpytorch_mll
    from botorch.models import SingleTaskGP
    from gpytorch.constraints import GreaterThan
    from gpytorch.kernels import MaternKernel, RBFKernel, ScaleKernel
    from gpytorch.likelihoods import GaussianLikelihood
    from gpytorch.mlls import ExactMarginalLogLikelihood
    from gpytorch.priors import LogNormalPrior

    d = U.shape[-1] if dims is None else len(dims[0])
    ls_prior = LogNormalPrior(loc=math.sqrt(2.0) + 0.5 * math.log(d), scale=math.sqrt(3.0))
    ls_kwargs = dict(ard_num_dims=d, lengthscale_prior=ls_prior,
                     lengthscale_constraint=GreaterThan(2.5e-2, transform=None, initial_value=ls_prior.mode))
    if dims is not None:
        ls_kwargs["active_dims"] = dims[0]
    if config.kernel == "rbf":
        base = RBFKernel(**ls_kwargs)
    else:
        base = MaternKernel(nu=2.5 if config.kernel == "matern52" else 1.5, **ls_kwargs)
    if dims is not None:  # smooth in the controls, exactly quadratic in the measurement variable
        from gpytorch.kernels import PolynomialKernel

        base = base * PolynomialKernel(power=2, active_dims=dims[1])
    covar = ScaleKernel(base, outputscale_prior=LogNormalPrior(0.0, 1.0))
    covar.outputscale = 1.0
    train_Y = ys.unsqueeze(-1)
    if noise_var is not None:
        model = SingleTaskGP(U, train_Y, train_Yvar=torch.full_like(train_Y, noise_var), covar_module=covar,
                             outcome_transform=None)
    else:
        floor = config.min_noise_std**2
        lik = GaussianLikelihood(noise_prior=LogNormalPrior(-4.0, 1.0),
                                 noise_constraint=GreaterThan(floor, transform=None,
                                                              initial_value=max(math.exp(-4.0), 2 * floor)))
        model = SingleTaskGP(U, train_Y, likelihood=lik, covar_module=covar, outcome_transform=None)
    if init:
        with torch.no_grad():
            for name, p in model.named_parameters():
                if name in init and tuple(torch.as_tensor(init[name]).shape) == tuple(p.shape):
                    p.copy_(torch.as_tensor(init[name], dtype=p.dtype))
    mll = ExactMarginalLogLikelihood(model.likelihood, model)
    with _torch_seed(seed):
        try:
            fit_gpytorch_mll(mll, optimizer_kwargs={"options": {"maxiter": config.fit_maxiter}})
        except Exception:  # noqa: BLE001 - botorch raises ModelFittingError after retries; keep prior values
            pass
    model.eval()
    return model


def _map_objective(gp) -> float:
    """Marginal log likelihood plus log prior of a fitted model (what the fit maximised), per data point."""
    from gpytorch.mlls import ExactMarginalLogLikelihood

    gp.train()
    try:
        with torch.no_grad():
            mll = ExactMarginalLogLikelihood(gp.likelihood, gp)
            value = float(mll(gp(*gp.train_inputs), gp.train_targets))
    finally:
        gp.eval()
    return value if math.isfinite(value) else -math.inf


def _freeze(gp, kernel: str, U: Tensor, ys: Tensor, y_mean: float, y_std: float,
            noise_var: float | None, dims: tuple[list[int], list[int]] | None = None) -> ExactGPState:
    covar = gp.covar_module
    quadratic = None
    if dims is None:
        ls = covar.base_kernel.lengthscale.detach().reshape(-1).to(torch.float64)
    else:
        stationary, poly = covar.base_kernel.kernels
        ls = stationary.lengthscale.detach().reshape(-1).to(torch.float64)
        quadratic = QuadraticFactor(float(poly.offset.detach().reshape(-1)[0]), list(dims[0]), list(dims[1]))
    outputscale = float(covar.outputscale.detach())
    noise = noise_var if noise_var is not None else float(gp.likelihood.noise.detach().reshape(-1)[0])
    mean = float(gp.mean_module.constant.detach().reshape(-1)[0])
    return ExactGPState.build(kernel, ls, outputscale, noise, mean, U, ys, y_mean, y_std, quadratic)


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
