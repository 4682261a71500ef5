"""bench/paired_seeds.py: the per-seed 'stays within' counts and their paired test, on runs built by hand."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "bench"))
import paired_seeds  # noqa: E402


def _run(problem: str, seed: int, ratios: list[float], variant=None) -> dict:
    """A BAX run whose estimate every 10 measurements has these ratios to the optimum."""
    spec = dict(algorithm="bax", problem=problem, noise=0.1, seed=seed, budget=10 * len(ratios), variant=variant)
    return dict(spec=spec, measurements=[10 * (i + 1) for i in range(len(ratios))], ratio=ratios)


def test_the_counts_and_the_sign_test_of_hand_made_runs(tmp_path):
    # recorded: every seed within 5% from 30 on; new: seeds 0-5 from 20 (sooner), seed 6 from 40, seed 7 never
    recorded = [_run("p", s, [1.3, 1.1, 1.04, 1.02, 1.01]) for s in range(8)]
    new = [_run("p", s, [1.3, 1.03, 1.02, 1.01, 1.0]) for s in range(6)]
    new += [_run("p", 6, [1.3, 1.1, 1.06, 1.03, 1.01]), _run("p", 7, [1.3, 1.1, 1.2, 1.2, 1.2])]
    new += [_run("p", 8, [1.0] * 5), _run("p", 1, [1.0] * 5, variant="other")]  # no pair / not the default variant
    (tmp_path / "rec.json").write_text(json.dumps(dict(runs=recorded)))
    (tmp_path / "new.json").write_text(json.dumps(dict(runs=new)))
    rec = paired_seeds.bax_runs([str(tmp_path / "rec.json")], 0.1)
    got = paired_seeds.bax_runs([str(tmp_path / "new.json")], 0.1)
    (row,) = paired_seeds.compare(rec, got, 0.05)
    assert row["seeds"] == list(range(8))
    assert row["recorded"] == [30.0] * 8 and row["new"][:6] == [20.0] * 6 and row["new"][6] == 40.0
    assert math.isinf(row["new"][7]) and row["never_new"] == 1 and row["never_recorded"] == 0
    assert (row["sooner"], row["later"], row["equal"]) == (6, 2, 0)
    # medians and quartiles as the paper tables (inverted CDF); the test's "never" is counted as budget + 1 = 51
    assert row["recorded_median"] == 30 and row["new_median"] == 20 and row["new_quartiles"] == [20, 20]
    # the oracle: scipy's exact Wilcoxon signed-rank test on the differences -10 (x6), +10, +21
    from scipy.stats import wilcoxon

    assert row["wilcoxon_p"] == pytest.approx(wilcoxon([-10] * 6 + [10, 21]).pvalue)
    line = paired_seeds.table([row], 0.05).splitlines()[-1]
    assert line.startswith("| p | 8 | 30 [30, 30] | 20 [20, 20] | 6 / 2 / 0 | -10 |") and line.endswith("| 0, 1 |")


def test_the_paired_ratios_are_the_held_curve_at_each_count():
    # estimates at 10, 20, ..., 50: at 25 measurements the curve holds the estimate made at 20
    recorded = [_run("p", s, [1.3, 1.10, 1.05, 1.02, 1.01]) for s in range(6)]
    new = [_run("p", s, [1.3, 1.10 + 0.01 * (s + 1), 1.04, 1.02, 1.01 - 0.002 * s]) for s in range(6)]
    rec = {("p", s): r for s, r in enumerate(recorded)}
    got = {("p", s): r for s, r in enumerate(new)}
    rows = paired_seeds.compare_ratios(rec, got, [25, 50, 60])
    assert [r["at"] for r in rows] == [25, 50]  # 60 is past the budget of 50: no ratio there, so no row
    at25, at50 = rows
    assert at25["recorded"] == [1.10] * 6 and at25["new"] == pytest.approx([1.10 + 0.01 * (s + 1) for s in range(6)])
    assert at25["new_worse"] == 6 and at25["median_difference"] == pytest.approx(0.035)
    from scipy.stats import wilcoxon

    assert at25["wilcoxon_p"] == pytest.approx(wilcoxon([0.01 * (s + 1) for s in range(6)]).pvalue)
    # at 50: differences 0, -0.002, ..., -0.010; the zero is dropped by the test, as scipy's "wilcox" method does
    assert at50["new_worse"] == 0 and at50["median_difference"] == pytest.approx(-0.005)
    assert at50["wilcoxon_p"] == pytest.approx(wilcoxon([-0.002 * s for s in range(1, 6)]).pvalue)
    line = paired_seeds.ratio_table([at25]).splitlines()[-1]
    assert line.startswith("| p | 25 | 6 | 1.1000 | 1.1350 | +0.0350 | 6 |")


def test_a_variant_is_read_only_when_asked_for(tmp_path):
    # one file holding the default runs and a re-average of them (variant "hl40"): each side picks its own
    runs = [_run("p", s, [1.2, 1.04, 1.01]) for s in range(3)] + [
        _run("p", s, [1.2, 1.1, 1.04], variant="hl40") for s in range(3)
    ]
    (tmp_path / "both.json").write_text(json.dumps(dict(runs=runs)))
    path = [str(tmp_path / "both.json")]
    default, hl40 = paired_seeds.bax_runs(path, 0.1), paired_seeds.bax_runs(path, 0.1, "hl40")
    assert {r["spec"]["variant"] for r in default.values()} == {None}
    assert {r["spec"]["variant"] for r in hl40.values()} == {"hl40"} and sorted(hl40) == [("p", 0), ("p", 1), ("p", 2)]
    (row,) = paired_seeds.compare(default, hl40, 0.05)
    assert row["recorded"] == [20.0] * 3 and row["new"] == [30.0] * 3 and row["later"] == 3
