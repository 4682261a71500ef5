"""Multipoint-BAX end to end: known optima on the toys, beats a full-scan optimiser, seeded, pluggable."""

import math
import subprocess
import sys
import textwrap

import pytest
import torch
from small_bax import small_config

from multipoint import JointDomain, Measurements, MultipointProblem, ScanObjective, control, measurement
from multipoint.baselines import NelderMeadConfig, run_nelder_mead
from multipoint.contract.registry import UnknownProblemError, available_problems, make_problem
from multipoint.contract.virtual import VirtualObjective
from multipoint.optimiser.bax import BAXConfig, MultipointBAX

BUDGET = 80


def true_ratio(problem, controls):
    return float(problem.true_objective(controls.reshape(1, -1))[0] / problem.optimum.value)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["toy-parabola", "toy-resonance"])
def test_bax_within_5_percent_of_the_known_optimum_and_beats_a_full_scan_optimiser(name, one_thread):
    """Over five seeds (one run's final estimate varies with its noise draw and, in the last bits, with the
    CPU's float kernels: on toy-parabola seeds 0-6 it ends 1.002-1.096 above the optimum, on an AMD EPYC
    seeds 0-2 gave 1.052, 1.004, 1.062), the median is within 5% and no run is far off."""
    bax_ratios, nm_ratios = [], []
    for seed in range(5):
        problem = make_problem(name, seed=seed)
        bax = MultipointBAX.for_problem(problem, BAXConfig(seed=seed))
        result = bax.run(problem, BUDGET, estimate_every=10**6)
        assert result.X.shape == (BUDGET, problem.domain.d)
        bax_ratios.append(true_ratio(problem, result.estimate.controls))
        # the same budget spent by Nelder-Mead on full scans (one scan = many measurements per query)
        nm = run_nelder_mead(make_problem(name, seed=seed), BUDGET, NelderMeadConfig(seed=seed))
        nm_ratios.append(float(nm.best_true[-1] / problem.optimum.value))
        assert int(nm.measurements[-1]) <= BUDGET + problem.virtual_objective.grid.shape[0]
    bax_median, nm_median = sorted(bax_ratios)[2], sorted(nm_ratios)[2]
    assert bax_median <= 1.05 and max(bax_ratios) <= 1.15, bax_ratios
    assert bax_median < 1 + 0.5 * (nm_median - 1), (bax_ratios, nm_ratios)  # at least twice as close


def test_same_seed_same_run(one_thread):
    runs = []
    for _ in range(2):
        problem = make_problem("toy-parabola", seed=4)
        bax = MultipointBAX.for_problem(problem, small_config(4))
        runs.append(bax.run(problem, 12, estimate_every=10**6))
    torch.testing.assert_close(runs[0].X, runs[1].X, rtol=0, atol=0)
    torch.testing.assert_close(runs[0].estimate.controls, runs[1].estimate.controls, rtol=0, atol=0)
    other = MultipointBAX.for_problem(make_problem("toy-parabola", seed=4), small_config(5))
    assert not torch.equal(other.run(make_problem("toy-parabola", seed=4), 12, estimate_every=10**6).X, runs[0].X)


class ThroughFocus(MultipointProblem):
    """A problem defined here, not in plugins/: a lens focus scan, spot size w(z) = sqrt(w0^2 + (t (z - f))^2).

    The objective is the smallest spot w0 from a fitted hyperbola, a function of one control (the lens
    tilt u) with its minimum w0 = 0.2 at u = 0.3. The measured spot fails (NaN) beyond |z| > 1.8.
    """

    name = "through-focus"

    def __init__(self):
        self.domain = JointDomain([control("u", -1.0, 1.0, "mrad"), measurement("z", -2.0, 2.0, "mm")])
        self.observable_names = ("spot",)
        self.virtual_objective = ScanObjective(self.domain, self.waist, points_per_dim=11)
        self.failures = 0

    @staticmethod
    def waist(z, w, weights):
        # the weighted form of the reducer contract: a setting off the camera has weight 0, on the instrument
        # (a failed measurement) and on a posterior sample (predicted to fail) alike
        z, y, r = z[..., 0], w[..., 0] ** 2, weights.sqrt()
        design = torch.stack([z * z, z, torch.ones_like(z)], -1) * r.unsqueeze(-1)
        a, b, c = torch.linalg.lstsq(design, (y * r).unsqueeze(-1)).solution[..., 0].unbind(-1)
        disc = 4 * a * c - b * b
        return torch.where(
            (a > 0) & (disc > 0),
            (disc.clamp_min(1e-30) / (4 * a.clamp_min(1e-30))).sqrt(),
            torch.full_like(a, math.nan),
        )

    def measure(self, points):
        u, z = points[:, 0], points[:, 1]
        w0 = 0.2 + (u - 0.3) ** 2
        spot = torch.sqrt(w0**2 + (1.0 * (z - 0.5 * u)) ** 2).unsqueeze(-1)
        bad = z.abs() > 1.8
        spot[bad] = math.nan
        self.failures += int(bad.sum())
        return Measurements(spot, ["spot off the camera" if b else None for b in bad.tolist()])


