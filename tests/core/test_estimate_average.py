"""The recommended controls: a recency-weighted mean of the estimates' minimisers (``estimate_halflife``)."""

import pytest
import torch

from multipoint.contract.registry import make_problem
from multipoint.optimiser.acquisition import AcquisitionConfig
from multipoint.optimiser.bax import BAXConfig, MultipointBAX, recency_weighted_mean

CHEAP = dict(
    n_initial=6, n_samples=8, n_features=256, acquisition=AcquisitionConfig(n_candidates=128, n_starts=2, steps=5)
)
HALFLIFE = 3.0


def test_recency_weighted_mean_by_hand():
    a, b, c, d = (torch.tensor([float(i), -2.0 * i], dtype=torch.float64) for i in (1, 2, 3, 4))
    history = [(10, a), (15, b), (20, c), (60, d)]
    mean, n_eff = recency_weighted_mean(history, 20, 5.0)  # weights 1/4, 1/2, 1; d (made later) not at all
    torch.testing.assert_close(mean, (a / 4 + b / 2 + c) / 1.75, rtol=0, atol=1e-15)
    assert n_eff == pytest.approx(1.75**2 / (1 / 16 + 1 / 4 + 1))
    mean, n_eff = recency_weighted_mean(history, 60, 40.0)  # halves every 40: 2^-1.25, 2^-1.125, 2^-1, 1
    w = torch.tensor([2**-1.25, 2**-1.125, 0.5, 1.0], dtype=torch.float64)
    torch.testing.assert_close(mean, (w[:, None] * torch.stack([a, b, c, d])).sum(0) / w.sum(), rtol=0, atol=1e-15)
    mean, n_eff = recency_weighted_mean(history, 60, 0)  # no averaging: the estimate made at 60 alone
    assert torch.equal(mean, d) and n_eff == 1
    with pytest.raises(
        ValueError, match=r"no estimate at 25 measurements in the history \(made at \[10, 15, 20, 60\]\)"
    ):
        recency_weighted_mean(history, 25, 5.0)


@pytest.fixture(scope="module")
def run():
    """toy-parabola, 16 measurements, an estimate before every model-based one: (problem, bax, RunResult)."""
    torch.set_num_threads(1)
    problem = make_problem("toy-parabola", seed=2)
    bax = MultipointBAX.for_problem(problem, BAXConfig(seed=2, estimate_halflife=HALFLIFE, **CHEAP))
    return problem, bax, bax.run(problem, 16, estimate_every=1)


def test_each_recommendation_weights_the_minimisers_so_far_by_recency(run):
    problem, bax, result = run
    steps = [n for n, _ in result.estimates]
    assert steps == list(range(6, 17))  # from the first fit on, and the final one at 16
    lo, hi = problem.domain.control_bounds
    fallbacks = 0
    for n, est in result.estimates:
        own = [(k, e.argmin) for k, e in result.estimates if k <= n]
        w = torch.tensor([0.5 ** ((n - k) / HALFLIFE) for k, _ in own], dtype=torch.float64)
        expected = (w[:, None] * torch.stack([c for _, c in own])).sum(0) / w.sum()
        if est.fallback is not None:  # the average is defined on no sample: a defined point is recommended
            fallbacks += 1
            assert est.fallback in ("minimiser", "most defined candidate") and est.n_valid >= 1
            continue
        torch.testing.assert_close(est.controls, expected, rtol=0, atol=1e-12)
        assert est.n_effective == pytest.approx(float(w.sum() ** 2 / (w * w).sum()))
        assert bool(((est.controls >= lo) & (est.controls <= hi)).all())
    assert fallbacks <= 2, f"{fallbacks} of {len(result.estimates)} estimates fell back: the average is rarely tested"
    # the minimisers do move between estimates, so the average is not the latest minimiser
    assert any(not torch.allclose(e.controls, e.argmin) for _, e in result.estimates[1:])
    assert [k for k, _ in bax.argmin_history] == steps


def test_the_objective_statistics_are_those_at_the_recommended_controls(run):
    problem, bax, result = run
    est = result.estimate
    with torch.no_grad():
        at = problem.virtual_objective.evaluate(bax.samples, est.controls.reshape(1, -1))[:, 0]
    torch.testing.assert_close(est.samples, at, equal_nan=True)
    assert est.objective_mean == pytest.approx(float(at[torch.isfinite(at)].mean()))


def test_estimating_again_at_the_same_count_replaces_its_own_minimiser(run):
    problem, bax, result = run
    before = list(bax.argmin_history)
    again = bax.estimate()
    assert [k for k, _ in bax.argmin_history] == [k for k, _ in before]
    torch.testing.assert_close(again.controls, result.estimate.controls, rtol=0, atol=1e-12)


def test_halflife_zero_recommends_the_latest_minimiser_and_restore_checks_its_input(run):
    problem, bax, result = run
    recorded = [(n, e.argmin) for n, e in result.estimates[:-1]]
    plain = MultipointBAX.for_problem(problem, BAXConfig(seed=2, estimate_halflife=0, **CHEAP))
    plain.observe(result.X, result.Y)
    plain.restore_argmins(recorded)
    est = plain.estimate()
    assert est.n_effective == 1
    torch.testing.assert_close(est.controls, est.argmin, rtol=0, atol=0)
    # restored, the weighted mean takes the recorded minimisers with the new one, as the run did
    weighted = MultipointBAX.for_problem(problem, BAXConfig(seed=2, estimate_halflife=HALFLIFE, **CHEAP))
    weighted.observe(result.X, result.Y)
    weighted.restore_argmins(recorded)
    est = weighted.estimate()
    w = torch.tensor([0.5 ** ((16 - k) / HALFLIFE) for k, _ in recorded] + [1.0], dtype=torch.float64)
    own = torch.stack([c for _, c in recorded] + [est.argmin])
    torch.testing.assert_close(est.controls, (w[:, None] * own).sum(0) / w.sum(), rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match=r"argmin history at 7 measurements: \[0.1\]; expected 2 finite"):
        plain.restore_argmins([(7, torch.tensor([0.1], dtype=torch.float64))])
    with pytest.raises(ValueError, match="estimate_halflife"):
        BAXConfig(estimate_halflife=-1.0)


@pytest.mark.parametrize("after, n_explored", [(0, 3), (11, 2)])  # steps 9, 12, 15; then 12, 15
def test_exploring_steps_redraw_one_control_of_the_latest_recommendation(after, n_explored):
    torch.set_num_threads(1)
    every = 3
    problem = make_problem("toy-parabola", seed=4)
    config = BAXConfig(seed=4, explore_every=every, explore_after=after, **CHEAP)
    bax = MultipointBAX.for_problem(problem, config)
    reports = []
    result = bax.run(problem, 18, sinks=[type("Keep", (), {"on_step": lambda self, r: reports.append(r)})()])
    lo, hi = problem.domain.control_bounds
    explored = []
    for r in reports:
        if r.info.kind == "initial":
            continue
        earlier = [e for k, e in result.estimates if k < r.step]
        if r.step % every or r.step < after or not earlier:
            assert r.info.kind == "eig"
            continue
        assert r.info.kind == "explore"
        controls = problem.domain.split(r.point)[0]
        changed = (controls - earlier[-1].controls).abs() > 1e-12
        assert int(changed.sum()) == 1  # the latest recommendation with one control redrawn in its range
        assert bool(((controls >= lo) & (controls <= hi)).all())
        explored.append(int(changed.nonzero()))
    assert len(explored) == n_explored  # step 6 comes before the first estimate
