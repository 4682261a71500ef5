"""Virtual objectives: the multipoint procedure run on posterior function samples.

A *function batch* ``f`` is any callable mapping joint points ``X (S, n, d)`` (physical units) to observables
``(S, n, m)``; batch member ``s`` is one fixed function (a pathwise posterior sample, the posterior mean, or
the real system behind :func:`measured_function`). A :class:`VirtualObjective` runs the full objective
procedure on every member at once:

- :meth:`VirtualObjective.evaluate` gives the objective of given controls on every member, ``(S, C)``;
- :meth:`VirtualObjective.execute` minimises it over the controls per member and returns the minimiser, the
  minimum and the *execution path* (the joint points the procedure looked at, with the member's values).

:class:`ScanObjective` is the generic case: scan the measurement variables at each control setting (a fixed
grid, or an adaptive procedure in a subclass), reduce the scan to a scalar, and minimise over the controls
with shared candidates then a batched local refinement (:mod:`multipoint.common.optim`).

The reduction is a :data:`Reducer`, ``reduce(settings, observables) -> values``: settings ``(..., M, dm)``
(physical units), observables ``(..., M, m)``, values ``(...)``, for any number ``dm`` of measurement
variables. The leading dimensions are ``(S, C)``, posterior samples by control settings; ``M`` is the number
of settings in one scan, ``points_per_dim ** dm`` on the default full factorial grid (:func:`grid_over`) or
the rows of a given ``grid (M, dm)``. It is written in torch, batched over the leading dimensions and
differentiable (the minimiser refines by gradient), and returns NaN where a scan gives no valid value.
"""

from __future__ import annotations

import inspect
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Callable, Literal, Protocol, runtime_checkable

import torch
from pydantic import Field
from torch import Tensor

from multipoint.common.config import StrictConfig
from multipoint.common.optim import QUADRATIC_MAX_DIM, refine
from multipoint.common.seeding import measure_with_context
from multipoint.contract.domain import JointDomain


class FunctionBatch(Protocol):
    """``S`` functions evaluated together: ``f(X (S, n, d)) -> (S, n, m)``, physical units both sides."""

    n_samples: int

    def __call__(self, X: Tensor) -> Tensor: ...


@runtime_checkable
class GridFunctionBatch(FunctionBatch, Protocol):
    """A function batch with the product-grid fast path (:meth:`multipoint.model.samples.PathwiseSamples.scan_grid`):
    ``scan_grid(controls (S or 1, C, dc), settings (M, dm)) -> (S, C, M, m)``, the batch at every (control,
    setting) pair, physical units. A scan uses it wherever the batch has it."""

    def scan_grid(self, controls: Tensor, settings: Tensor) -> Tensor:
        """Values ``(S, C, M, m)`` on controls ``(S or 1, C, dc)`` x settings ``(M, dm)``."""
        ...


@runtime_checkable
class PlacedFunctionBatch(FunctionBatch, Protocol):
    """A function batch that says where its tensors live (``device``): a virtual objective makes its
    candidates there. A batch without it gets CPU candidates."""

    @property
    def device(self) -> torch.device | str | None:
        """Where the batch's tensors live."""
        ...


