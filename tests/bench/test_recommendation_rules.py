"""bench/recommendation_rules.py: each rule against its closed form on hand-made minimiser histories, and a
curve judged by a real problem's true objective."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "bench"))
import recommendation_rules as rr  # noqa: E402

STEPS = torch.arange(10.0, 210.0, 10.0, dtype=torch.float64)  # an estimate every 10 measurements, 20 of them


def _jump(at: float, before=(0.2, 0.3), after=(0.7, 0.6)) -> torch.Tensor:
    """Minimisers (20, 2) at ``before`` until measurement ``at``, at ``after`` from then on."""
    b, a = torch.tensor(before, dtype=torch.float64), torch.tensor(after, dtype=torch.float64)
    return torch.where((STEPS < at)[:, None], b, a)


def test_the_halflife_rule_is_the_weighted_mean_by_hand():
    U = torch.rand(20, 2, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    w = 0.5 ** ((200 - STEPS) / 40)
    assert torch.allclose(rr.halflife_rule(40)(U, STEPS, 200.0), (w[:, None] * U).sum(0) / w.sum(), atol=1e-12)
    # only the estimates made by n count
    w = torch.where(STEPS <= 100, 0.5 ** ((100 - STEPS) / 40), 0.0)
    assert torch.allclose(rr.halflife_rule(40)(U, STEPS, 100.0), (w[:, None] * U).sum(0) / w.sum(), atol=1e-12)
    assert torch.allclose(rr.proportional_rule(0.2)(U, STEPS, 200.0), rr.halflife_rule(40)(U, STEPS, 200.0))


def test_the_suffix_rule_is_the_plain_mean_of_the_last_half():
    U = torch.rand(20, 2, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    assert torch.allclose(rr.suffix_rule(0.5)(U, STEPS, 200.0), U[9:].mean(0), atol=1e-12)  # steps 100..200


def test_the_median_follows_a_jump_once_half_the_weight_has_moved():
    # weights 2^(-(n-k)/h), h = 20, a jump at 110: at 110 the new estimate weighs 1 against the old ones' 2.34, at
    # 120 1.71 against 1.65 (sums of the geometric series)
    U = _jump(110.0)
    assert torch.equal(rr.median_rule(20)(U, STEPS, 110.0), torch.tensor([0.2, 0.3], dtype=torch.float64))
    assert torch.equal(rr.median_rule(20)(U, STEPS, 120.0), torch.tensor([0.7, 0.6], dtype=torch.float64))
    # the mean is still in between where the median has moved
    mean = rr.halflife_rule(20)(U, STEPS, 140.0)
    assert 0.2 < float(mean[0]) < 0.7


def test_the_mode_is_the_heavier_cluster_not_the_blend():
    U = _jump(150.0)  # 5 recent estimates at 'after', 14 older at 'before': with h = 20 'after' is heavier
    mode = rr.mode_rule(20, 0.05)(U, STEPS, 200.0)
    assert torch.allclose(mode, torch.tensor([0.7, 0.6], dtype=torch.float64), atol=1e-9)
    mode = rr.mode_rule(1000, 0.05)(U, STEPS, 200.0)  # nearly equal weights: the older cluster is heavier
    assert torch.allclose(mode, torch.tensor([0.2, 0.3], dtype=torch.float64), atol=1e-9)


def test_the_restart_drops_the_old_basin_after_m_far_minimisers_and_not_after_one():
    U = _jump(150.0)
    after = torch.tensor([0.7, 0.6], dtype=torch.float64)
    assert torch.allclose(rr.restart_rule(40, 0.1, 3)(U, STEPS, 200.0), after, atol=1e-12)
    # the restart waits for the m-th far minimiser (at 170 for m = 3): before it, the blend
    assert not torch.allclose(rr.restart_rule(40, 0.1, 3)(U, STEPS, 160.0), after, atol=1e-3)
    # a single outlier is jitter: nothing restarts (with d = 0.1 it would, since the outlier moves the average
    # 0.104 from its cluster, which then reads as far)
    U1 = _jump(1e9)
    U1[12] = after
    assert torch.allclose(rr.restart_rule(40, 0.2, 2)(U1, STEPS, 200.0), rr.halflife_rule(40)(U1, STEPS, 200.0))


def _run(seed: int, argmins: torch.Tensor) -> dict:
    spec = dict(algorithm="bax", problem="toy-parabola", noise=0.05, seed=seed, budget=200)
    return dict(
        key=f"bax/toy-parabola/seed={seed}",
        spec=spec,
        measurements=STEPS.long().tolist(),
        estimate_argmin=argmins.tolist(),
    )


def test_curves_are_the_true_objective_at_the_recommendation():
    # toy-parabola: optimum at controls (0.35, -0.25) in the box [-1, 1]^2. Seed 0 finds it at once; seed 1's
    # minimisers sit at (-0.9, 0.9) until 120, then at the optimum: the latest minimiser stays within 5% from 120
    from paper import RunSpec, make_benchmark_problem

    opt = torch.tensor([0.35, -0.25], dtype=torch.float64)
    far = torch.tensor([-0.9, 0.9], dtype=torch.float64)
    runs = {0: _run(0, opt.expand(20, 2)), 1: _run(1, torch.where((STEPS < 120)[:, None], far, opt))}
    rows = rr.compare(runs, {"latest": rr.halflife_rule(1e-9), "h=40": rr.halflife_rule(40)}, at=(150, 200))
    latest, h40 = rows
    assert latest["stay"] == {0: 10.0, 1: 120.0} and latest["within"] == {150: 2, 200: 2}
    assert latest["median"] == 10.0 and latest["late"] == []
    # the average lags: at 200 the old minimisers still hold a fifth of the weight (by hand), and the true
    # objective there is the curve's last value
    w = 0.5 ** ((200 - STEPS) / 40)
    blend = ((w * (STEPS < 120)).sum() * far + (w * (STEPS >= 120)).sum() * opt) / w.sum()
    problem = make_benchmark_problem(RunSpec(**runs[1]["spec"]))
    truth = float(problem.true_objective(blend[None])[0] / problem.optimum.value)
    assert rr.curve(runs[1], rr.halflife_rule(40), problem)[-1] == pytest.approx(truth, rel=1e-12)
    assert truth > 1.05 and math.isinf(h40["stay"][1]) and h40["late"] == [1] and h40["within"] == {150: 1, 200: 1}


def test_a_run_without_its_minimisers_is_refused():
    with pytest.raises(ValueError, match="estimate_argmin has shape"):
        from paper import RunSpec, make_benchmark_problem

        problem = make_benchmark_problem(
            RunSpec(algorithm="bax", problem="toy-parabola", noise=0.05, seed=0, budget=20)
        )
        rr.curve(_run(0, torch.zeros(20, 3)), rr.halflife_rule(40), problem)
