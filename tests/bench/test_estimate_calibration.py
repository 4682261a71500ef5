"""``bench/estimate_calibration.py``: coverage counted by hand on made-up estimates, and one tiny real run."""

import math
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "bench"))

from estimate_calibration import interval_of, run_one, summarise, table  # noqa: E402


def row(n, true, mean, std, at_mean=None, fresh=None):
    return dict(
        measurements=n,
        true=true,
        mean=mean,
        std=std,
        at_mean=mean if at_mean is None else at_mean,
        fresh=fresh or dict(mean=mean, std=std),
        z_pred_rms=[1.0],
    )


def test_coverage_and_z_are_counted_as_by_hand():
    runs = [
        dict(problem="p", seed=0, budget=40, estimates=[row(30, 1.0, 1.1, 0.1), row(40, 1.0, 1.3, 0.1)]),
        dict(problem="p", seed=1, budget=40, estimates=[row(30, 1.0, 0.95, 0.1), row(40, 1.0, 1.0, float("nan"))]),
    ]
    cell = summarise(runs)["p"]
    # |1 - 1.1| = 1 std, |1 - 1.3| = 3 std, |1 - 0.95| = 0.5 std: 2 of 3 (the NaN std has no interval)
    assert cell["reported"]["coverage"] == pytest.approx(2 / 3) and cell["reported"]["n"] == 3
    assert cell["reported_by_measurements"] == {30: 1.0, 40: 0.0}
    z = [-1.0, -3.0, 0.5]
    assert cell["z_mean"] == pytest.approx(sum(z) / 3)
    assert cell["z_rms"] == pytest.approx(math.sqrt(sum(v * v for v in z) / 3))
    assert cell["seeds"] == 2 and cell["estimates"] == 4
    assert interval_of(row(30, 1.0, 1.1, 0.1), "reported") == pytest.approx((0.9, 1.3))
    assert "| p | 2 | 4 | 0.67" in table(summarise(runs))


@pytest.mark.slow
def test_a_tiny_run_scores_its_estimates_against_the_closed_form_truth():
    run = run_one("toy-peak", 0, 16, every=3, after=3, fresh_samples=8, inflate=(), model={"fit_maxiter": 20})
    made = [e["measurements"] for e in run["estimates"]]
    assert made and min(made) >= 13 and made[-1] == 16  # n_initial 10 + 3 model-based, and the final one
    for e in run["estimates"]:
        assert e["true"] >= run["optimum"] - 1e-12  # no control beats the closed-form optimum (1.2)
        assert e["fresh"]["valid"] <= 8 and len(e["samples"]) == 32
