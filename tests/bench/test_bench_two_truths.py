"""``bench/paper.py`` by two truths: records, summaries and tables by each of a problem's extra truths, the
``--problem-options`` flag, and a run on the trait network (the scan range opt-in, the network's own truth).

Oracles: curves whose measurements-to-5% are known by hand, and the truths' own objectives at the recorded
controls.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "bench"))
import paper  # noqa: E402
import paper_outputs as outputs  # noqa: E402

SPEC = dict(problem="p", noise=0.1, algorithm="bax", budget=100, observable=None, bax={}, variant=None)


def _runs():
    """Two seeds; by the problem's truth both stay within 5% from 40 and 60, by 'network' only seed 0, from 80."""
    return [
        dict(
            spec=dict(SPEC, seed=0),
            key="a",
            measurements=[20, 40, 80],
            ratio=[1.2, 1.04, 1.01],
            wall_time=1,
            truths={"network": dict(optimum=0.5, ratio=[1.3, 1.08, 1.03])},
        ),
        dict(
            spec=dict(SPEC, seed=1),
            key="b",
            measurements=[20, 60, 80],
            ratio=[1.3, 1.02, 1.03],
            wall_time=1,
            truths={"network": dict(optimum=0.5, ratio=[1.3, 1.2, 1.1])},
        ),
    ]


def test_each_truth_gets_its_own_summary_and_rows_in_the_table(tmp_path):
    runs = _runs()
    assert outputs.truth_names(runs) == ["network"]
    (own,) = outputs.summarise(runs)
    (net,) = outputs.summarise(outputs.truth_runs(runs, "network"))
    assert own["stay_5"][1] == 40 and own["reached_5"] == 2 and own["final_ratio_median"] == pytest.approx(1.02)
    assert net["stay_5"] == [80, 80, math.inf] and net["reached_5"] == 1
    assert net["final_ratio_median"] == pytest.approx(1.065)
    notes = {
        "p": dict(
            extra_truths=[
                dict(name="network", definition="its own emittance", optimum_value=0.5, optimum_controls={"x": 0.1})
            ],
            outside_value_range=["model input Q used over [-6, 0] kG, outside its value_range"],
        )
    }
    paths = outputs.write_outputs(runs, {"name": "t"}, str(tmp_path), "t", figures=False, notes=notes)
    data = json.loads(Path(paths["json"]).read_text())
    assert data["summary_by_truth"]["network"][0]["stay_5"][0] == 80 and data["problem_notes"] == notes
    table = Path(paths["table"]).read_text()
    assert "| p | 0.1 | Multipoint-BAX | 2 | problem | 40 [40, 60] | 2/2 | 1.0200 |" in table
    assert "| p | 0.1 | Multipoint-BAX | 2 | network | 80 [80, never] | 1/2 | 1.0650 |" in table
    assert '- p, truth `network`: optimum 0.5 at {"x": 0.1}; its own emittance' in table
    assert "- p: model input Q used over [-6, 0] kG, outside its value_range" in table


def test_runs_without_extra_truths_change_nothing(tmp_path):
    runs = [{k: v for k, v in r.items() if k != "truths"} for r in _runs()]
    paths = outputs.write_outputs(runs, {"name": "t"}, str(tmp_path), "t", figures=False)
    data = json.loads(Path(paths["json"]).read_text())
    assert "summary_by_truth" not in data and "problem_notes" not in data
    assert "By each truth" not in Path(paths["table"]).read_text()


def test_truth_curves_are_each_truths_value_over_its_optimum_nan_rows_kept():
    from multipoint import Capabilities, KnownOptimum, NamedTruth

    class P:
        class domain:
            dc = 2

        capabilities = Capabilities(
            extra_truths=(
                NamedTruth("sum", lambda c: c.sum(-1), KnownOptimum(torch.zeros(2, dtype=torch.float64), 2.0), "x + y"),
            )
        )

    c = torch.tensor([[1.0, 2.0], [float("nan"), float("nan")], [0.5, 0.5]], dtype=torch.float64)
    got = paper.truth_curves(P(), c)
    assert got["sum"]["optimum"] == 2.0 and got["sum"]["ratio"][0] == 1.5 and got["sum"]["ratio"][2] == 0.5
    assert math.isnan(got["sum"]["ratio"][1])

    class Q(P):
        capabilities = Capabilities()

    assert paper.truth_curves(Q(), c) == {}