class MeasurableFunctions:
    """A function batch that answers as the experiment would: NaN where a measurement would fail.

    Wraps ``f`` (over ``domain``) and a mask ``measurable(X (..., d)) -> (...) bool`` (physical units; the
    optimiser passes the feasibility model's prediction,
    :meth:`multipoint.model.feasibility.FeasibilityModel.measurable`).
    Every
    observable at a point the mask rejects is NaN, as a failed measurement is in
    :class:`~multipoint.contract.problem.Measurements`: a virtual objective then drops those settings exactly as the
    real procedure drops failed points, instead of reducing values the model only extrapolates into. The
    contract of a scan's reducer is the same on samples and on the instrument: NaN rows are settings that could
    not be measured (see :data:`Reducer`).

    ``scan_grid`` is offered when ``f`` offers it (the product-grid fast path of
    :class:`~multipoint.model.samples.PathwiseSamples`), masked the same way: by ``measurable_grid(controls (S or 1,
    C, dc), settings (M, dm)) -> (S or 1, C, M)`` if given (a mask that factorises over the product), else by
    ``measurable`` on every joint point.
    """

    def __init__(
        self,
        f: FunctionBatch,
        measurable: Callable[[Tensor], Tensor],
        domain: JointDomain,
        measurable_grid: Callable[[Tensor, Tensor], Tensor] | None = None,
    ):
        self.f, self.measurable, self.domain = f, measurable, domain
        self.measurable_grid = measurable_grid  # the mask on controls (S or 1, C, dc) x settings (M, dm), if faster
        self.n_samples = f.n_samples
        self.device = f.device if isinstance(f, PlacedFunctionBatch) else None
        if isinstance(f, GridFunctionBatch):  # offered as f offers it: the wrapper is a GridFunctionBatch then
            self._grid_f = f
            self.scan_grid = self._scan_grid

    def __call__(self, X: Tensor) -> Tensor:
        """Values ``(S, n, m)`` at ``X (S or 1, n, d)``, NaN at the points the mask rejects."""
        values = self.f(X)
        ok = self.measurable(X).expand(values.shape[:-1])
        return torch.where(ok.unsqueeze(-1), values, torch.full_like(values, float("nan")))

    def _scan_grid(self, controls: Tensor, settings: Tensor) -> Tensor:
        """Values ``(S, C, M, m)`` on controls ``(S or 1, C, dc)`` x settings ``(M, dm)``, NaN where rejected."""
        values = self._grid_f.scan_grid(controls, settings)
        if self.measurable_grid is not None:
            ok = self.measurable_grid(controls, settings).expand(values.shape[:-1])
        else:
            S1, C, _ = controls.shape
            M = settings.shape[0]
            domain = self.domain
            pts = domain.join(
                controls.unsqueeze(2).expand(S1, C, M, domain.dc), settings.to(controls).expand(S1, C, M, domain.dm)
            )
            ok = self.measurable(pts).expand(values.shape[:-1])
        return torch.where(ok.unsqueeze(-1), values, torch.full_like(values, float("nan")))


class ExecutionShapeError(ValueError):
    """A virtual objective returned arrays whose shapes do not match the contract."""


@dataclass
class Execution:
    """What a virtual objective found on each of ``S`` function samples.

    Attributes:
        best_controls: ``(S, dc)`` minimiser per sample (physical units).
        best_values: ``(S,)`` objective there (NaN: no valid setting found on that sample).
        path_x: ``(S, N, d)`` joint points of the execution path of each sample.
        path_y: ``(S, N, m)`` the sample's values at those points (NaN where the path could not be measured).
        sample_failures: ``S`` entries, why the procedure found no valid setting on each sample whose
            ``best_values`` is NaN (``None`` where it found one); ``None``: the objective does not say.
    """

    best_controls: Tensor
    best_values: Tensor
    path_x: Tensor
    path_y: Tensor
    sample_failures: list[str | None] | None = None

    def failure_counts(self) -> dict[str, int]:
        """How many samples failed, by reason (``"unknown"`` where the objective gave none), largest first."""
        failed = ~torch.isfinite(self.best_values)
        if not bool(failed.any()):
            return {}
        reasons = self.sample_failures or [None] * int(self.best_values.shape[0])
        counts: dict[str, int] = {}
        for bad, reason in zip(failed.tolist(), reasons):
            if bad:
                counts[reason or "unknown"] = counts.get(reason or "unknown", 0) + 1
        return dict(sorted(counts.items(), key=lambda kv: -kv[1]))

    def validate(self, n_samples: int, domain: JointDomain, m: int) -> "Execution":
        """Raise :class:`ExecutionShapeError` unless every array matches the contract."""
        S, dc, d = n_samples, domain.dc, domain.d
        checks = [
            ("best_controls", self.best_controls, (S, dc)),
            ("best_values", self.best_values, (S,)),
        ]
        for name, t, shape in checks:
            if tuple(t.shape) != shape:
                raise ExecutionShapeError(f"Execution.{name}: shape {tuple(t.shape)}, expected {shape}")
        if self.path_x.ndim != 3 or self.path_x.shape[0] != S or self.path_x.shape[2] != d:
            raise ExecutionShapeError(f"Execution.path_x: shape {tuple(self.path_x.shape)}, expected ({S}, N, {d})")
        N = self.path_x.shape[1]
        if tuple(self.path_y.shape) != (S, N, m):
            raise ExecutionShapeError(
                f"Execution.path_y: shape {tuple(self.path_y.shape)}, expected ({S}, {N}, {m}) to match "
                f"path_x {tuple(self.path_x.shape)}"
            )
        if self.sample_failures is not None and len(self.sample_failures) != S:
            raise ExecutionShapeError(f"Execution.sample_failures: {len(self.sample_failures)} entries, expected {S}")
        return self


