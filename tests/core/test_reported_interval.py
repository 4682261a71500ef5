"""The estimate's reported interval (``Estimate.interval``): the mean +- 2 std of the model pooled with its
rougher alternatives (``BAXConfig.interval_roughness``), against independent oracles.

- a rougher alternative is the fitted GP with scaled lengthscales conditioned on the same data: its posterior
  equals botorch's posterior of the same gpytorch model with those lengthscales set;
- the leave-one-out log density that compares such models equals the posterior of the GP refactorised without
  each point;
- the interval is the mean +- 2 std of the equal-weight mixture of the members, each member's statistics those
  of its own samples recomputed here; an empty list leaves the model's own mean +- 2 std.
"""

import math

import pytest
import torch
from test_estimate_spread import Smooth, fitted

from multipoint import JointDomain, control, measurement
from multipoint.common.seeding import SeedStream, step_seed
from multipoint.model.gp_state import ExactGPState
from multipoint.model.observable import ObservableModel
from multipoint.model.samples import PathwiseSamples
from multipoint.optimiser.bax import BAXConfig, MultipointBAX


def smooth(X):
    return torch.stack([torch.sin(3 * X[:, 0]) + 0.5 * X[:, 1] ** 2, torch.cos(2 * X[:, 0] + X[:, 1])], -1)


@pytest.fixture
def fitted_model():
    domain = JointDomain([control("a", 0.0, 2.0), measurement("b", -1.0, 1.0)])
    X = domain.sobol(30, seed=1)
    gen = torch.Generator().manual_seed(1)
    Y = smooth(X) + 0.02 * torch.randn(30, 2, generator=gen, dtype=torch.float64)
    return domain, ObservableModel(domain, 2).fit(X, Y)


