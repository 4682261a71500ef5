"""The curve bookkeeping and the acceptance rule shared by the baselines (no optimiser involved)."""

import math

import torch
from multipoint_toys.parabola import ToyParabola

from multipoint.baselines import accept_query
from multipoint.baselines.curve import CurveRecorder
from multipoint.contract.problem import ObjectiveQuery


def _query(value, n=13, **extra):
    q = ObjectiveQuery(value, n, torch.zeros(n, 3, dtype=torch.float64), torch.zeros(n, 1, dtype=torch.float64))
    for k, v in extra.items():
        setattr(q, k, v)
    return q


def test_failed_and_too_uncertain_values_are_refused():
    assert accept_query(_query(1.0), 0.7) == (True, None)
    ok, reason = accept_query(_query(float("nan")), 0.7)
    assert not ok and reason
    # the paper's rule: more than 70% relative uncertainty is ignored, up to 70% is kept
    assert not accept_query(_query(2.0, uncertainty=1.5), 0.7)[0]
    assert accept_query(_query(2.0, uncertainty=1.3), 0.7)[0]
    assert accept_query(_query(2.0, uncertainty=1.5), None)[0]


def test_recorder_counts_every_query_and_keeps_the_best_accepted_one():
    problem = ToyParabola(noise_std=0.0)
    rec = CurveRecorder(problem)
    x_far, x_near = torch.tensor([-0.9, 0.9]), problem.x_star + 0.05
    rec.add(x_far, _query(float("nan"), 10), False, "failed")  # nothing accepted yet: no best
    rec.add(x_far, _query(3.0, 12), True, None)
    rec.add(x_near, _query(0.5, 11), True, None)
    rec.add(x_far, _query(0.1, 13), False, "too uncertain")  # refused, however good it looks
    c = rec.curve()
    assert c.measurements.tolist() == [10, 22, 33, 46]
    assert math.isnan(c.best_measured[0]) and c.best_measured[1:].tolist() == [3.0, 0.5, 0.5]
    assert torch.equal(c.best_controls[-1], x_near.double())
    # the ground truth comes from the problem's closed form at the best controls
    expected = problem.true_objective(torch.stack([x_far, x_near, x_near]).double())
    torch.testing.assert_close(c.best_true[1:], expected)
    assert c.as_dict()["n_failed"] == 2
