"""The runner-up mode of the model's fit and its place in the estimate's interval, against independent oracles.

- the evidence of a frozen GP (``ExactGPState.log_marginal_likelihood``) is torch's multivariate normal density
  of the targets under the GP's prior covariance plus noise;
- a restart from the priors keeps the better of the two fits; the runner-up is the other one: its lengthscales
  are those of the warm fit made alone (no restart) or of the cold fit from the priors made alone, whichever the
  model did not keep, and its gap is the difference of the two evidences on the current data;
- the interval pools the runner-up and its own rougher copy with the model and its rougher copy while the gap is
  within ``interval_runner_up_gap``: the mixture's mean +- 2 std recomputed here from the members; beyond it the
  member is listed and left out;
- the runner-up travels in the warm-start state a record keeps: a model resumed from it has the same runner-up.
"""

import math

import pytest
import torch
from test_estimate_spread import Smooth, fitted

from multipoint import JointDomain, control, measurement
from multipoint.model.gp_state import ExactGPState
from multipoint.model.observable import ModelConfig, ObservableModel
from multipoint.optimiser.bax import BAXConfig


def test_the_evidence_is_the_gaussian_density_of_the_targets():
    gen = torch.Generator().manual_seed(2)
    U = torch.rand(25, 3, generator=gen, dtype=torch.float64)
    y = torch.sin(4 * U[:, 0]) * U[:, 1] + 0.05 * torch.randn(25, generator=gen, dtype=torch.float64)
    noise = 0.01 + 0.02 * torch.rand(25, generator=gen, dtype=torch.float64)  # per point, as relative noise gives
    state = ExactGPState.build(
        "matern52", torch.tensor([0.3, 0.6, 2.0], dtype=torch.float64), 0.8, noise, 0.2, U, y, 0.0, 1.0
    )
    cov = state.k(U, U) + torch.diag(noise + 1e-8 * 0.8)  # the state's jitter
    expected = torch.distributions.MultivariateNormal(torch.full((25,), 0.2, dtype=torch.float64), cov).log_prob(y)
    assert state.log_marginal_likelihood() == pytest.approx(float(expected), rel=1e-10)


def _two_mode_data():
    """A line in z that moves with the control, measured at 20 scattered joint points: the data a restart from the
    priors may read otherwise than the warm fit."""
    domain = JointDomain([control("a", -1.0, 1.0), control("b", -1.0, 1.0), measurement("z", -3.0, 3.0)])
    X = domain.sobol(20, seed=4)
    centre = 0.5 + 0.6 * X[:, 0] - 0.4 * X[:, 1]
    gen = torch.Generator().manual_seed(4)
    y = 0.2 + 1.0 / (1 + ((X[:, 2] - centre) / 0.6) ** 2) + 0.05 * torch.randn(20, generator=gen, dtype=torch.float64)
    return domain, X, y.unsqueeze(-1)


def _warm_then(domain, X, Y, **config):
    """A model fitted to the first 19 points (cold), then to all 20 from that warm start."""
    model = ObservableModel(domain, 1, ModelConfig(noise="learned", **config))
    model.fit(X[:19], Y[:19])
    return model.fit(X, Y)


def test_no_runner_up_before_a_restart():
    domain, X, Y = _two_mode_data()
    assert (
        ObservableModel(domain, 1, ModelConfig(noise="learned")).fit(X, Y).runner_up_model() is None
    )  # cold: no restart
    assert _warm_then(domain, X, Y, restart_every=0).runner_up_model() is None  # warm without restarts


def test_the_runner_up_is_the_fit_the_restart_discarded_and_its_gap_the_evidence_difference():
    domain, X, Y = _two_mode_data()
    model = _warm_then(domain, X, Y)  # 20 points: a multiple of restart_every = 10
    warm_alone = _warm_then(domain, X, Y, restart_every=0)
    cold_alone = ObservableModel(domain, 1, ModelConfig(noise="learned")).fit(X, Y)  # the restart's own start and seed
    fits = model.fit_report[0].fits
    assert [f.start for f in fits] == ["warm", "prior"] and sum(f.kept for f in fits) == 1
    kept, other = (cold_alone, warm_alone) if fits[1].kept else (warm_alone, cold_alone)
    torch.testing.assert_close(model.states[0].lengthscale, kept.states[0].lengthscale)
    alt, gap = model.runner_up_model()
    torch.testing.assert_close(alt.states[0].lengthscale, other.states[0].lengthscale)
    assert alt.states[0].noise == pytest.approx(other.states[0].noise, rel=1e-12)
    # the gap by the oracle density of the standardised targets under each fit's hyperparameters
    s = model.states[0]

    def density(state):
        cov = state.k(s.U, s.U) + torch.diag(state.train_noise + 1e-8 * state.outputscale)
        mean = torch.full_like(s.y, state.mean)
        return float(torch.distributions.MultivariateNormal(mean, cov).log_prob(s.y))

    assert gap == pytest.approx(density(s) - density(other.states[0]), rel=1e-8, abs=1e-8)
    # the runner-up is conditioned on the model's data and leaves the model untouched
    assert torch.equal(alt.states[0].U, s.U) and torch.equal(alt.states[0].y, s.y)
    assert model.runner_up_model()[1] == gap