class VirtualObjective(ABC):
    """The objective of a multipoint problem, computed from observables on a batch of functions.

    ``minimiser``: how the optimiser's estimate minimises this objective over the controls (``None``: the
    :class:`MinimiserConfig` defaults; a :class:`ScanObjective` has its own).
    """

    minimiser: "MinimiserConfig | None" = None
    failure_reasons: tuple[str, ...] = ("", "no valid value")
    """Why the procedure fails on a member, by code (0: it did not); a :class:`ScanResult`'s ``failures``
    index into it."""

    @abstractmethod
    def evaluate(self, f: FunctionBatch, controls: Tensor) -> Tensor:
        """Objective of controls ``(C, dc)`` (shared) or ``(S, C, dc)`` (per sample) on each member: ``(S, C)``.

        NaN where the procedure fails on a member (e.g. a non-physical fit).
        """

    @abstractmethod
    def execute(self, f: FunctionBatch, domain: JointDomain, seed: int = 0) -> Execution:
        """Minimise over the controls on every member; return a validated :class:`Execution`."""


# ------------------------------------------------------------------------------------------------------
# batched minimisation over the controls


class MinimiserConfig(StrictConfig):
    """Settings of :func:`minimise_batched` (validated; unknown keys are refused).

    n_candidates: shared Sobol candidates in the control box; n_starts: best candidates refined per sample;
    method: the refinement, ``"quadratic"`` (:func:`~multipoint.common.optim.quadratic_search`: ``iterations`` rounds
    from stencils of size ``radius``; 0 iterations: candidates only), ``"adam"`` (projected Adam:
    ``steps`` iterations of size ``lr``; 0 steps: candidates only), or ``"auto"`` (the default: quadratic
    up to ``QUADRATIC_MAX_DIM`` controls, Adam beyond). The quadratic one is chosen where it can: on the
    emittance virtual objective (200 measurements, 32 samples, 3 seeds) it found lower minima than 30 Adam
    steps on 60-61% of the samples (higher on 7-11%, the mean 27-29% lower) at 44-46% of the CPU time, and it
    needs no gradient through the objective. Its stencil has ``p (p + 3) / 2`` points in ``p`` controls, so it
    costs more than Adam beyond a few: on toy-parabola at 200 measurements 0.45 / 1.11 / 1.86 CPU s per step
    with 3 / 6 / 10 controls against Adam's 0.68 / 0.96 / 0.91.
    """

    n_candidates: int = Field(256, ge=1, description="shared Sobol candidates in the control box")
    n_starts: int = Field(4, ge=1, description="best candidates refined by gradient per sample")
    steps: int = Field(30, ge=0, description="Adam iterations of the refinement in the unit cube (0: candidates only)")
    lr: float = Field(0.03, gt=0, description="Adam step size in the unit cube")
    method: Literal["auto", "adam", "quadratic"] = Field(
        "auto",
        description="refinement: 'quadratic' (trust-region steps on local quadratic models, no gradients: "
        "'iterations', 'radius'), 'adam' (projected Adam: 'steps', 'lr'), or 'auto': quadratic up to "
        f"{QUADRATIC_MAX_DIM} controls, Adam beyond (the quadratic stencil grows as the square of the dimension)",
    )
    iterations: int = Field(
        4, ge=0, description="rounds of the quadratic refinement (each evaluates a stencil and a step)"
    )
    radius: float = Field(
        0.05, gt=0, le=0.5, description="initial stencil radius of the quadratic refinement (unit cube)"
    )
    max_step: float = Field(
        0.25,
        gt=0,
        le=1.0,
        description="the quadratic refinement's largest step and stencil radius (unit cube): how far from its "
        "start it may go in one round",
    )


