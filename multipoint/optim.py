"""Batched projected Adam in the unit cube: the local refinement shared by the virtual objective's minimiser
and the acquisition optimiser.

Every start is refined independently and at once (the starts are a batch, not a loop); the best point seen
per start is kept, so refinement never returns anything worse than where it started.
"""

from __future__ import annotations

from typing import Callable

import torch
from torch import Tensor


def refine_in_unit_cube(loss: Callable[[Tensor], Tensor], u0: Tensor, v0: Tensor, steps: int,
                        lr: float) -> tuple[Tensor, Tensor]:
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
