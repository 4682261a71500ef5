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
from typing import Callable, Literal, Sequence

import torch
from pydantic import BaseModel, ConfigDict, Field, field_validator
from torch import Tensor

from .domain import JointDomain
from .fit_objective import map_loss_closure
from .kernels import kernel_matrix
from .measurement_factors import FeatureFactor, PolynomialFactor, feature_kernel_gpytorch

JITTER = 1e-8  # relative to the output scale, added to the noisy kernel matrix before Cholesky


class ModelConfig(BaseModel):
    """How the observable GPs are built and fitted.

    kernel: ``"rbf"`` (the paper), ``"matern52"`` or ``"matern32"``, ARD over every joint variable.
    noise: ``"learned"`` (by marginal likelihood, floor ``min_noise_std``), ``"fixed"`` (the paper: a
    noise level estimated offline, ``noise_std`` per observable in physical units, else the problem's),
    ``"relative"`` (a known std proportional to the value) or ``"auto"`` (relative if known, else learned).
    """

    model_config = ConfigDict(extra="forbid")

    kernel: Literal["rbf", "matern52", "matern32"] = "rbf"
    measurement_kernel: Literal["stationary", "quadratic", "polynomial", "features"] = Field(
        "stationary", description="'stationary': the kernel above over every variable; 'polynomial': the kernel "
        "over the controls times (z z' + offset)^p over the one measurement variable z (unit cube), i.e. every "
        "function is a polynomial of degree p = measurement_degree in z whose coefficients vary smoothly with the "
        "controls (sigma^2 of a quad scan: 2 for a thin quad, 4 for a thick one); 'quadratic': the same with p = 2; "
        "'features': every function is sum_i phi_i(z) g_i(controls) with phi the problem's known measurement "
        "features (MultipointProblem.measurement_features) and each g_i its own GP over the controls")
    measurement_degree: int = Field(4, ge=1, le=8, description="p of measurement_kernel='polynomial'")
    noise: Literal["auto", "learned", "fixed", "relative"] = Field(
        "auto", description="'relative': a known noise std proportional to the value, relative_noise[j] * |y| "
        "per observable (a beam size measured to 10%); the GP's noise then differs per point. 'auto': "
        "'relative' when a relative noise is known (config or problem), else 'learned'")
    noise_std: list[float] | None = None
    relative_noise: list[float] | None = Field(
        None, description="noise std per observable as a fraction of the value (noise='relative'); default: "
        "the problem's relative_noise_std")
    min_noise_std: float = Field(1e-3, gt=0, description="floor of a learned noise std, in standardised units")
    max_lengthscale: float | None = Field(
        None, gt=0, description="upper bound of every lengthscale (unit cube). A lengthscale well beyond 1 says "
        "a variable hardly matters over its range; a small effect confined to part of the domain (a corrector "
        "seen only at the beam waist) is then fitted that way and the model cannot represent the optimum it "
        "makes. A bound of about 1 keeps every variable in play. None: unbounded (the prior alone)")
    fit_maxiter: int = Field(200, ge=1)
    fit_ftol: float = Field(
        1e-5, gt=0, lt=1, description="L-BFGS-B stops once an iteration improves the per-point MAP loss by less "
        "than this (relative to max(|loss|, 1)): 1e-5 is 1.5e-3 nats over 150 points, far inside the "
        "hyperparameters' posterior. scipy's default 2.2e-9 reaches the same MAP values with about 1.8x the "
        "evaluations (an emittance run's fits: 44% less CPU)")
    warm_start: bool = Field(True, description="start each fit from the previous fit's hyperparameters")
    restart_every: int = Field(10, ge=0, description="with warm starts, also fit from the prior mode when the "
                               "number of observations is a multiple of this, keeping the better fit (0: never)")
    restart_until: int = Field(100, ge=0, description="no such restarts beyond this many observations: poor "
                               "modes come from sparse early data, and a cold fit of a large data set is slow")

    @field_validator("noise_std", "relative_noise")
    @classmethod
    def _positive(cls, v: list[float] | None, info) -> list[float] | None:
        if v is not None:
            for i, s in enumerate(v):
                if not (math.isfinite(s) and s > 0):
                    unit = "in physical units" if info.field_name == "noise_std" else "as a fraction of the value"
                    raise ValueError(f"{info.field_name}[{i}]={s!r}: expected a positive finite std {unit}")
        return v

    @property
    def degree(self) -> int:
        """Degree in the measurement variable of a polynomial measurement kernel."""
        return 2 if self.measurement_kernel == "quadratic" else self.measurement_degree