def minimise_batched(
    objective: Callable[[Tensor], Tensor],
    n_samples: int,
    domain: JointDomain,
    config: MinimiserConfig | None = None,
    seed: int = 0,
    differentiable: bool = True,
    candidate_values: Tensor | None = None,
    device: torch.device | str | None = None,
) -> tuple[Tensor, Tensor]:
    """Minimise ``objective`` over the control box independently for ``S`` samples, all at once.

    Args:
        objective: maps controls ``(S, C, dc)`` or shared ``(1, C, dc)`` (physical) to values ``(S, C)``;
            NaN counts as failure.
        n_samples: ``S``.
        differentiable: whether autograd through ``objective`` is meaningful (else candidates only).
        candidate_values: ``(S, n_candidates)`` the objective at ``domain.sobol_controls(config.n_candidates,
            seed)``, if the caller has evaluated them already (then they are not evaluated again).
        device: where the candidates are made (default: ``candidate_values``'s device, else the CPU).

    Returns:
        best controls ``(S, dc)`` and best values ``(S,)`` (NaN where no candidate was valid).
    """
    cfg = config or MinimiserConfig()
    S = n_samples
    device = candidate_values.device if candidate_values is not None else device
    cand = domain.sobol_controls(cfg.n_candidates, seed=seed).to(device)  # (C, dc)
    if candidate_values is None:
        with torch.no_grad():
            vals = objective(cand.unsqueeze(0))  # shared candidates, (S, C)
    else:
        vals = candidate_values.detach()
    _check_values(vals, (S, cfg.n_candidates), "objective(candidates)")
    safe = torch.where(torch.isfinite(vals), vals, torch.full_like(vals, float("inf")))
    k = min(cfg.n_starts, cfg.n_candidates)
    top_vals, top_idx = safe.topk(k, dim=1, largest=False)  # (S, k)
    starts = cand[top_idx]  # (S, k, dc)
    best_x, best_v = starts[:, 0].clone(), top_vals[:, 0].clone()
    refined = refine(
        lambda u: objective(domain.controls_from_unit(u)),
        domain.controls_to_unit(starts),
        top_vals,
        domain.dc,
        cfg,
        differentiable,
    )
    if refined is not None:
        u, v = refined  # (S, k, dc), (S, k)
        j = v.argmin(dim=1)
        rows = torch.arange(S, device=u.device)
        best_x, best_v = domain.controls_from_unit(u[rows, j]), v[rows, j]
    best_v = torch.where(torch.isfinite(best_v), best_v, torch.full_like(best_v, float("nan")))
    return best_x.detach(), best_v.detach()


def _check_values(vals: Tensor, shape: tuple[int, ...], where: str) -> None:
    if tuple(vals.shape) != shape:
        raise ExecutionShapeError(f"{where}: shape {tuple(vals.shape)}, expected {shape}")


# ------------------------------------------------------------------------------------------------------
# the generic scan objective

