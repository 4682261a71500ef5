"""Declared capabilities: a problem says what it offers, the core reads that and probes nothing."""

from __future__ import annotations

import pytest
import torch

from multipoint import (
    Capabilities,
    JointDomain,
    KnownOptimum,
    Measurements,
    MultipointProblem,
    ScanObjective,
    control,
    measurement,
)
from multipoint.baselines.curve import CurveRecorder
from multipoint.contract.problem import ObjectiveQuery
from multipoint.optimiser.bax import MultipointBAX


class Bowl(MultipointProblem):
    """A noiseless bowl with a true_objective method; what it declares is up to each test."""

    name = "bowl"

    def __init__(self, **declared):
        self.domain = JointDomain([control("x", -1, 1), measurement("z", -1, 1)])
        self.observable_names = ("y",)
        self.virtual_objective = ScanObjective(self.domain, lambda z, y: y[..., 0].amin(-1), points_per_dim=5)
        self.capabilities = Capabilities(**declared)
        self.truth_calls = 0

    def measure(self, points, context):
        return Measurements((points[:, :1] - 0.2) ** 2 + points[:, 1:] ** 2)

    def true_objective(self, controls):
        self.truth_calls += 1
        return (torch.as_tensor(controls, dtype=torch.float64)[:, 0] - 0.2) ** 2


def test_capabilities_are_checked_and_default_to_nothing_offered():
    caps = Capabilities()
    assert caps.optimum is None and not caps.true_objective and caps.noise_std is None and caps.noise_seed is None
    assert Capabilities(noise_std=[0.1, 0.2]).noise_std.dtype == torch.float64
    with pytest.raises(ValueError, match=r"Capabilities.noise_std: \[\[0.1\]\], expected \(m,\) finite values"):
        Capabilities(noise_std=[[0.1]])
    with pytest.raises(ValueError, match="relative_noise_std: \\[-0.1\\]"):
        Capabilities(relative_noise_std=[-0.1])
    with pytest.raises(TypeError, match="optimum: tuple, expected a KnownOptimum"):
        Capabilities(optimum=((0.2,), 0.0))
    with pytest.raises(TypeError, match="noise_seed: 1.5"):
        Capabilities(noise_seed=1.5)


def test_the_attributes_of_a_problem_read_and_set_its_declaration():
    a, b = Bowl(), Bowl()
    a.optimum = KnownOptimum(torch.tensor([0.2], dtype=torch.float64), 0.0)
    a.noise_std = torch.tensor([0.01], dtype=torch.float64)
    assert a.capabilities.optimum is a.optimum and float(a.capabilities.noise_std[0]) == 0.01
    assert b.optimum is None and b.capabilities.noise_std is None  # one problem's declaration is its own
    assert MultipointProblem.capabilities.optimum is None


def test_the_optimiser_takes_the_declared_noise_and_features(monkeypatch):
    import multipoint.optimiser.bax as bax_module

    given = {}

    class Recorder:  # stands in for the model: what the optimiser hands it is what the problem declared
        def __init__(self, domain, m, config, noise_std, relative_noise, measurement_features, quadratic_controls):
            given.update(
                noise_std=noise_std,
                relative_noise=relative_noise,
                features=measurement_features,
                quadratic=quadratic_controls,
            )

    monkeypatch.setattr(bax_module, "ObservableModel", Recorder)
    features = lambda z: torch.stack([torch.ones_like(z[..., 0]), z[..., 0]], -1).unsqueeze(-2)  # noqa: E731
    MultipointBAX.for_problem(
        Bowl(noise_std=[0.05], relative_noise_std=[0.1], measurement_features=features, quadratic_controls=("x",))
    )
    assert given["noise_std"].tolist() == [0.05] and given["relative_noise"].tolist() == [0.1]
    assert given["features"] is features and given["quadratic"] == ("x",)
    MultipointBAX.for_problem(Bowl())
    assert given == dict(noise_std=None, relative_noise=None, features=None, quadratic=())


