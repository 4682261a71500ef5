"""``bench/objective_profile.py``: a recorded run's refitted model along one control, beside the truth.

Oracles: the emittance observables' conversions are closed forms; on emittance-lcls-sim the adaptive scan's fit
of the simulator's exact sizes is the simulator's own emittance (the procedure truth is the truth); the
measurement counts near each setting are counted by hand; a model fitted to many exact measurements around the
profile's centre reproduces the truth there.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "bench"))
import objective_profile as op  # noqa: E402
from estimate_calibration import noise_free  # noqa: E402
from paper import RunSpec, make_benchmark_problem  # noqa: E402


def test_the_observables_convert_in_closed_form():
    Y = torch.tensor([[4e-8, 9e-8], [1e-8, 2.5e-9]], dtype=torch.float64)
    torch.testing.assert_close(op.as_observable(Y, "sigma2", "sigma"), Y.sqrt(), rtol=0, atol=0)
    torch.testing.assert_close(op.as_observable(Y, "sigma2", "log_sigma"), torch.log(Y.sqrt()), rtol=1e-15, atol=0)
    assert op.as_observable(Y, "sigma2", None) is Y
    with pytest.raises(ValueError, match="from a 'sigma' record, expected 'sigma' or 'log_sigma'"):
        op.as_observable(Y, "sigma", "log_sigma")


def _recorded(n: int = 60):
    """A run record of ``n`` exact measurements of emittance-lcls-sim: half at random, half around the optimum's
    controls (scan settings at random), its estimate there."""
    problem = make_benchmark_problem(RunSpec("bax", "emittance-lcls-sim", 0.1, 0, 200))
    lo, hi = problem.domain.bounds
    g = torch.Generator().manual_seed(3)
    X = lo + (hi - lo) * torch.rand(n, 4, generator=g, dtype=torch.float64)
    opt = problem.optimum.controls
    jitter = torch.rand(n - n // 2, 3, generator=g, dtype=torch.float64) - 0.5
    X[n // 2 :, :3] = opt + 0.05 * (hi[:3] - lo[:3]) * jitter
    with torch.no_grad():
        Y = noise_free(problem)(X[None])[0]
    problem.close()
    spec = dict(problem="emittance-lcls-sim", noise=0.1, seed=0, algorithm="bax", budget=200, observable=None, bax={})
    run = dict(
        key="s0",
        spec=dict(spec, variant=None),
        measurements=[n],
        estimate_controls=[opt.tolist()],
        points=X.tolist(),
        values=Y.tolist(),
    )
    return run, X, opt


def test_a_profile_reads_the_truth_the_procedure_and_a_model_that_knows_the_centre():
    run, X, opt = _recorded()
    row = op.profile(run, 60, "SOL1", points=5, span=0.2, n_samples=8)
    settings = torch.tensor(row["settings"], dtype=torch.float64)
    assert settings[2].item() == pytest.approx(opt[0].item(), abs=1e-12)  # centred on the recommendation
    assert settings[-1] - settings[0] == pytest.approx(0.2 * 0.025, rel=1e-9)  # 20% of SOL1's 0.46-0.485
    problem = make_benchmark_problem(RunSpec("bax", "emittance-lcls-sim", 0.1, 0, 200))
    C = opt.repeat(5, 1)
    C[:, 0] = settings
    truth = (problem.true_objective(C) / problem.optimum.value).tolist()
    problem.close()
    assert row["truth"] == pytest.approx(truth, rel=1e-12)
    assert row["procedure"] == pytest.approx(truth, rel=3e-3)  # the simulator's fit is its truth
    step = (settings[1] - settings[0]).item()
    by_hand = [int(((X[:, 0] - s).abs() <= 0.5 * step).sum()) for s in settings.tolist()]
    assert row["measurements_near"] == by_hand and by_hand[2] > 0
    # 30 exact measurements within 2.5% of the box around the centre: the model knows the objective there
    assert row["sample_mean"][2] == pytest.approx(truth[2], rel=0.03)
    assert row["at_posterior_mean"][2] == pytest.approx(truth[2], rel=0.03)
    text = op.markdown([row])
    assert "emittance-lcls-sim seed 0, 60 measurements, model of sigma2" in text and text.count("\n| 0.4") == 5


def test_an_unknown_control_or_count_is_refused():
    run, _, _ = _recorded(20)
    with pytest.raises(ValueError, match="--control 'XCOR': expected one of the problem's controls"):
        op.profile(run, 20, "XCOR", points=3, span=0.2, n_samples=4)
    with pytest.raises(ValueError, match="--at 25: expected one of run s0's estimate counts"):
        op.profile(run, 25, "SOL1", points=3, span=0.2, n_samples=4)


def test_the_command_writes_the_table_and_its_numbers(tmp_path, capsys):
    import json

    run, _, _ = _recorded(20)
    record = tmp_path / "run.json"
    record.write_text(json.dumps({"runs": [run]}))
    out = tmp_path / "profile.md"
    argv = ["--record", str(record), "--seeds", "0", "--at", "20", "--control", "SQ1"]
    argv += ["--points", "3", "--samples", "4"]
    assert op.main(argv + ["--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert out.read_text() == printed and "along SQ1 through" in printed
    saved = json.loads((tmp_path / "profile.json").read_text())
    assert saved["settings"]["control"] == "SQ1" and [r["seed"] for r in saved["rows"]] == [0]
    with pytest.raises(SystemExit):
        op.main(["--record", str(record), "--seeds", "5", "--control", "SQ1"])  # no such seed recorded