Reducer = Callable[[Tensor, Tensor], Tensor]
"""``reduce(settings (..., M, dm), observables (..., M, m)) -> (...)``: one objective value per scan.

A row of ``observables`` that is NaN is a setting that could not be measured: on the instrument a failed
measurement (:class:`~multipoint.contract.problem.Measurements`), on a posterior sample a setting the feasibility model
predicts unmeasurable (:class:`MeasurableFunctions`). Two forms, which :class:`ScanObjective` tells apart by
the reducer's signature:

- ``reduce(settings, observables, weights)``, a third parameter named ``weights``: it gets ``weights
  (..., M)``, 1.0 for a measured setting and 0.0 for one that could not be measured, and the observables with
  those rows set to 0 (finite, so a least-squares solve never sees a NaN); it fits with those weights;
- ``reduce(settings, observables)``: it gets the NaN rows as they are and must leave them out itself (a NaN
  that reaches a linear-algebra routine makes it fail: :class:`ScanObjective` then says which reducer and why).

Either way it returns NaN where too few settings are left, as the real procedure does.
"""


class ScanResult:
    """One scan per (sample, control setting).

    values: ``(S, C)`` objective; points: ``(S, C, M, d)`` joint points scanned (may be given as a zero-argument
    callable, built only if read: the minimiser never needs them); observations: ``(S, C, M, m)`` the
    function's values there; failures: ``(S, C)`` int64, why each scan gave no value, an index into the
    objective's ``failure_reasons`` (0 where it gave one; ``None``: not said).
    """

    def __init__(
        self,
        values: Tensor,
        points: Tensor | Callable[[], Tensor],
        observations: Tensor,
        failures: Tensor | None = None,
    ):
        self.values = values
        self._points = points
        self.observations = observations
        self.failures = failures

    @property
    def points(self) -> Tensor:
        if callable(self._points):
            self._points = self._points()
        return self._points


