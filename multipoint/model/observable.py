"""GP models of the direct observables over the joint domain (:class:`ObservableModel`).

One independent GP per observable (e.g. sigma_x and sigma_y), inputs scaled to the unit cube, outputs
standardised, its form in the measurement variable(s) given by a measurement structure
(:mod:`multipoint.model.structures`, chosen by ``ModelConfig.measurement_kernel``). This module orchestrates the
fits: which observations each GP gets, the noise model, warm starts and restarts. The pieces live apart:

- :mod:`multipoint.model.model_config`: :class:`ModelConfig`, the settings;
- :mod:`multipoint.model.gp_fit`: one GP's hyperparameter fit by botorch (ARD lengthscales, output scale, noise if
  learned, by maximising the marginal likelihood plus log priors) and its :class:`FitReport`;
- :mod:`multipoint.model.gp_state`: :class:`ExactGPState`, a fitted GP frozen into the training data, the fitted
  structure and the Cholesky factor of the noisy kernel matrix, which every later computation of the step
  (posterior, pathwise samples, path-conditioned variances for the information gain) reuses.

Observations that are NaN (failed measurements) are skipped per observable; they stay in the run record.
"""

from __future__ import annotations

from typing import Callable, Sequence

import torch
from torch import Tensor

from multipoint.contract.domain import JointDomain
from multipoint.model.gp_fit import FitOutcome, FitReport, fit_gp, freeze, map_objective
from multipoint.model.gp_state import ExactGPState
from multipoint.model.model_config import ModelConfig
from multipoint.model.structures import MeasurementStructure, structure_class

RUNNER_UP_PREFIX = "runner_up."
"""Prefix of the runner-up's raw hyperparameters in :attr:`ObservableModel.warm_start` (a fit ignores them)."""

FIT_SEED_STRIDE = 7919
"""Observable ``j``'s fit at model seed ``s`` draws its restarts with seed ``s * FIT_SEED_STRIDE + j`` (a prime
larger than any observable count, so no two (seed, observable) pairs share a stream)."""