def test_declared_quadratic_controls_choose_the_model_and_extrapolate_the_bowl():
    """The bowl is (x - 0.2)^2 + z^2, exactly quadratic in x. Declared so, the default model (measurement_kernel
    'auto') is quadratic in x and continues the bowl beyond the data; undeclared it is the stationary GP, whose
    mean reverts to the data's mean there. Oracle: the closed form at x = 1, fitted on 30 points at x <= 0.3."""
    from multipoint.model.model_config import ModelConfig

    with pytest.raises(ValueError, match=r"quadratic_controls: 'x', expected a tuple of distinct control names"):
        Capabilities(quadratic_controls="x")
    with pytest.raises(ValueError, match=r"quadratic_controls: \('x', 'x'\)"):
        Capabilities(quadratic_controls=("x", "x"))
    assert ModelConfig().for_problem(()).measurement_kernel == "stationary"
    assert ModelConfig().for_problem(["x"]).quadratic_controls == ["x"]
    assert ModelConfig(measurement_kernel="stationary").for_problem(["x"]).measurement_kernel == "stationary"
    assert ModelConfig(quadratic_controls=["w"]).for_problem(["x"]).quadratic_controls == ["w"]  # the config's win

    g = torch.Generator().manual_seed(0)
    X = torch.stack(
        [
            torch.rand(30, generator=g, dtype=torch.float64) * 1.3 - 1.0,
            torch.rand(30, generator=g, dtype=torch.float64) * 2 - 1,
        ],
        -1,
    )
    far = torch.tensor([[1.0, 0.0], [1.0, 0.5]], dtype=torch.float64)
    truth = ((far[:, 0] - 0.2) ** 2 + far[:, 1] ** 2).tolist()
    errors = {}
    for declared in ((), ("x",)):
        problem = Bowl(quadratic_controls=declared)
        bax = MultipointBAX.for_problem(problem)
        expected = "quadratic_controls" if declared else "stationary"
        assert bax.model.config.measurement_kernel == expected
        bax.observe(X, problem.measure(X, problem.own_context).values)
        bax.fit()
        mean = bax.model.posterior(far)[0][:, 0]
        errors[declared] = max(abs(float(m) - t) for m, t in zip(mean, truth))
    assert errors[("x",)] < 0.02 < 0.1 < errors[()]


def test_a_true_objective_is_used_only_where_it_is_declared():
    for declared, calls in ((False, 0), (True, 1)):
        problem = Bowl(true_objective=declared)
        recorder = CurveRecorder(problem)
        x = torch.tensor([0.5], dtype=torch.float64)
        recorder.add(x, ObjectiveQuery(0.09, 5, torch.zeros(5, 2), torch.zeros(5, 1)), True, None)
        curve = recorder.curve()
        assert problem.truth_calls == calls
        assert (float(curve.best_true[0]) == pytest.approx(0.09)) if declared else torch.isnan(curve.best_true).all()


def test_extra_truths_are_named_checked_and_looked_up():
    from multipoint import NamedTruth

    opt = KnownOptimum(torch.tensor([0.0], dtype=torch.float64), 0.0)
    other = NamedTruth(
        "other-bowl", lambda c: torch.as_tensor(c, dtype=torch.float64)[:, 0] ** 2, opt, "x^2, the bowl centred at 0"
    )
    problem = Bowl(extra_truths=[other])
    assert problem.capabilities.extra_truths == (other,)  # a list becomes a tuple: the declaration is frozen
    assert problem.extra_truth("other-bowl") is other
    assert problem.extra_truth("other-bowl").objective(torch.tensor([[0.5]])).tolist() == [0.25]
    with pytest.raises(KeyError, match=r"no extra truth 'network'; it has \['other-bowl'\]"):
        problem.extra_truth("network")
    assert Capabilities().extra_truths == () and Bowl().capabilities.extra_truths == ()
    with pytest.raises(ValueError, match=r"names \['other-bowl', 'other-bowl'\], expected each once"):
        Capabilities(extra_truths=(other, other))
    with pytest.raises(TypeError, match="holds a tuple, expected NamedTruth"):
        Capabilities(extra_truths=[("network", len, opt, "?")])
    with pytest.raises(ValueError, match=r"NamedTruth.name='Network truth': expected 1-32 characters"):
        NamedTruth("Network truth", len, opt, "words")
    with pytest.raises(TypeError, match="optimum is a float, expected a KnownOptimum"):
        NamedTruth("network", len, 0.5, "words")
    with pytest.raises(ValueError, match="definition=' ', expected words"):
        NamedTruth("network", len, opt, " ")