class ScanObjective(VirtualObjective):
    """Scan the measurement variables at each control setting, reduce each scan to a scalar, minimise.

    The default scan is a fixed grid ``grid (M, dm)`` over the measurement variables. Subclasses with an
    adaptive procedure override :meth:`scan` (it may call ``f`` several times; each member of ``f`` is one
    consistent function, so later requests may depend on earlier answers).

    Args:
        domain: the joint domain.
        reduce: see :data:`Reducer`; must be written in torch (differentiable for refinement).
        grid: ``(M, dm)`` measurement settings; default ``points_per_dim`` evenly spaced per dimension.
        minimiser: candidate and refinement settings.
    """

    def __init__(
        self,
        domain: JointDomain,
        reduce: Reducer,
        grid: Tensor | None = None,
        points_per_dim: int = 15,
        minimiser: MinimiserConfig | None = None,
    ):
        self.domain = domain
        self.reduce = reduce
        self.grid = (
            grid_over(domain.measurement_bounds, points_per_dim)
            if grid is None
            else torch.as_tensor(grid, dtype=torch.float64)
        )
        if self.grid.ndim != 2 or self.grid.shape[1] != domain.dm:
            raise ValueError(f"grid: shape {tuple(self.grid.shape)}, expected (M, {domain.dm})")
        self.minimiser: MinimiserConfig = MinimiserConfig.model_validate(minimiser or {})  # also from a dict
        self._takes_weights = _takes_weights(reduce)

    failure_reasons = ("", "no measurable setting in the scan", "the scan's reduction gave no value")
    _shared_memo: tuple[FunctionBatch, Tensor, Tensor] | None = None  # see evaluate: (f, controls, values)

    def reduce_scan(self, settings: Tensor, observations: Tensor) -> Tensor:
        """The reducer on ``settings (..., M, dm)`` and ``observations (..., M, m)`` (NaN rows: settings that
        could not be measured), called in its form (see :data:`Reducer`): ``(...)``."""
        measured = torch.isfinite(observations).all(-1)  # (..., M)
        if self._takes_weights:
            filled = torch.where(measured.unsqueeze(-1), observations, torch.zeros_like(observations))
            # the weighted form, told apart by its signature (_takes_weights): Reducer's type is the other one's
            return self.reduce(settings, filled, weights=measured.to(observations.dtype))  # type: ignore[call-arg]
        if bool(measured.all()):  # an error on fully measured scans is the reducer's own: passed on unchanged
            return self.reduce(settings, observations)
        try:
            return self.reduce(settings, observations)
        except RuntimeError as e:
            raise RuntimeError(
                f"ScanObjective: the reducer {getattr(self.reduce, '__qualname__', self.reduce)!r} failed on scans "
                f"with settings that could not be measured (NaN rows): {e}. A reducer must leave NaN rows out, or "
                "take a third argument 'weights' (1 measured, 0 not; see multipoint.contract.virtual.Reducer); "
                "feasibility.mask_virtual=false runs the samples' scans unmasked"
            ) from e

    def scan(self, f: FunctionBatch, controls: Tensor) -> ScanResult:
        """Run the scan at controls ``(S, C, dc)`` on every member of ``f``."""
        S1, C, _ = controls.shape
        S, M = f.n_samples, self.grid.shape[0]
        grid = self.grid.to(controls)

        def points() -> Tensor:  # (S, C, M, d)
            return self.domain.join(controls.unsqueeze(2), grid).expand(S, C, M, -1)

        if isinstance(f, GridFunctionBatch):  # product structure known to the function batch: much faster
            obs = f.scan_grid(controls, grid)
        else:
            obs = f(points()[:S1].reshape(S1, C * M, self.domain.d)).reshape(S, C, M, -1)
        values = self.reduce_scan(grid.expand(S, C, M, -1), obs)
        unmeasured = ~torch.isfinite(obs).all(-1).any(-1)  # (S, C): no setting of the scan could be measured
        failures = torch.where(torch.isfinite(values), 0, torch.where(unmeasured, 1, 2))
        return ScanResult(values, points, obs, failures)

    def evaluate(self, f: FunctionBatch, controls: Tensor) -> Tensor:
        """As :meth:`VirtualObjective.evaluate`. Without autograd the values at shared controls ``(1, C, dc)`` are
        kept for the same ``f`` (the same object) and the same controls: the step's :meth:`execute` and the
        estimate that follows it evaluate the same Sobol candidates on the same samples, and the second pays
        nothing."""
        controls = _batched_controls(controls, f.n_samples, self.domain.dc)
        keep = controls.shape[0] == 1 and not torch.is_grad_enabled() and not controls.requires_grad
        memo = self._shared_memo
        if (
            keep
            and memo is not None
            and memo[0] is f
            and memo[1].shape == controls.shape
            and memo[1].device == controls.device
            and torch.equal(memo[1], controls)
        ):
            return memo[2]
        values = self.scan(f, controls).values
        if keep:
            self._shared_memo = (f, controls.clone(), values)
        return values

    def execute(self, f: FunctionBatch, domain: JointDomain | None = None, seed: int = 0) -> Execution:
        domain = domain or self.domain
        S = f.n_samples
        with torch.no_grad():  # kept for evaluate: an estimate on the same samples and candidates reuses them
            device = f.device if isinstance(f, PlacedFunctionBatch) else None
            cand = domain.sobol_controls(self.minimiser.n_candidates, seed).to(device)
            shared = cand.unsqueeze(0)
            at = self.scan(f, shared)
            self._shared_memo = (f, shared.clone(), at.values)
        best_x, best_v = minimise_batched(
            lambda c: self.scan(f, c).values, S, domain, self.minimiser, seed, candidate_values=at.values
        )
        with torch.no_grad():
            res = self.scan(f, best_x.unsqueeze(1))
        m = res.observations.shape[-1]
        ex = Execution(
            best_x, best_v, res.points[:, 0], res.observations[:, 0], self._sample_failures(best_v, at.failures)
        )
        return ex.validate(S, domain, m)

    def _sample_failures(self, best_values: Tensor, failures: Tensor | None) -> list[str | None] | None:
        """Per sample: ``None`` if it has a value, else the commonest reason over its candidates' scans."""
        if failures is None:
            return None
        n = len(self.failure_reasons)
        counts = torch.nn.functional.one_hot(failures.clamp(0, n - 1).long(), n).sum(1)  # (S, reasons)
        counts[:, 0] = 0
        commonest = counts.argmax(1).tolist()
        return [
            None if ok else (self.failure_reasons[i] if i else None)
            for ok, i in zip(torch.isfinite(best_values).tolist(), commonest)
        ]


