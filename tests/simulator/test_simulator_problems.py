"""The registered simulator problems: built through the emittance problem factory, with their optima."""

from __future__ import annotations

import pytest
import torch

from multipoint_emittance.simulator.problems import make_facet2_sim, make_lcls_nn, make_lcls_sim


@pytest.mark.parametrize("factory, name", [(make_lcls_sim, "emittance-lcls-sim"),
                                           (make_facet2_sim, "emittance-facet2-sim"),
                                           (make_lcls_nn, "emittance-lcls-nn")])
def test_problem_truth_and_measurement(factory, name):
    problem = factory(relative_noise=0.1, seed=4)
    assert problem.name == name
    opt = problem.optimum
    assert problem.true_objective(opt.controls[None]).item() == pytest.approx(opt.value, rel=1e-9)
    # the optimum is the best among random settings in the box
    lo, hi = problem.domain.bounds[:, list(problem.domain.control_index)]
    g = torch.Generator().manual_seed(0)
    c = lo + (hi - lo) * torch.rand(64, 3, generator=g, dtype=torch.float64)
    vals = problem.true_objective(c)
    assert bool((vals[torch.isfinite(vals)] >= opt.value * (1 - 1e-9)).all())
    m = problem.measure(torch.cat([opt.controls, torch.tensor([-3.0], dtype=torch.float64)])[None])
    assert m.values.shape == (1, 2) and m.reasons == [None]