def test_problem_options_are_checked_passed_and_shown_in_keys():
    opts = paper.parse_problem_options('{"scan_range_kg": [-6, 0], "allow_outside_value_range": true}')
    spec = paper.RunSpec("bax", "emittance-lcls-nn-files", 0.1, 3, 30, problem_options=opts)
    assert spec.key == (
        "bax/emittance-lcls-nn-files[allow_outside_value_range=true,scan_range_kg=[-6,0]]/noise=0.1/seed=3"
    )
    assert paper.RunSpec("bax", "p", 0.1, 3, 30).key == "bax/p/noise=0.1/seed=3"  # none: the keys as before
    old = {k: v for k, v in paper.asdict(spec).items() if k != "problem_options"}  # a record made before the flag
    assert paper.RunSpec(**old).problem_options is None
    with pytest.raises(SystemExit, match=r"--problem-options sets \['relative_noise', 'seed'\], which the benchmark"):
        paper.parse_problem_options('{"seed": 1, "relative_noise": 0.2}')
    with pytest.raises(SystemExit, match="expected a non-empty JSON object"):
        paper.parse_problem_options("[1]")


def test_a_run_on_the_trait_network_reports_by_both_truths(tmp_path, monkeypatch, capsys):
    """Nelder-Mead on the trait network over the paper's scan range, in this process: its record's curve by
    'network' is the network's own emittance at its best controls over that truth's optimum."""
    pytest.importorskip("lume_torch")
    from multipoint_emittance.simulator import nn_truth
    from multipoint_emittance.simulator.trait_network import build_trait_network

    build_trait_network(tmp_path / "m", n_u=32, n_c=96, n_train=4000, n_check=100)
    monkeypatch.setenv("MULTIPOINT_LCLS_NN_DIR", str(tmp_path / "m"))
    monkeypatch.setenv(nn_truth.CACHE_ENV, str(tmp_path / "cache"))
    monkeypatch.setattr(nn_truth, "ADAPTIVE_GRID", 3)
    opts = {"scan_range_kg": [-6, 0], "allow_outside_value_range": True}
    spec = paper.RunSpec("nm", "emittance-lcls-nn-files", 0.1, 0, 60, problem_options=opts)
    with pytest.raises(ValueError, match=r"could not be built .*scan_range_kg \[-6, 0\] kG: outside the value_range"):
        paper.check_problems(
            [paper.RunSpec("nm", "emittance-lcls-nn-files", 0.1, 0, 60, problem_options={"scan_range_kg": [-6, 0]})]
        )
    notes = paper.check_problems([spec])
    (label,) = notes
    assert label == "emittance-lcls-nn-files[allow_outside_value_range=true,scan_range_kg=[-6,0]]"
    assert [t["name"] for t in notes[label]["extra_truths"]] == ["network"]
    assert "QUAD:IN20:525:BCTRL used over [-6, 0] kG" in notes[label]["outside_value_range"][0]
    assert "QUAD:IN20:525:BCTRL used over [-6, 0] kG" in capsys.readouterr().out
    run = paper.run_one(spec)
    problem = paper.make_benchmark_problem(spec)
    truth = problem.extra_truth("network")
    assert run["truths"]["network"]["optimum"] == truth.optimum.value
    ratio = torch.tensor(run["truths"]["network"]["ratio"], dtype=torch.float64)
    controls = torch.tensor(run["best_controls"], dtype=torch.float64)
    assert len(ratio) == len(run["ratio"]) == controls.shape[0] and torch.isfinite(ratio[-1])
    expected = torch.full_like(ratio, float("nan"))
    seen = torch.isfinite(controls).all(-1)  # before the first accepted query there are no controls yet
    expected[seen] = truth.objective(controls[seen]) / truth.optimum.value
    torch.testing.assert_close(ratio, expected, rtol=1e-12, atol=0, equal_nan=True)
    assert float(ratio[seen].min()) >= 1 - 1e-9  # no setting is below the truth's own optimum
