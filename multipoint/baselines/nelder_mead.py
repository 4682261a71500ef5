"""Nelder-Mead simplex on the full multipoint objective (the paper's simplex baseline, appendix G).

scipy's Nelder-Mead runs in the unit cube of the controls from a uniform random start, with the cube as
bounds (scipy clips every vertex into them). Every function evaluation is one full multipoint query
(``problem.query_objective``). A failed query gets ``failure_value``, a number larger than any real
objective, so the simplex moves away from it. The run stops when the measurement budget is spent or when
the simplex has shrunk below ``xatol`` (then the curve stays at its best).
"""

from __future__ import annotations

import numpy as np
import torch
from pydantic import Field
from scipy.optimize import minimize

from multipoint.baselines.curve import BaselineCurve, CurveRecorder, accept_query
from multipoint.common.config import StrictConfig
from multipoint.contract.problem import MultipointProblem


class NelderMeadConfig(StrictConfig):
    """Settings of :func:`run_nelder_mead` (validated; unknown keys refused).

    initial_step: edge of the initial simplex in the unit cube (each vertex moves one control by this,
    inward from the start). xatol, fatol: scipy's termination tolerances (unit cube, objective units).
    failure_value: objective given to a failed query. max_relative_uncertainty: as in BO, applied only if
    the query reports an ``uncertainty`` (a refused value also gets ``failure_value``).
    """

    initial_step: float = Field(0.1, gt=0, le=0.5)
    xatol: float = Field(1e-4, gt=0)
    fatol: float = Field(0.0, ge=0)
    failure_value: float = 1e300
    max_relative_uncertainty: float | None = 0.7
    seed: int = 0


class _BudgetSpent(Exception):
    """Raised inside the objective to stop scipy once the budget is used."""


def _initial_simplex(x0: np.ndarray, step: float) -> np.ndarray:
    """``(dc + 1, dc)`` vertices: ``x0`` and ``x0 +/- step e_i``, the sign chosen to stay in the cube."""
    verts = [x0]
    for i in range(x0.size):
        v = x0.copy()
        v[i] = v[i] + step if v[i] + step <= 1.0 else v[i] - step
        verts.append(v)
    return np.stack(verts)


def run_nelder_mead(problem: MultipointProblem, budget: int, config: NelderMeadConfig | None = None) -> BaselineCurve:
    """Minimise ``problem``'s objective by Nelder-Mead on full multipoint queries until ``budget`` measurements.

    Args:
        problem: any multipoint problem; ``query_objective(controls (dc,))`` per function evaluation.
        budget: observable measurements to spend (the last query may overshoot by its own cost).
        config: :class:`NelderMeadConfig`; the seed picks the random start.

    Returns:
        the :class:`BaselineCurve` (best = lowest measured objective among accepted queries).
    """
    config = config or NelderMeadConfig()
    dom = problem.domain
    dc = dom.dc
    rec = CurveRecorder(problem)
    rng = np.random.default_rng(config.seed)
    x0 = rng.uniform(0.0, 1.0, dc)

    def objective(u: np.ndarray) -> float:
        if rec.used >= budget:
            raise _BudgetSpent
        u_t = torch.as_tensor(np.clip(u, 0.0, 1.0), dtype=torch.float64).reshape(1, dc)
        controls = dom.controls_from_unit(u_t)[0]
        query = problem.query_objective(controls)
        ok, reason = accept_query(query, config.max_relative_uncertainty)
        rec.add(controls, query, ok, reason)
        return float(query.value) if ok else config.failure_value

    try:
        minimize(
            objective,
            x0,
            method="Nelder-Mead",
            bounds=[(0.0, 1.0)] * dc,
            options=dict(
                initial_simplex=_initial_simplex(x0, config.initial_step),
                xatol=config.xatol,
                fatol=config.fatol,
                maxfev=10**9,
                maxiter=10**9,
                adaptive=dc > 3,
            ),
        )
    except _BudgetSpent:
        pass
    return rec.curve()
