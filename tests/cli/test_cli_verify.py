"""``multipoint run --verify``: one full query at the recommended controls after the run, printed and recorded
with every point it measured; a query that fails is recorded with its reason and warned of."""

from __future__ import annotations

import json
import math

import torch

from multipoint.cli.main import main
from multipoint.record.store import read_jsonl

FAST = {
    "bax": {
        "n_initial": 3,
        "n_samples": 4,
        "n_features": 128,
        "seed": 1,
        "model": {"fit_maxiter": 40},
        "acquisition": {"n_candidates": 64, "n_starts": 2, "steps": 2},
    },
    "problem": {"scan_points": 7},
}


def _run(tmp_path, capsys):
    cfg = tmp_path / "fast.json"
    cfg.write_text(json.dumps(FAST))
    out = tmp_path / "run"
    code = main(["run", "toy-parabola", "-n", "5", "--config", str(cfg), "--out", str(out), "--quiet", "--verify"])
    return out, code, capsys.readouterr()


def test_the_verification_is_measured_at_the_estimate_and_recorded(tmp_path, capsys):
    out, code, printed = _run(tmp_path, capsys)
    assert code in (0, 3), printed.err  # 3: a warning about a vague 5-measurement estimate is allowed
    rows = read_jsonl(out / "verification.jsonl")
    assert len(rows) == 1
    row = rows[0]
    final = [r for r in read_jsonl(out / "estimates.jsonl") if r.get("final")][-1]
    assert row["controls"] == final["controls"] and row["reason"] is None
    # every point of the scan is kept: 7 settings at the estimate's controls, the readings beside them
    points = torch.tensor(row["points"])
    assert row["n_measurements"] == 7 == points.shape[0] == len(row["values"])
    assert torch.allclose(points[:, :2], torch.tensor(list(final["controls"].values())).expand(7, 2))
    lo, hi = row["interval"]
    assert math.isfinite(row["value"]) and lo < hi
    assert f"verification at the estimate: measured objective {row['value']:.6g}, interval [" in printed.out
    # and the report says it
    assert main(["report", str(out), "--out", str(tmp_path / "report")]) == 0
    summary = next((tmp_path / "report").glob("*.md")).read_text()
    assert f"Verified at the estimate: measured objective {row['value']:.6g}, interval [" in summary


def test_a_failing_verification_is_recorded_and_warned_of(tmp_path, capsys, monkeypatch):
    from multipoint_toys.parabola import ToyParabola

    def refuse(self, controls):
        raise RuntimeError("the machine refused the scan")

    monkeypatch.setattr(ToyParabola, "query_objective", refuse)
    out, code, printed = _run(tmp_path, capsys)
    assert code == 3  # the run itself finished: warnings, not a stop
    row = read_jsonl(out / "verification.jsonl")[0]
    assert row["reason"] == "RuntimeError: the machine refused the scan" and row["points"] == []
    assert "warning: the verification query at the estimate failed: RuntimeError: the machine refused" in printed.err
    assert len(read_jsonl(out / "measurements.jsonl")) == 5  # the run's own record is whole