def test_a_problem_defined_outside_the_plugins_runs_through_the_public_api(one_thread):
    estimates = []
    for seed in range(3):  # 30 measurements with 16 samples: one run's estimate varies by about 0.15
        problem = ThroughFocus()
        bax = MultipointBAX.for_problem(problem, small_config(seed).model_copy(update={"n_samples": 16}))
        result = bax.run(problem, 30, estimate_every=10**6)
        # failed measurements are kept in the record with their reason, and skipped by the model
        failed = [r for r in result.reasons if r is not None]
        assert len(failed) == problem.failures and all(r == "spot off the camera" for r in failed)
        assert torch.isnan(result.Y).any(dim=1).sum() == problem.failures
        assert bax.model.states[0].n == 30 - problem.failures
        estimates.append(float(result.estimate.controls[0]))
    assert abs(sorted(estimates)[1] - 0.3) < 0.15, estimates  # the known optimum, by the median


def test_registry_lists_bundled_problems_and_names_unknown_ones():
    names = set(available_problems())
    assert {"toy-parabola", "toy-resonance"} <= names
    with pytest.raises(UnknownProblemError, match="'no-such' is not installed; installed problems: .*toy-parabola"):
        make_problem("no-such")


def test_a_problem_packaged_outside_this_repository_registers_by_entry_point(distribution):
    """An installed distribution (here: a dist-info on sys.path) adds a problem without touching this repo."""
    tmp_path = distribution(
        "ext-optics",
        "ext_optics",
        """
        import torch
        from multipoint import JointDomain, Measurements, MultipointProblem, ScanObjective, control, measurement

        class Cavity(MultipointProblem):
            name = "ext-cavity"
            def __init__(self, centre=0.25):
                self.centre = centre
                self.domain = JointDomain([control("g", -1, 1), measurement("f", -1, 1)])
                self.observable_names = ("power",)
                self.virtual_objective = ScanObjective(self.domain, lambda z, y: y[..., 0].amax(-1), points_per_dim=5)
            def measure(self, points):
                return Measurements((points[:, :1] - self.centre) ** 2)

        def make(**options):
            return Cavity(**options)
    """,
        {"ext-cavity": "ext_optics:make"},
    )
    code = textwrap.dedent(f"""
        import sys; sys.path.insert(0, {str(tmp_path)!r})
        from multipoint.contract.registry import make_problem
        from multipoint.cli.main import main
        p = make_problem("ext-cavity", centre=0.5)
        import torch
        print(type(p).__name__, float(p.measure(torch.tensor([[0.0, 0.1]])).values[0, 0]))
        main(["problems"])
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert lines[0] == "Cavity 0.25"
    assert any(line.startswith("ext-cavity") and "ext_optics:make" in line and "(ext-optics)" in line for line in lines)


def test_observe_validates_its_input():
    problem = make_problem("toy-parabola")
    bax = MultipointBAX.for_problem(problem)
    with pytest.raises(ValueError, match=r"values: shape \(1, 2\), expected \(1, 1\)"):
        bax.observe(torch.tensor([[0.0, 0.0, 0.0]]), torch.tensor([[1.0, 2.0]]))
    with pytest.raises(ValueError, match="z=5.0 is outside its bounds"):
        bax.observe(torch.tensor([[0.0, 0.0, 5.0]]), torch.tensor([[1.0]]))
    with pytest.raises(ValueError, match="n_initial"):
        BAXConfig(n_initial=1)
    with pytest.raises(ValueError, match="extra"):
        BAXConfig(n_sample=3)


def test_risk_averse_estimate_trades_expected_value_for_certainty(one_thread):
    # same data, same samples: the risk-averse estimate minimises mean + 2 std, the plain one the mean.
    # Each is (up to its minimiser's tolerance) optimal for its own criterion, which implies the risk-averse
    # estimate's spread over the samples is no larger than the plain one's.
    problem = make_problem("toy-resonance", seed=3)
    gen = torch.Generator().manual_seed(3)
    X = problem.domain.random(25, generator=gen)
    Y = problem.measure(X).values
    estimates = {}
    for risk in (0.0, 2.0):
        bax = MultipointBAX.for_problem(problem, BAXConfig(seed=3, n_samples=16, estimate_risk=risk))
        bax.observe(X, Y)
        estimates[risk] = bax.estimate()
    plain, averse = estimates[0.0], estimates[2.0]
    crit = lambda e: e.objective_mean + 2 * e.objective_std  # noqa: E731
    scale = abs(plain.objective_mean)
    assert crit(averse) <= crit(plain) + 1e-3 * scale
    assert plain.objective_mean <= averse.objective_mean + 1e-3 * scale
    assert averse.objective_std <= plain.objective_std + 1e-3 * scale
    assert averse.objective_std < 0.9 * plain.objective_std  # this case does exercise the trade-off
    with pytest.raises(ValueError, match="estimate_risk"):
        BAXConfig(estimate_risk=-1.0)


class _FailsOnMostSamples(VirtualObjective):
    """A problem's own objective, failing (NaN) on three of every four posterior samples at every setting."""

    def __init__(self, inner):
        self.inner, self.minimiser = inner, inner.minimiser

    def evaluate(self, f, controls):
        vals = self.inner.evaluate(f, controls)
        kept = (torch.arange(vals.shape[0]) % 4 == 0).unsqueeze(-1)
        return torch.where(kept, vals, torch.full_like(vals, float("nan")))

    def execute(self, f, domain, seed=0):
        return self.inner.execute(f, domain, seed)


@pytest.fixture(scope="module")
def toy_run_data():
    """A 60-measurement run on toy-parabola: its problem and data (the data pin the optimum down)."""
    torch.set_num_threads(1)
    problem = make_problem("toy-parabola", seed=5)
    # the data are an input here: collected with the gradient refinements (the quadratic ones, the defaults
    # since, gather other data on this seed, 1.10 x the optimum instead of 1.05 after 60; on seeds 6 and 7
    # 1.00 and 1.01 instead of 1.07 and 1.16), so that the estimate's tests below see the same data as before
    own = problem.virtual_objective.minimiser
    problem.virtual_objective.minimiser = own.model_copy(update={"method": "adam"})
    config = BAXConfig(seed=5, n_samples=16, acquisition={"method": "adam"})
    result = MultipointBAX.for_problem(problem, config).run(problem, 60, estimate_every=10**6)
    problem.virtual_objective.minimiser = own
    return problem, result.X, result.Y


def _fitted(problem, X, Y, **config):
    bax = MultipointBAX.for_problem(problem, BAXConfig(seed=5, n_samples=16, **config))
    bax.observe(X, Y)
    return bax


def test_estimate_still_finds_the_optimum_when_the_objective_fails_on_most_samples(toy_run_data):
    # a vague model can make the procedure fail on most samples everywhere; the estimate must then rank the
    # settings by the samples that do succeed, not fall back to an arbitrary candidate
    problem, X, Y = toy_run_data
    bax = _fitted(problem, X, Y)
    # with every sample: 1.05 before the quadratic refinements and float32 control features, 1.11 since
    assert true_ratio(problem, bax.estimate().controls) <= 1.15
    bax.virtual_objective = _FailsOnMostSamples(problem.virtual_objective)
    est = bax.estimate()
    assert 0 < est.n_valid <= 4  # only the kept samples count
    # the mean over 4 samples scatters (1.01-1.31 over sample seeds 5-10 on one run's data); a fixed "more than
    # half" rule, which falls back to an arbitrary candidate, gave 2.3 here
    assert true_ratio(problem, est.controls) <= 1.5


def test_estimate_samples_draws_its_own_samples(toy_run_data):
    problem, X, Y = toy_run_data
    plain = _fitted(problem, X, Y).estimate()
    same = _fitted(problem, X, Y, estimate_samples=16).estimate()  # = n_samples: the step's own draws
    # NaN marks a sample on which the procedure failed: the same samples fail in both
    torch.testing.assert_close(same.samples, plain.samples, rtol=0, atol=0, equal_nan=True)
    more = _fitted(problem, X, Y, estimate_samples=64).estimate()
    assert more.samples.shape == (64,)
    finite = more.samples[torch.isfinite(more.samples)]
    assert more.n_valid == finite.numel() > 32 and more.objective_mean == pytest.approx(float(finite.mean()))
    assert true_ratio(problem, more.controls) <= 1.05
    with pytest.raises(ValueError, match="estimate_samples"):
        BAXConfig(estimate_samples=0)
