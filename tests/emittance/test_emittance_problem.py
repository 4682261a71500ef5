"""The emittance problem: domain, measure, machine-side query, ground truth, bad bindings."""

import pytest
import torch
from multipoint_emittance.analytic import AnalyticBeam
from multipoint_emittance.problem import make_emittance_problem

from multipoint.contract.domain import control


def _problem(ws02, **kw):
    src = AnalyticBeam(ws02.optics(), noise=kw.pop("noise", 0.0), seed=1)
    return make_emittance_problem(ws02, src, controls=[control("u1", -2, 2), control("u2", -2, 2)], **kw), src


def test_domain_and_measure(ws02):
    p, src = _problem(ws02, observable="sigma")
    assert p.domain.names == ("u1", "u2", "Q525") and p.domain.measurement_bounds.tolist() == [[-8.0], [2.0]]
    X = p.domain.sobol(5)
    m = p.measure(X)
    assert torch.allclose(m.values, src.true_sizes(X[:, :2], X[:, 2]))
    p2, _ = _problem(ws02)  # the default observable: sizes squared
    assert p2.observable_names == ("sigma_x^2", "sigma_y^2")
    assert torch.allclose(p2.measure(X).values, m.values**2)


def test_query_objective_runs_the_adaptive_scan(ws02):
    p, src = _problem(ws02)
    c = torch.tensor([0.5, -0.5], dtype=torch.float64)
    q = p.query_objective(c)
    assert q.reason is None and 15 <= q.n_measurements <= 22
    assert q.value == pytest.approx(float(src.true_emittance(c)), rel=1e-9)
    assert q.points.shape == (q.n_measurements, 3) and torch.all(q.points[:, :2] == c)


def test_true_objective_and_optimum(ws02):
    p, src = _problem(ws02)
    C = p.domain.sobol_controls(16)
    assert torch.allclose(p.true_objective(C), src.true_emittance(C))
    assert p.optimum.value == pytest.approx(float(p.true_objective(p.optimum.controls.unsqueeze(0))))
    pb, _ = _problem(ws02, objective="emittance_bmag")
    assert pb.optimum is None and (pb.true_objective(C) >= p.true_objective(C) - 1e-18).all()  # bmag >= 1


def test_beamline_controls_and_mismatch(ws02):
    src = AnalyticBeam(ws02.optics(), control_names=("SOL1", "CQ1"), centre=(0.47, 0.0), width=(0.01, 0.01))
    p = make_emittance_problem("lcls-ws02", src)
    assert p.domain.control_bounds.tolist() == [[0.46, -0.015], [0.485, 0.015]]
    with pytest.raises(ValueError, match=r"source.control_names=\('SOL1', 'CQ1'\): expected \('CQ1', 'SOL1'\)"):
        make_emittance_problem("lcls-ws02", src, controls=["CQ1", "SOL1"])
    with pytest.raises(ValueError, match="'XQ9' is not a control of beamline 'lcls-ws02'"):
        make_emittance_problem("lcls-ws02", src, controls=["XQ9", "SOL1"])


def test_the_noise_model_takes_the_sources_relative_error_else_the_default(ws02):
    from multipoint_emittance.problem import DEFAULT_RELATIVE_NOISE

    p, _ = _problem(ws02, noise=0.03)  # the source knows its 3% size error: 6% on sigma^2
    torch.testing.assert_close(p.relative_noise_std, torch.full((2,), 0.06, dtype=torch.float64))
    p, _ = _problem(ws02, noise=0.0)  # a source that does not know: the default assumption
    torch.testing.assert_close(p.relative_noise_std, torch.full((2,), 2 * DEFAULT_RELATIVE_NOISE, dtype=torch.float64))
    p, _ = _problem(ws02, noise=0.03, relative_noise=0.05, observable="sigma")  # the caller's figure wins
    torch.testing.assert_close(p.relative_noise_std, torch.full((2,), 0.05, dtype=torch.float64))
    with pytest.raises(ValueError, match=r"relative_noise=-0.1: expected a positive relative error"):
        _problem(ws02, relative_noise=-0.1)


def test_the_problem_declares_what_its_source_is(ws02):
    from multipoint_emittance.problem import DEFAULT_RELATIVE_NOISE
    from multipoint_emittance.source import BeamSizes

    class Machine:
        """A source that is neither simulated nor knows the truth, as a machine adapter."""

        control_names = ("u1", "u2")

        def beam_sizes(self, controls, quad_kg):
            return BeamSizes(torch.full((controls.shape[0], 2), 1e-4, dtype=torch.float64))

    controls = [control("u1", -2, 2), control("u2", -2, 2)]
    sim = make_emittance_problem(ws02, AnalyticBeam(ws02.optics(), noise=0.05, seed=8), controls=controls)
    caps = sim.capabilities
    assert caps.true_objective and caps.optimum is not None and caps.noise_seed == 8
    torch.testing.assert_close(caps.relative_noise_std, torch.full((2,), 0.1, dtype=torch.float64))  # 2 x 5%
    assert caps.measurement_features is not None  # sigma^2 is linear in the beam matrix
    live = make_emittance_problem(ws02, Machine(), controls=controls)
    caps = live.capabilities
    assert not caps.true_objective and caps.optimum is None and caps.noise_seed is None
    torch.testing.assert_close(
        caps.relative_noise_std, torch.full((2,), 2 * DEFAULT_RELATIVE_NOISE, dtype=torch.float64)
    )
    with pytest.raises(NotImplementedError, match="no true_beam_matrices"):
        live.true_objective(torch.zeros(1, 2))
    assert live.measure(torch.zeros(1, 3, dtype=torch.float64)).values.shape == (1, 2)  # no context needed


def test_the_emittance_minimisers_refinement_moves_at_most_a_twentieth_of_the_box_per_round():
    """The emittance objective's minimiser is the core's but for max_step 0.05 (the core's 0.25 sent posterior
    samples' minimisers to the box's edge): by default, through a partial override by name, and on the
    registered problems; a core MinimiserConfig given explicitly is kept as given."""
    from multipoint_emittance.virtual_emittance import EmittanceMinimiserConfig, VirtualEmittance

    from multipoint.contract.registry import make_problem
    from multipoint.contract.virtual import MinimiserConfig

    assert EmittanceMinimiserConfig().max_step == 0.05 and MinimiserConfig().max_step == 0.25
    core = MinimiserConfig().model_dump()
    assert {k: v for k, v in EmittanceMinimiserConfig().model_dump().items() if k != "max_step"} == {
        k: v for k, v in core.items() if k != "max_step"
    }
    problem = make_problem("emittance-lcls-sim", minimiser={"n_candidates": 64})
    assert problem.virtual_objective.minimiser.max_step == 0.05
    assert problem.virtual_objective.minimiser.n_candidates == 64
    assert make_problem("emittance-lcls-nn").virtual_objective.minimiser.max_step == 0.05
    vo = problem.virtual_objective
    kept = VirtualEmittance(vo.domain, vo.optics, minimiser=MinimiserConfig(max_step=0.3))
    assert kept.minimiser.max_step == 0.3