__all__ = ["ExactGPState", "FitOutcome", "FitReport", "ModelConfig", "ObservableModel"]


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
        quadratic_controls: names of the controls every observable is known to be a quadratic polynomial in
            (the problem's ``Capabilities.quadratic_controls``): ``config.measurement_kernel == "auto"`` then
            models them so (:meth:`ModelConfig.for_problem`).

    ``config`` is kept resolved for the problem: ``self.config.measurement_kernel`` names the structure in use.

    Attributes:
        structures: the unfitted measurement structure of each observable.
        states: after :meth:`fit`, the frozen GP of each observable (:class:`ExactGPState`).
        fit_report: after :meth:`fit`, how each observable's hyperparameter fit went (:class:`FitReport`).
        warm_start: raw hyperparameters per observable that the next fit starts from (the last fit's).
        runner_up: per observable, the raw hyperparameters of the fit its latest restart discarded (``None``
            where none has been made): a second mode of the marginal likelihood, see :meth:`runner_up_model`. They
            travel in :attr:`warm_start` too (names prefixed ``RUNNER_UP_PREFIX``), so a resumed run has them.
    """

    def __init__(
        self,
        domain: JointDomain,
        m: int,
        config: ModelConfig | None = None,
        noise_std: Sequence[float] | Tensor | None = None,
        relative_noise: Sequence[float] | Tensor | None = None,
        measurement_features: Callable[[Tensor], Tensor] | None = None,
        quadratic_controls: Sequence[str] = (),
    ):
        self.domain = domain
        self.m = m
        self.config = (config or ModelConfig()).for_problem(quadratic_controls)
        structure = structure_class(self.config.measurement_kernel)
        self.structures: list[MeasurementStructure] = [
            structure.for_observable(domain, self.config, j, measurement_features) for j in range(m)
        ]
        self.states: list[ExactGPState] = []
        self.fit_report: list[FitReport] = []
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
                raise ValueError(
                    "model noise='relative' needs relative_noise (in the config or from the problem's "
                    "relative_noise_std)"
                )
            rel = [float(r) for r in torch.as_tensor(rel, dtype=torch.float64).reshape(-1)]
            if len(rel) != m:
                raise ValueError(f"relative_noise: {len(rel)} values for {m} observables")
            self.relative_noise = rel
        self.gpytorch_models: list = []
        self.warm_start: list[dict[str, list]] | None = None
        self.runner_up: list[dict[str, list] | None] = [None] * m

    @property
    def device(self) -> torch.device:
        """Where the fitted GPs live: the device of the data given to :meth:`fit` (CPU before a fit)."""
        return self.states[0].U.device if self.states else torch.device("cpu")

    @property
    def fitted(self) -> bool:
        return len(self.states) == self.m

    def fit(self, X: Tensor, Y: Tensor, seed: int = 0) -> "ObservableModel":
        """Fit every observable's GP to joint points ``X (n, d)`` (physical) and values ``Y (n, m)``.

        Rows where an observable is NaN are left out of that observable's GP. Needs at least 2 valid rows per
        observable. Deterministic for a given ``seed``. A fit that fails keeps its starting hyperparameters
        (the warm start or the priors' modes); :attr:`fit_report` says so.
        """
        X = torch.as_tensor(X, dtype=torch.float64)
        Y = torch.as_tensor(Y, dtype=torch.float64)
        if X.ndim != 2 or X.shape[1] != self.domain.d:
            raise ValueError(f"X: shape {tuple(X.shape)}, expected (n, {self.domain.d})")
        if Y.shape != (X.shape[0], self.m):
            raise ValueError(f"Y: shape {tuple(Y.shape)}, expected ({X.shape[0]}, {self.m})")
        U_all = self.domain.to_unit(X)
        states, models, reports = [], [], []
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
            if init is not None and self.runner_up[j] is None:  # a resumed run: the recorded runner-up
                kept = {k[len(RUNNER_UP_PREFIX) :]: v for k, v in init.items() if k.startswith(RUNNER_UP_PREFIX)}
                self.runner_up[j] = kept or None
            structure = self.structures[j]
            n = X.shape[0]
            restart = (
                init is not None
                and self.config.restart_every
                and n % self.config.restart_every == 0
                and n <= self.config.restart_until
            )
            # relative noise, warm: the warm start is the previous fit's optimum, a measurement away from this
            # one, so its posterior mean gives every point's noise without a first fit on the measured values'
            # noise (half the fit's time; the one fit below then starts from the warm start)
            one_pass = rel is not None and init is not None and not restart
            gp, outcome = fit_gp(
                U,
                ys,
                structure,
                self.config,
                noise_var,
                seed=seed * FIT_SEED_STRIDE + j,
                init=init,
                optimise=not one_pass,
            )
            outcomes = [] if one_pass else [outcome]
            if restart:
                # a warm start can stay in a poor mode (e.g. "it is all noise" from the first sparse data):
                # periodically also fit from the prior's mode and keep the better posterior
                fresh, fresh_outcome = fit_gp(U, ys, structure, self.config, noise_var, seed=seed * FIT_SEED_STRIDE + j)
                better = map_objective(fresh) > map_objective(gp)
                outcome.kept, fresh_outcome.kept = not better, better
                outcomes.append(fresh_outcome)
                loser = gp if better else fresh
                self.runner_up[j] = {n_: p.detach().tolist() for n_, p in loser.named_parameters()}
                if better:
                    gp = fresh
            if rel is not None:
                # second pass: noise from the fitted values, because weights 1/y_i^2 from the noisy values
                # favour the points that happened to be measured low (an optimistic, too-small waist)
                with torch.no_grad():
                    fitted = y_mean + y_std * gp.posterior(U).mean.reshape(-1)
                noise_var = self._relative_variance(fitted, rel, y_std)
                init2 = {n_: p.detach().tolist() for n_, p in gp.named_parameters()}
                gp, refit = fit_gp(
                    U,
                    ys,
                    structure,
                    self.config,
                    noise_var,
                    seed=seed * FIT_SEED_STRIDE + j,
                    init=init2,
                    start="warm" if one_pass else "refit",
                )
                outcomes.append(refit)
            models.append(gp)
            reports.append(FitReport(j, int(ok.sum()), outcomes))
            states.append(freeze(gp, structure, U, ys, y_mean, y_std, noise_var, rel, self.config.min_noise_std**2))
        self.states, self.gpytorch_models, self.fit_report = states, models, reports
        if self.config.warm_start:
            self.warm_start = [
                {n: p.detach().tolist() for n, p in gp.named_parameters()}
                | {RUNNER_UP_PREFIX + n: v for n, v in (r or {}).items()}
                for gp, r in zip(models, self.runner_up)
            ]
        return self

    def with_scaled_lengthscales(self, control_factor: float, measurement_factor: float = 1.0) -> "ObservableModel":
        """A copy of this fitted model whose GPs have their control lengthscales scaled by ``control_factor``
        and their measurement lengthscales by ``measurement_factor`` (where the structure has them), conditioned
        on the same data (noise, output scales and measurement structure unchanged; no refit).

        With factors below 1 it is the same data seen through a rougher prior: where a fitted stationary kernel
        blurs a feature that moves with the controls (a resonance line, a quad scan's waist), its posterior is
        less biased and wider. The estimate's reported interval pools such alternatives with the model
        (:attr:`multipoint.optimiser.bax.BAXConfig.interval_roughness`).
        """
        self._require_fit()
        for name, factor in (("control_factor", control_factor), ("measurement_factor", measurement_factor)):
            if not factor > 0:
                raise ValueError(f"{name}={factor}: expected a positive lengthscale factor")
        dims = list(self.domain.control_index)
        return self._frozen_with(
            [
                ExactGPState.from_structure(
                    s.structure.with_scaled_lengthscales(control_factor, measurement_factor, dims),
                    s.train_noise,
                    s.mean,
                    s.U,
                    s.y,
                    s.y_mean,
                    s.y_std,
                    s.relative_noise,
                    s.noise_floor,
                )
                for s in self.states
            ]
        )

    def _frozen_with(self, states: list[ExactGPState]) -> "ObservableModel":
        """A copy of this model with other frozen ``states``: algebra only, never refitted (no gpytorch models,
        warm start or runner-up)."""
        copy = object.__new__(ObservableModel)
        copy.__dict__.update(self.__dict__)
        copy.states = states
        copy.gpytorch_models, copy.warm_start, copy.runner_up = [], None, [None] * self.m
        return copy

    def runner_up_model(self) -> tuple["ObservableModel", float] | None:
        """The model with the hyperparameters of its latest restarts' discarded fits, conditioned on the current
        data, and how much less likely the data are under it: ``(model, gap)``, ``gap`` the sum over the
        observables of the log marginal likelihood of this model minus that of the runner-up (nats; negative if
        the runner-up now explains the data better). ``None`` before a restart has been discarded.

        A restart from the priors (``ModelConfig.restart_every``) can find a second mode of the marginal
        likelihood: with few data, a line that moves with the controls is explained as well by a short control
        lengthscale as by a short measurement one. The fitted model is the better mode at the restart; the
        other is a model the data did not rule out. An observable without a runner-up keeps its own state;
        one with a learned noise takes the runner-up's noise, a known noise stays the current data's.
        """
        self._require_fit()
        if all(r is None for r in self.runner_up):
            return None
        states, gap = [], 0.0
        for j, (s, r) in enumerate(zip(self.states, self.runner_up)):
            if r is None:
                states.append(s)
                continue
            noise_var = None if self.noise_mode == "learned" else s.train_noise
            gp, _ = fit_gp(s.U, s.y, self.structures[j], self.config, noise_var, seed=0, init=r, optimise=False)
            alt = freeze(
                gp, self.structures[j], s.U, s.y, s.y_mean, s.y_std, noise_var, s.relative_noise, s.noise_floor
            )
            gap += s.log_marginal_likelihood() - alt.log_marginal_likelihood()
            states.append(alt)
        return self._frozen_with(states), gap

    def loo_log_density(self) -> float:
        """The leave-one-out log predictive density of the data, summed over the observables' training points
        (standardised units: models of the same data compare by it; see
        :meth:`~multipoint.model.gp_state.ExactGPState.loo_log_density`)."""
        self._require_fit()
        return float(sum(s.loo_log_density().sum() for s in self.states))

    def _relative_variance(self, values: Tensor, rel: float, y_std: float) -> Tensor:
        """Standardised noise variances ``(n,)`` of relative noise ``rel`` at physical ``values (n,)``."""
        return ((rel * values.abs() / y_std) ** 2).clamp_min(self.config.min_noise_std**2)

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
            return torch.tensor([s.noise * s.y_std**2 for s in self.states], dtype=torch.float64, device=self.device)
        U = self.domain.to_unit(X)
        return torch.stack([s.noise_at_points(U) * s.y_std**2 for s in self.states], -1)

    def hyperparameters(self) -> list[dict]:
        """JSON-ready fitted hyperparameters per observable (lengthscales in unit-cube units), with the
        measurement structure's name and its own hyperparameters (e.g. ``polynomial_offset``)."""
        return [
            dict(
                kernel=s.kernel,
                lengthscale=s.lengthscale.tolist(),
                outputscale=s.outputscale,
                noise=s.noise,
                mean=s.mean,
                y_mean=s.y_mean,
                y_std=s.y_std,
                n=s.n,
                relative_noise=s.relative_noise,
                measurement_kernel=s.structure.name,
                **s.structure.hyperparameters(),
            )
            for s in self.states
        ]

    def _require_fit(self) -> None:
        if not self.fitted:
            raise RuntimeError("ObservableModel: call fit() first")
