"""Batched local refinement in the unit cube, shared by the virtual objective's minimiser and the acquisition
optimiser: projected Adam on the gradient (:func:`refine_in_unit_cube`), or trust-region steps on local
quadratic models without gradients (:func:`quadratic_search`, the default of both).

Every start is refined independently and at once (the starts are a batch, not a loop); the best point seen
per start is kept, so refinement never returns anything worse than where it started.
"""

from __future__ import annotations

from typing import Callable, Protocol

import torch
from torch import Tensor


def refine_in_unit_cube(
    loss: Callable[[Tensor], Tensor], u0: Tensor, v0: Tensor, steps: int, lr: float
) -> tuple[Tensor, Tensor]:
    """Minimise ``loss`` from starts ``u0 (..., p)`` in ``[0, 1]^p``.

    Args:
        loss: maps ``(..., p)`` points to ``(...)`` values, differentiable; non-finite values mark a failed
            point (no gradient from it, never kept as best).
        u0: starting points; v0: their values ``(...)`` (``inf`` for a failed start).
        steps, lr: Adam iterations and step size; each step is projected back onto the cube.

    Returns:
        the best point ``(..., p)`` and value ``(...)`` seen for each start (detached).
    """
    best_u, best_v = u0.detach().clone(), v0.detach().clone()
    u = u0.detach().clone().requires_grad_(True)
    opt = torch.optim.Adam([u], lr=lr)

    def keep(v: Tensor, at: Tensor) -> None:
        nonlocal best_u, best_v
        vv = torch.where(torch.isfinite(v), v, torch.full_like(v, float("inf")))
        better = vv < best_v
        best_v = torch.where(better, vv, best_v)
        best_u = torch.where(better.unsqueeze(-1), at, best_u)

    for _ in range(steps):
        opt.zero_grad()
        v = loss(u)
        total = torch.where(torch.isfinite(v), v, torch.zeros_like(v)).sum()
        with torch.no_grad():
            keep(v.detach(), u.detach().clone())
        if not total.requires_grad:  # nothing differentiable came back (e.g. every point failed)
            break
        total.backward()
        opt.step()
        with torch.no_grad():
            u.clamp_(0.0, 1.0)
    with torch.no_grad():  # the last update is evaluated too
        keep(loss(u), u.detach().clone())
    return best_u, best_v


QUADRATIC_MAX_DIM = 4
"""``method="auto"`` refines by :func:`quadratic_search` in up to this many variables, by Adam beyond."""


def resolved_method(method: str, dim: int) -> str:
    """``"quadratic"`` or ``"adam"`` for a refinement ``method`` (``"auto"`` resolved by the dimension ``dim``)."""
    if method == "auto":
        return "quadratic" if dim <= QUADRATIC_MAX_DIM else "adam"
    return method


class RefinementSettings(Protocol):
    """The refinement fields shared by :class:`~multipoint.contract.virtual.MinimiserConfig` and
    :class:`~multipoint.optimiser.acquisition.AcquisitionConfig` (read-only here: a config may narrow a type, as
    ``method`` to its ``Literal`` of names)."""

    @property
    def method(self) -> str: ...

    @property
    def steps(self) -> int: ...

    @property
    def lr(self) -> float: ...

    @property
    def iterations(self) -> int: ...

    @property
    def radius(self) -> float: ...

    @property
    def max_step(self) -> float: ...


def refine(
    loss: Callable[[Tensor], Tensor],
    u0: Tensor,
    v0: Tensor,
    dim: int,
    settings: RefinementSettings,
    differentiable: bool = True,
) -> tuple[Tensor, Tensor] | None:
    """Refine starts ``u0 (..., k, p)`` with values ``v0 (..., k)`` by the method ``settings`` name (``"auto"``
    resolved for ``dim`` variables): :func:`quadratic_search` or, for a ``differentiable`` loss,
    :func:`refine_in_unit_cube`. ``None`` where nothing is refined (0 iterations or steps)."""
    method = resolved_method(settings.method, dim)
    if method == "quadratic" and settings.iterations > 0:
        return quadratic_search(loss, u0, v0, settings.iterations, settings.radius, settings.max_step)
    if method == "adam" and differentiable and settings.steps > 0:
        return refine_in_unit_cube(loss, u0, v0, settings.steps, settings.lr)
    return None


def stencil_offsets(p: int, dtype=torch.float64, device=None) -> Tensor:
    """The ``2 p + p (p - 1) / 2`` unit offsets ``(P, p)`` that with the centre determine a quadratic in ``p``
    variables: ``+e_i``, ``-e_i`` and ``e_i + e_j`` for ``i < j``."""
    eye = torch.eye(p, dtype=dtype, device=device)
    i, j = torch.triu_indices(p, p, offset=1, device=device)
    return torch.cat([eye, -eye, eye[i] + eye[j]])


def _quadratic_design(D: Tensor) -> Tensor:
    """Columns of a quadratic without constant term at displacements ``D (..., P, p)``: the ``p`` linear terms,
    then ``d_i d_j / 2`` (``i == j``) and ``d_i d_j`` (``i < j``), ``(..., P, p + p (p + 1) / 2)``."""
    p = D.shape[-1]
    i, j = torch.triu_indices(p, p, device=D.device)
    half = torch.where(i == j, 0.5, 1.0).to(D)
    return torch.cat([D, D[..., i] * D[..., j] * half], -1)


