"""Multipoint-BAX: the ask/tell optimiser and its run loop.

Each step (:meth:`MultipointBAX.suggest`):

1. fit the observable GPs to every valid measurement so far (:mod:`multipoint.model.observable`);
2. draw ``K`` pathwise posterior samples (:mod:`multipoint.model.samples`);
3. run the virtual objective on all samples at once: per-sample minimiser and execution path
   (:mod:`multipoint.contract.virtual`);
4. maximise the expected information gain about the minimiser over the joint domain
   (:mod:`multipoint.optimiser.acquisition`), times the probability that a measurement there succeeds
   (:mod:`multipoint.model.feasibility`, once a failure has been seen), and return that single joint point.

The first ``n_initial`` points are uniform random over the joint domain (the paper: 10). Every random
choice of step ``t`` is seeded from ``(seed, t)``, so the same seed and the same measurements replay the
same run, also after a restart from the record.
"""

from __future__ import annotations

import math
import time
from typing import Callable, Literal, Sequence

import torch
from pydantic import Field, field_validator
from torch import Tensor

from multipoint.common.config import StrictConfig
from multipoint.common.seeding import SeedStream, step_seed
from multipoint.contract.domain import JointDomain
from multipoint.contract.problem import MultipointProblem, as_points, validate_values
from multipoint.contract.virtual import (
    FunctionBatch,
    MeasurableFunctions,
    MinimiserConfig,
    VirtualObjective,
    minimise_batched,
)
from multipoint.model.feasibility import FeasibilityConfig, FeasibilityModel
from multipoint.model.observable import ModelConfig, ObservableModel
from multipoint.model.samples import PathwiseSamples, PosteriorMean
from multipoint.optimiser.acquisition import AcquisitionConfig, PathEIG, PredictiveEntropy, optimize_acquisition
from multipoint.optimiser.loop import run_loop
from multipoint.optimiser.steps import Estimate, RunResult, StepInfo


class BAXConfig(StrictConfig):
    """Settings of :class:`MultipointBAX` (validated; unknown keys are refused).

    n_initial: random joint points before the first model-based step. n_samples: posterior function samples
    ``K`` per step. n_features: random Fourier features per sample. seed: fixes every random choice.
    """

    n_initial: int = Field(10, ge=2)
    n_samples: int = Field(32, ge=1)
    n_features: int = Field(1024, ge=16)
    estimate_risk: float = Field(
        0.0,
        ge=0.0,
        description="the estimate minimises the mean plus estimate_risk "
        "standard deviations of the objective over the posterior samples: 0 is the "
        "expected objective; > 0 prefers controls the model is sure of",
    )
    estimate_samples: int | None = Field(
        None,
        ge=1,
        description="posterior samples the estimate averages over "
        "(None: the step's own n_samples draws); more samples steady the "
        "estimate of a vague model at a proportional cost",
    )
    estimate_halflife: float = Field(
        40.0,
        ge=0.0,
        description="the recommended controls are a weighted mean of the "
        "minimisers found by every estimate so far, an estimate's weight halving "
        "every estimate_halflife measurements since it was made (0: the latest "
        "minimiser alone); each noisy measurement moves the minimiser, and the "
        "average keeps the part of the movement that persists (40: chosen from "
        "0-80 on the emittance benchmark at 5, 10 and 30% noise, docs/concepts.md)",
    )
    interval_roughness: list[float] = Field(
        [0.25],
        description="control-lengthscale factors (each in (0, 1)) of the rougher alternatives of the fitted "
        "model that the estimate's interval pools with it: the mean +- 2 std of the objective at the "
        "recommended controls over the equal-weight mixture of the model and these ([]: the model's own "
        "mean +- 2 std). A stationary kernel blurs a feature that moves with the controls, and the model's "
        "own spread does not see that bias",
    )
    interval_runner_up_gap: float | None = Field(
        3.0,
        ge=0.0,
        description="the runner-up mode of the model's fit (the fit its latest restart from the priors "
        "discarded, ObservableModel.runner_up_model) joins the interval's mixture while the data are at most "
        "this many nats less likely under it than under the model (None: never). With few data the marginal "
        "likelihood can have two modes of nearly equal height that predict different objectives",
    )
    explore_every: int = Field(
        0,
        ge=0,
        description="every explore_every-th measurement (0: never) is taken at "
        "the recommended controls with one control, chosen at random, redrawn uniformly "
        "over its range, at the measurement settings of most EIG there. InfoBAX measures "
        "where the samples' minimisers are; when early noise put them all at one place "
        "(a bound), the data stay there and the rest of a control's range near the "
        "optimum is never seen again",
    )
    explore_after: int = Field(
        0,
        ge=0,
        description="exploration steps (explore_every) begin once this many "
        "measurements are in (0: from the first estimate on); neither option has shown a "
        "gain yet (bench/results/NOTES.md, commit 3fc4a5e)",
    )
    grid_precision: Literal["double", "single"] = Field(
        "single",
        description="precision of the posterior samples' feature sums on scan grids (the virtual "
        "objective's largest cost): 'single' takes the controls' cos/sin and sums in float32, about 2x faster, "
        "within ~1e-7 (median; 1.5e-6 at most) of the sample's scale of double (see PathwiseSamples)",
    )
    device: str = Field(
        "cpu",
        description="torch device of the step: the model, the posterior samples, the virtual "
        "objective and the acquisition ('cpu', 'cuda', 'cuda:1'); the measurements, the suggested "
        "points and the estimates stay on the CPU. Random draws use a generator on this device, so a "
        "run on another device draws other samples",
    )
    seed: int = 0
    model: ModelConfig = Field(default_factory=ModelConfig)

    @field_validator("device")
    @classmethod
    def _device(cls, v: str) -> str:
        try:
            device = torch.device(v)
        except (RuntimeError, TypeError) as e:
            raise ValueError(f"device={v!r}: not a torch device ({e}); expected e.g. 'cpu' or 'cuda'") from None
        if device.type == "cuda" and not torch.cuda.is_available():
            raise ValueError(f"device={v!r}: torch sees no CUDA device on this machine; expected 'cpu'")
        return v

    @field_validator("interval_roughness")
    @classmethod
    def _interval_roughness(cls, v: list[float]) -> list[float]:
        bad = [f for f in v if not 0.0 < f < 1.0]
        if bad:
            raise ValueError(f"interval_roughness={v}: {bad} outside (0, 1); expected lengthscale factors below 1")
        return v

    acquisition: AcquisitionConfig = Field(default_factory=AcquisitionConfig)
    feasibility: FeasibilityConfig = Field(default_factory=FeasibilityConfig)


