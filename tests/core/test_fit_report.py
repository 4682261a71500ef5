"""A GP fit that fails is recorded, not swallowed: in the model's fit report, the step and the run record.

Oracles: the closed-form modes of the lengthscale priors and the warm-start values a failed fit must keep,
gpytorch's own marginal likelihood for the loss a converged fit reports, L-BFGS-B's iteration limit.
"""

import io
import json
import math
import warnings

import pytest
import torch
from botorch.exceptions.warnings import OptimizationWarning
from botorch.optim.core import OptimizationResult, OptimizationStatus

from multipoint import JointDomain, control, measurement
from multipoint.contract.registry import make_problem
from multipoint.model.gp_fit import map_objective
from multipoint.model.observable import ModelConfig, ObservableModel
from multipoint.optimiser.acquisition import AcquisitionConfig
from multipoint.optimiser.bax import BAXConfig, MultipointBAX
from multipoint.record.store import RunRecord, read_jsonl
from multipoint.views.progress import ProgressPrinter

DOM = JointDomain([control("a", -1.0, 1.0), control("c", 0.0, 1.0), measurement("z", -2.0, 2.0)])


def data(n=15, seed=0):
    X = DOM.sobol(n, seed=seed)
    gen = torch.Generator().manual_seed(seed)
    f = (X[:, 2] - 0.8 * X[:, 0]) ** 2 * (1 + X[:, 1]) + 0.3
    return X, (f * (1 + 0.05 * torch.randn(n, generator=gen, dtype=torch.float64))).unsqueeze(-1)


def prior_mode_lengthscale(d: int) -> float:
    """The mode ``exp(mu - sigma^2)`` of the fit's LogNormal lengthscale prior (mu = sqrt 2 + log(d) / 2,
    sigma^2 = 3), where a fit from the priors starts."""
    return math.exp(math.sqrt(2.0) + 0.5 * math.log(d) - 3.0)


@pytest.mark.parametrize("structure, d", [("stationary", 3), ("quadratic", 2)])
def test_a_fit_that_raises_is_reported_and_keeps_its_start(structure, d, one_thread):
    """A real failure, no fake: an output scale at 0 (a softplus underflow, as a restart of the quadratic
    structure reached on its own) has no log prior density, and torch.distributions raises ValueError at the
    first evaluation. botorch does not retry that; before the fit report, it vanished in ``except Exception``."""
    X, Y = data()
    model = ObservableModel(DOM, 1, ModelConfig(measurement_kernel=structure, noise="learned"))
    model.warm_start = [{"covar_module.raw_outputscale": -1000.0}]  # softplus(-1000) == 0.0 in double
    with warnings.catch_warnings():
        warnings.simplefilter("error", OptimizationWarning)  # nothing of the failure escapes as a warning
        model.fit(X, Y)
    report = model.fit_report[0]
    assert (report.observable, report.n, report.status, report.converged) == (0, 15, "failed", False)
    (fit,) = report.fits
    assert fit.start == "warm" and fit.status == "failed" and fit.iterations is None and fit.loss is None
    assert fit.reason.startswith("ValueError: Expected value argument") and "LogNormalPrior" in fit.reason
    assert report.reason == "warm start: " + fit.reason
    # the starting values stay: the warm start's output scale, the prior mode elsewhere
    gp = model.gpytorch_models[0]
    assert gp.covar_module.raw_outputscale.item() == -1000.0
    stationary = gp.covar_module.base_kernel if structure == "stationary" else gp.covar_module.base_kernel.kernels[0]
    torch.testing.assert_close(
        stationary.lengthscale.reshape(-1),  # the prior holds its mode in float32
        torch.full((d,), prior_mode_lengthscale(d), dtype=torch.float64),
        rtol=1e-7,
        atol=0,
    )


def test_a_failed_warm_fit_loses_to_the_restart_instead_of_stopping_the_fit(one_thread):
    """The warm start of the test above at a restart step (20 observations): the failed warm fit's MAP
    objective cannot be evaluated either; it used to raise out of the comparison with the restart."""
    X, Y = data(20)
    model = ObservableModel(DOM, 1, ModelConfig(noise="learned", restart_every=10))
    model.warm_start = [{"covar_module.raw_outputscale": -1000.0}]
    model.fit(X, Y)
    warm, fresh = model.fit_report[0].fits
    assert (warm.start, warm.status, warm.kept) == ("warm", "failed", False)
    assert (fresh.start, fresh.status, fresh.kept) == ("prior", "converged", True)
    assert model.fit_report[0].status == "converged"  # the model in use is the restart's
    assert model.states[0].outputscale > 0.01


def _failing_scipy_fit(calls):
    """A fake of botorch's L-BFGS-B fit that fails as a line search does (no real fit fails on demand): it
    returns a FAILURE result and warns as ``fit_gpytorch_mll_scipy`` then does; botorch's own retry policy
    (5 attempts, the later ones from prior draws, then ModelFittingError) runs for real."""

    def fit(mll, closure=None, **kwargs):
        calls.append(kwargs)
        warnings.warn(
            "`scipy_minimize` terminated with status OptimizationStatus.FAILURE, displaying original "
            "message from `scipy.optimize.minimize`: ABNORMAL_TERMINATION_IN_LNSRCH",
            OptimizationWarning,
        )
        return OptimizationResult(
            step=3, fval=float("nan"), status=OptimizationStatus.FAILURE, message="ABNORMAL_TERMINATION_IN_LNSRCH"
        )

    return fit


