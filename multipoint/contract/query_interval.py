"""How sure a measured objective is: a parametric-bootstrap interval for the value of one full query.

A full multipoint query (:meth:`multipoint.contract.problem.MultipointProblem.query_objective`) measures a scan and
reduces it to the objective. Where the problem declares its measurement noise (``Capabilities.noise_std`` or
``relative_noise_std``) and the procedure is a fixed scan (:class:`~multipoint.contract.virtual.ScanObjective`), the
noise can be propagated by redrawing it: ``B`` replicas of the measured scan, each with fresh noise of the
declared size added, reduced as the scan was. The interval is the *basic* bootstrap interval
``[2 v - q_hi, 2 v - q_lo]`` (``q`` the replicas' quantiles): a reducer that is not linear in the data is
biased by the noise, and its replicas are biased again by about as much, so reflecting them about ``v``
removes the bias to first order. Measured (``bench/verification_coverage.py``; 200-300 noisy queries at fixed
settings near the optimum, or at the recommended controls of recorded runs): a least-squares fit whose weights
come from the noisy readings (toy-resonance's half width) is covered 97-99% of the time by the basic interval
and 28-44% by the plain percentile interval ``[q_lo, q_hi]``; the largest reading over a sweep (toy-peak), nearly
unbiased itself, 85-92% by the basic one and 95-98% by the percentile one; a calibration by a second bootstrap
level did worse on both (64-77% and 84-88%). A procedure that is not a fixed scan, or a problem without a
declared noise, gets no interval here (its own ``query_objective`` may report one, as the emittance plugin's
fit does).
"""

from __future__ import annotations

import torch
from torch import Tensor

from multipoint.contract.virtual import ScanObjective


def scan_bootstrap_interval(
    problem, points: Tensor, values: Tensor, value: float, level: float = 0.95, n_replicas: int = 400, seed: int = 0
) -> tuple[float, float] | None:
    """The basic-bootstrap ``level`` interval of a fixed scan's objective ``value``.

    Args:
        problem: the problem measured (its ``virtual_objective`` and declared noise are used).
        points: ``(M, d)`` the joint points of the scan, in the order the procedure asked for them.
        values: ``(M, m)`` what was measured there (physical units).
        value: the objective the procedure computed from ``values``.
        level: the interval's nominal coverage; n_replicas: bootstrap draws ``B``; seed: fixes the draws.

    Returns:
        ``(lo, hi)``, or ``None`` where the procedure is not a fixed scan, no noise is declared, the value is
        not finite, or fewer than half of the replicas could be reduced.
    """
    vo, caps = problem.virtual_objective, problem.capabilities
    if not isinstance(vo, ScanObjective) or not (value == value):
        return None
    M, m = values.shape
    if caps.relative_noise_std is not None:
        scale = torch.as_tensor(caps.relative_noise_std, dtype=torch.float64).reshape(-1).expand(m) * values.abs()
    elif caps.noise_std is not None:
        scale = torch.as_tensor(caps.noise_std, dtype=torch.float64).reshape(-1).expand(m).expand(M, m)
    else:
        return None
    gen = torch.Generator().manual_seed(int(seed))
    eps = torch.randn(n_replicas, 1, M, m, generator=gen, dtype=torch.float64)
    replicas = values.to(torch.float64) + eps * scale  # (B, 1, M, m)
    settings = points[:, list(problem.domain.measurement_index)].to(torch.float64)  # (M, dm)
    with torch.no_grad():
        boot = vo.reduce_scan(settings.expand(n_replicas, 1, M, -1), replicas)[:, 0]  # (B,)
    boot = boot[torch.isfinite(boot)]
    if boot.numel() < n_replicas / 2:
        return None
    tail = (1.0 - level) / 2
    q_lo, q_hi = torch.quantile(boot, torch.tensor([tail, 1.0 - tail], dtype=torch.float64)).tolist()
    return 2 * value - q_hi, 2 * value - q_lo
