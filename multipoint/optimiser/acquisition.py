"""The InfoBAX expected information gain over execution paths, and its optimiser over the joint domain.

For observable ``j`` with noise variance ``s_j^2`` (at ``x``, for a relative noise model), latent posterior variance
``v_j(x)`` given the data and
``v_j^k(x)`` given the data plus the execution path of sample ``k`` (noise-free values, a small jitter):

    EIG(x) = sum_j [ 1/2 log(v_j(x) + s_j^2) - 1/K sum_k 1/2 log(v_j^k(x) + s_j^2) ]

With fixed hyperparameters ``v_j^k`` depends only on where path ``k`` lies, not on its values, so all K
path-conditioned variances come from one batched Schur complement:

    v^k(x) = v(x) - c_k(x)^T C_k^-1 c_k(x),
    C_k  = K(P_k, P_k) - V_k^T V_k + jitter I,      V_k = L^-1 K(U, P_k)
    c_k(x) = K(P_k, x) - V_k^T L^-1 K(U, x)

where ``L`` is the Cholesky factor of the data kernel matrix, reused from the model. ``C_k`` and its
Cholesky factor are computed once per step (:class:`PathEIG` construction); each evaluation costs two
triangular solves batched over samples and candidates.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Protocol, runtime_checkable

import torch
from pydantic import Field
from torch import Tensor

from multipoint.common.config import StrictConfig
from multipoint.common.optim import refine
from multipoint.contract.domain import JointDomain
from multipoint.model.gp_state import ExactGPState
from multipoint.model.observable import ObservableModel


class AcquisitionConfig(StrictConfig):
    """Settings of the EIG optimiser.

    n_candidates: Sobol points over the joint domain; path points of every sample are added as candidates
    too. n_starts: best candidates refined, by Adam in the unit cube for ``steps`` steps of size ``lr``
    (``method="adam"``) or by ``iterations`` trust-region steps on local quadratic models
    (``method="quadratic"``, :func:`~multipoint.common.optim.quadratic_search`); ``"auto"`` (the default): quadratic
    up to ``optim.QUADRATIC_MAX_DIM`` joint variables, Adam beyond. On the emittance problem (4 variables) the
    quadratic refinement found EIG maxima within 0.3% of Adam's at under half the time.
    jitter: added to the path covariance (standardised units) for the noise-free conditioning.
    """

    n_candidates: int = Field(512, ge=1)
    n_starts: int = Field(8, ge=1)
    method: Literal["auto", "adam", "quadratic"] = "auto"
    steps: int = Field(30, ge=0)
    lr: float = Field(0.02, gt=0)
    iterations: int = Field(4, ge=0)
    radius: float = Field(0.05, gt=0, le=0.5)
    max_step: float = Field(0.25, gt=0, le=1.0, description="the quadratic refinement's largest step (unit cube)")
    include_path_points: bool = True
    jitter: float = Field(1e-6, gt=0)


class _ObservableEIG:
    """Precomputed path factorisations of one observable."""

    def __init__(self, st: ExactGPState, P: Tensor, jitter: float, keep: Tensor | None = None):
        self.st = st
        K, N, _ = P.shape
        self.P = P  # (K, N, d) unit cube
        self.VP = st.whiten(P)  # (K, n, N)
        C = st.k(P, P) - self.VP.transpose(-1, -2) @ self.VP
        C = C + jitter * st.outputscale * torch.eye(N, dtype=P.dtype, device=P.device)
        if keep is not None:  # a masked path point gets a huge noise: conditioning on it changes nothing
            C = C + torch.diag_embed((~keep).to(P.dtype) * 1e8 * st.outputscale)
        self.LC = torch.linalg.cholesky(C)  # (K, N, N)

    def variances(self, Ux: Tensor) -> tuple[Tensor, Tensor]:
        """Latent variance ``(q,)`` given the data and ``(K, q)`` given data plus each path, at ``Ux (q, d)``."""
        st = self.st
        Vx = st.whiten(Ux)  # (n, q)
        v = (st.prior_variance(Ux) - (Vx * Vx).sum(0)).clamp_min(1e-12 * st.outputscale)  # (q,)
        c = st.k(self.P, Ux) - self.VP.transpose(-1, -2) @ Vx  # (K, N, q)
        W = torch.linalg.solve_triangular(self.LC, c, upper=False)  # (K, N, q)
        vk = (v - (W * W).sum(-2)).clamp_min(1e-12 * st.outputscale)  # (K, q)
        return v, vk


class PathEIG:
    """EIG of a single measurement at joint points, given execution paths ``path_x (K, N, d)``.

    Args:
        model: the fitted observable model (its factorisation is reused).
        path_x: execution paths in physical units; paths of samples whose execution failed should be left out
            by the caller.
        jitter: see :class:`AcquisitionConfig`.
        path_mask: ``(K, N)`` bool, the path points to condition on (``None``: all). A masked point is one the
            procedure could not measure (:mod:`multipoint.model.feasibility`): knowing the sample's value there is
            not knowledge the experiment can have, so it adds no information about the path.
    """

    def __init__(self, model: ObservableModel, path_x: Tensor, jitter: float = 1e-6, path_mask: Tensor | None = None):
        if path_x.ndim != 3 or path_x.shape[-1] != model.domain.d or path_x.shape[0] < 1:
            raise ValueError(f"path_x: shape {tuple(path_x.shape)}, expected (K >= 1, N, {model.domain.d})")
        if path_mask is not None and tuple(path_mask.shape) != tuple(path_x.shape[:2]):
            raise ValueError(f"path_mask: shape {tuple(path_mask.shape)}, expected {tuple(path_x.shape[:2])}")
        self.model = model
        P = model.domain.to_unit(path_x)
        self._parts = [_ObservableEIG(st, P, jitter, path_mask) for st in model.states]

    def __call__(self, X: Tensor) -> Tensor:
        """EIG ``(q,)`` (nats) at joint points ``X (q, d)`` in physical units; differentiable in ``X``."""
        U = self.model.domain.to_unit(X)
        total = torch.zeros(X.shape[0], dtype=X.dtype, device=X.device)
        for part in self._parts:
            v, vk = part.variances(U)
            s2 = part.st.noise_at_points(U)  # (q,): the noise of a measurement at U
            total = total + 0.5 * torch.log(v + s2) - 0.5 * torch.log(vk + s2).mean(0)
        return total


class PredictiveEntropy:
    """Fallback acquisition when no execution path is usable: the entropy gain of the measurement itself."""

    def __init__(self, model: ObservableModel):
        self.model = model

    def __call__(self, X: Tensor) -> Tensor:
        U = self.model.domain.to_unit(X)
        total = torch.zeros(X.shape[0], dtype=X.dtype, device=X.device)
        for st in self.model.states:
            mean, var = st.posterior(U)
            total = total + 0.5 * torch.log1p(var / st.noise_at(mean))
        return total


@runtime_checkable
class ModelAcquisition(Protocol):
    """An acquisition computed from a fitted observable model (:class:`PathEIG`, :class:`PredictiveEntropy`):
    ``acq(X (q, d)) -> (q,)``; :func:`optimize_acquisition` makes its candidates on the model's device."""

    model: ObservableModel

    def __call__(self, X: Tensor) -> Tensor: ...