def test_a_fit_whose_attempts_all_fail_keeps_the_warm_start(monkeypatch, one_thread):
    X, Y = data(16)
    model = ObservableModel(DOM, 1, ModelConfig(noise="learned")).fit(X[:15], Y[:15])
    assert model.fit_report[0].status == "converged"
    start = {k: torch.tensor(v, dtype=torch.float64) for k, v in model.warm_start[0].items()}
    calls = []
    monkeypatch.setattr("botorch.optim.fit.fit_gpytorch_mll_scipy", _failing_scipy_fit(calls))
    with warnings.catch_warnings():
        warnings.simplefilter("error", OptimizationWarning)
        model.fit(X, Y)
    assert len(calls) == 5 and calls[0]["options"] == {"maxiter": 200, "ftol": 1e-5}  # the config's settings
    (fit,) = model.fit_report[0].fits
    assert (fit.start, fit.status, fit.attempts) == ("warm", "failed", 5)
    assert fit.reason.startswith("ModelFittingError: All attempts to fit the model have failed.")
    assert "; attempt 1: FAILURE: ABNORMAL_TERMINATION_IN_LNSRCH; attempt 2: " in fit.reason
    assert "attempt 5:" in fit.reason
    for name, p in model.gpytorch_models[0].named_parameters():  # rolled back to the warm start
        torch.testing.assert_close(p.detach(), start[name].to(p), rtol=0, atol=0)


def test_a_fit_at_the_iteration_limit_is_reported_as_stopped(one_thread):
    X, Y = data()
    model = ObservableModel(DOM, 1, ModelConfig(noise="learned", fit_maxiter=1)).fit(X, Y)
    (fit,) = model.fit_report[0].fits
    assert (fit.start, fit.status, fit.iterations, fit.attempts) == ("prior", "stopped", 1, 1)
    assert "ITERATIONS REACHED LIMIT" in fit.reason.upper()
    assert model.fit_report[0].status == "stopped"


@pytest.mark.parametrize("structure", ["stationary", "polynomial"])
def test_a_converged_fit_reports_the_map_loss_it_reached(structure, one_thread):
    X, Y = data(30)
    model = ObservableModel(DOM, 1, ModelConfig(measurement_kernel=structure, noise="learned")).fit(X, Y)
    (fit,) = model.fit_report[0].fits
    assert fit.status == "converged" and fit.iterations >= 1
    assert fit.reason.startswith("CONVERGENCE")
    # a retry is said too (the polynomial one's first attempt fails here: a line search into a bad point)
    assert ("; attempt 1: " in fit.reason) == (fit.attempts > 1)
    # the loss L-BFGS-B ended at (the plain-torch one for the stationary structure) is gpytorch's own
    # negative MAP objective per point at the fitted values
    assert fit.loss == pytest.approx(-map_objective(model.gpytorch_models[0]), rel=1e-9, abs=1e-12)


def test_restarts_and_the_second_pass_of_relative_noise_are_each_reported(one_thread):
    X, Y = data(20)
    model = ObservableModel(DOM, 1, ModelConfig(noise="relative", relative_noise=[0.05], restart_every=10))
    model.fit(X[:19], Y[:19]).fit(X, Y)  # 20 observations, warm: a restart from the priors too
    fits = model.fit_report[0].fits
    assert [f.start for f in fits] == ["warm", "prior", "refit"]
    assert sorted(f.kept for f in fits[:2]) == [False, True] and fits[2].kept  # the better of the two is kept


def test_a_failed_fit_is_in_the_step_the_record_and_the_console(monkeypatch, tmp_path, one_thread):
    problem = make_problem("toy-parabola", seed=1)
    config = BAXConfig(
        seed=1,
        n_initial=4,
        n_samples=4,
        n_features=64,
        acquisition=AcquisitionConfig(n_candidates=32, n_starts=1, steps=2),
    )
    bax = MultipointBAX.for_problem(problem, config)
    monkeypatch.setattr("botorch.optim.fit.fit_gpytorch_mll_scipy", _failing_scipy_fit([]))
    console = io.StringIO()
    bax.run(problem, 6, sinks=[RunRecord(tmp_path), ProgressPrinter(6, problem.domain.control_names, console, False)])
    assert bax.last_step.fit_report[0].status == "failed"
    rows = read_jsonl(tmp_path / "steps.jsonl")
    assert [r["fit"] is None for r in rows] == [True] * 4 + [False] * 2  # no fit during the initial design
    (fit,) = rows[-1]["fit"]
    assert fit["observable"] == problem.observable_names[0] and fit["status"] == "failed"
    assert fit["reason"].startswith("warm start: ModelFittingError") and fit["fits"][0]["attempts"] == 5
    json.dumps(rows)  # the record stays plain JSON
    lines = console.getvalue().splitlines()
    assert sum(f"FIT FAILED for {problem.observable_names[0]}" in ln for ln in lines) == 2, lines


def test_a_warm_fit_of_relative_noise_is_one_fit_whose_noise_follows_the_fitted_values(one_thread):
    """Between restarts a warm fit of relative noise takes the noise from the warm start's posterior mean and
    fits once; the noise it ends with is still the relative noise of (close to) its own fitted values."""
    X, Y = data(23)
    model = ObservableModel(DOM, 1, ModelConfig(noise="relative", relative_noise=[0.05], restart_every=10))
    model.fit(X[:22], Y[:22]).fit(X, Y)  # 23 observations: no restart
    (fit,) = model.fit_report[0].fits
    assert fit.start == "warm" and fit.status == "converged" and fit.iterations >= 1
    gp, st = model.gpytorch_models[0], model.states[0]
    with torch.no_grad():
        fitted = st.y_mean + st.y_std * gp.posterior(st.U).mean.reshape(-1)
    expected = (0.05 * fitted / st.y_std) ** 2  # the oracle: 5% of the model's own values, standardised
    assert ((st.train_noise / expected - 1).abs() < 0.1).all()
