"""The registered simulator problems: built through the emittance problem factory, with their optima."""

from __future__ import annotations

import pytest
import torch
from multipoint_emittance.simulator.problems import make_facet2_sim, make_lcls_nn, make_lcls_sim


@pytest.mark.parametrize(
    "factory, name",
    [
        (make_lcls_sim, "emittance-lcls-sim"),
        (make_facet2_sim, "emittance-facet2-sim"),
        (make_lcls_nn, "emittance-lcls-nn"),
    ],
)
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


def test_beam_matrix_features_span_the_simulated_scan_exactly():
    # sigma^2 at the wire is linear in the beam matrix at the quad entrance: three settings fix the three
    # elements, which then predict every other setting (the simulator's slices share one energy at the quad)
    problem = make_lcls_sim(observable="sigma2", relative_noise=0.1)
    gen = torch.Generator().manual_seed(0)
    controls = problem.domain.random(4, generator=gen)[:, :3]
    q = torch.linspace(-8.0, 2.0, 9, dtype=torch.float64)
    phi = problem.measurement_features(q.unsqueeze(-1))  # (9, 2, 3)
    for c in controls:
        sizes2 = problem.source.true_sizes(c.expand(9, 3), q) ** 2  # (9, 2)
        for plane in range(2):
            s = torch.linalg.solve(phi[[0, 4, 8], plane], sizes2[[0, 4, 8], plane])
            pred = phi[:, plane] @ s
            torch.testing.assert_close(pred, sizes2[:, plane], rtol=1e-9, atol=0)
            # and the beam matrix is physical: its determinant is (geometric emittance)^2 > 0
            assert s[0] * s[2] - s[1] ** 2 > 0


@pytest.mark.parametrize(
    "observable, relative, absolute", [("sigma", 0.1, None), ("sigma2", 0.2, None), ("log_sigma", None, 0.1)]
)
def test_known_relative_noise_becomes_each_observables_noise(observable, relative, absolute):
    problem = make_lcls_sim(observable=observable, relative_noise=0.1)
    if relative is None:
        assert problem.relative_noise_std is None
    else:
        torch.testing.assert_close(problem.relative_noise_std, torch.full((2,), relative, dtype=torch.float64))
    if absolute is None:
        assert problem.noise_std is None
    else:
        torch.testing.assert_close(problem.noise_std, torch.full((2,), absolute, dtype=torch.float64))
    assert (problem.measurement_features is not None) == (observable == "sigma2")