def _estimate(gap):
    problem = Smooth(1.0, 0.3)
    config = BAXConfig(n_initial=5, n_samples=64, seed=6, interval_runner_up_gap=gap, model={"noise": "fixed"})
    bax = fitted(problem, 29, seed=6, config=config)
    bax.fit()  # 29 points cold, then the 30th warm with its restart
    x = problem.domain.random(1, generator=torch.Generator().manual_seed(60))
    bax.observe(x, problem.measure(x, problem.own_context).values)
    return bax, bax.estimate()


def test_the_interval_pools_the_runner_up_and_its_rougher_copy_within_the_gap():
    bax, est = _estimate(math.inf)
    rough, runner_up, runner_up_rough = est.interval_members
    assert [m["kind"] for m in est.interval_members] == ["rougher", "runner-up", "runner-up rougher"]
    assert runner_up["pooled"] and runner_up["gap"] == pytest.approx(bax.model.runner_up_model()[1], rel=1e-12)
    assert runner_up_rough["factor"] == rough["factor"] == 0.25
    stats = [(est.objective_mean, est.objective_std)] + [(m["mean"], m["std"]) for m in est.interval_members]
    centre = sum(m for m, _ in stats) / 4
    spread = math.sqrt(sum(s * s + (m - centre) ** 2 for m, s in stats) / 4)
    assert est.interval == pytest.approx((centre - 2 * spread, centre + 2 * spread), rel=1e-12)
    # this data's runner-up is the model's own mode (a gap of a few thousandths of a nat): the mixture of the two
    # pairs is the mixture of one pair, to the small differences of the two fits
    _, alone = _estimate(None)
    assert est.interval == pytest.approx(alone.interval, rel=0.02)


def test_a_runner_up_beyond_the_gap_is_listed_and_left_out():
    _, pooled = _estimate(math.inf)
    gap = pooled.interval_members[1]["gap"]
    assert gap > 0  # this data's model is the better mode, by a little
    _, est = _estimate(gap / 2)
    rough, runner_up = est.interval_members  # no rougher copy of a runner-up left out
    assert not runner_up["pooled"] and runner_up["gap"] == gap and runner_up["mean"] is None  # not drawn
    centre = (est.objective_mean + rough["mean"]) / 2
    var = (est.objective_std**2 + rough["std"] ** 2) / 2 + ((est.objective_mean - rough["mean"]) / 2) ** 2
    assert est.interval == pytest.approx((centre - 2 * math.sqrt(var), centre + 2 * math.sqrt(var)), rel=1e-12)


def test_no_runner_up_member_when_the_gap_is_none():
    _, est = _estimate(None)
    assert [m["kind"] for m in est.interval_members] == ["rougher"]


def test_a_negative_gap_is_refused():
    with pytest.raises(ValueError, match="interval_runner_up_gap"):
        BAXConfig(interval_runner_up_gap=-1.0)


def test_the_runner_up_travels_with_the_warm_start_so_a_resumed_run_has_it():
    domain, X, Y = _two_mode_data()
    model = _warm_then(domain, X, Y)
    resumed = ObservableModel(domain, 1, ModelConfig(noise="learned"))
    resumed.warm_start = model.warm_start  # what the record keeps with each measurement (BAX.checkpoint)
    x = domain.sobol(21, seed=4)[20:]
    more_X, more_Y = torch.cat([X, x]), torch.cat([Y, torch.tensor([[0.3]], dtype=torch.float64)])
    model.fit(more_X, more_Y)  # 21 points: no restart in either
    resumed.fit(more_X, more_Y)
    (a, gap_a), (b, gap_b) = model.runner_up_model(), resumed.runner_up_model()
    torch.testing.assert_close(a.states[0].lengthscale, b.states[0].lengthscale, rtol=0, atol=0)
    assert gap_a == gap_b


def test_the_console_says_when_the_runner_up_is_in_the_interval(capsys):
    from multipoint.cli.main import _print_estimate

    for gap, said in ((math.inf, True), (None, False)):
        bax, est = _estimate(gap)
        _print_estimate(Smooth(1.0, 0.3), est)
        line = [x for x in capsys.readouterr().out.splitlines() if x.startswith("interval:")][0]
        assert ("and its fit's runner-up mode" in line) == said, line