@dataclass
class ExactGPState:
    """A fitted GP of one observable, frozen for fast posterior algebra (all in standardised units).

    Attributes:
        kernel: kernel name; lengthscale ``(d,)`` in the unit cube; outputscale: variance.
        noise: the noise variance (homoscedastic), or the median of ``train_noise`` (relative noise).
        mean: constant prior mean. U: ``(n, d)`` training inputs in the unit cube; y: ``(n,)`` targets.
        chol: ``(n, n)`` lower Cholesky factor of ``K + diag(train_noise)``; alpha: ``(n,)``
            ``(K + diag(train_noise))^-1 (y - mean)``.
        y_mean, y_std: the standardisation, physical = y_mean + y_std * standardised.
        polynomial: the measurement factor of a polynomial measurement kernel, else ``None``.
        features: the known measurement features and per-feature control kernels of a ``"features"``
            measurement kernel, else ``None`` (then ``lengthscale`` is ``(F, dc)`` and ``outputscale`` the sum).
        train_noise: ``(n,)`` noise variance of each training point (all equal to ``noise`` unless relative).
        relative_noise: noise std as a fraction of the physical value (``None``: homoscedastic); the noise of
            a new measurement is then taken at the posterior mean, see :meth:`noise_at`.
        noise_floor: smallest noise variance :meth:`noise_at` returns (relative noise near a zero value).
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
    polynomial: "PolynomialFactor | None" = None
    features: "FeatureFactor | None" = None
    train_noise: Tensor | None = None
    relative_noise: float | None = None
    noise_floor: float = 0.0

    @classmethod
    def build(cls, kernel: str, lengthscale: Tensor, outputscale: float, noise: float | Tensor, mean: float,
              U: Tensor, y: Tensor, y_mean: float, y_std: float,
              polynomial: "PolynomialFactor | None" = None, relative_noise: float | None = None,
              noise_floor: float = 0.0, features: "FeatureFactor | None" = None) -> "ExactGPState":
        """Factorise ``K + noise``; ``noise`` is a variance, or ``(n,)`` variances for relative noise."""
        train_noise = torch.as_tensor(noise, dtype=torch.float64).expand(U.shape[0]).clone()
        st = cls(kernel, lengthscale, float(outputscale), float(train_noise.median()), float(mean), U, y, None,
                 None, float(y_mean), float(y_std), polynomial, features, train_noise,
                 None if relative_noise is None else float(relative_noise), float(noise_floor))
        K = st.k(U, U) + torch.diag(train_noise + JITTER * outputscale)
        st.chol = torch.linalg.cholesky(K)
        st.alpha = torch.cholesky_solve((y - mean).unsqueeze(-1), st.chol).squeeze(-1)
        return st

    @property
    def n(self) -> int:
        return self.U.shape[0]

    def noise_at(self, mean: Tensor) -> Tensor:
        """Noise variance of a new measurement whose latent posterior mean is ``mean (...)`` (standardised)."""
        if self.relative_noise is None:
            return torch.full_like(mean, self.noise)
        physical = self.y_mean + self.y_std * mean
        return ((self.relative_noise * physical / self.y_std) ** 2).clamp_min(self.noise_floor)

    def noise_at_points(self, A: Tensor) -> Tensor:
        """Noise variance ``(..., a)`` of new measurements at unit-cube points ``A (..., a, d)``.

        Homoscedastic noise is a constant, so the posterior mean is only computed for relative noise.
        """
        if self.relative_noise is None:
            return torch.full(A.shape[:-1], self.noise, dtype=A.dtype)
        return self.noise_at(self.predictive_mean(A))

    def predictive_mean(self, A: Tensor) -> Tensor:
        """Latent posterior mean ``(..., a)`` at unit-cube points ``A (..., a, d)`` (no variance)."""
        return self.mean + self.k(A, self.U) @ self.alpha

    def k(self, A: Tensor, B: Tensor) -> Tensor:
        """Prior covariance ``(..., a, b)`` between unit-cube points ``A (..., a, d)`` and ``B (..., b, d)``."""
        if self.features is not None:
            return self.features.k(self.kernel, A, B)
        q = self.polynomial
        if q is None:
            return kernel_matrix(self.kernel, A, B, self.lengthscale, self.outputscale)
        kc = kernel_matrix(self.kernel, A[..., q.control_dims], B[..., q.control_dims], self.lengthscale,
                           self.outputscale)
        return kc * q.factor(A[..., q.measurement_dims], B[..., q.measurement_dims])

    def prior_variance(self, A: Tensor) -> Tensor:
        """Prior variance ``(..., a)`` at unit-cube points ``A (..., a, d)`` (the kernel's diagonal)."""
        if self.features is not None:
            phi = self.features.phi(A[..., self.features.measurement_dims])
            return (phi * phi * self.features.outputscales).sum(-1)
        q = self.polynomial
        if q is None:
            return torch.full(A.shape[:-1], self.outputscale, dtype=A.dtype)
        z = A[..., q.measurement_dims[0]]
        return self.outputscale * (z * z + q.offset) ** q.power

    def whiten(self, A: Tensor) -> Tensor:
        """``L^-1 K(U, A)``: ``(..., n, a)`` for ``A (..., a, d)``; the building block of every posterior."""
        KDa = self.k(self.U, A)  # (..., n, a)
        chol = self.chol.expand(*KDa.shape[:-2], self.n, self.n)
        return torch.linalg.solve_triangular(chol, KDa, upper=False)

    def posterior(self, A: Tensor) -> tuple[Tensor, Tensor]:
        """Latent posterior mean and variance ``(..., a)`` at unit-cube points ``A (..., a, d)``."""
        mean = self.predictive_mean(A)
        V = self.whiten(A)
        var = (self.prior_variance(A) - (V * V).sum(-2)).clamp_min(1e-12 * self.outputscale)
        return mean, var


class ObservableModel:
    """Independent GPs of the ``m`` observables over a joint domain.

    Args:
        domain: the joint domain (inputs are scaled to its unit cube).
        config: kernel and noise settings.
        noise_std: ``(m,)`` known measurement noise in physical units (used when ``config.noise == "fixed"``
            and ``config.noise_std`` is not given).
        relative_noise: ``(m,)`` known noise std as a fraction of the value (used when
            ``config.noise == "relative"`` and ``config.relative_noise`` is not given).
        measurement_features: physical settings ``(..., dm)`` -> ``(..., m, F)`` known features of each
            observable (needed by ``config.measurement_kernel == "features"``).
    """

    def __init__(self, domain: JointDomain, m: int, config: ModelConfig | None = None,
                 noise_std: Sequence[float] | Tensor | None = None,
                 relative_noise: Sequence[float] | Tensor | None = None,
                 measurement_features: Callable[[Tensor], Tensor] | None = None):
        self.domain = domain
        self.m = m
        self.config = config or ModelConfig()
        self.feature_factors: list[FeatureFactor] | None = None
        if self.config.measurement_kernel == "features":
            if measurement_features is None:
                raise ValueError("model measurement_kernel='features' needs the problem's measurement_features")
            self._dims()  # one measurement variable
            self.feature_factors = [FeatureFactor.for_domain(domain, _select(measurement_features, j))
                                    for j in range(m)]
        self.states: list[ExactGPState] = []
        fixed = self.config.noise_std if self.config.noise_std is not None else noise_std
        rel = self.config.relative_noise if self.config.relative_noise is not None else relative_noise
        self.noise_mode = self.config.noise
        if self.noise_mode == "auto":
            self.noise_mode = "relative" if rel is not None else "learned"
        if self.noise_mode == "fixed":
            if fixed is None:
                raise ValueError("model noise='fixed' needs noise_std (in the config or from the problem)")
            fixed = [float(s) for s in torch.as_tensor(fixed, dtype=torch.float64).reshape(-1)]
            if len(fixed) != m:
                raise ValueError(f"noise_std: {len(fixed)} values for {m} observables")
        self.fixed_noise_std = fixed if self.noise_mode == "fixed" else None
        self.relative_noise = None
        if self.noise_mode == "relative":
            if rel is None:
                raise ValueError("model noise='relative' needs relative_noise (in the config or from the problem's "
                                 "relative_noise_std)")
            rel = [float(r) for r in torch.as_tensor(rel, dtype=torch.float64).reshape(-1)]
            if len(rel) != m:
                raise ValueError(f"relative_noise: {len(rel)} values for {m} observables")
            self.relative_noise = rel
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
            rel = None if self.relative_noise is None else self.relative_noise[j]
            if self.fixed_noise_std is not None:
                noise_var = (self.fixed_noise_std[j] / y_std) ** 2
            elif rel is not None:  # first pass: the noise of each point from its measured value
                noise_var = self._relative_variance(y, rel, y_std)
            init = self.warm_start[j] if self.warm_start and len(self.warm_start) == self.m else None
            ff = None if self.feature_factors is None else self.feature_factors[j]
            gp = _fit_gpytorch(U, ys, self.config, noise_var, seed=seed * 7919 + j, init=init, dims=self._dims(),
                               features=ff)
            n = X.shape[0]
            if (init is not None and self.config.restart_every and n % self.config.restart_every == 0
                    and n <= self.config.restart_until):
                # a warm start can stay in a poor mode (e.g. "it is all noise" from the first sparse data):
                # periodically also fit from the prior's mode and keep the better posterior
                fresh = _fit_gpytorch(U, ys, self.config, noise_var, seed=seed * 7919 + j, init=None,
                                      dims=self._dims(), features=ff)
                if _map_objective(fresh) > _map_objective(gp):
                    gp = fresh
            if rel is not None:
                # second pass: noise from the fitted values, because weights 1/y_i^2 from the noisy values
                # favour the points that happened to be measured low (an optimistic, too-small waist)
                with torch.no_grad():
                    fitted = y_mean + y_std * gp.posterior(U).mean.reshape(-1)
                noise_var = self._relative_variance(fitted, rel, y_std)
                init2 = {n_: p.detach().tolist() for n_, p in gp.named_parameters()}
                gp = _fit_gpytorch(U, ys, self.config, noise_var, seed=seed * 7919 + j, init=init2,
                                   dims=self._dims(), features=ff)
            models.append(gp)
            states.append(_freeze(gp, self.config.kernel, U, ys, y_mean, y_std, noise_var, self._dims(), rel,
                                  self.config.min_noise_std**2, ff))
        self.states, self.gpytorch_models = states, models
        if self.config.warm_start:
            self.warm_start = [{n: p.detach().tolist() for n, p in gp.named_parameters()} for gp in models]
        return self

    def _relative_variance(self, values: Tensor, rel: float, y_std: float) -> Tensor:
        """Standardised noise variances ``(n,)`` of relative noise ``rel`` at physical ``values (n,)``."""
        return ((rel * values.abs() / y_std) ** 2).clamp_min(self.config.min_noise_std**2)

    def _dims(self) -> tuple[list[int], list[int]] | None:
        """Control and measurement columns when the measurement kernel is polynomial, else ``None``."""
        if self.config.measurement_kernel == "stationary":
            return None
        if self.domain.dm != 1:
            raise ValueError(f"measurement_kernel={self.config.measurement_kernel!r}: needs exactly one measurement variable, the domain "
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

    def noise_variance(self, X: Tensor | None = None) -> Tensor:
        """Observation-noise variance in physical units: ``(m,)`` (typical), or ``(..., n, m)`` at joint points
        ``X (..., n, d)`` (differs from the typical one only for relative noise, taken at the posterior mean)."""
        self._require_fit()
        if X is None:
            return torch.tensor([s.noise * s.y_std**2 for s in self.states], dtype=torch.float64)
        U = self.domain.to_unit(X)
        return torch.stack([s.noise_at_points(U) * s.y_std**2 for s in self.states], -1)

    def hyperparameters(self) -> list[dict]:
        """JSON-ready fitted hyperparameters per observable (lengthscales in unit-cube units)."""
        return [dict(kernel=s.kernel, lengthscale=s.lengthscale.tolist(), outputscale=s.outputscale,
                     noise=s.noise, mean=s.mean, y_mean=s.y_mean, y_std=s.y_std, n=s.n,
                     relative_noise=s.relative_noise,
                     polynomial_offset=None if s.polynomial is None else s.polynomial.offset,
                     polynomial_degree=None if s.polynomial is None else s.polynomial.power,
                     feature_outputscales=None if s.features is None else s.features.outputscales.tolist())
                for s in self.states]

    def _require_fit(self) -> None:
        if not self.fitted:
            raise RuntimeError("ObservableModel: call fit() first")


def _select(features: Callable[[Tensor], Tensor], j: int) -> Callable[[Tensor], Tensor]:
    """Observable ``j``'s features ``(..., F)`` from a problem's ``(..., m, F)`` feature function."""
    return lambda z: torch.as_tensor(features(z), dtype=torch.float64)[..., j, :]


def _fit_gpytorch(U: Tensor, ys: Tensor, config: ModelConfig, noise_var: float | Tensor | None, seed: int,
                  init: dict[str, list] | None = None, dims: tuple[list[int], list[int]] | None = None,
                  features: "FeatureFactor | None" = None):
    """Build and fit a botorch SingleTaskGP on unit-cube inputs and standardised targets.

    ``init`` (raw parameter values by name, from an earlier fit) replaces the prior-mode starting point: a
    step adds one measurement, so the previous optimum is a few L-BFGS iterations from the new one.
    """
    from botorch.fit import fit_gpytorch_mll
    from botorch.models import SingleTaskGP
    from gpytorch.constraints import GreaterThan, Interval
    from gpytorch.kernels import MaternKernel, RBFKernel, ScaleKernel
    from gpytorch.likelihoods import GaussianLikelihood
    from gpytorch.mlls import ExactMarginalLogLikelihood
    from gpytorch.priors import LogNormalPrior

    d = U.shape[-1] if dims is None else len(dims[0])
    ls_prior = LogNormalPrior(loc=math.sqrt(2.0) + 0.5 * math.log(d), scale=math.sqrt(3.0))
    if config.max_lengthscale is None:
        ls_constraint = GreaterThan(2.5e-2, transform=None, initial_value=ls_prior.mode)
    else:
        ls_constraint = Interval(2.5e-2, config.max_lengthscale, transform=None,
                                 initial_value=min(float(ls_prior.mode), 0.5 * config.max_lengthscale))
    ls_kwargs = dict(ard_num_dims=d, lengthscale_prior=ls_prior, lengthscale_constraint=ls_constraint)
    if dims is not None:
        ls_kwargs["active_dims"] = dims[0]
    if features is not None:
        covar = feature_kernel_gpytorch(config.kernel, features, dims, ls_kwargs)
    else:
        if config.kernel == "rbf":
            base = RBFKernel(**ls_kwargs)
        else:
            base = MaternKernel(nu=2.5 if config.kernel == "matern52" else 1.5, **ls_kwargs)
        if dims is not None:  # smooth in the controls, a polynomial in the measurement variable
            from gpytorch.kernels import PolynomialKernel

            base = base * PolynomialKernel(power=config.degree, active_dims=dims[1])
        covar = ScaleKernel(base, outputscale_prior=LogNormalPrior(0.0, 1.0))
        covar.outputscale = 1.0
    train_Y = ys.unsqueeze(-1)
    if noise_var is not None:
        train_Yvar = torch.as_tensor(noise_var, dtype=train_Y.dtype).expand(train_Y.shape[0]).reshape(-1, 1)
        model = SingleTaskGP(U, train_Y, train_Yvar=train_Yvar.clone(), covar_module=covar,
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
    closure = map_loss_closure(mll)  # the same loss in plain torch, half the CPU; None: gpytorch's own
    with _torch_seed(seed):
        try:
            fit_gpytorch_mll(mll, closure=closure, optimizer_kwargs={"options": {"maxiter": config.fit_maxiter,
                                                                              "ftol": config.fit_ftol}})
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
            noise_var: float | Tensor | None, dims: tuple[list[int], list[int]] | None = None,
            relative_noise: float | None = None, noise_floor: float = 0.0,
            features: "FeatureFactor | None" = None) -> ExactGPState:
    covar = gp.covar_module
    polynomial = None
    noise = noise_var if noise_var is not None else float(gp.likelihood.noise.detach().reshape(-1)[0])
    mean = float(gp.mean_module.constant.detach().reshape(-1)[0])
    if features is not None:
        scaled = [part.kernels[0] for part in covar.kernels]
        ls = torch.stack([k.base_kernel.lengthscale.detach().reshape(-1) for k in scaled]).to(torch.float64)
        os_ = torch.stack([k.outputscale.detach().reshape(()) for k in scaled]).to(torch.float64)
        ff = FeatureFactor(features.features, features.lower, features.upper, features.scale,
                           features.control_dims, features.measurement_dims, ls, os_)
        return ExactGPState.build(kernel, ls, float(os_.sum()), noise, mean, U, ys, y_mean, y_std, None,
                                  relative_noise, noise_floor, ff)
    if dims is None:
        ls = covar.base_kernel.lengthscale.detach().reshape(-1).to(torch.float64)
    else:
        stationary, poly = covar.base_kernel.kernels
        ls = stationary.lengthscale.detach().reshape(-1).to(torch.float64)
        polynomial = PolynomialFactor(float(poly.offset.detach().reshape(-1)[0]), list(dims[0]), list(dims[1]),
                                      int(poly.power))
    outputscale = float(covar.outputscale.detach())
    return ExactGPState.build(kernel, ls, outputscale, noise, mean, U, ys, y_mean, y_std, polynomial,
                              relative_noise, noise_floor)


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