def quadratic_search(
    loss: Callable[[Tensor], Tensor],
    u0: Tensor,
    v0: Tensor,
    iterations: int,
    radius: float = 0.05,
    max_step: float = 0.25,
) -> tuple[Tensor, Tensor]:
    """Minimise ``loss`` from starts ``u0 (..., k, p)`` in ``[0, 1]^p`` with trust-region steps on local quadratic
    models, without gradients.

    Each iteration evaluates, for every start at once, a stencil of ``2 p + p (p - 1) / 2`` points at distance
    ``radius`` around it (one call of ``loss``), fits a quadratic to them (weighted least squares: a failed
    point has no weight), and evaluates its minimiser within ``max_step`` (a second call; a Newton step,
    regularised where the model is not convex). The start moves to the best point seen; its radius doubles
    (at most ``max_step``) when the model's step improved and halves otherwise. For smooth objectives of a
    few variables this converges in a handful of iterations where projected Adam takes tens of steps, and it
    needs no autograd through the objective (on the emittance virtual objective at 200 measurements, 3 controls,
    32 samples x 4 starts: 4 iterations found lower minima than 30 Adam steps on 60% of the samples at under
    half the CPU time; bench/results/NOTES.md, 2026-12-22).

    Args:
        loss: maps points ``(..., N, p)`` to values ``(..., N)`` for any ``N`` (the starts' axis is reused for
            the stencils); non-finite values mark failed points (never kept as best).
        u0: starting points ``(..., k, p)``; v0: their values ``(..., k)`` (``inf`` for a failed start).
        iterations: stencil-and-step rounds (each calls ``loss`` twice).
        radius: initial stencil radius (unit cube); max_step: the largest step and radius.

    Returns:
        the best point ``(..., k, p)`` and value ``(..., k)`` seen for each start (detached).
    """
    *batch, k, p = u0.shape
    best_u = u0.detach().clone()
    best_v = torch.where(torch.isfinite(v0), v0, torch.full_like(v0, float("inf"))).detach().clone()
    E = stencil_offsets(p, u0.dtype, u0.device)  # (P, p)
    P = E.shape[0]
    r = torch.full(best_v.shape, float(radius), dtype=u0.dtype, device=u0.device)  # (..., k)
    n_coef = p + p * (p + 1) // 2
    ridge = 1e-9 * torch.eye(n_coef, dtype=u0.dtype, device=u0.device)
    iu, ju = torch.triu_indices(p, p, device=u0.device)

    def finite(v: Tensor) -> Tensor:
        return torch.where(torch.isfinite(v), v, torch.full_like(v, float("inf")))

    for _ in range(iterations):
        pts = (best_u.unsqueeze(-2) + r[..., None, None] * E).clamp(0.0, 1.0)  # (..., k, P, p)
        with torch.no_grad():
            fv = finite(loss(pts.reshape(*batch, k * P, p)).reshape(*batch, k, P))
        # the model in units of the radius: f(u + r d) - f(u) = g.d + d'Hd/2 from the (possibly clamped) stencil
        D = (pts - best_u.unsqueeze(-2)) / r[..., None, None]
        A = _quadratic_design(D)  # (..., k, P, n_coef)
        ok = torch.isfinite(fv) & torch.isfinite(best_v).unsqueeze(-1)
        w = ok.to(A.dtype).unsqueeze(-1)
        b = torch.where(ok, fv - best_v.unsqueeze(-1), torch.zeros_like(fv)).unsqueeze(-1)
        AtA = (A * w).transpose(-1, -2) @ A + ridge * (1 + (A * w).square().sum((-1, -2), keepdim=True))
        coef = torch.linalg.solve(AtA, (A * w).transpose(-1, -2) @ b).squeeze(-1)  # (..., k, n_coef)
        g = coef[..., :p]
        H = torch.zeros(*batch, k, p, p, dtype=u0.dtype, device=u0.device)
        H[..., iu, ju] = coef[..., p:]
        H = H + H.transpose(-1, -2) - torch.diag_embed(torch.diagonal(H, dim1=-2, dim2=-1))
        # a Newton step where the model is convex, shifted to be so where not; then capped at max_step
        lam_min = torch.linalg.eigvalsh(H)[..., 0]
        shift = (1e-3 * H.diagonal(dim1=-2, dim2=-1).abs().amax(-1) - lam_min).clamp_min(0.0)
        shift = shift + 1e-12 * (1 + g.abs().amax(-1))
        step = -torch.linalg.solve(
            H + shift[..., None, None] * torch.eye(p, dtype=H.dtype, device=H.device), g.unsqueeze(-1)
        ).squeeze(-1) * r.unsqueeze(-1)
        norm = step.norm(dim=-1, keepdim=True)
        step = torch.where(norm > max_step, step * (max_step / norm.clamp_min(1e-300)), step)
        u_new = (best_u + step).clamp(0.0, 1.0)
        with torch.no_grad():
            v_new = finite(loss(u_new))
        # the best of centre, stencil and step
        sv, si = fv.min(-1)
        s_u = torch.gather(pts, -2, si[..., None, None].expand(*batch, k, 1, p)).squeeze(-2)
        improved = v_new < torch.minimum(best_v, sv)
        r = torch.where(improved, (2 * r).clamp(max=max_step), 0.5 * r)
        cand_v = torch.where(improved, v_new, sv)
        cand_u = torch.where(improved.unsqueeze(-1), u_new, s_u)
        better = cand_v < best_v
        best_v = torch.where(better, cand_v, best_v)
        best_u = torch.where(better.unsqueeze(-1), cand_u, best_u)
    return best_u.detach(), best_v.detach()