def _takes_weights(reduce: Reducer) -> bool:
    """Whether ``reduce`` has a parameter named ``weights`` (the weighted form of :data:`Reducer`)."""
    try:
        return "weights" in inspect.signature(reduce).parameters
    except (TypeError, ValueError):  # a builtin or C callable without a signature: the two-argument form
        return False


def _batched_controls(controls: Tensor, S: int, dc: int) -> Tensor:
    controls = torch.as_tensor(controls, dtype=torch.float64)
    if controls.ndim == 1:
        controls = controls.unsqueeze(0)
    if controls.ndim == 2:
        controls = controls.unsqueeze(0)  # shared by every member
    if controls.ndim != 3 or controls.shape[0] not in (1, S) or controls.shape[2] != dc:
        raise ValueError(f"controls: shape {tuple(controls.shape)}, expected (C, {dc}) or ({S}, C, {dc})")
    return controls


def grid_over(bounds: Tensor, points_per_dim: int) -> Tensor:
    """A full factorial grid ``(points_per_dim ** k, k)`` over ``bounds (2, k)``."""
    axes = [torch.linspace(float(lo), float(hi), points_per_dim, dtype=torch.float64) for lo, hi in bounds.T]
    return torch.cartesian_prod(*axes).reshape(-1, bounds.shape[1])


# ------------------------------------------------------------------------------------------------------
# per-scan settings: exact pointwise evaluation, or a dense grid plus interpolation


