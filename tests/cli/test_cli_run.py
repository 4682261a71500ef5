"""The command line end to end on a toy problem: a run without the monitor, then its report."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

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

# the run in a fresh interpreter, so that sys.modules shows what a run without the monitor really imports
SCRIPT = """
import sys
from multipoint.cli.main import main
rc = main(sys.argv[1:])
loaded = sorted(m for m in sys.modules if m == "rerun" or m.startswith("rerun.") or m.startswith("rerun_"))
print("LOADED=" + ",".join(loaded))
sys.exit(rc)
"""


@pytest.fixture(scope="module")
def cli_run(tmp_path_factory):
    base = tmp_path_factory.mktemp("cli")
    cfg = base / "fast.json"
    cfg.write_text(json.dumps(FAST))
    out = base / "run"
    proc = subprocess.run(
        [
            sys.executable,
            "-c",
            SCRIPT,
            "run",
            "toy-parabola",
            "--measurements",
            "4",
            "--config",
            str(cfg),
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "COLUMNS": "100"},
    )
    return out, proc


def test_run_without_monitor_never_imports_rerun(cli_run):
    out, proc = cli_run
    # finished; at 4 measurements the estimate may rest on too few samples for a spread: a warning, exit 3
    assert proc.returncode == 0 or proc.returncode == 3 and "warning: the estimate's objective" in proc.stderr, (
        proc.stderr
    )
    assert "LOADED=\n" in proc.stdout  # not rerun, nor any of its modules
    assert not list(out.glob("*.rrd"))


def test_run_prints_progress_and_estimate(cli_run):
    out, proc = cli_run
    lines = [ln for ln in proc.stderr.splitlines() if ln.startswith("[")]
    # stderr is a pipe here: one line per measurement, no bar redrawing
    assert [ln.split("]")[0] for ln in lines] == ["[1/4", "[2/4", "[3/4", "[4/4"]
    assert "\r" not in proc.stderr and "note:" not in proc.stderr  # 4 measurements: one past the initial design
    assert "objective" in lines[-1] and "±" in lines[-1]
    final = [json.loads(x) for x in (out / "estimates.jsonl").read_text().splitlines()][-1]
    assert final["final"] and f"x1={final['controls']['x1']:.6g}" in proc.stdout


def test_record_files(cli_run):
    out, _ = cli_run
    for name in ("run.json", "measurements.jsonl", "estimates.jsonl", "steps.jsonl", "diagnostics.jsonl"):
        assert (out / name).exists(), name
    meta = json.loads((out / "run.json").read_text())
    assert meta["known_optimum"]["value"] == pytest.approx(0.1**0.5)
    assert len((out / "measurements.jsonl").read_text().splitlines()) == 4


def test_report_writes_its_files_from_the_record(cli_run, tmp_path, capsys):
    from multipoint.cli.main import main

    out, _ = cli_run
    dest = tmp_path / "rep"
    assert main(["report", str(out), "--out", str(dest)]) == 0
    names = {"convergence.png", "posterior_scans.png", "controls.png", "summary.md"}
    assert {Path(p).name for p in capsys.readouterr().out.split()} == names
    for png in names - {"summary.md"}:
        data = (dest / png).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000
    summary = (dest / "summary.md").read_text()
    final = [json.loads(x) for x in (out / "estimates.jsonl").read_text().splitlines()][-1]
    assert "# Run report: toy-parabola" in summary
    assert f"| x1 | {final['controls']['x1']:.6g} | {final['argmin']['x1']:.6g} |" in summary  # with its argmin
    assert "measurements: 4 of 4 (0 failed)" in summary
    assert "× the known optimum 0.316228" in summary
    for png in names - {"summary.md"}:
        assert f"]({png})" in summary


def test_report_shows_the_objective_as_the_record_says(cli_run, tmp_path, capsys):
    """A record whose problem reads its objective in mm (x 1000): the report scales what the record holds."""
    import shutil

    from multipoint.cli.main import main

    out = tmp_path / "run"
    shutil.copytree(cli_run[0], out)
    meta = json.loads((out / "run.json").read_text())
    meta["problem"]["objective_display"] = dict(name="width", unit="mm", scale=1000.0)
    (out / "run.json").write_text(json.dumps(meta))
    assert main(["report", str(out), "--out", str(tmp_path / "rep")]) == 0
    capsys.readouterr()
    summary = (tmp_path / "rep" / "summary.md").read_text()
    final = [json.loads(x) for x in (out / "estimates.jsonl").read_text().splitlines()][-1]
    # a spread of None (too few valid samples) is shown as nan
    mean, std = (1000 * final[k] if final[k] is not None else math.nan for k in ("objective_mean", "objective_std"))
    assert f"Width at the estimate: {mean:.6g} ± {std:.3g} mm over" in summary
    assert f"× the known optimum {1000 * 0.1**0.5:.6g} mm" in summary


def test_a_run_within_the_initial_design_says_so_before_it_starts(tmp_path, capsys):
    from multipoint.cli.main import main

    assert main(["run", "toy-parabola", "-n", "3", "--out", str(tmp_path / "run"), "--quiet"]) == 3  # warnings
    printed = capsys.readouterr()
    assert printed.err.startswith(
        "note: --measurements 3 is within the initial design of 10 random points "
        "(bax.n_initial): no model-based step and no estimate"
    )
    assert "warning: no estimate: too few valid measurements" in printed.err
    assert len((tmp_path / "run" / "measurements.jsonl").read_text().splitlines()) == 3
