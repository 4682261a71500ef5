"""``bench/estimate_diagnosis.py``: the model's view at the known optimum and at a run's estimate."""

import json
import subprocess
import sys
from dataclasses import asdict
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "bench"))

from estimate_diagnosis import diagnose, noise_sensitivity, rounded  # noqa: E402
from paper import RunSpec, make_benchmark_problem  # noqa: E402


@pytest.fixture(scope="module")
def dense_record():
    """A BAX-like record on toy-parabola: 400 random low-noise measurements, the 'estimate' a far corner.

    (400, because with 150 random points over the 3-d joint domain the model does not yet pin the invariant
    at the optimum down: the virtual objective fails on half the samples there.)"""
    spec = RunSpec("bax", "toy-parabola", 0.01, 0, 400, bax={"n_samples": 8, "n_initial": 6})
    problem = make_benchmark_problem(spec)
    X = problem.domain.random(400, generator=torch.Generator().manual_seed(3))
    Y = problem.measure(X).values
    corner = torch.tensor([[-0.9, 0.9]], dtype=torch.float64)
    true_corner = float(problem.true_objective(corner)[0] / problem.optimum.value)
    return dict(
        key="bax/toy-parabola/noise=0.01/seed=0",
        spec=asdict(spec),
        points=X.tolist(),
        values=Y.tolist(),
        measurements=[400],
        estimate_controls=corner.tolist(),
        ratio=[true_corner],
    ), true_corner


def test_a_well_measured_model_sees_the_known_optimum_and_the_bad_estimate(dense_record):
    record, true_corner = dense_record
    out = diagnose(record, n_samples=64)
    assert true_corner > 1.5  # the corner is far from the optimum (sqrt(a c) there vs sqrt(0.1))
    assert out["true_at_estimate"] == pytest.approx(true_corner, abs=1e-4)
    # the closed-form optimum: the model's objective there is the true minimum, to a few percent
    assert out["model_at_optimum"] == pytest.approx(1.0, abs=0.08)
    assert out["model_at_estimate"] == pytest.approx(true_corner, rel=0.15)
    assert out["p_optimum_better"] > 0.95
    assert out["model_at_optimum_valid"] > 56 and out["measurements"] == 400 == out["estimate_made_at"]


def test_it_uses_the_last_estimate_made_with_at_most_that_many_measurements(dense_record):
    record, _ = dense_record
    record = dict(
        record,
        measurements=[100, 400],
        estimate_controls=[[0.35, -0.25]] + record["estimate_controls"],
        ratio=[1.0] + record["ratio"],
    )
    out = diagnose(record, at=120, n_samples=16)
    assert (out["measurements"], out["estimate_made_at"], out["true_at_estimate"]) == (120, 100, 1.0)


def test_bad_requests_name_what_is_wrong(dense_record):
    record, _ = dense_record
    with pytest.raises(ValueError, match="at=0: expected 1 to 400"):
        diagnose(record, at=0)
    with pytest.raises(ValueError, match="first estimate after 400"):
        diagnose(record, at=40)
    no_points = {k: v for k, v in record.items() if k not in ("points", "values")}
    with pytest.raises(ValueError, match="no recorded measurements"):
        diagnose(no_points)


def test_command_line_prints_one_line_per_bax_run(dense_record, tmp_path):
    record, true_corner = dense_record
    path = tmp_path / "runs.json"
    path.write_text(json.dumps({"runs": [record, dict(record, key="bo/x", spec=dict(record["spec"], algorithm="bo"))]}))
    proc = subprocess.run(
        [sys.executable, str(ROOT / "bench" / "estimate_diagnosis.py"), str(path), "--samples", "16"],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=ROOT,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    lines = [json.loads(line) for line in proc.stdout.splitlines()]
    assert [line["key"] for line in lines] == [record["key"]]
    assert lines[0]["true_at_estimate"] == pytest.approx(true_corner, abs=1e-4)


def test_sample_argmins_and_a_refit_with_other_model_settings(dense_record):
    record, _ = dense_record
    out = diagnose(record, n_samples=16, model={"max_lengthscale": 0.5})
    # the refit honours the bound on every lengthscale of every observable
    assert max(max(ls) for ls in out["lengthscales"]) <= 0.5 + 1e-9
    arg = out["argmins"]
    assert arg["samples"] == 8 and 0 < arg["valid"] <= 8  # the step's own draw: the run's n_samples
    assert set(arg["at_bound"]) == {"x1", "x2"}  # per control, by name
    assert all(0.0 <= f <= 1.0 for f in arg["at_bound"].values())
    # no control setting beats the stored true optimum (the closed form of toy-parabola)
    assert arg["true_median"] >= 1.0 - 1e-9
    # the well-measured model's sample minima lie near the optimum, not at the box's corners
    assert arg["true_median"] < 1.2


def test_unknown_model_settings_are_refused_by_name(dense_record):
    from pydantic import ValidationError

    record, _ = dense_record
    with pytest.raises(ValidationError, match="max_lengthscal"):
        diagnose(record, n_samples=8, model={"max_lengthscal": 2})


def test_command_line_seed_filter_names_what_it_did_not_find(dense_record, tmp_path):
    record, _ = dense_record
    path = tmp_path / "runs.json"
    path.write_text(json.dumps({"runs": [record]}))
    proc = subprocess.run(
        [sys.executable, str(ROOT / "bench" / "estimate_diagnosis.py"), str(path), "--seeds", "7,9"],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=ROOT,
    )
    assert proc.returncode == 2 and "no Multipoint-BAX runs of seeds [7, 9]" in proc.stderr


def test_noise_sensitivity_remeasures_the_runs_points(dense_record):
    record, _ = dense_record
    out = noise_sensitivity(record, at=None, draws=2)
    assert len(out["renoise"]) == 2
    # 400 points at a small noise pin the closed-form optimum down, with or without noise
    for estimate in [out["clean"], *out["renoise"]]:
        assert 1.0 - 1e-9 <= estimate["true"] <= 1.05
        assert len(estimate["controls"]) == 2
    # fresh noise draws are other data: the two refits land on other controls, the clean one on a third
    a, b, c = out["renoise"][0]["controls"], out["renoise"][1]["controls"], out["clean"]["controls"]
    assert a != b and c not in (a, b)


def test_lengthscales_of_any_shape_are_rounded():
    # the "features" structure fits a row of control lengthscales per feature, (F, dc): nested lists
    assert rounded([[0.12345, 2.0], [1.23456, 0.5]]) == [[0.123, 2.0], [1.235, 0.5]]
    assert rounded([0.98765, 3.0]) == [0.988, 3.0] and rounded(0.55555, 2) == 0.56


def test_noise_sensitivity_with_other_estimate_settings(dense_record):
    from pydantic import ValidationError

    record, _ = dense_record
    plain = noise_sensitivity(record, at=None, draws=0)["clean"]
    averse = noise_sensitivity(record, at=None, draws=0, estimate={"estimate_risk": 0.5})["clean"]
    # the setting reaches the estimate (another minimiser), and both still find the closed-form optimum
    assert averse["controls"] != plain["controls"]
    for estimate in (plain, averse):
        assert 1.0 - 1e-9 <= estimate["true"] <= 1.05
    with pytest.raises(ValidationError, match="estimate_rsk"):
        noise_sensitivity(record, at=None, draws=0, estimate={"estimate_rsk": 1.0})