class ScanEvaluator:
    """Values of a function batch at controls ``(S or 1, C, dc)`` and per-scan settings ``(S or 1, C, M)``.

    For an adaptive scan the settings differ per sample and control, so the product-grid fast path of
    :meth:`PathwiseSamples.scan_grid` does not apply directly. With one measurement variable and a batch that
    has ``scan_grid``, this evaluates the batch once on a dense uniform grid of ``n_grid`` settings over the
    measurement bounds and interpolates each request with Catmull-Rom cubics (error ~ (h / lengthscale)^3:
    about 1e-3 of the sample's scale at the default 64 points for a lengthscale a quarter of the range; on the
    emittance problem at 200 measurements the per-sample minimisers moved by a median 1e-7 of the control
    range from 256 points to 64, against a spread of 0.2 between samples, at half the cost of 128).
    Otherwise (``n_grid=None``, several measurement variables, or a plain callable) every point is evaluated
    exactly. Either way the result is differentiable in the controls and the settings.
    """

    def __init__(self, f: FunctionBatch, domain: JointDomain, controls: Tensor, n_grid: int | None = 64):
        self.f, self.domain, self.controls = f, domain, controls
        self._grid_values: Tensor | None = None
        if n_grid is not None and domain.dm == 1 and isinstance(f, GridFunctionBatch):
            if n_grid < 4:
                raise ValueError(f"n_grid={n_grid}: expected at least 4 (cubic interpolation)")
            lo, hi = (float(b) for b in domain.measurement_bounds[:, 0])
            self._lo, self._h = lo, (hi - lo) / (n_grid - 1)
            grid = torch.linspace(lo, hi, n_grid, dtype=controls.dtype, device=controls.device).unsqueeze(-1)
            self._grid_values = f.scan_grid(controls, grid)  # (S, C, G, m)

    def points(self, settings: Tensor) -> Tensor:
        """Joint points ``(S, C, M, d)`` of ``settings (S or 1, C, M)`` (or ``(S or 1, C, M, dm)``)."""
        S1 = max(self.controls.shape[0], settings.shape[0])
        C, M = settings.shape[1], settings.shape[2]
        z = settings.unsqueeze(-1) if settings.ndim == 3 else settings
        pts = self.domain.join(self.controls.unsqueeze(2).expand(S1, C, M, -1), z.expand(S1, C, M, self.domain.dm))
        return pts.expand(self.f.n_samples, C, M, -1)

    def values(self, settings: Tensor) -> Tensor:
        """Values ``(S, C, M, m)`` at ``settings (S or 1, C, M)``."""
        S = self.f.n_samples
        if self._grid_values is None:
            S1 = max(self.controls.shape[0], settings.shape[0])
            pts = self.points(settings)[:S1]
            return self.f(pts.reshape(S1, -1, self.domain.d)).reshape(S, settings.shape[1], settings.shape[2], -1)
        return self._interpolate(self._grid_values, settings.expand(S, *settings.shape[1:3]))

    def __call__(self, settings: Tensor) -> tuple[Tensor, Tensor]:
        """Joint points ``(S, C, M, d)`` and values ``(S, C, M, m)`` at ``settings (S or 1, C, M)``."""
        return self.points(settings), self.values(settings)

    def _interpolate(self, V: Tensor, q: Tensor) -> Tensor:
        """Catmull-Rom interpolation of the grid values ``V (S, C, G, m)`` at settings ``q (S, C, M)``."""
        G, m = V.shape[-2], V.shape[-1]
        t = ((q - self._lo) / self._h).clamp(0.0, G - 1.0)
        i = t.detach().floor().clamp(1, G - 3)  # cell start, kept off the ends so 4 neighbours exist
        u = t - i  # in [-1, 2] at the ends (mild extrapolation of the end cubic), [0, 1] inside
        w = torch.stack(
            [
                (-(u**3) + 2 * u**2 - u) / 2,
                (3 * u**3 - 5 * u**2 + 2) / 2,
                (-3 * u**3 + 4 * u**2 + u) / 2,
                (u**3 - u**2) / 2,
            ],
            -1,
        )  # (S, C, M, 4)
        idx = (i.long().unsqueeze(-1) + torch.arange(-1, 3, device=i.device)).clamp(0, G - 1)  # (S, C, M, 4)
        S, C, M = idx.shape[:3]
        # gathered along the grid axis of V itself: its gradient is a scatter into (S, C, G, m), not into an
        # (S, C, M, G, m) expansion of it
        gathered = torch.gather(V, 2, idx.reshape(S, C, M * 4, 1).expand(S, C, M * 4, m)).reshape(S, C, M, 4, m)
        return (w.unsqueeze(-1) * gathered).sum(-2)


# ------------------------------------------------------------------------------------------------------
# the real system as a one-member function batch


class MeasurementLog:
    """Every point a :func:`measured_function` was asked for, with what came back."""

    def __init__(self) -> None:
        self.points: list[Tensor] = []
        self.values: list[Tensor] = []
        self.reasons: list[str | None] = []

    def concatenated(self) -> tuple[Tensor, Tensor, list[str | None]]:
        if not self.points:
            return torch.empty(0), torch.empty(0), []
        return torch.cat(self.points), torch.cat(self.values), list(self.reasons)


def measured_function(problem, context=None) -> tuple[FunctionBatch, MeasurementLog]:
    """Wrap ``problem.measure`` as a one-member function batch, logging every measurement it makes.

    Lets a black-box optimiser run the same scan procedure on the real system that Multipoint-BAX runs on
    posterior samples, and count what it costs. Every call measures with ``context`` (a
    :class:`~multipoint.common.seeding.MeasurementContext`; default: the problem's ``own_context``).
    """
    log = MeasurementLog()
    context = problem.own_context if context is None else context

    class _Measured:
        n_samples = 1

        def __call__(self, X: Tensor) -> Tensor:
            if X.ndim != 3 or X.shape[0] != 1:
                raise ValueError(f"measured function: X shape {tuple(X.shape)}, expected (1, n, d)")
            res = measure_with_context(problem, X[0].detach(), context)
            log.points.append(X[0].detach().clone())
            log.values.append(res.values)
            log.reasons.extend(res.reasons)
            return res.values.unsqueeze(0)

    return _Measured(), log