class MultipointBAX:
    """Ask/tell Multipoint-BAX over a joint domain.

    Args:
        domain: the joint domain.
        observable_names: names of the ``m`` observables.
        virtual_objective: the objective procedure run on posterior samples.
        config: see :class:`BAXConfig`.
        noise_std: known noise per observable (physical units), used if the model's noise is fixed.
        relative_noise: known noise std per observable as a fraction of the value, used if the model's noise
            is relative.
        measurement_features: the problem's known features of the measurement variable (physical settings
            ``(..., dm)`` -> ``(..., m, F)``), used by a ``"features"`` measurement kernel.
        feasible: the problem's known constraint, joint points ``(n, d)`` -> ``(n,)`` bool
            (:attr:`multipoint.contract.problem.Capabilities.feasible`), used by the feasibility model.
        quadratic_controls: names of the controls the observables are known to be quadratic in
            (:attr:`multipoint.contract.problem.Capabilities.quadratic_controls`), used by the model's
            ``measurement_kernel="auto"``.
    """

    def __init__(
        self,
        domain: JointDomain,
        observable_names: Sequence[str],
        virtual_objective: VirtualObjective,
        config: BAXConfig | None = None,
        noise_std: Sequence[float] | Tensor | None = None,
        relative_noise: Sequence[float] | Tensor | None = None,
        measurement_features=None,
        feasible=None,
        quadratic_controls: Sequence[str] = (),
    ):
        self.domain = domain
        self.observable_names = tuple(observable_names)
        self.virtual_objective = virtual_objective
        self.config = config or BAXConfig()
        self.device = torch.device(self.config.device)
        self.model = ObservableModel(
            domain,
            len(self.observable_names),
            self.config.model,
            noise_std,
            relative_noise,
            measurement_features,
            quadratic_controls,
        )
        self.feasibility = FeasibilityModel(domain, self.config.feasibility, feasible)
        self.X = torch.empty(0, domain.d, dtype=torch.float64)
        self.Y = torch.empty(0, len(self.observable_names), dtype=torch.float64)
        self.reasons: list[str | None] = []
        self.last_step: StepInfo | None = None
        self._fitted_n = -1
        self._samples: PathwiseSamples | None = None
        self._functions: FunctionBatch | None = None  # the samples as the virtual objective sees them
        # (measurements, (dc,) minimiser) of every estimate so far: what the recommended controls average
        self.argmin_history: list[tuple[int, Tensor]] = []

    @classmethod
    def for_problem(cls, problem: MultipointProblem, config: BAXConfig | None = None) -> "MultipointBAX":
        """An optimiser for ``problem``: its domain, observables and virtual objective, and what its
        :class:`~multipoint.contract.problem.Capabilities` declare of its noise, measurement features,
        feasible region and quadratic controls."""
        caps = problem.capabilities
        return cls(
            problem.domain,
            problem.observable_names,
            problem.virtual_objective,
            config,
            caps.noise_std,
            caps.relative_noise_std,
            caps.measurement_features,
            caps.feasible,
            caps.quadratic_controls,
        )

    # -- data ----------------------------------------------------------------------------------------
    @property
    def n_observations(self) -> int:
        """All measurements so far, failed ones included."""
        return self.X.shape[0]

    @property
    def n_valid(self) -> int:
        """Measurements where every observable is finite."""
        return int(torch.isfinite(self.Y).all(-1).sum())

    def observe(self, points: Tensor, values: Tensor, reasons: Sequence[str | None] | None = None) -> None:
        """Add measurements: joint points ``(n, d)`` and observables ``(n, m)`` (NaN for a failure)."""
        X = as_points(points, self.domain.d)
        Y = validate_values(values, X.shape[0], len(self.observable_names))
        self.domain.check_points(X)
        reasons = (
            list(reasons)
            if reasons is not None
            else [None if torch.isfinite(r).all() else "non-finite value" for r in Y]
        )
        if len(reasons) != X.shape[0]:
            raise ValueError(f"reasons: {len(reasons)} entries for {X.shape[0]} points")
        self.X = torch.cat([self.X, X])
        self.Y = torch.cat([self.Y, Y])
        self.reasons.extend(reasons)

    def restore_argmins(self, history: Sequence[tuple[int, Tensor]]) -> None:
        """Take over the minimisers of a recorded run's estimates, ``[(measurements, (dc,) controls)]``, so that
        a resumed run recommends what the uninterrupted one would have (see ``BAXConfig.estimate_halflife``)."""
        rows = []
        for n, c in history:
            c = torch.as_tensor(c, dtype=torch.float64).reshape(-1)
            if c.shape[0] != self.domain.dc or not bool(torch.isfinite(c).all()):
                raise ValueError(
                    f"argmin history at {n} measurements: {c.tolist()}; expected {self.domain.dc} finite control values"
                )
            rows.append((int(n), c))
        self.argmin_history = rows

    # -- what the run loop drives (multipoint.optimiser.loop.Solver) ------------------------------------------------
    @property
    def seed(self) -> int:
        """The seed of every random choice of the optimiser (``config.seed``, the command line's ``--seed``)."""
        return self.config.seed

    def describe(self) -> dict:
        """The configuration, JSON-ready (``run.json``'s ``config``; ``multipoint resume`` rebuilds it)."""
        return self.config.model_dump()

    def restore(self, recorded) -> None:
        """Continue a recorded run (:class:`multipoint.record.store.RecordedRun`): its measurements, the model's
        warm-start
        state recorded with the last one and its estimates' minimisers, so that it fits and recommends exactly as
        the uninterrupted run would have."""
        if recorded.n_measured:
            self.observe(recorded.X, recorded.Y, recorded.reasons)
            self.model.warm_start = recorded.model_state
            self.restore_argmins(recorded.argmins)

    def checkpoint(self) -> list | None:
        """The model's warm-start state, recorded with each measurement: a resumed run fits exactly as the
        uninterrupted one would."""
        return self.model.warm_start

    def _step_seed(self, stream: SeedStream) -> int:
        return step_seed(self.config.seed, self.n_observations, int(stream))

    # -- model ---------------------------------------------------------------------------------------
    def fit(self) -> ObservableModel:
        """Fit the model to the current data (a no-op if nothing changed) and redraw the samples."""
        if self._fitted_n != self.n_observations:
            self.model.fit(self.X.to(self.device), self.Y.to(self.device), seed=self._step_seed(SeedStream.MODEL_FIT))
            self.feasibility.fit(self.X, self.Y)  # deterministic in the data: a resumed run fits the same
            self._samples = PathwiseSamples(
                self.model,
                self.config.n_samples,
                self.config.n_features,
                seed=self._step_seed(SeedStream.POSTERIOR_SAMPLES),
                grid_precision=self.config.grid_precision,
            )
            self._functions = self._as_measured(self._samples)
            self._fitted_n = self.n_observations
        return self.model

    def _as_measured(self, f: FunctionBatch) -> FunctionBatch:
        """``f`` as the virtual objective should see it: NaN where a measurement is predicted to fail
        (:class:`~multipoint.contract.virtual.MeasurableFunctions`, once the feasibility model is active and
        ``feasibility.mask_virtual``), else ``f`` itself."""
        feas, cfg = self.feasibility, self.config.feasibility
        if not (feas.active and cfg.mask_virtual):
            return f
        return MeasurableFunctions(
            f,
            lambda X: feas.measurable(X, cfg.min_point_success),
            self.domain,
            lambda c, z: feas.measurable_grid(c, z, cfg.min_point_success),
        )

    @property
    def samples(self) -> PathwiseSamples:
        """The posterior samples of the current fit."""
        self.fit()
        assert self._samples is not None
        return self._samples

    @property
    def fitted_samples(self) -> PathwiseSamples | None:
        """The samples of the last fit, without refitting (``None`` before the first fit).

        Between a measurement and the next :meth:`suggest` these are the samples that chose that measurement
        and gave the step's estimate; a sink that draws them must not trigger a refit (it would move the fit's
        cost into the sink and out of the next step's timings).
        """
        return self._samples

    @property
    def model_ready(self) -> bool:
        """Whether the initial design is done: enough valid measurements to fit the model."""
        finite = torch.isfinite(self.Y)
        return int(finite.all(-1).sum()) >= self.config.n_initial and bool((finite.sum(0) >= 2).all())

    # -- ask -----------------------------------------------------------------------------------------
    @property
    def initial_points_left(self) -> int:
        """Initial-design points still to measure (0 once the model is ready): so many valid measurements are
        missing, and whatever comes back, the next so many suggestions are initial points."""
        if self.model_ready:
            return 0
        return max(1, self.config.n_initial - int(torch.isfinite(self.Y).all(-1).sum()))

    def initial_step(self, step: int) -> StepInfo:
        """The initial-design point of measurement ``step`` (``StepInfo.point`` ``(1, d)``, physical units): uniform
        over the joint domain from the step's own seed, redrawn (at most 100 times) until a known constraint is
        met. It depends on ``step`` and the seed alone, not on the data, so the points of several initial steps
        can be known, and measured, at once; :meth:`suggest` gives the same point at that step."""
        gen = torch.Generator().manual_seed(step_seed(self.config.seed, int(step), int(SeedStream.INITIAL_DESIGN)))
        x = self.domain.random(1, generator=gen)
        if self.feasibility.known is not None:  # a known constraint: redraw (at most 100 times) until met
            for _ in range(100):
                if bool(self.feasibility.known_feasible(x).all()):
                    break
                x = self.domain.random(1, generator=gen)
        return StepInfo(int(step), x, "initial", p_success=float(self.feasibility.probability(x)[0]))

    def suggest(self) -> Tensor:
        """The next joint point to measure, ``(1, d)`` in physical units."""
        step = self.n_observations
        if not self.model_ready:
            self.last_step = self.initial_step(step)
            return self.last_step.point
        t = {}
        t0 = time.perf_counter()
        self.fit()
        t["fit"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        samples = self.samples
        t["sampling"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        assert self._functions is not None
        ex = self.virtual_objective.execute(
            self._functions, self.domain, seed=self._step_seed(SeedStream.VIRTUAL_CANDIDATES)
        )
        ex.validate(samples.n_samples, self.domain, len(self.observable_names))
        t["virtual_objective"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        ok = torch.isfinite(ex.best_values) & torch.isfinite(ex.path_x).all(-1).all(-1)
        feas = self.feasibility
        if feas.active:  # a sample whose minimiser cannot be scanned is left out, as a failed one is (if any remain)
            measurable = ok & (feas.scan_success(ex.best_controls) >= self.config.feasibility.min_scan_success)
            ok = measurable if measurable.any() else ok
        acq: Callable[[Tensor], Tensor]  # (q, d) joint points -> (q,)
        if ok.any():
            mask = None
            if feas.active:  # the path is known only where it can be measured
                with torch.no_grad():
                    mask = feas.probability(ex.path_x[ok]) >= self.config.feasibility.min_point_success
            acq = PathEIG(self.model, ex.path_x[ok], self.config.acquisition.jitter, mask)
            extra = ex.path_x[ok] if self.config.acquisition.include_path_points else None
            kind = "eig"
        else:  # no sample produced a usable path: learn about the observables themselves
            acq, extra, kind = PredictiveEntropy(self.model), None, "entropy"
        if feas.active:  # EIG x P(success): a failed measurement gains nothing
            acq = _weighted_by_success(acq, feas, self.config.feasibility.min_measure_success)
        explore_at = self._exploration_controls()
        if explore_at is not None:
            explore_at = explore_at.to(self.device)  # the path points are candidates at other controls: not this step's
            extra, kind = None, "explore"
        res = optimize_acquisition(
            acq,
            self.domain,
            self.config.acquisition,
            extra,
            seed=self._step_seed(SeedStream.ACQUISITION),
            fixed_controls=explore_at,
        )
        t["acquisition"] = time.perf_counter() - t0
        t["total"] = sum(t.values())
        with torch.no_grad():
            mu, var = self.model.posterior(res.point)
            p_success = float(feas.probability(res.point)[0])
        pred_std = (var[0] + self.model.noise_variance(res.point)[0]).sqrt()
        point = res.point.cpu()  # what the problem measures and the record keeps
        self.last_step = StepInfo(
            step,
            point,
            kind,
            res.value,
            t,
            ex,
            mu[0].cpu(),
            pred_std.cpu(),
            self.model.fit_report,
            p_success,
            feas.describe_fit(),
            ex.failure_counts(),
            samples.n_samples,
        )
        return point

    def _exploration_controls(self) -> Tensor | None:
        """The controls ``(dc,)`` this step explores at (``BAXConfig.explore_every``, ``explore_after``), or
        ``None``: the recommendation of the latest estimate with one control redrawn uniformly over its range."""
        every, n = self.config.explore_every, self.n_observations
        if not every or n % every or n < self.config.explore_after or not self.argmin_history:
            return None
        latest = max(k for k, _ in self.argmin_history)
        controls, _ = recency_weighted_mean(self.argmin_history, latest, self.config.estimate_halflife)
        gen = torch.Generator().manual_seed(self._step_seed(SeedStream.EXPLORATION))
        i = int(torch.randint(self.domain.dc, (1,), generator=gen))
        lo, hi = self.domain.control_bounds
        controls = torch.minimum(torch.maximum(controls, lo), hi)  # a new tensor: the history is not touched
        controls[i] = lo[i] + (hi[i] - lo[i]) * torch.rand((), generator=gen, dtype=torch.float64)
        return controls

    # -- estimate ------------------------------------------------------------------------------------
    def estimate(self) -> Estimate | None:
        """The controls that minimise the posterior expectation of the objective, with its spread.

        With ``config.estimate_risk = r > 0`` they minimise the expectation plus ``r`` standard deviations over
        the samples instead: the minimum of a noisy model landscape sits where the model is most optimistic,
        and a risk-averse estimate recommends controls whose objective the model has pinned down. The
        expectation is the mean of the virtual objective over the posterior samples (samples where the
        procedure fails are left out; a setting is eligible if it succeeds on at least half as many samples as
        the most successful of the minimiser's candidates: on half of them when that one succeeds on all). This
        is more robust than minimising the objective of the posterior-mean function, which is smoother than
        any sample and so biased for curvature-like objectives; that value is reported too
        (``objective_at_mean``). ``None`` before the model can be fitted (during the initial design).

        The minimiser found is kept (``argmin``, and in :attr:`argmin_history`); the recommended ``controls``
        average it with the minimisers of the earlier estimates, an estimate's weight halving every
        ``config.estimate_halflife`` measurements since it was made; the objective's statistics are those at the
        recommended controls. Where the noise moves the minimiser from one estimate to the next, the average
        keeps its drift and loses its jitter. The default half-life, 40 measurements, was chosen from 0, 10, 20,
        30, 40, 60 and 80 on the emittance benchmark's recorded runs (40 seeds per cell, re-averaged exactly):
        at 30% beam-size noise the median seed stays within 5% of the optimum from 160 / 110 measurements
        (lcls-nn / lcls-sim) against 195 / 130 with 20, and 26 against 22 lcls-nn seeds end within 5%; at 10%
        it lags (later than 20 on 15 of 40 lcls-nn seeds, mostly by 5 measurements, sooner on 3; the ratio
        after 200 unchanged); 60 and 80 hide a drift at 10% (lcls-nn: 4 seeds never within 5%, against 1), 0
        (the latest minimiser) is the worst everywhere. The interval (``Estimate.interval``) pools the model
        with its rougher alternatives (``config.interval_roughness``).
        """
        if not self.model_ready:
            return None
        self.fit()
        vo = self.virtual_objective
        k = self.config.estimate_samples or self.config.n_samples  # None: as many as the step's own samples
        own = k == self.config.n_samples
        samples = (
            self._functions
            if own
            else self._as_measured(
                PathwiseSamples(
                    self.model,
                    k,
                    self.config.n_features,
                    seed=self._step_seed(SeedStream.ESTIMATE_SAMPLES),
                    grid_precision=self.config.grid_precision,
                )
            )
        )
        assert samples is not None

        # on the step's own samples, the step's own candidates (salt 4, as in suggest): the virtual objective
        # then has their values already (ScanObjective.evaluate), and the estimate skips the costliest part
        risk, minimiser, seed = (
            self.config.estimate_risk,
            _estimate_minimiser(vo),
            self._step_seed(SeedStream.VIRTUAL_CANDIDATES if own else SeedStream.ESTIMATE_CANDIDATES),
        )
        candidates = self.domain.sobol_controls(minimiser.n_candidates, seed).to(self.device)  # the minimiser's own
        with torch.no_grad():
            at_candidates = vo.evaluate(samples, candidates[None])  # (S, C)
        # eligible: settings where at least half as many samples succeed as at the most successful candidate
        # (all of them with a confident model; still some with a vague one, where a fixed "more than half"
        # can leave no setting at all and the argmin an arbitrary corner)
        eligible_fraction = 0.5 * float(torch.isfinite(at_candidates).double().mean(0).max())

        feas, min_scan = self.feasibility, self.config.feasibility.min_scan_success
        scan_ok = None
        if feas.active:  # controls whose scans are mostly unmeasurable are not recommended (if any others exist)
            with torch.no_grad():
                scan_ok = feas.scan_success(candidates) >= min_scan  # (C,)
            if not bool(scan_ok.any()):
                scan_ok = None  # no restriction: measurable() is None (and feas unused)

        def measurable(controls: Tensor) -> Tensor | None:  # (1, C, dc) -> (C,) bool, or None: no restriction
            if scan_ok is None:
                return None
            with torch.no_grad():
                return feas.scan_success(controls[0]) >= min_scan

        def criterion(vals: Tensor, allowed: Tensor | None) -> Tensor:  # (S, C), (C,) -> (1, C)
            ok = torch.isfinite(vals)
            count = ok.sum(0).clamp_min(1)
            mean = torch.where(ok, vals, torch.zeros_like(vals)).sum(0) / count
            if risk > 0:  # the spread over the samples: where the model is unsure, the value is worse
                dev = torch.where(ok, vals - mean, torch.zeros_like(vals))
                mean = mean + risk * ((dev * dev).sum(0) / count).clamp_min(1e-30).sqrt()
            eligible = (ok.double().mean(0) >= eligible_fraction) & ok.any(0)
            if allowed is not None:
                eligible = eligible & allowed
            return torch.where(eligible, mean, torch.full_like(mean, float("nan"))).unsqueeze(0)

        def expected(controls: Tensor) -> Tensor:  # (1 or S', C, dc) -> (1, C)
            controls = controls if controls.shape[0] == 1 else controls[:1]
            return criterion(vo.evaluate(samples, controls), measurable(controls))

        with torch.enable_grad():
            best, _ = minimise_batched(
                expected, 1, self.domain, minimiser, seed=seed, candidate_values=criterion(at_candidates, scan_ok)
            )
        n = self.n_observations
        argmin = best[0].detach().cpu()
        self.argmin_history = [(k, c) for k, c in self.argmin_history if k != n] + [(n, argmin)]
        controls, n_effective = recency_weighted_mean(self.argmin_history, n, self.config.estimate_halflife)
        lo, hi = self.domain.control_bounds
        controls = torch.minimum(torch.maximum(controls, lo), hi)  # a mean of in-box points, up to rounding
        fallback = None
        with torch.no_grad():
            vals = vo.evaluate(samples, controls.reshape(1, 1, -1).to(self.device))[:, 0].cpu()
            if not bool(torch.isfinite(vals).any()):
                # the average of the minimisers can fall where the objective is defined on no sample (between two
                # regions where it is, or beyond a boundary the data moved): recommend this estimate's own
                # minimiser, or else the candidate defined on the most samples, rather than no estimate at all
                controls, vals, fallback = self._defined_fallback(vo, samples, argmin, candidates, at_candidates)
                n_effective = 1.0
            at = controls.reshape(1, -1).to(self.device)
            at_mean = float(vo.evaluate(self._as_measured(PosteriorMean(self.model)), at)[0, 0])
        ok = torch.isfinite(vals)
        n_ok = int(ok.sum())
        mean = float(vals[ok].mean()) if n_ok else float("nan")
        std = float(vals[ok].std()) if n_ok > 1 else float("nan")
        sample_seed = self._step_seed(SeedStream.POSTERIOR_SAMPLES if own else SeedStream.ESTIMATE_SAMPLES)
        interval, members = self._robust_interval(vo, at, mean, std, samples.n_samples, sample_seed)
        return Estimate(controls, mean, std, at_mean, vals, n_ok, argmin, n_effective, fallback, interval, members)

    def _robust_interval(
        self, vo: VirtualObjective, at: Tensor, mean: float, std: float, n_samples: int, seed: int
    ) -> tuple[tuple[float, float], list[dict]]:
        """The estimate's interval at controls ``at (1, dc)``, and the alternatives' statistics.

        The members are the model (the objective's ``mean`` and ``std`` over its samples), each rougher
        alternative (``config.interval_roughness``): the fitted model with its control lengthscales scaled by
        the factor, conditioned on the same data
        (:meth:`~multipoint.model.observable.ObservableModel.with_scaled_lengthscales`), and the runner-up mode
        of the fit (:meth:`~multipoint.model.observable.ObservableModel.runner_up_model`) with its own rougher
        copies while the data are at most ``config.interval_runner_up_gap`` nats less likely under it. Each
        draws ``n_samples`` posterior samples with the seed of the estimate's own (``seed``: the same random
        numbers, so the members differ by their hyperparameters, not by Monte Carlo noise). The interval is the
        mean +- 2 std of their equal-weight mixture: mean ``M = avg m_i``, variance ``avg s_i^2 + avg (m_i -
        M)^2``. A member whose procedure succeeds on fewer than two samples is left out; NaN bounds: no member
        is left. A runner-up beyond the gap is listed with its gap alone (``pooled`` False, no samples drawn,
        ``mean`` and ``std`` None), so the estimate says how far it was.
        """
        stats = [(mean, std)] if math.isfinite(mean) and math.isfinite(std) else []
        alternatives: list[tuple[ObservableModel, dict]] = [
            (self.model.with_scaled_lengthscales(f), dict(kind="rougher", factor=f, gap=None, pooled=True))
            for f in self.config.interval_roughness
        ]
        max_gap = self.config.interval_runner_up_gap
        runner_up = self.model.runner_up_model() if max_gap is not None else None
        if runner_up is not None and max_gap is not None:
            alt, gap = runner_up
            pooled = gap <= max_gap
            alternatives.append((alt, dict(kind="runner-up", factor=None, gap=gap, pooled=pooled)))
            # the other mode gets the same rougher copies as the model: a runner-up that agrees with the model
            # then leaves the mixture as it was, rather than diluting the rougher copies' share
            alternatives += [
                (alt.with_scaled_lengthscales(f), dict(kind="runner-up rougher", factor=f, gap=gap, pooled=True))
                for f in (self.config.interval_roughness if pooled else [])
            ]
        members = []
        for model, member in alternatives:
            if not member["pooled"]:  # listed with its gap, not drawn (free)
                members.append(dict(member, mean=None, std=None, n_valid=0))
                continue
            samples = PathwiseSamples(
                model, n_samples, self.config.n_features, seed=seed, grid_precision=self.config.grid_precision
            )
            with torch.no_grad():
                vals = vo.evaluate(self._as_measured(samples), at)[:, 0].cpu()
            ok = vals[torch.isfinite(vals)]
            m = float(ok.mean()) if ok.numel() else math.nan
            s = float(ok.std()) if ok.numel() > 1 else math.nan
            members.append(dict(member, mean=m, std=s, n_valid=int(ok.numel())))
            if math.isfinite(m) and math.isfinite(s):
                stats.append((m, s))
        if not stats:
            return (math.nan, math.nan), members
        centre = sum(m for m, _ in stats) / len(stats)
        spread = math.sqrt(sum(s * s + (m - centre) ** 2 for m, s in stats) / len(stats))
        return (centre - 2 * spread, centre + 2 * spread), members

    def _defined_fallback(
        self, vo: VirtualObjective, samples: FunctionBatch, argmin: Tensor, candidates: Tensor, at_candidates: Tensor
    ) -> tuple[Tensor, Tensor, str]:
        """Controls ``(dc,)`` where the objective is defined on some sample, their values ``(S,)`` and which
        they are: the estimate's own minimiser if it is, else the candidate (of ``candidates (C, dc)``, values
        ``at_candidates (S, C)``) defined on the most samples; the minimiser itself if none is."""
        vals = vo.evaluate(samples, argmin.reshape(1, 1, -1).to(self.device))[:, 0].cpu()
        if bool(torch.isfinite(vals).any()):
            return argmin, vals, "minimiser"
        share = torch.isfinite(at_candidates).double().mean(0)  # (C,)
        if float(share.max()) == 0.0:
            return argmin, vals, "none defined"
        j = int(share.argmax())
        return candidates[j].detach().cpu(), at_candidates[:, j].detach().cpu(), "most defined candidate"

    # -- run loop ------------------------------------------------------------------------------------
    def run(
        self, problem: MultipointProblem, n_measurements: int, sinks: Sequence = (), estimate_every: int = 1
    ) -> RunResult:
        """Measure ``problem`` until ``n_measurements`` measurements exist (earlier ones count).

        After each step the sinks' ``on_step(report)`` is called with a :class:`~multipoint.optimiser.steps.StepReport`
        (record, monitor, progress bar). The estimate is refreshed every ``estimate_every`` steps and at the
        end. See :func:`multipoint.optimiser.loop.run_loop`.
        """
        return run_loop(self, problem, n_measurements, sinks, estimate_every)


def recency_weighted_mean(history: Sequence[tuple[int, Tensor]], n: int, halflife: float) -> tuple[Tensor, float]:
    """The mean ``(dc,)`` of the controls in ``history`` (``[(measurements, (dc,) controls)]``) recorded with at
    most ``n`` measurements, the entry made at ``k`` weighted ``0.5 ** ((n - k) / halflife)`` (``halflife = 0``:
    the entry made at ``n`` alone), and the effective number of entries, ``(sum w)^2 / sum w^2``.

    A weighted mean of points in a box stays in it. The weights count measurements, not estimates, so the
    recommendation means the same whether estimates are refreshed every step or every few steps.
    """
    steps = torch.tensor([k for k, _ in history], dtype=torch.float64)
    if not bool((steps == n).any()):
        raise ValueError(f"no estimate at {n} measurements in the history (made at {steps.long().tolist()})")
    w = recency_weights(steps, n, halflife)
    controls = torch.stack([c for _, c in history]).to(torch.float64)
    return (w[:, None] * controls).sum(0) / w.sum(), float(w.sum() ** 2 / (w * w).sum())


def recency_weights(steps: Tensor, n: float, halflife: float) -> Tensor:
    """The weights ``(E,)`` of estimates made at measurement counts ``steps (E,)``, seen after ``n`` measurements:
    ``0.5 ** ((n - k) / halflife)`` for those made by ``n``, 0 for later ones (``halflife = 0``: 1 for the one made
    at ``n`` alone)."""
    if halflife == 0:
        return (steps == n).double()
    return torch.where(steps <= n, torch.exp2(-(n - steps).clamp_min(0) / halflife), torch.zeros_like(steps))


def _weighted_by_success(acq, feasibility: FeasibilityModel, threshold: float):
    """``acq(X) * P(success at X)``, an acquisition ``(q, d) -> (q,)`` weighed by the feasibility model, and
    a further 1e-3 where ``P < threshold``: such points are chosen only if nothing else is left."""

    def weighted(X: Tensor) -> Tensor:
        p = feasibility.probability(X)
        return acq(X) * p * torch.where(p >= threshold, 1.0, 1e-3)

    return weighted


def _estimate_minimiser(vo: VirtualObjective) -> MinimiserConfig:
    """The objective's own minimiser settings if it declares them (a scan objective does), else the defaults."""
    return vo.minimiser or MinimiserConfig()