@pytest.mark.parametrize("control_factor, measurement_factor", [(0.5, 1.0), (1.0, 0.6), (0.3, 0.7)])
def test_a_rougher_alternative_is_botorchs_posterior_with_those_lengthscales(
    fitted_model, control_factor, measurement_factor
):
    domain, model = fitted_model
    rough = model.with_scaled_lengthscales(control_factor, measurement_factor)
    Xt = domain.sobol(40, seed=5)
    mu, var = rough.posterior(Xt)
    for j, (gp, st) in enumerate(zip(model.gpytorch_models, model.states)):
        scale = torch.tensor([control_factor, measurement_factor], dtype=torch.float64)  # columns: a (control), b
        with torch.no_grad():
            gp.covar_module.base_kernel.lengthscale = st.lengthscale * scale
            post = gp.posterior(domain.to_unit(Xt))
        # to the jitter both add to the kernel matrix (1e-8 of the scale; values of order 1)
        torch.testing.assert_close(mu[:, j], st.y_mean + st.y_std * post.mean[:, 0], rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(var[:, j], post.variance[:, 0] * st.y_std**2, rtol=1e-3, atol=1e-8)
    # the fitted model itself is untouched
    assert torch.equal(model.states[0].lengthscale, model.gpytorch_models[0].covar_module.base_kernel.lengthscale[0])


def test_a_rougher_alternative_keeps_the_data_noise_and_scale(fitted_model):
    _, model = fitted_model
    rough = model.with_scaled_lengthscales(0.5)
    for a, b in zip(model.states, rough.states):
        assert torch.equal(a.U, b.U) and torch.equal(a.y, b.y)
        assert (a.noise, a.outputscale, a.mean, a.y_mean, a.y_std) == (
            b.noise,
            b.outputscale,
            b.mean,
            b.y_mean,
            b.y_std,
        )
        torch.testing.assert_close(b.lengthscale, a.lengthscale * torch.tensor([0.5, 1.0], dtype=torch.float64))


@pytest.mark.parametrize("factor", [0.0, -1.0, math.nan])
def test_a_lengthscale_factor_must_be_positive(fitted_model, factor):
    _, model = fitted_model
    with pytest.raises(ValueError, match=r"control_factor=.*expected a positive lengthscale factor"):
        model.with_scaled_lengthscales(factor)


def test_the_leave_one_out_density_is_the_posterior_without_each_point():
    gen = torch.Generator().manual_seed(0)
    U = torch.rand(15, 2, generator=gen, dtype=torch.float64)
    y = torch.sin(5 * U[:, 0]) + 0.1 * torch.randn(15, generator=gen, dtype=torch.float64)
    ls, noise = torch.tensor([0.3, 0.5], dtype=torch.float64), 0.01
    state = ExactGPState.build("rbf", ls, 1.0, noise, 0.1, U, y, 0.0, 1.0)
    loo = state.loo_log_density()
    for i in range(15):
        keep = [j for j in range(15) if j != i]
        without = ExactGPState.build("rbf", ls, 1.0, noise, 0.1, U[keep], y[keep], 0.0, 1.0)
        m, v = without.posterior(U[i : i + 1])
        v = float(v) + noise
        expected = -0.5 * (math.log(2 * math.pi * v) + float(y[i] - m) ** 2 / v)
        assert float(loo[i]) == pytest.approx(expected, abs=1e-5)  # the state's jitter, 1e-8 of the scale


def test_the_interval_pools_the_model_and_its_rougher_alternative():
    problem = Smooth(1.0, 0.3)
    config = BAXConfig(n_initial=5, n_samples=64, seed=3, model={"noise": "fixed"}, interval_roughness=[0.5])
    bax = fitted(problem, 30, seed=3, config=config)
    est = bax.estimate()
    assert est.interval is not None and est.interval_members is not None
    (member,) = est.interval_members
    # the member recomputed: the model's rougher copy, drawn with the seed of the step's own samples
    rough = PathwiseSamples(
        bax.model.with_scaled_lengthscales(0.5),
        64,
        config.n_features,
        seed=step_seed(3, 30, SeedStream.POSTERIOR_SAMPLES),
        grid_precision=config.grid_precision,
    )
    with torch.no_grad():
        vals = problem.virtual_objective.evaluate(rough, est.controls.reshape(1, -1))[:, 0]
    assert member["factor"] == 0.5 and member["n_valid"] == 64
    assert member["mean"] == pytest.approx(float(vals.mean()), rel=1e-12)
    assert member["std"] == pytest.approx(float(vals.std()), rel=1e-12)
    # the equal-weight mixture of two members: its mean and variance by the law of total variance
    centre = (est.objective_mean + member["mean"]) / 2
    var = (est.objective_std**2 + member["std"] ** 2) / 2 + ((est.objective_mean - member["mean"]) / 2) ** 2
    assert est.interval == pytest.approx((centre - 2 * math.sqrt(var), centre + 2 * math.sqrt(var)), rel=1e-12)
    assert est.bounds == est.interval
    # a rougher prior with the same data is less sure of a linear functional of the observable
    assert member["std"] > est.objective_std


def test_no_alternatives_leave_the_models_own_two_std():
    problem = Smooth(1.0, 0.3)
    config = BAXConfig(n_initial=5, n_samples=32, seed=4, model={"noise": "fixed"}, interval_roughness=[])
    est = fitted(problem, 20, seed=4, config=config).estimate()
    assert est.interval_members == []
    assert est.interval == pytest.approx(
        (est.objective_mean - 2 * est.objective_std, est.objective_mean + 2 * est.objective_std), rel=1e-12
    )


@pytest.mark.parametrize("factors", [[1.0], [0.5, 0.0], [-0.2], [2.0]])
def test_roughness_factors_outside_zero_one_are_refused(factors):
    with pytest.raises(
        ValueError, match=r"interval_roughness=.*outside \(0, 1\); expected lengthscale factors below 1"
    ):
        BAXConfig(interval_roughness=factors)


def test_the_interval_is_recorded_and_reported(tmp_path):
    from multipoint.record.store import RunRecord, read_jsonl
    from multipoint.views.report import RunData, summary_markdown

    problem = Smooth(1.0, 0.3)
    bax = MultipointBAX.for_problem(problem, BAXConfig(n_initial=5, n_samples=16, n_features=256, seed=5))
    result = bax.run(problem, 8, sinks=[RunRecord(tmp_path)], estimate_every=1)
    lines = read_jsonl(tmp_path / "estimates.jsonl")
    final = [line for line in lines if line["final"]][-1]
    assert final["interval"] == pytest.approx(list(result.estimate.interval), rel=1e-12)
    # every estimate of the run carries one, and it holds the model's own mean
    assert all(line["interval"][0] <= line["objective_mean"] <= line["interval"][1] for line in lines)
    text = summary_markdown(RunData(tmp_path))
    lo, hi = result.estimate.interval
    assert f"Reported interval: [{lo:.6g}, {hi:.6g}]" in text