@dataclass
class AcquisitionResult:
    """The chosen joint point ``(1, d)`` and its acquisition value."""

    point: Tensor
    value: float


def optimize_acquisition(
    acq,
    domain: JointDomain,
    config: AcquisitionConfig | None = None,
    extra_candidates: Tensor | None = None,
    seed: int = 0,
    fixed_controls: Tensor | None = None,
) -> AcquisitionResult:
    """Maximise ``acq`` (maps ``(q, d)`` physical points to ``(q,)``) over the joint domain.

    Sobol candidates (plus ``extra_candidates (r, d)``, e.g. the path points), then batched Adam refinement of
    the best ``n_starts`` in the unit cube, clamped to the bounds. With ``fixed_controls (dc,)`` only the
    measurement settings are optimised: every point, candidates included, has those controls.
    """
    cfg = config or AcquisitionConfig()
    device = acq.model.device if isinstance(acq, ModelAcquisition) else None  # the model's, if it has one
    cand = domain.sobol(cfg.n_candidates, seed=seed).to(device)
    if extra_candidates is not None and extra_candidates.numel():
        cand = torch.cat([cand, extra_candidates.reshape(-1, domain.d).clamp(domain.bounds[0], domain.bounds[1])])
    if fixed_controls is not None:
        fixed = torch.as_tensor(fixed_controls, dtype=torch.float64, device=cand.device).reshape(-1)
        lo, hi = domain.control_bounds.to(fixed)
        if fixed.shape[0] != domain.dc or not bool(((fixed >= lo) & (fixed <= hi)).all()):
            raise ValueError(
                f"fixed_controls: {fixed.tolist()}; expected {domain.dc} values within "
                f"{lo.tolist()} .. {hi.tolist()} ({', '.join(domain.control_names)})"
            )
        free_acq = acq

        def acq(X: Tensor) -> Tensor:  # the controls carry no gradient, so refinement leaves them alone
            return free_acq(domain.join(fixed, domain.split(X)[1]))

        cand = domain.join(fixed, domain.split(cand)[1])
    with torch.no_grad():
        vals = acq(cand)
    vals = torch.where(torch.isfinite(vals), vals, torch.full_like(vals, -float("inf")))
    k = min(cfg.n_starts, cand.shape[0])
    top_v, top_i = vals.topk(k)
    best_x, best_v = cand[top_i], top_v
    # refinement minimises the negative acquisition
    refined = refine(lambda u: -acq(domain.from_unit(u)), domain.to_unit(best_x), -best_v, domain.d, cfg)
    if refined is not None:
        u, neg = refined
        best_x, best_v = domain.from_unit(u), -neg
    i = int(best_v.argmax())
    point = best_x[i : i + 1].detach()
    if fixed_controls is not None:
        point = domain.join(fixed, domain.split(point)[1])
    return AcquisitionResult(point, float(best_v[i]))
