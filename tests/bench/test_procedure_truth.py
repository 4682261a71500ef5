"""``bench/procedure_truth.py``: recorded runs judged by the virtual objective on the noise-free system.

Oracles: on emittance-lcls-sim the adaptive scan's fit of the simulator's exact sizes is the simulator's own
emittance, so the procedure's optimum is the known optimum and its ratios are the recorded truth's; the counts of
curves whose crossings are known by hand.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "bench"))
import procedure_truth as pt  # noqa: E402
from paper import RunSpec, make_benchmark_problem  # noqa: E402


def _run(problem, seed, controls, measurements):
    ratio = (problem.true_objective(controls) / problem.optimum.value).tolist()
    spec = dict(
        problem="emittance-lcls-sim", noise=0.1, seed=seed, algorithm="bax", budget=200, observable=None, bax={}
    )
    spec["variant"] = None
    return dict(spec=spec, key=f"s{seed}", measurements=measurements, ratio=ratio, estimate_controls=controls.tolist())


def test_on_the_simulator_the_procedure_is_the_truth():
    problem = make_benchmark_problem(RunSpec("bax", "emittance-lcls-sim", 0.1, 0, 200))
    opt = problem.optimum.controls
    near = torch.stack([opt + torch.tensor([0.004, 0.0, 0.0]), opt, opt + torch.tensor([0.0, 0.0, 0.012])]).double()
    far = torch.stack([opt + torch.tensor([0.0, 0.018, 0.0])] * 3).double()
    runs = [_run(problem, 0, near, [50, 150, 200]), _run(problem, 1, far, [50, 150, 200])]
    problem.close()
    (row,) = pt.judge(runs, 0.05, [150, 200])
    assert row["procedure_optimum"]["over_truth_optimum"] == pytest.approx(1.0, abs=2e-3)
    for run, ratio in zip(runs, row["procedure_ratio"]):
        assert ratio == pytest.approx(run["ratio"], rel=2e-3)
    # by hand: seed 0 is within 5% from 50 on (its last point is 1.0x), seed 1 never (CQ1 0.018 off: +30%)
    assert run["ratio"][-1] > 1.05 and runs[0]["ratio"][1] < 1.05
    for which in ("truth", "procedure"):
        counts = row[which]
        assert counts["never"] == 1 and counts["within_at"] == {"150": 1, "200": 1}
        assert math.isinf(counts["stay"][2])
    text = pt.markdown([row], 0.05, [150, 200])
    assert "| emittance-lcls-sim | procedure's | 2 |" in text


def test_a_file_without_bax_runs_is_refused(tmp_path):
    f = tmp_path / "empty.json"
    f.write_text('{"runs": []}')
    with pytest.raises(SystemExit):
        pt.main(["--record", str(f)])
